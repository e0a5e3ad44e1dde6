"""The loaded index answers exactly what the brute-force oracle answers, within limits."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from index.build import build_index
from index.engine import MAX_LIMIT, open_index
from index.oracle import Oracle
from index.query import QueryLimitError, QueryTimeout
from keys.errors import MotionkeysError

_spec = importlib.util.spec_from_file_location("make_golden", Path(__file__).parent / "golden" / "make_golden.py")
golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(golden)

ALPH = golden.ALPHABETS
KEYS = list(ALPH)


# -- random queries of every construct -------------------------------------------------

def value(draw, key: str) -> str:
    a = ALPH[key]
    s = draw(st.integers(0, a.size - 1))
    return a.names[s] if a.names else str(s)


@st.composite
def element(draw, key: str, depth: int = 0) -> str:
    a = ALPH[key]
    kind = draw(st.sampled_from(["value", "value", "value", "any", "set", "notset", "range", "tol", "group"]))
    if kind == "any":
        e = "_"
    elif kind == "set":
        e = "[" + ",".join(sorted({value(draw, key) for _ in range(draw(st.integers(1, 3)))})) + "]"
    elif kind == "notset":
        e = "[^" + value(draw, key) + "]"
    elif kind == "range" and a.names is None:
        lo = draw(st.integers(0, a.size - 1))
        e = f"[{lo}..{draw(st.integers(lo, a.size - 1))}]"
    elif kind == "tol" and a.names is None:
        e = f"({draw(st.integers(0, a.size - 1))}~{draw(st.integers(0, 2))})"
    elif kind == "group" and depth < 2:
        alts = [draw(sequence(key, depth + 1)) for _ in range(draw(st.integers(1, 2)))]
        e = "(" + " | ".join(alts) + ")"
    else:
        e = value(draw, key)
    rep = draw(st.sampled_from(["", "", "", "", "+", "+", "+", "*", "?", "{1,2}", "{2}", "{0,3}"]))
    e += rep
    # @ constraints only on top-level single elements (the language refuses them inside
    # repetitions, and a few of those refusals are enough)
    if depth == 0 and kind != "group" and rep in ("", "+") and draw(st.integers(0, 5)) == 0:
        e += draw(st.sampled_from(["@#1", "@#0", "@0.2s", "@0.1s"]))
    return e


@st.composite
def sequence(draw, key: str, depth: int = 0) -> str:
    return " ".join(draw(element(key, depth)) for _ in range(draw(st.integers(1, 4))))


@st.composite
def atomic(draw) -> str:
    key = draw(st.sampled_from(KEYS))
    body = draw(sequence(key))
    if draw(st.booleans()):
        body = " | ".join([body, draw(sequence(key))]) if draw(st.booleans()) else body
    pre = draw(st.sampled_from(["", "", "_* ", "_+ "]))
    post = draw(st.sampled_from(["", "", " _*", " _+"]))
    edits = draw(st.sampled_from(["", "", "", "", " ~1"]))
    return f"{key}: {pre}{body}{post}{edits}"


@st.composite
def query(draw) -> str:
    n = draw(st.sampled_from([1, 1, 2, 2, 3]))
    parts = [draw(atomic()) for _ in range(n)]
    out = parts[0]
    for p in parts[1:]:
        op = draw(st.sampled_from(["AND", "AND", "OR", "AND NOT"]))
        out = f"({out}) {op} ({p})"
    if draw(st.integers(0, 4)) == 0:
        out += f" WITHIN {draw(st.sampled_from(['0.1s', '0.5s', '2s']))}"
    return out


def answer(searcher, q: str):
    """Results of ``q`` or the kind and text of the error it raised."""
    try:
        return searcher.search(q, limit=MAX_LIMIT).results
    except MotionkeysError as exc:
        return (type(exc).__name__, str(exc))


@pytest.fixture(autouse=True, params=["arrays", "regex", "scan"])
def chain_mode(request, monkeypatch):
    """Every test three times: chain atoms matched as arrays (index/query/chain.py) whatever
    the number of candidates, and never (one regular expression per motion); and "scan": a
    query of one chain atom over every motion's runs, without candidates (a small key,
    ``engine.SCAN_ALL_RUNS``), the other two looking its candidates up at any size."""
    from index import engine
    from index.query import evaluate

    from index.query import chain

    least = 10 ** 9 if request.param == "regex" else 0
    monkeypatch.setattr(evaluate, "CHAIN_MIN_MOTIONS", least)
    monkeypatch.setattr(evaluate, "CHAIN_MIN_MOTIONS_ALONE", least)
    monkeypatch.setattr(chain, "ANCHOR_MIN_RUNS", 0)  # suffix-index anchors at any size
    # a one-piece chain of single values starts from the index's occurrences (arrays), or never
    monkeypatch.setattr(chain, "FROM_INDEX_MAX", 10 ** 9 if request.param == "arrays" else -1)
    monkeypatch.setattr(engine, "SCAN_ALL_RUNS", 10 ** 9 if request.param == "scan" else -1)
    return request.param


def seeded_databases(tmp_path_factory, specs, tag: str) -> list:
    """``(index, oracle)`` of each ``(seed, motions, run_p)`` of ``specs``: a golden synthetic
    database of up to 30 keyframes per motion, indexed in a fresh folder ``{tag}{seed}``
    (the fixtures of this module and of the modules that import it)."""
    out = []
    for seed, motions, run_p in specs:
        db = golden.synthetic_database(seed, motions=motions, max_keyframes=30, run_p=run_p)
        path = build_index(db, ALPH, tmp_path_factory.mktemp(f"{tag}{seed}") / "idx")
        out.append((open_index(path), Oracle(db, ALPH)))
    return out


@pytest.fixture(scope="module")
def databases(tmp_path_factory):
    """A few seeded databases, built once per module: (index, oracle)."""
    return seeded_databases(tmp_path_factory, ((1, 10, 0.6), (2, 10, 0.3), (3, 10, 0.8)), "db")


# derandomized: the same 250 queries every run (a wider search found a catastrophic fuzzy
# pattern in the matcher itself, reported to its owner; CI must not hit it by chance)
@settings(max_examples=250, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(q=query(), which=st.integers(0, 2))
def test_index_equals_oracle_on_random_queries(databases, q, which):
    index, oracle = databases[which]
    assert answer(index, q) == answer(oracle, q)


def test_index_equals_oracle_on_crafted_queries(databases):
    queries = [
        "support: BF+ RF+", "support: _* BF _*", "support: [LF,RF]{2,3} BF",
        "disp.right_hand: (3~1)+ 5", "com_disp: [2..5]+ @#1", "com_disp: 1 @0.1s",
        "support: BF+ $a AND disp.right_hand: 4+ @$a", "support: RF ~1",
        "(support: BF+) OR (com_disp: 3 4)", "(support: BF+) AND NOT (com_disp: 8)",
        "support: BF RF LF BF ~1", "com_disp: 3 4 5 6 7 ~2", "disp.right_hand: 1+ 2+ 3+ 4 ~1",
    ]
    for index, oracle in databases:
        for q in queries:
            assert answer(index, q) == answer(oracle, q), q


def test_candidates_prune_but_results_match(databases):
    index, oracle = databases[0]
    q = "disp.right_hand: 9 9 0"
    page = index.search(q)
    assert page.results == oracle.search(q).results
    assert page.stats["sequences"] < len(oracle.motion_keys)  # the index skipped motions


def test_a_chain_of_single_values_starts_from_the_index_and_caches_clear(databases, chain_mode):
    """``support: BF+ RF+`` is one piece of single values: with chains as arrays it starts
    from the suffix index's occurrences of the runs BF RF (no candidate motions, no motion's
    sequence read), memoising the factor's trie ranges, which ``clear_caches`` forgets along
    with compiled queries and factor lookups; the answers stay the oracle's."""
    index, oracle = databases[0]
    index.clear_caches()
    for q in ("support: BF+ RF+", "support: RF BF BF", "support: BF{1,2} RF+ LF"):
        page = index.search(q)
        assert page.results == oracle.search(q).results, q
        if chain_mode == "arrays":
            assert page.stats["candidates"] == 0 and page.stats["sequences"] == 0, q
        elif chain_mode == "scan":  # (a small key: every motion's runs walked, none read as a sequence)
            assert page.stats["candidates"] == len(oracle.motion_keys) and page.stats["sequences"] == 0, q
    ranges = index.source._ranges["support"]
    bf, rf = (ALPH["support"].names.index(n) for n in ("BF", "RF"))
    assert (frozenset({bf}), frozenset({rf})) in ranges or chain_mode != "arrays"
    assert index._compiled
    index.clear_caches()
    assert not ranges and not index._compiled and not index.source._cache
    assert index.search("support: BF+ RF+").results == oracle.search("support: BF+ RF+").results


def test_paging_and_limits(databases):
    index, oracle = databases[0]
    q = "support: _"
    everything = index.search(q, limit=MAX_LIMIT)
    assert everything.total > 6
    page = index.search(q, limit=3, offset=2)
    assert page.results == everything.results[2:5] and page.total == everything.total and page.offset == 2
    with pytest.raises(QueryLimitError, match="limit must be in 0..10000"):
        index.search(q, limit=MAX_LIMIT + 1)
    with pytest.raises(QueryLimitError, match="offset"):
        index.search(q, offset=-1)
    with pytest.raises(QueryLimitError, match="characters"):
        index.search("support: " + " ".join(["BF"] * 3000))


def test_small_pages_of_many_ranked_matches(databases):
    """A page much smaller than the matches ranks only the rows that can reach it (a cut
    at the page's last score): every page is the same slice of the whole ranking."""
    for index, oracle in databases:
        for q in ("disp.right_hand: (4~3)", "com_disp: (4~2)+", "support: _"):
            everything = oracle.search(q, limit=MAX_LIMIT).results
            assert len(everything) > 12  # so that pages of up to 3 take the cut
            for offset, limit in ((0, 1), (0, 3), (1, 2), (2, 1), (len(everything) - 2, 5)):
                page = index.search(q, limit=limit, offset=offset)
                assert page.results == everything[offset:offset + limit], (q, offset, limit)
                assert page.total == len(everything)


def test_time_budget_is_enforced(databases):
    index, _ = databases[0]
    with pytest.raises(QueryTimeout):
        index.search("support: _* [BF,LF] _*", time_budget_s=0.0)


def test_unknown_key_is_a_clear_error(databases):
    index, _ = databases[0]
    with pytest.raises(MotionkeysError, match="suport"):
        index.search("suport: BF+")


def test_info_and_golden_search():
    ix = open_index(Path(__file__).parent / "golden" / "v1")
    info = ix.info()
    assert info["motions"] == 12 and [k["name"] for k in info["keys"]] == KEYS
    want = Oracle(golden.synthetic_database(7), ALPH).search("support: BF+ RF+", limit=MAX_LIMIT)
    got = ix.search("support: BF+ RF+", limit=MAX_LIMIT)
    assert got.results == want.results and got.total == want.total > 0
    ix.close()


def test_warm_builds_per_key_structures_and_freezes_the_heap():
    """``warm`` builds every key's runs and text and moves the live heap out of the
    collector's reach (``gc.freeze``); ``freeze=False`` leaves the collector alone."""
    import gc

    ix = open_index(Path(__file__).parent / "golden" / "v1")
    try:
        gc.unfreeze()
        assert ix.warm(freeze=False) >= 0 and gc.get_freeze_count() == 0
        assert set(ix.source._runs) == set(ix.source._texts) == set(KEYS)
        ix.warm()
        assert gc.get_freeze_count() > 0
        want = Oracle(golden.synthetic_database(7), ALPH).search("support: BF+ RF+", limit=MAX_LIMIT)
        assert ix.search("support: BF+ RF+", limit=MAX_LIMIT).results == want.results
        # every compiled kernel a query runs was compiled (or loaded) by warm, for the index's
        # own (read-only, memory-mapped) arrays: a first query never pays for numba
        from index import suffix
        from index.query import deep, sets, walk

        kernels = [walk.walk_rows, walk.anchor_walk, walk.greedy_rows, walk.motion_of, walk.run_starts,
                   walk.symbol_counts, walk.single_piece, walk.plain_chain, walk.set_runs, walk.split_keys, walk.scan_single_piece, sets._raise, sets._mark,
                   sets._keep, suffix._trie_walk, suffix._length_checked, suffix.occurrence_rows, deep.deep_walk]
        before = [len(k.signatures) for k in kernels]
        for q in ("support: BF+ RF+ BF+", "disp.right_hand: (3~1)+ (5~1)+ _* (3~1)+", "support: _ BF _",
                  "com_disp: [2..5]+ @#1", "support: BF+ $a AND disp.right_hand: 4+ @$a", "support: BF RF RF BF"):
            assert ix.search(q, limit=MAX_LIMIT).results is not None
        assert [len(k.signatures) for k in kernels] == before
        assert all(k.signatures for k in kernels)  # each ran (warm compiled or loaded it)
    finally:
        gc.unfreeze()
        ix.close()


def test_keep_freed_memory_sets_glibc_malloc():
    """On glibc (this machine) both ``mallopt`` calls succeed."""
    import platform

    from index.engine import keep_freed_memory

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("no glibc")
    assert keep_freed_memory() is True


def test_key_text_is_the_encoded_symbols():
    """``key_text`` (decoded straight from the memory map) == ``regexgen.encode``."""
    from index.query.regexgen import encode

    ix = open_index(Path(__file__).parent / "golden" / "v1")
    try:
        for k, ka in ix.files.keys.items():
            text, offsets = ix.source.key_text(k)
            assert text == encode(np.asarray(ka.symbols), ka.alphabet.size)
            assert offsets == np.asarray(ix.files.offsets).tolist()
    finally:
        ix.close()


def test_key_stats_are_the_same_counted_from_runs_or_keyframes():
    """``key_stats`` counts a key's values from its run arrays once they are built (while
    making the run starts) and from the keyframe symbols otherwise: the same numbers."""
    golden_dir = Path(__file__).parent / "golden" / "v1"
    cold, warm = open_index(golden_dir), open_index(golden_dir)
    try:
        warm.warm(["support"], freeze=False)
        assert set(warm.source._runs) == {"support"}
        got, want = warm.key_stats(), cold.key_stats()
        assert got == want
        for k, ka in cold.files.keys.items():
            assert want["counts"][k] == np.bincount(np.asarray(ka.symbols), minlength=ka.alphabet.size).tolist()
    finally:
        cold.close()
        warm.close()


def test_index_on_real_keys_equals_oracle(shared_data, tmp_path):
    """Real key sequences of a few Bandai clips: index == oracle on queries cut from them."""
    from keys.extract import extract
    from keys.io import find_motion_files, load_motion

    files = find_motion_files([shared_data / "bandai1"])[:12]
    db = [extract(load_motion(f)) for f in files]
    alphabets = {k: s for k, s in _alphabets_of(db).items()}
    ix = open_index(build_index(db, alphabets, tmp_path / "real", keys=["support", "shape.body", "com"]))
    oracle = Oracle(db, alphabets)
    rng = np.random.default_rng(5)
    for _ in range(20):
        mk = db[rng.integers(len(db))]
        key = ["support", "shape.body", "com"][rng.integers(3)]
        syms = mk.sequences[key].symbols
        runs = syms[np.r_[True, syms[1:] != syms[:-1]]] if len(syms) else syms
        if len(runs) < 3:
            continue
        s = int(rng.integers(0, len(runs) - 2))
        a = alphabets[key]
        # `v+` is one whole run, so cut three consecutive runs
        q = f"{key}: " + " ".join(f"{a.label(v)}+" for v in runs[s:s + 3])
        assert answer(ix, q) == answer(oracle, q), q
        assert ix.search(q).total >= 1  # cut from the database, so it matches


def _alphabets_of(db):
    from keys.registry import default_registry

    return default_registry().alphabets()


def test_a_closed_warm_index_is_freed_without_the_cyclic_collector():
    """``warm`` freezes the heap, so nothing it built may hang in a reference cycle: with
    the collector off (after collecting a query's own garbage, which is never frozen),
    closing drops the source and the memory maps."""
    import gc
    import weakref

    ix = open_index(Path(__file__).parent / "golden" / "v1")
    ix.warm(freeze=False)
    ix.search("support: BF+ RF+ BF+")
    source, files = weakref.ref(ix.source), weakref.ref(ix.files)
    enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        ix.close()
        del ix
        assert source() is None and files() is None
    finally:
        if enabled:
            gc.enable()


@settings(deadline=None, max_examples=100)
@given(st.lists(st.tuples(st.floats(0, 5), st.floats(0, 2)), max_size=12),
       st.lists(st.tuples(st.floats(0, 5), st.floats(0, 2)), max_size=12), st.sampled_from([0.0, 0.5, 3.0]))
def test_pairs_of_hits_open_at_both_ends_are_every_pair(a, b, within):
    """Two atoms' hits all open at both ends (``_* ... _*``): ``CompiledQuery._pairs`` gives
    every pair in order, what the one-by-one time test (``_pairs_small``) finds for them."""
    from index.query import compile_query
    from index.query.evaluate import _Hit

    cq = compile_query(f"support: _* BF _* AND com_disp: _* 3 _* WITHIN {within}s", ALPH)
    hits = lambda xs: [_Hit(0, 1, t0, t0 + d, True, True, 1.0, 1, (), (), ()) for t0, d in xs]  # noqa: E731
    A, B = hits(a), hits(b)
    assert cq._pairs(A, B) == cq._pairs_small(A, B)
    if A and B:
        assert len(cq._pairs(A, B)) == len(A) * len(B)
