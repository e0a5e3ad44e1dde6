"""Prepared atoms (index.query.prepared, through index.fuse's per-motion path): the atoms of
perform's fixed shape matched in one compiled call equal the general compile and match, on
random atoms of that shape over seeded databases; anything else, and every error, goes to
the general path."""
from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from index import fuse
from index.build import build_index
from index.engine import SCAN_ALL_RUNS, open_index
from index.fuse import AtomError, fuse_search, motion_keyframes
from index.query import QueryTimeout, QueryValueError, prepared
from keys.alphabet import Alphabet

import test_engine as engine_tests  # noqa: E402  (its golden databases' maker)

golden = engine_tests.golden

#: the golden keys, and a numeric key of 300 symbols (a uint16 run text)
WIDE = {**golden.ALPHABETS, "wide": Alphabet(0.0, 299.0, 1.0)}


@pytest.fixture(scope="module")
def indexes(tmp_path_factory):
    """Seeded databases, built once: three of the golden keys, one with the wide key too.
    The compiled scan is loaded first, as a server's ``fuse.warm`` loads it (compiling it
    inside a query would spend the query's time budget)."""
    fuse.warm()
    out = []
    for seed, motions, run_p, alph in ((21, 12, 0.6, golden.ALPHABETS), (22, 30, 0.3, golden.ALPHABETS),
                                       (23, 20, 0.8, WIDE)):
        db = golden.synthetic_database(seed, motions=motions, max_keyframes=30, run_p=run_p, alphabets=alph)
        ix = open_index(build_index(db, alph, tmp_path_factory.mktemp(f"s7p{seed}") / "idx"))
        ix.warm(freeze=False)  # (the general path's kernels too: a compile inside a query spends its budget)
        out.append(ix)
    yield out
    for ix in out:
        ix.close()


def _element(alphabet: Alphabet):
    """An element of the prepared shape on ``alphabet``, now and then a value it lacks."""
    if alphabet.names is not None:
        return st.one_of(st.sampled_from(alphabet.names), st.sampled_from(["XX", "still", "lf"])).map(lambda n: f"{n}+")
    size = alphabet.size
    return st.one_of(
        st.integers(0, size + 1).map(lambda v: f"{v}+"),
        st.tuples(st.integers(0, size + 1), st.integers(0, 3)).map(lambda t: f"({t[0]}~{t[1]})+"))


@st.composite
def shaped_atom(draw, alphabets):
    key = draw(st.sampled_from(sorted(alphabets)))
    els = draw(st.lists(_element(alphabets[key]), min_size=1, max_size=4))
    return f"{key}: {' '.join(els)}"


def _prepared(index):
    """The prepared path of ``index`` as ``fn(text, budget)`` (None: not prepared)."""
    return lambda q, budget: index.prepared_best(q, time_budget_s=budget)


def _equal_best(a, b):
    for f in ("motion", "score", "start", "end", "covered"):
        x, y = getattr(a, f), getattr(b, f)
        assert x.dtype == y.dtype and x.tolist() == y.tolist(), f
    assert a.total == b.total
    rows = np.arange(len(b.motion))[::-1]  # any order of rows
    assert a.results(rows) == b.results(rows)
    assert a.fields(rows, lambda p: f"2.{p}") == b.fields(rows, lambda p: f"2.{p}")
    assert a.fields(rows) == b.fields(rows)


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data(), which=st.integers(0, 2))
def test_prepared_equals_general_motion_best(indexes, data, which):
    index = indexes[which]
    q = data.draw(shaped_atom(index.alphabets))
    fn = _prepared(index)
    try:
        ref = index.general_motion_best(q)  # the general path (compiles)
    except QueryValueError as exc:  # a bad value: the prepared path leaves it to the general one
        assert fn(q, None) is None, (q, exc)
        return
    got = fn(q, None)
    assert got is not None, q  # every valid atom of the shape is prepared on these small keys
    _equal_best(got, ref)


@settings(max_examples=40, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data(), which=st.integers(0, 2), limit=st.integers(1, 12))
def test_fused_search_with_prepared_atoms_equals_general(indexes, data, which, limit, monkeypatch_module):
    index = indexes[which]
    atoms = data.draw(st.lists(shaped_atom(index.alphabets), min_size=1, max_size=3))
    kf = motion_keyframes(index)

    def run():
        try:
            page = fuse_search(index, atoms, limit=limit, atom_limit=10_000, keyframes=kf, ranking=True)
        except AtomError as exc:
            return ("error", exc.atom, str(exc))
        rk = {k: v.tolist() for k, v in page.stats["ranking"].items()}
        return page.results, page.total, rk, page.stats["rank_keys"], page.stats["atom_totals"]

    got = run()
    with monkeypatch_module.context() as mp:
        mp.setattr(type(index), "prepared_best", lambda self, q, time_budget_s=None: None)
        ref = run()
    assert got == ref


@pytest.fixture(scope="module")
def monkeypatch_module():
    mp = pytest.MonkeyPatch()
    yield mp
    mp.undo()


@pytest.mark.parametrize("text", [
    "support: BF+ RF+", "support: BF+", "disp.right_hand: (3~1)+ 4+ (0~0)+", "a.b-c: x_1+ (12~3)+",
])
def test_read_shape_accepts_the_shape(text):
    atom = prepared.read_shape(text)
    assert atom is not None and atom.key == text.split(":")[0] and len(atom.elements) == len(text.split()) - 1


@pytest.mark.parametrize("text", [
    "support: BF+  RF+", "support:BF+", " support: BF+", "support: BF+ ", "support: BF", "support: BF* RF+",
    "support: _* BF+ _*", "support: BF+ ~1", "support: BF+ AND support: RF+", "support: BF+ $a", "support: AND+",
    "support: [BF RF]+", "support: (BF|RF)+", "disp.right_hand: (1..3)+", "disp.right_hand: ( 3~1)+",
    "support: BF{2,}", "(support: BF+)", "support: " + " ".join(["BF+"] * (prepared.MAX_ELEMENTS + 1)),
])
def test_read_shape_refuses_anything_else(text):
    assert prepared.read_shape(text) is None


def test_spec_of_is_the_general_sets():
    alph = golden.ALPHABETS["disp.right_hand"]  # 10 symbols
    spec = prepared.spec_of(prepared.read_shape("disp.right_hand: (0~2)+ 4+ (9~1)+ (5~0)+"), alph)
    assert spec.reshape(-1, 4).T.tolist() == [[0, 4, 8, 5], [2, 4, 9, 5], [0, -1, 9, -1], [2, 0, 1, 0]]
    for bad in ("disp.right_hand: 10+", "disp.right_hand: (10~1)+", "disp.right_hand: BF+",
                "disp.right_hand: (3~1001)+"):
        assert prepared.spec_of(prepared.read_shape(bad), alph) is None
    assert prepared.spec_of(prepared.read_shape("support: 1+"), golden.ALPHABETS["support"]) is None


@pytest.mark.parametrize("atom, where", [
    ("nokey: BF+", "nokey"), ("support: XX+", "XX"), ("disp.right_hand: (12~1)+", "12"),
    ("disp.right_hand: (3~5000)+", "5000"), ("support: (3~1)+", "categorical"),
])
def test_a_bad_atom_is_one_error_naming_it(indexes, atom, where):
    index = indexes[0]
    assert _prepared(index)(atom, None) is None  # left to the general path ...
    with pytest.raises(AtomError) as err:  # ... whose error names the atom
        fuse_search(index, ["support: BF+", atom], limit=5, keyframes=motion_keyframes(index))
    assert err.value.atom == 1 and atom[:20] in str(err.value) and where in str(err.value)


def test_a_spent_budget_times_out(indexes):
    index = indexes[0]
    with pytest.raises(QueryTimeout):
        prepared.motion_best("support: BF+", index.alphabets, index.source, time.monotonic() - 1.0, SCAN_ALL_RUNS)
    with pytest.raises(AtomError) as err:
        fuse_search(index, ["support: BF+ RF+"], time_budget_s=-1.0)
    assert isinstance(err.value.cause, QueryTimeout)


def test_a_key_of_many_runs_takes_the_general_path(indexes):
    index = indexes[1]
    assert prepared.motion_best("support: BF+", index.alphabets, index.source, None, 0) is None
    assert prepared.motion_best("support: BF+", index.alphabets, index.source, None, SCAN_ALL_RUNS) is not None


def test_motion_best_asks_the_prepared_path_first(indexes, monkeypatch):
    """``Index.motion_best`` answers a prepared atom by ``prepared_best`` and anything else by
    ``general_motion_best``; a subclass of the Index inherits both."""
    class Sub(type(indexes[0])):
        pass

    sub = object.__new__(Sub)
    sub.__dict__.update(indexes[0].__dict__)
    ref = indexes[0].general_motion_best("support: BF+ RF+")
    monkeypatch.setattr(type(indexes[0]), "general_motion_best", lambda *a, **k: pytest.fail("asked the general path"))
    _equal_best(sub.motion_best("support: BF+ RF+"), ref)
    with pytest.raises(pytest.fail.Exception, match="general path"):
        sub.motion_best("support: BF+ _* RF+")  # not of the shape


def _reference_scan(ra, spec: np.ndarray):
    """What the general path computes for a prepared atom's spec on run arrays ``ra``: the
    chain matcher's one-piece scan (``walk.scan_single_piece``, as ``chain._match_plain``
    calls it), ``walk.best_per_motion`` on numpy's rounded scores, Python's ``round``."""
    from index.query.chain import GAP_WEIGHT, TOLERANCE_WEIGHT, lut_width
    from index.query.walk import best_per_motion, scan_single_piece

    E = len(spec) // 4
    sp = spec.reshape(E, 4)
    luts = np.zeros((E, lut_width(ra.size)), dtype=bool)
    for e, (lo, hi, _, _) in enumerate(sp.tolist()):
        luts[e, lo:hi + 1] = True
    ones = np.ones(E, dtype=np.int64)
    m, st, en, score, es, ee = scan_single_piece(
        ra.run_offsets, ra.sym, ra.start, ra.symbols, ra.offsets, luts, ones, -ones, np.ascontiguousarray(sp[:, 2]),
        sp[:, 3].astype(np.float64), np.arange(len(ra.run_offsets) - 1, dtype=np.int64), GAP_WEIGHT, TOLERANCE_WEIGHT)
    best, covered = best_per_motion(m, st, en, -score.round(6))
    return (np.vstack([m, st, en, es, ee]), score, np.vstack([best, m[best], st[best], en[best], covered]),
            [round(x, 6) for x in score[best].tolist()])


@settings(max_examples=200, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2 ** 32 - 1), size=st.sampled_from([2, 3, 5, 10, 300]), motions=st.integers(1, 12),
       run_p=st.floats(0.0, 0.9), data=st.data())
def test_scan_kernel_equals_the_chain_matchers_kernels(seed, size, motions, run_p, data):
    from index.query.chain import RunArrays, lut_width

    rng = np.random.default_rng(seed)
    lengths = rng.integers(0, 25, size=motions)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    fresh = rng.integers(0, min(size, 6), size=int(offsets[-1]))  # (few values: long stretches and overlaps)
    keep = rng.random(len(fresh)) < run_p
    symbols = np.where(keep, np.roll(fresh, 1), fresh).astype(np.uint8 if size < 255 else np.uint16)
    ra = RunArrays.from_symbols(symbols, offsets, np.arange(len(symbols)) / 30.0, size)
    E = data.draw(st.integers(1, 4))
    spec = []
    for _ in range(E):
        lo = data.draw(st.integers(0, min(size, 6) - 1))
        hi = data.draw(st.integers(lo, min(size - 1, lo + 2)))
        tol = data.draw(st.booleans())
        spec += [lo, hi, (lo + hi) // 2 if tol else -1, max(hi - lo, 1) if tol else 0]
    spec = np.array(spec, dtype=np.int64)
    rows, score, best, rounded, ok = prepared._scan_best(ra.run_offsets, ra.sym, ra.start, ra.symbols, ra.offsets,
                                                         spec, lut_width(size), 0.5, 0.5)
    r_rows, r_score, r_best, r_rounded = _reference_scan(ra, spec)
    assert ok and rows.tolist() == r_rows.tolist() and score.tolist() == r_score.tolist()
    assert best.tolist() == r_best.tolist() and rounded.tolist() == r_rounded
    assert rows.flags.c_contiguous and best.flags.c_contiguous


def test_a_json_tree_or_a_long_text_takes_the_general_path(indexes):
    index = indexes[0]
    tree = {"atom": {"key": "support", "pattern": "BF+"}}
    assert index.prepared_best(tree) is None
    assert index.prepared_best("support: " + "BF+ RF+ " * 600 + "BF+") is None


def test_motion_best_fn_of_an_index_takes_the_prepared_path(indexes, monkeypatch):
    index = indexes[2]
    best = fuse.motion_best_fn(index)
    q = "support: BF+ RF+"
    ref = index.general_motion_best(q)
    monkeypatch.setattr(type(index), "general_motion_best", lambda *a, **k: pytest.fail("asked the general path"))
    _equal_best(best(q, None), ref)
