"""capture.keyselect: which keys characterise a performance."""
from __future__ import annotations

import numpy as np
import pytest

from capture.keyselect import KeyStats, divergence, score_keys, select_keys
from capture.querybuild import QueryParams
from keys.alphabet import Alphabet
from keys.sequence import KeySequence, MotionKeys

NUMERIC = Alphabet(0.0, 9.0, 1.0)
P = QueryParams(tolerance=0, stillness=0.0)


def motion(name: str, **symbols) -> MotionKeys:
    n = len(next(iter(symbols.values())))
    f = np.arange(n)
    return MotionKeys(name, n / 30.0, 30.0, {k: KeySequence(k, f, f / 30.0, np.asarray(v)) for k, v in symbols.items()})


def test_stats_count_symbols_and_surprisal_orders_rarity():
    db = [motion("a", k=[0, 0, 0, 1]), motion("b", k=[0, 0, 2, 2])]
    st = KeyStats.from_motion_keys(db, {"k": NUMERIC})
    assert st.counts["k"][:3].tolist() == [5, 1, 2] and st.motions == 2
    assert st.band_surprisal("k", 1, 1) > st.band_surprisal("k", 2, 2) > st.band_surprisal("k", 0, 0)
    assert st.band_surprisal("k", 0, 9) < 0.01  # everything: no information
    assert st.band_surprisal("unknown", 0, 0) == 1.0
    again = KeyStats.from_json(st.to_json())
    assert np.array_equal(again.counts["k"], st.counts["k"])
    assert st.keyframes.tolist() == [4, 4] and np.array_equal(again.keyframes, st.keyframes)


def test_constant_key_scores_zero_and_varying_key_wins():
    perf = motion("p", flat=[4] * 12, varied=[0, 0, 3, 3, 6, 6, 3, 3, 0, 0, 3, 3], few=[0] * 6 + [5] * 6)
    al = {k: NUMERIC for k in perf.sequences}
    scores = {s.key: s for s in score_keys(perf.sequences, al, params=P)}
    assert scores["flat"].bits == 0
    assert scores["varied"].bits > scores["few"].bits > 0
    assert select_keys(perf.sequences, al, params=P, n_keys=2) == ["varied", "few"]


def test_database_rarity_beats_mere_variation():
    # "common" varies more, but only between values every clip shows; "rare" shows a value no
    # clip of the database holds
    rng = np.random.default_rng(0)
    db = [motion(f"m{i}", common=list(rng.integers(0, 3, 40)), rare=[1] * 40) for i in range(20)]
    al = {"common": NUMERIC, "rare": NUMERIC}
    st = KeyStats.from_motion_keys(db, al)
    perf = motion("p", common=[0, 0, 1, 1, 2, 2, 0, 0, 1, 1, 2, 2, 0, 0], rare=[1, 1, 1, 8, 8, 8, 8, 8, 1, 1, 1, 1, 1, 1])
    assert select_keys(perf.sequences, al, params=P, n_keys=1) == ["common"]  # no stats: variation
    assert select_keys(perf.sequences, al, stats=st, params=P, n_keys=1) == ["rare"]


def test_redundant_keys_are_skipped():
    a = [0, 0, 3, 3, 6, 6, 3, 3, 0, 0]
    perf = motion("p", a=a, a_copy=[v + 1 for v in a], other=[0, 0, 0, 5, 5, 5, 5, 2, 2, 2])
    al = {k: NUMERIC for k in perf.sequences}
    chosen = select_keys(perf.sequences, al, params=P, n_keys=2)
    assert chosen[1] == "other" and set(chosen) & {"a", "a_copy"}
    assert len(select_keys(perf.sequences, al, params=P, n_keys=3)) == 3  # filled up


def test_divergence_selection_prefers_unusual_values():
    rng = np.random.default_rng(1)
    db = [motion(f"m{i}", usual=list(rng.integers(0, 4, 30)), odd=list(rng.integers(0, 4, 30))) for i in range(10)]
    al = {"usual": NUMERIC, "odd": NUMERIC}
    st = KeyStats.from_motion_keys(db, al)
    # both vary equally; "odd" does so among values the database never holds
    perf = motion("p", usual=[0, 1, 2, 3] * 3, odd=[6, 7, 8, 9] * 3)
    assert divergence(st.counts["odd"], perf.sequences["odd"].symbols) > divergence(st.counts["usual"], perf.sequences["usual"].symbols)
    assert select_keys(perf.sequences, al, stats=st, params=P, n_keys=1, method="kl") == ["odd"]


def test_noise_sensitivity_measures_and_discounts_fragile_keys():
    from capture.keyselect import noise_sensitivity

    clean = motion("c", steady=[0, 0, 4, 4, 0, 0, 4, 4], fragile=[0, 0, 4, 4, 0, 0, 4, 4])
    noisy = motion("n", steady=[0, 0, 4, 4, 0, 0, 4, 4], fragile=[9, 1, 7, 4, 2, 8, 4, 6])
    al = {"steady": NUMERIC, "fragile": NUMERIC}
    noise = noise_sensitivity([clean.sequences], [noisy.sequences], al)
    assert noise["steady"] == 0.0 and noise["fragile"] > 0.5
    st = KeyStats.from_motion_keys([clean], al)
    # judged on every segment (select_min_run=1), "fragile" varies most; noise discounts it
    assert select_keys(noisy.sequences, al, stats=st, params=P, n_keys=1, select_min_run=1) == ["fragile"]
    assert select_keys(noisy.sequences, al, stats=st.with_noise(noise), params=P, n_keys=1, select_min_run=1) == ["steady"]
    # by default one-keyframe segments are jitter: "fragile" says nothing even without noise figures
    assert select_keys(noisy.sequences, al, stats=st, params=P, n_keys=1) == ["steady"]
    assert KeyStats.from_json(st.with_noise(noise).to_json()).noise == noise


def test_stats_from_an_index_info_reply(tmp_path):
    """KeyStats.from_info reads Index.info()["key_stats"], also nested as the server sends it."""
    from index.build import build_index
    from index.engine import open_index

    db = [motion("a", k=[0, 0, 0, 1]), motion("b", k=[0, 0, 2, 2, 3])]
    expected = KeyStats.from_motion_keys(db, {"k": NUMERIC})
    with open_index(build_index(db, {"k": NUMERIC}, tmp_path / "idx")) as idx:
        info = idx.info()
    for doc in (info, {"index": info, "server": {"protocol": 1}}):
        st = KeyStats.from_info(doc)
        assert np.array_equal(st.counts["k"], expected.counts["k"]) and st.motions == 2
        assert st.keyframes.tolist() == [4, 5]
    assert KeyStats.from_info({"index": {"motions": 2}}) is None  # an index without statistics


def _gait_db(rng, n=30):
    """A database where ``cyc`` cycles 0-1-2 in every motion (a gait) and ``dir`` is mostly 0,
    with a run of 5 (a rare direction) in a few motions."""
    db = []
    for i in range(n):
        cyc = np.repeat(np.tile([0, 1, 2], 6), 2)
        d = np.zeros(len(cyc), dtype=int)
        if i % 10 == 0:
            d[10:20] = 5
        db.append(motion(f"m{i}", cyc=list(cyc), dir=list(d), other=list(rng.integers(0, 2, len(cyc)).repeat(1))))
    return db


def test_rarest_segment_beats_many_common_segments():
    # "cyc" has six segments of common values, "dir" two, one of them rare: summed bits
    # favour the cycle, the rarest segment (the sequence's frequency bound) the direction
    rng = np.random.default_rng(2)
    al = {"cyc": NUMERIC, "dir": NUMERIC, "other": NUMERIC}
    st = KeyStats.from_motion_keys(_gait_db(rng), al)
    perf = motion("p", cyc=[0, 0, 1, 1, 2, 2] * 2, dir=[0, 0, 0, 5, 5, 5, 5, 5, 5, 5, 5, 5], other=[0] * 12)
    assert select_keys(perf.sequences, al, stats=st, params=P, n_keys=1, method="bits") == ["cyc"]
    assert select_keys(perf.sequences, al, stats=st, params=P, n_keys=1) == ["dir"]
    scores = {s.key: s.bits for s in score_keys(perf.sequences, al, stats=st, params=P)}
    assert scores["dir"] == max(st.band_surprisal("dir", 0, 0), st.band_surprisal("dir", 5, 5)) * 1.0


def test_weak_third_key_does_not_dilute_the_fused_query():
    a = [0, 0, 3, 3, 6, 6, 3, 3, 0, 0, 3, 3]
    b = [0, 0, 0, 5, 5, 5, 2, 2, 2, 2, 2, 2]
    c = [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 2, 2]
    db = [motion(f"m{i}", a=[9] * 12, b=[9] * 12, c=[1] * 6 + [2] * 6) for i in range(20)]
    al = {k: NUMERIC for k in "abc"}
    st = KeyStats.from_motion_keys(db, al)
    perf = motion("p", a=a, b=b, c=c)
    scores = {s.key: s.bits for s in score_keys(perf.sequences, al, stats=st, params=P)}
    assert scores["c"] > 0 and scores["c"] < 0.7 * scores["a"]  # "c" varies among common values
    assert select_keys(perf.sequences, al, stats=st, params=P, n_keys=3) == ["a", "b"]
    assert set(select_keys(perf.sequences, al, stats=st, params=P, n_keys=3, min_share=0.0)) == {"a", "b", "c"}


def test_short_performance_falls_back_to_every_segment():
    perf = motion("p", k=[0, 3, 6, 3, 0, 3], flat=[2] * 6)  # no segment lasts two keyframes
    al = {"k": NUMERIC, "flat": NUMERIC}
    assert score_keys(perf.sequences, al, params=P)[0].bits == 0
    assert select_keys(perf.sequences, al, params=P, n_keys=1) == ["k"]


from hypothesis import given, settings, strategies as hst  # noqa: E402


@given(hst.lists(hst.integers(0, 9), max_size=60), hst.integers(0, 3))
def test_run_segments_equal_the_keyframe_segmentation(symbols, tolerance):
    from capture.keyselect import run_segments
    from capture.querybuild import segment_symbols

    s = np.repeat(np.asarray(symbols, dtype=np.int64), 1 + np.arange(len(symbols)) % 3)  # runs of 1-3
    assert run_segments(s, tolerance) == segment_symbols(s, tolerance)


@given(hst.lists(hst.integers(0, 20), min_size=1, max_size=12), hst.lists(hst.tuples(hst.integers(-3, 25), hst.integers(0, 25)), max_size=10))
def test_band_surprisals_equal_band_surprisal(counts, bands):
    st = KeyStats({"k": np.asarray(counts, dtype=np.int64)}, 1)
    lows = np.array([a for a, _ in bands], dtype=np.int64)
    highs = np.array([b for _, b in bands], dtype=np.int64)
    got = st.band_surprisals("k", lows, highs)
    want = [st.band_surprisal("k", int(a), int(b)) for a, b in bands]
    assert np.allclose(got, want, rtol=0, atol=1e-12)
    assert np.array_equal(st.band_surprisals("other", lows, highs), np.ones(len(bands)))


def test_a_key_holding_one_rare_value_scores_its_surprisal():
    """A key with one lasting segment scores 0 unless its value is rare (QueryParams.single_bits),
    then its surprisal; a lone jitter keyframe never counts as that segment."""
    db = [motion("db", rare=[1] * 78 + [8, 8], common=[1] * 80, other=[0, 5] * 40)]  # 8: 4.9 bits
    al = {k: NUMERIC for k in db[0].sequences}
    st = KeyStats.from_motion_keys(db, al)
    perf = motion("p", rare=[8] * 10, common=[1] * 10, other=[0, 0, 0, 0, 0, 5, 5, 5, 5, 5])
    scores = {s.key: s for s in score_keys(perf.sequences, al, stats=st, params=P)}
    assert scores["rare"].bits == st.band_surprisal("rare", 8, 8) > 4 and scores["rare"].segments == 1
    assert scores["common"].bits == 0 and scores["other"].bits > 0
    assert select_keys(perf.sequences, al, stats=st, params=P, n_keys=2) == ["rare", "other"]
    off = QueryParams(tolerance=0, stillness=0.0, single_bits=float("inf"))
    assert {s.key: s.bits for s in score_keys(perf.sequences, al, stats=st, params=off)}["rare"] == 0
    assert {s.key: s.bits for s in score_keys(perf.sequences, al, params=P)}["rare"] == 0  # no statistics
    jitter = motion("j", rare=[1, 1, 1, 1, 8, 1, 1, 1, 1, 1], common=[1] * 10, other=[0] * 5 + [5] * 5)
    assert {s.key: s.bits for s in score_keys(jitter.sequences, al, stats=st, params=P)}["rare"] == 0


def test_robustness_discounts_by_the_measured_noise_and_floors_at_zero():
    from capture.keyselect import NOISE_WEIGHT, KeyStats, robustness

    st = KeyStats({"a": np.ones(3, np.int64)}, 1, {"a": 0.1, "b": 1.0 / NOISE_WEIGHT + 0.01})
    assert robustness(st, "a") == pytest.approx(1 - NOISE_WEIGHT * 0.1)
    assert robustness(st, "b") == 0.0 and robustness(st, "unknown") == 1.0 and robustness(None, "a") == 1.0


# ----------------------------------------------------------------------------- compiled == plain

CATEGORICAL = Alphabet.categorical(["still", "moving", "left", "right"])


def draw_run_symbols(draw, top: int, length: int, max_run: int) -> np.ndarray:
    """int64 ``[length]`` symbols in runs of 1..``max_run`` of values 0..``top``, the last run
    stretched to the length (a hypothesis ``draw``; tests/test_querybuild.py draws so too)."""
    runs = draw(hst.lists(hst.tuples(hst.integers(0, top), hst.integers(1, max_run)), max_size=length))
    sym = np.repeat([v for v, _ in runs], [r for _, r in runs])[:length].astype(np.int64) if runs else np.zeros(0, np.int64)
    return np.concatenate([sym, np.full(length - len(sym), sym[-1] if len(sym) else 0, np.int64)])


def draw_key_stats(draw, alphabets: dict) -> KeyStats | None:
    """None, or statistics over some of ``alphabets``' keys: random counts per symbol and
    noise sensitivities (a hypothesis ``draw``)."""
    if not draw(hst.booleans()):
        return None
    counts = {k: np.asarray(draw(hst.lists(hst.integers(0, 50), min_size=a.size, max_size=a.size)), np.int64)
              for k, a in alphabets.items() if draw(hst.integers(0, 5))}
    noise = {k: draw(hst.floats(0.0, 0.4)) for k in alphabets if draw(hst.booleans())}
    return KeyStats(counts, 3, noise)


@hst.composite
def performances(draw, equal_lengths=True):
    """(sequences, alphabets, stats or None): 1-6 keys, numeric or categorical, symbols mostly in
    their alphabet (now and then past it: the plain loop's case), statistics with noise."""
    n_keys = draw(hst.integers(1, 6))
    n = draw(hst.integers(0, 30))
    seqs, alphabets = {}, {}
    for i in range(n_keys):
        alphabet = draw(hst.sampled_from([NUMERIC, CATEGORICAL, Alphabet(0.0, 3.0, 1.0)]))
        length = n if equal_lengths else draw(hst.integers(0, 30))
        top = alphabet.size - 1 + (1 if draw(hst.integers(0, 9)) == 0 else 0)
        sym = draw_run_symbols(draw, top, length, 4)
        name = f"k{i}" if draw(hst.booleans()) else f"z{n_keys - i}"  # dict order is not name order
        f = np.arange(length)
        seqs[name] = KeySequence(name, f, f / 30.0, sym)
        if draw(hst.integers(0, 7)):  # now and then a key without an alphabet
            alphabets[name] = alphabet
    return seqs, alphabets, draw_key_stats(draw, alphabets)


query_params = hst.builds(
    QueryParams, tolerance=hst.integers(0, 2), min_run=hst.integers(1, 3), max_segments=hst.integers(1, 5),
    min_segments=hst.integers(1, 3), single_bits=hst.sampled_from([0.5, 2.0, 4.0, float("inf")]),
    stillness=hst.sampled_from([0.0, 0.05, 0.3]))


@given(performances(), query_params, hst.sampled_from(["rarest", "bits"]), hst.integers(1, 3), hst.integers(1, 4),
       hst.sampled_from([0.0, 0.5, 0.8]))
@settings(max_examples=400, deadline=None)
def test_compiled_selection_equals_the_plain_loops(perf, params, method, select_min_run, n_keys, max_overlap):
    from capture.keyselect import _score_keys_python, _select_keys_python

    seqs, alphabets, stats = perf
    kw = dict(stats=stats, params=params, method=method, select_min_run=select_min_run)
    assert score_keys(seqs, alphabets, **kw) == _score_keys_python(seqs, alphabets, **kw)
    kw.update(n_keys=n_keys, max_overlap=max_overlap)
    assert select_keys(seqs, alphabets, **kw) == _select_keys_python(seqs, alphabets, **kw)
    if stats is not None:  # again from the tables built by the first call
        assert select_keys(seqs, alphabets, **kw) == _select_keys_python(seqs, alphabets, **kw)


@given(performances(equal_lengths=False), query_params, hst.sampled_from(["rarest", "bits"]))
@settings(max_examples=150, deadline=None)
def test_compiled_scores_equal_the_plain_loop_for_sequences_of_any_length(perf, params, method):
    from capture.keyselect import _score_keys_python

    seqs, alphabets, stats = perf
    kw = dict(stats=stats, params=params, method=method)
    assert score_keys(seqs, alphabets, **kw) == _score_keys_python(seqs, alphabets, **kw)


def test_selection_on_bandai_clips_equals_the_plain_loops(shared_data):
    """Every 7th Bandai clip with the database's own statistics (the compiled scoring reads
    per-key tables built once; the plain loop counts per segment)."""
    from capture.keyselect import _select_keys_python
    from keys.extract import extract
    from keys.io import load_motion
    from keys.registry import default_registry

    registry = default_registry()
    files = sorted((shared_data / "bandai1" / "bvh").glob("*.bvh"))[::7]
    mks = [extract(load_motion(f), registry) for f in files]
    alphabets = registry.alphabets()
    st = KeyStats.from_motion_keys(mks, alphabets)
    p = QueryParams(tolerance=1, max_segments=3)
    for mk in mks:
        assert select_keys(mk.sequences, alphabets, stats=st, params=p) == \
            _select_keys_python(mk.sequences, alphabets, stats=st, params=p)


def test_a_single_rare_band_past_its_alphabet_goes_to_the_plain_loop():
    """A key left with one lasting band whose value lies past its alphabet (the surprisal
    tables end there): the compiled scoring gives up (it must not read the next key's table)
    and the plain loop scores it; the random performances above reach this rarely."""
    from capture.keyselect import _score_keys_python, _scores
    from capture.querybuild import pack_symbols

    small = Alphabet(0.0, 3.0, 1.0)  # symbols 0..3
    seqs = {"a": KeySequence("a", np.arange(8), np.arange(8) / 30.0, np.full(8, 5)),  # past it
            "b": KeySequence("b", np.arange(8), np.arange(8) / 30.0, np.array([0, 0, 1, 1, 2, 2, 3, 3]))}
    alphabets = {"a": small, "b": NUMERIC}
    stats = KeyStats({"a": np.array([50, 50, 50, 1]), "b": np.arange(10) + 1}, 3, {})
    p = QueryParams(tolerance=0, stillness=0.0, min_segments=2, single_bits=0.5)
    assert _scores(seqs, alphabets, stats, p, "rarest", 2, (0, 7), pack_symbols(seqs)) is None
    assert score_keys(seqs, alphabets, stats=stats, params=p) == _score_keys_python(seqs, alphabets, stats=stats, params=p)
    inside = {**seqs, "a": KeySequence("a", np.arange(8), np.arange(8) / 30.0, np.full(8, 3))}
    got = score_keys(inside, alphabets, stats=stats, params=p)
    assert got == _score_keys_python(inside, alphabets, stats=stats, params=p)
    assert {s.key: s.bits > 0 for s in got}["a"]  # the rare value 3, held throughout: worth its bits


def test_the_rows_memo_is_bounded_and_shared_by_threads():
    """``_SelectTable.rows``: one table serves every thread planning with the same
    statistics; its memo of key orders stays small, and threads evicting at once raise nothing."""
    import itertools
    import threading

    from capture.keyselect import _select_table

    alphabets = {f"k{i}": NUMERIC for i in range(5)}
    table = _select_table(alphabets, KeyStats({}, 1), 0)
    orders = list(itertools.permutations(list(alphabets) + ["none"], 3))  # 120 orders
    errors = []

    def plan():
        try:
            for names in orders:
                got = table.rows(names)
                assert got.tolist() == [table.row.get(k, -1) for k in names]
        except Exception as exc:  # noqa: BLE001 - any error fails the test below
            errors.append(exc)

    threads = [threading.Thread(target=plan) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert len(table.rows_of) <= 64 + len(threads)
