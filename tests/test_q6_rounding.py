"""index.fuse.round_scores: a chain atom's per-motion scores rounded in one compiled pass,
exactly as Python's round(v, 6) rounds each (MotionBest.score, what a Result reports)."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from index.fuse import round_scores


@settings(max_examples=200, deadline=None)
@given(st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                          st.floats(0.0, 1.0),
                          st.integers(0, 10 ** 6).map(lambda k: (k + 0.5) / 1e6),
                          st.sampled_from([1.25e-5, 0.1234565, 0.0000005, 2.5e9, 0.0, 1.0, -0.0, -1e-7])),
                max_size=40))
def test_round_scores_is_pythons_round(values):
    got = round_scores(np.array(values, dtype=np.float64)).tolist()
    want = [round(v, 6) for v in values]
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert (g == w and np.signbit(g) == np.signbit(w)) or (g != g and w != w)


def test_chain_scores_and_their_neighbours_round_as_python_rounds():
    """Every score a chain match can have on short matches (1 - (0.5 gaps + 0.5 deviations) /
    length, deviations in halves and thirds of a tolerance) and the doubles next to them, plus
    exact midpoints of the 6th decimal (half to even)."""
    n = np.arange(1, 301, dtype=np.float64)[:, None]
    pen = (np.arange(0, 301, dtype=np.float64) / 6)[None, :]
    v = np.maximum(0.0, 1.0 - pen / n).ravel()
    v = np.concatenate([v, np.arange(1, 40_001, 2) / 128 / 313, (np.arange(0, 20_000) + 0.5) / 1e6])
    v = np.concatenate([v, np.nextafter(v, 0.0), np.nextafter(v, 2.0)])
    assert round_scores(v).tolist() == [round(x, 6) for x in v.tolist()]


def test_round_scores_takes_any_float_array():
    assert round_scores(np.zeros(0)).tolist() == []
    x = np.array([0.12345651, 0.5, 0.9999996], dtype=np.float32)  # widened first, as .tolist() does
    assert round_scores(x).tolist() == [round(v, 6) for v in x.astype(np.float64).tolist()]
    strided = np.linspace(0, 1, 41)[::4]
    assert round_scores(strided).tolist() == [round(v, 6) for v in strided.tolist()]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(0, 10 ** 7), min_size=1, max_size=60), st.booleans())
def test_the_compiled_median_is_numpys(values, repeated):
    """The fusion's median of the keyframes per motion, worked out in the compiled ranking
    (``index.fuse._median_of``), is ``float(np.median(...))`` (ties and repeats included)."""
    from index.fuse import _median_of

    a = np.array(values * (3 if repeated else 1), dtype=np.int64)
    before = a.copy()
    assert _median_of(a) == float(np.median(a))
    assert a.tolist() == before.tolist()  # (worked on a copy)


def test_the_compiled_median_on_many_lengths():
    from index.fuse import _median_of

    rng = np.random.default_rng(3)
    for n in list(range(1, 40)) + [173, 174, 1740, 17401]:
        a = rng.integers(1, 3000, n)
        assert _median_of(a) == float(np.median(a)), n
