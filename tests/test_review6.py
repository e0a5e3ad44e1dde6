"""Review of this session's chain engine paths (dacee0a..): plain chains of several
single-value pieces started from the index (``chain.joined_starts``, ``walk.plain_chain``'s
``occ``/``ob`` search), a piece's occurrences in one compiled pass
(``suffix.occurrence_rows``, ``chain._listed``), one-piece chains of sets started from deep
anchors (``index.query.deep``), ``Piece.made`` and the engine's caches. Everything is held to
the brute-force oracle (or to the plain matcher / the path it replaced) on databases made
here: runs around the stored 255 cap, a uint16 alphabet where 255 is an ordinary value, empty
and one-keyframe motions, int64 suffix arrays, uint32 suffix motions (>= 65,536 motions),
starts cut into blocks, tight deep-descent limits, budgets and result limits."""
from __future__ import annotations

import dataclasses
import functools
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from index.build import build_index
from index.engine import MAX_LIMIT, _Narrowed, open_index, query_candidates
from index.oracle import Oracle
from index.query import QueryLimitError, QueryTimeout, compile_query
from keys.alphabet import Alphabet
from keys.errors import MotionkeysError
from keys.sequence import MotionKeys

import test_review5 as review5  # noqa: E402  (its motions, wide suffix arrays and sized keys)
from test_review5 import index_sized_keys  # noqa: F401,E402  (autouse here too: no whole-key scans)

#: k: 4 symbols (uint8 run text); w: 256 symbols (uint16 run text: 255 an ordinary value)
ALPH = {"k": Alphabet(0.0, 3.0, 1.0), "w": Alphabet(0.0, 255.0, 1.0)}
#: each key's symbols are k's mapped (the keys share keyframes, so one run structure)
MAPS = {"k": (0, 1, 2, 3), "w": (254, 255, 253, 0)}
#: run lengths around the stored cap (255 = "255 or more")
LENGTHS = (1, 1, 1, 2, 2, 3, 4, 254, 255, 256, 300)


def _motion(name: str, k: list[int]) -> MotionKeys:
    return review5._motion(name, k, MAPS)


def long_runs(seed: int) -> list[MotionKeys]:
    """Motions of 1..13 runs of 1 to 300 keyframes (3 rarer), an empty and a one-keyframe one."""
    rng = np.random.default_rng(seed)
    out = []
    for m in range(8):
        ks, last = [], -1
        for _ in range(int(rng.integers(1, 14))):
            v = int(rng.choice([0, 1, 2, 3], p=[0.3, 0.3, 0.3, 0.1]))
            if v == last:
                v = (v + 1) % 4
            ks += [v] * int(rng.choice(LENGTHS))
            last = v
        out.append(_motion(f"long_{seed}_{m}", ks))
    out.insert(1, _motion(f"empty_{seed}", []))
    out.insert(3, _motion(f"one_{seed}", [1]))
    return out


def dense(seed: int) -> list[MotionKeys]:
    """A few motions of 20..120 short runs: many occurrences of every factor per motion
    (later pieces searched past occurrences that fail, matches inside the previous one)."""
    rng = np.random.default_rng(seed)
    out = []
    for m in range(4):
        ks, last = [], -1
        for _ in range(int(rng.integers(20, 120))):
            v = int(rng.integers(0, 4))
            if v == last:
                v = (v + 1) % 4
            ks += [v] * int(rng.choice([1, 1, 2, 3, 5, 256]))
            last = v
        out.append(_motion(f"dense_{seed}_{m}", ks))
    return out


@pytest.fixture(scope="module")
def dbs(tmp_path_factory):
    """(index, oracle, motions) of a long-run and a dense database, warmed as a server does."""
    out = []
    for i, db in enumerate((long_runs(6), dense(7))):
        ix = open_index(build_index(db, ALPH, tmp_path_factory.mktemp(f"rv6_{i}") / "idx"))
        ix.warm(freeze=False)
        out.append((ix, Oracle(db, ALPH), db))
    yield out
    for ix, _, _ in out:
        ix.close()


def _answer(searcher, q, **page):
    try:
        return [r.to_json() for r in searcher.search(q, **page).results]
    except MotionkeysError as exc:
        return type(exc).__name__, str(exc)


def _best(searcher, q):
    try:
        b = searcher.motion_best(q)
    except MotionkeysError as exc:
        return type(exc).__name__, str(exc)
    return (b.motion.tolist(), b.score.tolist(), b.start.tolist(), b.end.tolist(), b.covered.tolist(), b.total)


def _json(index, q):
    try:
        return json.dumps(index.search_json(q, limit=MAX_LIMIT)["results"], sort_keys=True)
    except MotionkeysError as exc:
        return type(exc).__name__, str(exc)


def _same(index, oracle, q, best: bool = True):
    assert _answer(index, q, limit=MAX_LIMIT) == _answer(oracle, q, limit=MAX_LIMIT), q
    want = _answer(oracle, q, limit=MAX_LIMIT)
    if not isinstance(want, tuple):
        assert _json(index, q) == json.dumps([r for r in want], sort_keys=True), q
    if best:
        assert _best(index, q) == _best(oracle, q), q


def _path(index, q) -> str:
    """"index": the one atom started from the suffix index in every motion (no candidates)."""
    from index.query.chain import starts_from_index

    cq = index._compile(q)
    a = cq.atoms[0]
    if len(cq.atoms) == 1 and a.chain is not None and starts_from_index(a.chain, index.source.run_arrays(a.key)):
        return "index"
    return "candidates"


# -- query strategies ---------------------------------------------------------------------

_QUANT = ["", "", "+", "+", "{1,2}", "{2,}", "{2}", "{3,}", "{1,3}", "{255,}", "{254,256}"]
_GAPS = [" _* ", " _+ ", " _{2,} ", " _{3,} ", " _{5,} ", " _* _ ", " _ _* "]


@st.composite
def _value_piece(draw, m):
    els = []
    for _ in range(draw(st.sampled_from([1, 1, 2, 3]))):
        els.append(f"{m[draw(st.sampled_from([0, 1, 2, 3]))]}{draw(st.sampled_from(_QUANT))}")
    return " ".join(els)


@st.composite
def joined_chain(draw) -> str:
    """A plain chain of 2..4 pieces of single values (the gap atoms' shape), bounded and
    unbounded elements, gap minimums that can land inside a later piece's run, pieces of the
    same factor; open ends without minimums (so the chain stays plain)."""
    key = draw(st.sampled_from(["k", "k", "w"]))
    m = MAPS[key]
    body = draw(_value_piece(m))
    for _ in range(draw(st.sampled_from([1, 1, 2, 3]))):
        body += draw(st.sampled_from(_GAPS)) + draw(_value_piece(m))
    return f"{key}: {draw(st.sampled_from(['', '', '_* ']))}{body}{draw(st.sampled_from(['', '', ' _*']))}"


@st.composite
def _set_element(draw, key, first):
    m = MAPS[key]
    kind = draw(st.sampled_from(["tol", "set", "range", "val"]))
    if kind == "tol":
        x = f"({m[draw(st.sampled_from([0, 1, 2, 3]))]}~{draw(st.sampled_from([1, 1, 2]))})"
    elif kind == "set":
        a, b = draw(st.lists(st.sampled_from([0, 1, 2, 3]), min_size=2, max_size=2, unique=True))
        x = f"[{m[a]} {m[b]}]"
    elif kind == "range":
        x = draw(st.sampled_from(["0..1", "1..2", "2..3", "0..2"] if key == "k" else ["253..255", "254..255"]))
    else:
        x = str(m[draw(st.sampled_from([0, 1, 2, 3]))])
    return x + draw(st.sampled_from(["+", "+", "{2,}"] if first else _QUANT))


@st.composite
def deep_chain(draw) -> str:
    """One piece of sets led by an unbounded element (tolerance atoms' shape), sometimes with
    a label, an ``@`` constraint or open-end minimums (the general array path from every
    motion)."""
    key = draw(st.sampled_from(["k", "k", "w"]))
    els = [draw(_set_element(key, True))]
    els += [draw(_set_element(key, False)) for _ in range(draw(st.sampled_from([1, 1, 2, 3])))]
    tag = draw(st.sampled_from(["", "", "", "", " $a", " @#2", " @#0", " @0.2s"]))
    body = " ".join(els) + tag
    if tag == " $a" and draw(st.booleans()):
        body += f" {MAPS[key][draw(st.sampled_from([0, 1, 2]))]}+ @$a"
    lead = draw(st.sampled_from(["", "", "_* ", "_+ ", "_{2,} "]))
    trail = draw(st.sampled_from(["", "", " _*", " _+"]))
    return f"{key}: {lead}{body}{trail}"


_SETTINGS = dict(deadline=None, derandomize=True,
                 suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


@settings(max_examples=120, **_SETTINGS)
@given(q=joined_chain(), which=st.integers(0, 1))
def test_joined_plain_chains_are_the_oracles(dbs, q, which):
    """search, search_json and motion_best of a plain chain of several single-value pieces
    (from the index: ``joined_starts`` and ``plain_chain``'s occurrence search) equal the
    oracle's."""
    index, oracle, _ = dbs[which]
    _same(index, oracle, q, best=False)


@settings(max_examples=100, **_SETTINGS)
@given(q=deep_chain(), which=st.integers(0, 1))
def test_one_piece_set_chains_from_deep_anchors_are_the_oracles(dbs, q, which):
    """A one-piece chain of sets led by an unbounded element starts from its deep anchors in
    every motion (``chain.starts_from_index`` -> ``deep.starts_from_index``): the oracle's
    answer, its ranking and per-motion best included."""
    index, oracle, _ = dbs[which]
    _same(index, oracle, q)


_run = st.tuples(st.sampled_from([0, 1, 1, 2, 2, 3]), st.sampled_from([1, 1, 1, 2, 2, 3, 4, 254, 255, 256, 300]))
_db_runs = st.lists(st.lists(_run, min_size=0, max_size=14), min_size=1, max_size=6)


@settings(max_examples=150, **_SETTINGS)
@given(runs=_db_runs, q=st.one_of(joined_chain(), deep_chain()))
def test_random_databases(tmp_path, runs, q):
    """On random databases (built and opened as the engine does, one per example: runs of 1
    to 300 keyframes, empty motions), joined chains and deep-anchored set chains are the
    oracle's answer."""
    import tempfile

    db = [_motion(f"r{i}", [v for v, n in m for _ in range(n)]) for i, m in enumerate(runs)]
    ix = open_index(build_index(db, ALPH, tempfile.mkdtemp(dir=tmp_path) + "/idx"))
    try:
        assert _answer(ix, q, limit=MAX_LIMIT) == _answer(Oracle(db, ALPH), q, limit=MAX_LIMIT), q
    finally:
        ix.close()


def test_the_paths_under_review_are_taken(dbs):
    """The strategies above reach the new paths (else they test the old ones)."""
    index, _, _ = dbs[0]
    for q in ("k: 1+ _* 2", "k: 1 _{2,} 2{1,2} _* 0+", "w: 255+ _* 254", "k: (1~1)+ 3", "k: [1 2]+ $a 0 @#1",
              "w: (254~1)+ 0"):
        assert _path(index, q) == "index", q
        assert index.search(q).stats["candidates"] == 0, q


CRAFTED = [
    # pieces of the same factor; three and four pieces
    "k: 1+ _* 1+ _* 1+", "k: 1 _* 1 _* 1", "k: 1{2} _{2,} 1{2} _{2,} 1{2}", "k: 2+ 0+ _* 2+ 0+ _* 2+ 0+",
    "k: _* 1 _* 2 _* 3 _* 0", "k: 1+ _+ 2+ _+ 1+ _+ 2+",
    # a later piece's first element bounded, or placed inside its run by a gap minimum
    "k: 2{1,3} _{2,} 2{1,3}", "k: 1 1 1+ _* 2 2 2+", "k: 0 _{254,} 1", "k: 1+ _{300,} 2+", "k: 0{255,} _* 1",
    "k: 2 _{3,} 2{2} 3", "k: 1{254,256} _* 0{255,}",
    # one piece of sets from deep anchors: overlapping sets, 255 cap, labels and constraints
    "k: (1~1)+ 3", "k: (3~1)+ 1", "k: (0~1)+ 2 _* 3", "k: 3+ (2~1)+", "k: [0 3]+ [1 3]+", "k: (1~1){2,} 3",
    "k: (1~1){255,} 3", "k: (2~1)+ (1~1)+ (2~1)+", "k: (1~1)+ 3 (1~1)+", "k: (1~1)+ $a 3 @$a",
    "k: _{3,} (1~1)+ 3 _{3,}", "k: (1~1)+ @#0 3", "k: [1 2]+ [2 3]+ [3 0]+ [0 1]+",
    # uint16 run text (255 an ordinary value)
    "w: (254~1)+ 0", "w: 255+ _* 255+", "w: (255~1)+ 253 254", "w: [253 255]+ 254", "w: 253 _+ 254+ 255",
]


@pytest.mark.parametrize("q", CRAFTED)
def test_crafted_chains(dbs, q):
    for index, oracle, _ in dbs:
        _same(index, oracle, q)


@pytest.mark.parametrize("limits", [dict(max_live=1), dict(max_depth=2), dict(max_work=3), dict(scan_below=0),
                                    dict(scan_below=10 ** 9), dict(scan=False),
                                    dict(max_live=2, max_depth=3, max_work=5, scan_below=2)])
def test_deep_descent_limits_keep_a_superset(dbs, monkeypatch, limits):
    """The descent stopped by breadth, depth or work, or finishing every interval suffix by
    suffix (or none), keeps a superset of the anchors: the same answers. (``DeepAnchors``
    calls ``deep_ranges`` with its defaults, bound at definition time: patched here.)"""
    from index.query import deep

    monkeypatch.setattr(deep, "deep_ranges", functools.partial(deep.deep_ranges, **limits))
    for index, oracle, _ in dbs:
        index.clear_caches()  # (the memoised anchors)
        for q in ("k: (1~1)+ 3", "k: (2~1)+ (1~1)+ (2~1)+", "k: [1 2]+ [2 3]+ [3 0]+ [0 1]+",
                  "k: (1~1)+ 3 (1~1)+ _*", "w: (254~1)+ 0 (0~1)+"):
            assert _answer(index, q, limit=MAX_LIMIT) == _answer(oracle, q, limit=MAX_LIMIT), (limits, q)
    for index, _, _ in dbs:
        index.clear_caches()


@pytest.mark.parametrize("blocks", [1, 2, 5])
def test_starts_cut_into_blocks(dbs, monkeypatch, blocks):
    """``BLOCK_STARTS`` of a few starts (each block ends at a motion boundary): the joined
    later pieces and the deep anchors' starts give the same answers."""
    import index.query.chain as chain

    monkeypatch.setattr(chain, "BLOCK_STARTS", blocks)
    for index, oracle, _ in dbs:
        for q in ("k: 1+ _* 2", "k: 1 _* 1 _* 1", "k: 2{1,3} _{2,} 2{1,3}", "k: (1~1)+ 3", "k: (1~1)+ $a 3 @$a"):
            assert _answer(index, q, limit=MAX_LIMIT) == _answer(oracle, q, limit=MAX_LIMIT), q


def test_small_from_index_caps_fall_back_to_candidates(dbs, monkeypatch):
    """With the occurrence and deep-anchor caps below the counts, the same chains come from
    candidate motions (and, with ``ANCHOR_MIN_RUNS`` 0, their deep anchors in those motions,
    ``chain._anchored_starts``): the same answers."""
    import index.query.chain as chain
    from index.query import deep, evaluate

    monkeypatch.setattr(chain, "FROM_INDEX_MAX", 2)
    monkeypatch.setattr(deep, "FROM_INDEX_MAX", 2)
    monkeypatch.setattr(chain, "ANCHOR_MIN_RUNS", 0)
    monkeypatch.setattr(evaluate, "CHAIN_MIN_MOTIONS", 0)
    monkeypatch.setattr(evaluate, "CHAIN_MIN_MOTIONS_ALONE", 0)
    for index, oracle, _ in dbs:
        for q in ("k: 1+ _* 2", "k: 1 _* 1 _* 1", "k: (1~1)+ 3", "k: (1~1)+ _* (2~1)+ 3", "k: 1 _* (1~1)+ 3",
                  "(k: (1~1)+ 3) AND (k: 0 1)", "k: (2~1)+ (1~1)+ (2~1)+"):
            assert _path(index, q) == "candidates", q
            assert _answer(index, q, limit=MAX_LIMIT) == _answer(oracle, q, limit=MAX_LIMIT), q


# -- the arrays' widths -----------------------------------------------------------------

def test_int64_suffix_arrays_and_uint32_suffix_motions(tmp_path):
    """int64 suffix array (from 2^31 runs) and uint32 suffix motions, set before the key's
    first use (``DeepAnchors`` keeps the arrays it was made with): the joined and deep paths
    read them the same way."""
    db = long_runs(8)
    ix = open_index(build_index(db, ALPH, tmp_path / "idx"))
    try:
        review5.widen_suffix_arrays(ix)
        oracle = Oracle(db, ALPH)
        for q in ("k: 1+ _* 2", "k: 1 _{2,} 2{1,2} _* 0+", "w: 255 _* 254+", "k: (1~1)+ 3", "w: (254~1)+ 0",
                  "k: (1~1)+ $a 0 @#1"):
            assert _path(ix, q) == "index", q
            assert _answer(ix, q, limit=MAX_LIMIT) == _answer(oracle, q, limit=MAX_LIMIT), q
        assert ix.source.run_arrays("k").deep._sa.dtype == np.int64
    finally:
        ix.close()


def test_more_than_65536_motions(tmp_path):
    """70,000 motions of 0..5 keyframes: the suffix motions are uint32, and the motion packed
    with each occurrence (``suffix.occurrence_rows``) and each deep anchor is read back whole."""
    rng = np.random.default_rng(5)
    db = [_motion(f"b{m}", rng.integers(0, 4, int(rng.integers(0, 6))).tolist()) for m in range(70_000)]
    alph = {"k": ALPH["k"]}
    ix = open_index(build_index(db, alph, tmp_path / "idx"))
    try:
        assert ix.files.keys["k"].suffix.sa_motion.dtype == np.uint32
        oracle = Oracle(db, alph)
        for q in ("k: 3 0 1 2", "k: 1 2 3 0 1", "k: (0~1)+ 3 2"):
            assert _path(ix, q) == "index", q
            got = _answer(ix, q, limit=MAX_LIMIT)
            assert got == _answer(oracle, q, limit=MAX_LIMIT), q
            assert max(r["motion_id"] for r in got) >= 65_536, q  # (motions past uint16 are reported)
    finally:
        ix.close()


# -- budgets and limits on the paths ----------------------------------------------------

@pytest.mark.parametrize("q", ["k: 1+ _* 2", "k: (1~1)+ 3"])
@pytest.mark.parametrize("how", ["search", "search_json", "motion_best"])
def test_the_time_budget_holds(dbs, q, how):
    index, _, _ = dbs[0]
    with pytest.raises(QueryTimeout):
        getattr(index, how)(q, time_budget_s=-1.0)


@pytest.mark.parametrize("q", ["k: 1 _* 2", "k: (1~1)+ (3~1)", "k: [0 1]+ [2 3]"])
def test_the_result_limit_holds(dbs, monkeypatch, q):
    """``max_results`` one below the total refuses (QueryLimitError), at the total answers,
    from every motion with the starts in blocks and in one block."""
    import index.query.chain as chain

    index, oracle, _ = dbs[1]
    cq = compile_query(q, ALPH)
    total = oracle.search(q).total
    assert total > 3
    assert query_candidates(cq, index.source) == {id(cq.atoms[0]): None}
    for blocks in (1, 1 << 18):
        monkeypatch.setattr(chain, "BLOCK_STARTS", blocks)
        for k in (total - 1, total):
            src = _Narrowed(index.source, query_candidates(cq, index.source))
            if k < total:
                with pytest.raises(QueryLimitError):
                    cq.evaluate_page_lazy(src, max_results=k)
            else:
                assert cq.evaluate_page_lazy(src, max_results=k)[1] == total


# -- the pieces the compile makes ---------------------------------------------------------

@pytest.mark.parametrize("q", [
    "k: 1+ (2~1) 0..2{2,} [1 3]{1,2} $a 3 @#2 (1~0)+ @0.5s",
    "k: (0~1)+ $b 1 @$b _* 2{3} @#1",
    "w: (255~2)+ 0 _* 254{3} 253..255+",
    "k: _+ 1 _{2,} [0 2]+ _* (3~1){1,4} _+",
])
def test_piece_made_is_post_init(q):
    """``chain_spec``'s pieces (``Piece.made``) hold what ``__post_init__`` works out from
    their elements: the same kernel (values, dtypes, contiguity), integer rows, tolerances
    and plainness, for values, ranges, sets, tolerances, labels and ``@``."""
    from index.query.chain import Piece

    spec = compile_query(q, ALPH).atoms[0].chain
    assert spec is not None
    for p in spec.pieces:
        ref = Piece(p.elements, p.gap_min, p.gap_path)  # (tables stacked from the elements)
        assert p.plain == ref.plain
        for a, b in [*zip(p.kernel, ref.kernel), (p.ints, ref.ints), (p.tol_eps, ref.tol_eps)]:
            assert np.array_equal(a, b) and a.dtype == b.dtype and a.flags.c_contiguous == b.flags.c_contiguous, q
        for k, e in enumerate(p.elements):
            assert type(e.symbols) is frozenset and e.lut.base is not None
            assert np.shares_memory(e.lut, p.kernel[0]) and np.array_equal(e.lut, p.kernel[0][k]), q
    ck = spec.chain_kernel
    assert [len(x) for x in ck[1:5]] == [sum(len(p.elements) for p in spec.pieces)] * 4
    assert ck[5].tolist() == [0, *np.cumsum([len(p.elements) for p in spec.pieces]).tolist()]


# -- the occurrences' fallbacks against the one compiled pass ---------------------------

def _matches(cm):
    return [(int(cm.motion[i]), int(cm.start[i]), int(cm.end[i]), float(cm.score[i]),
             tuple((p, int(s[i]), int(e[i])) for p, s, e in cm.elements)) for i in range(len(cm.motion))]


@pytest.mark.parametrize("q", ["k: 1+ _* 2", "k: 1 _{2,} 2{1,2} _* 0+", "k: 1 2", "k: 1{1,2} 2 _* 1",
                               "w: 255 _* 254+", "k: 2{1,3} _{2,} 2{1,3}"])
def test_listed_without_occurrence_rows_is_the_same(dbs, q):
    """``chain._listed`` through ``RunArrays.occurrences`` (``occurrence_rows`` None) and
    through the compiled pass: the same matches from every motion; and from candidate
    motions (no occurrences at all) too."""
    from index.query.chain import match_chain, starts_from_index

    for index, _, _ in dbs:
        ca = compile_query(q, ALPH).atoms[0]
        ra = index.source.run_arrays(ca.key)
        assert starts_from_index(ca.chain, ra), q
        slow = dataclasses.replace(ra, occurrence_rows=None, _time_cache={})
        want = _matches(match_chain(ca.chain, ra, None, ca.key, ca._local_labels))
        assert _matches(match_chain(ca.chain, slow, None, ca.key, ca._local_labels)) == want, q
        none = dataclasses.replace(ra, occurrences=None, occurrence_rows=None, deep=None, _time_cache={})
        every = np.arange(len(ra.offsets) - 1, dtype=np.int64)
        assert _matches(match_chain(ca.chain, none, every, ca.key, ca._local_labels)) == want, q


@pytest.mark.parametrize("q", ["k: (1~1)+ 3", "k: (2~1)+ (1~1)+ (2~1)+", "k: [1 2]+ $a 0 @#1", "w: (254~1)+ 0"])
def test_deep_starts_are_the_motions_own(dbs, monkeypatch, q):
    """From deep anchors in every motion, and from the candidate motions' runs with no deep
    anchors or suffix-index anchors at all: the same matches."""
    import index.query.chain as chain

    monkeypatch.setattr(chain, "ANCHOR_MIN_RUNS", 0)
    for index, _, _ in dbs:
        ca = compile_query(q, ALPH).atoms[0]
        ra = index.source.run_arrays(ca.key)
        assert chain.starts_from_index(ca.chain, ra), q
        want = _matches(chain.match_chain(ca.chain, ra, None, ca.key, ca._local_labels))
        every = np.arange(len(ra.offsets) - 1, dtype=np.int64)
        # candidate motions with deep anchors (``_anchored_starts`` -> ``deep.anchored_starts``)
        assert _matches(chain.match_chain(ca.chain, ra, every, ca.key, ca._local_labels)) == want, q
        bare = dataclasses.replace(ra, anchors=None, anchor_count=None, occurrences=None, occurrence_rows=None,
                                   deep=None, _time_cache={})
        assert _matches(chain.match_chain(ca.chain, bare, every, ca.key, ca._local_labels)) == want, q


def _brute_occurrences(ra, factor):
    """Every run position where the run factor ``factor`` starts, and its motion."""
    T = len(ra.sym)
    motion = np.repeat(np.arange(len(ra.run_offsets) - 1), np.diff(ra.run_offsets))
    pos = [r for r in range(T) if all(r + i < T and int(ra.sym[r + i]) in s for i, s in enumerate(factor))]
    return np.array(pos, dtype=np.int64), motion[pos]


@pytest.mark.parametrize("q", ["k: 1+ 2", "k: 0 _* 1+ 2+", "k: 2+ 0 _* 3 _* 1", "w: 255+ 254"])
def test_occurrences_in_a_mask_with_their_marks(dbs, q):
    """``_listed`` (positions, in the motions of a mask, their motions marked) and
    ``piece_starts`` from every motion of a mask are the brute-force occurrences."""
    from index.query.chain import _listed, piece_starts

    index, _, _ = dbs[1]
    ca = compile_query(q, ALPH).atoms[0]
    ra = index.source.run_arrays(ca.key)
    n_m = len(ra.offsets) - 1
    rng = np.random.default_rng(1)
    for piece in ca.chain.pieces:
        pos, mo = _brute_occurrences(ra, piece.run_factor)
        for mask in (None, rng.random(n_m) < 0.5, np.zeros(n_m, dtype=bool)):
            keep = np.ones(len(pos), dtype=bool) if mask is None else mask[mo]
            mark = np.zeros(n_m, dtype=bool)
            got = _listed(ra, piece, mask, mark, False)
            # (run bounds may leave out occurrences that cannot hold the piece: none here)
            assert piece.run_bounds is None
            assert sorted(got.tolist()) == sorted(pos[keep].tolist()), q
            assert np.flatnonzero(mark).tolist() == sorted(set(mo[keep].tolist())), q
            if piece.elements[0].unbounded:
                p, r, m = piece_starts(piece, ra, None, mask, False, 0)
                order = np.argsort(pos[keep])
                assert r.tolist() == pos[keep][order].tolist() and m.tolist() == mo[keep][order].tolist(), q
                assert p.tolist() == ra.start[r].astype(np.int64).tolist()


# -- bugs found (and mended: clear_caches iterates snapshots; deep._scan reads at most
# max_depth runs per suffix and 16 x max_work runs in all) ----------------------------------

def test_clear_caches_while_another_thread_opens_a_key(tmp_path):
    """Another thread's first query on key ``w`` builds its run arrays (adding to the source's
    dicts) while ``clear_caches`` goes through them: simulated deterministically by running
    that first use from inside the loop (a thread switch at that point). Seen with real
    threads too (notes/r6_report.md): 2 of 5 runs of 120 keys opened while one thread clears."""
    db = long_runs(9)
    ix = open_index(build_index(db, ALPH, tmp_path / "idx"))
    try:
        ra = ix.source.run_arrays("k")
        real = ra.deep

        class OtherThread:
            def clear(self):
                real.clear()
                ix.source.run_arrays("w")  # what another thread's first query on w does meanwhile

        ra.deep = OtherThread()
        ix.clear_caches()  # (raised RuntimeError: dictionary changed size during iteration)
    finally:
        ix.close()


def test_deep_anchors_of_a_piece_that_never_completes_are_bounded(tmp_path):
    """Ten motions of 25,000 runs of 0..2 ending in a 3: ``[0 1]+ 2 [0 1 2]{1,3} 3`` matches
    a few times; its walk stops after three keyframes of ``[0 1 2]``, but the deep automaton
    (which ignores the maximum) stays alive up to the 3. Without deep anchors the query
    takes a few ms; with them ``deep.count`` alone took 1.2-1.8 s here (``deep_ranges(...,
    scan=False)``: 0.6 ms, the same anchors) and the search runs past a 0.25 s budget."""
    rng = np.random.default_rng(0)
    db = [_motion(f"s{m}", (np.cumsum(np.r_[0, rng.integers(1, 3, 24_999)]) % 3).tolist() + [3]) for m in range(10)]
    alph = {"k": ALPH["k"]}
    path = build_index(db, alph, tmp_path / "idx")
    q = "k: [0 1]+ 2 [0 1 2]{1,3} 3"
    want = _answer(Oracle(db, alph), q, limit=MAX_LIMIT)
    assert 0 < len(want) < 20
    with open_index(path) as plain:  # the path before deep anchors: candidates, boundary anchors
        plain.source.run_arrays("k").deep = None
        assert _answer(plain, q, limit=MAX_LIMIT, time_budget_s=0.25) == want
    with open_index(path) as ix:
        assert _answer(ix, q, limit=MAX_LIMIT, time_budget_s=60.0) == want  # (right, only slow)
        ix.clear_caches()
        # (was a QueryTimeout: the descent took seconds)
        assert _answer(ix, q, limit=MAX_LIMIT, time_budget_s=0.25) == want
