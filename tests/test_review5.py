"""Review of the one-chain-atom path that starts from the suffix index's occurrences
(``chain.starts_from_index``, ``match_chain(..., motions=None)``, ``query_candidates``
answering None) and of the masked occurrences in candidate motions: the index still
answers what the oracle answers, through ``search``, ``search_json`` and ``motion_best``,
on the shapes the golden databases never hold (runs of 255 keyframes and more, whose stored
run length is capped; uint16 run texts, where 255 is an ordinary symbol; empty and
one-keyframe motions; int64 suffix arrays), and the limits, budgets and composites keep
their behaviour."""
from __future__ import annotations

import dataclasses
import json
import threading
import time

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
from keys.sequence import KeySequence, MotionKeys

#: k: 4 symbols (uint8 run text); w: 256 symbols (uint16 run text, 255 an ordinary value);
#: u: 254 symbols (the largest uint8 alphabet: 253 is one below the separator)
ALPH = {"k": Alphabet(0.0, 3.0, 1.0), "w": Alphabet(0.0, 255.0, 1.0), "u": Alphabet(0.0, 253.0, 1.0)}
#: each key's symbols are k's mapped (the keys share keyframes, so one run structure)
MAPS = {"k": (0, 1, 2, 3), "w": (254, 255, 253, 0), "u": (253, 252, 0, 1)}
#: run lengths around the stored cap (255 = "255 or more")
LENGTHS = (1, 1, 2, 3, 254, 255, 256, 300)


@pytest.fixture(autouse=True)
def index_sized_keys(monkeypatch):
    """These small databases stand for large ones: their one-chain queries look candidates up
    or start from the index's occurrences, never walk the whole key (``SCAN_ALL_RUNS``, which
    tests/test_engine.py's "scan" mode covers)."""
    import index.engine as engine_module

    monkeypatch.setattr(engine_module, "SCAN_ALL_RUNS", -1)


def _motion(name: str, k: list[int], maps: dict = MAPS) -> MotionKeys:
    """A motion whose keys hold ``k``'s symbols, each mapped through its key's ``maps`` entry
    (one keyframe every 3 frames at 30 fps)."""
    n = len(k)
    frames = np.arange(n, dtype=np.int64) * 3
    times = frames / 30.0
    seqs = {key: KeySequence(key, frames, times, np.array([m[x] for x in k], dtype=np.int16))
            for key, m in maps.items()}
    return MotionKeys(name, max(n, 1) * 3 / 30.0, 30.0, seqs)


def widen_suffix_arrays(ix) -> None:
    """Give every key of ``ix`` an int64 suffix array (as from 2^31 runs) and uint32 suffix
    motions (as from 65,536 motions), before any key's first use."""
    for key, ka in list(ix.files.keys.items()):
        s = ka.suffix
        wide = dataclasses.replace(s, sa=np.asarray(s.sa).astype(np.int64),
                                   sa_motion=np.asarray(s.sa_motion).astype(np.uint32))
        ix.files.keys[key] = dataclasses.replace(ka, suffix=wide)


def long_run_database(seed: int) -> list[MotionKeys]:
    """Seeded motions of runs of 1 to 300 keyframes over the values 0..2 (3 is rare), with
    an empty and a one-keyframe motion among them."""
    rng = np.random.default_rng(seed)
    out = []
    for m in range(10):
        runs, last = [], -1
        for _ in range(int(rng.integers(3, 13))):
            v = int(rng.choice([0, 1, 2, 3], p=[0.3, 0.3, 0.3, 0.1]))
            if v == last:
                v = (v + 1) % 3
            runs.append((v, int(rng.choice(LENGTHS))))
            last = v
        out.append(_motion(f"long_{seed}_{m}", [v for v, n in runs for _ in range(n)]))
    out.insert(2, _motion(f"empty_{seed}", []))
    out.insert(4, _motion(f"one_{seed}", [int(rng.integers(0, 3))]))
    return out


@pytest.fixture(scope="module")
def long_dbs(tmp_path_factory):
    """(index, oracle) of two long-run databases, warmed as a server warms them."""
    out = []
    for seed in (1, 2):
        db = long_run_database(seed)
        ix = open_index(build_index(db, ALPH, tmp_path_factory.mktemp(f"rv5_{seed}") / "idx"))
        ix.warm(freeze=False)
        out.append((ix, Oracle(db, ALPH)))
    yield out
    for ix, _ in out:
        ix.close()


def _answer(searcher, q, **page):
    try:
        return list(searcher.search(q, **page).results)
    except MotionkeysError as exc:
        return type(exc).__name__, str(exc)


def _best(searcher, q):
    try:
        b = searcher.motion_best(q)
    except MotionkeysError as exc:
        return type(exc).__name__, str(exc)
    return (b.motion.tolist(), b.score.tolist(), b.start.tolist(), b.end.tolist(), b.covered.tolist(), b.total,
            [r.to_json() for r in b.results(np.arange(len(b.motion)))])


def _json(index, q, **page):
    try:
        return json.dumps(index.search_json(q, **page)["results"], sort_keys=True)
    except MotionkeysError as exc:
        return type(exc).__name__, str(exc)


def _oracle_json(oracle, q, **page):
    try:
        return json.dumps([r.to_json() for r in oracle.search(q, **page).results], sort_keys=True)
    except MotionkeysError as exc:
        return type(exc).__name__, str(exc)


# -- random one-piece chains of single values (and a few of two pieces) ------------------

_QUANT = ["", "", "", "+", "+", "+", "{1,2}", "{2,}", "{255,}", "{256}", "{1,300}", "{254,256}", "{2}"]
_TAG = [""] * 16 + [" $a", " $a", " @#255", " @#0", " @#300", " @30s", " @0s"]


@st.composite
def single_value_chain(draw, key: str | None = None, m: tuple | None = None) -> str:
    """A chain of single values of ``key`` (default: any of ``MAPS``), value ``x`` of the
    draws written ``m[x]`` (default: the key's ``MAPS``)."""
    key = key or draw(st.sampled_from(sorted(MAPS)))
    m = m or MAPS[key]

    def piece():
        els, last = [], None
        for _ in range(draw(st.sampled_from([1, 2, 2, 3, 4]))):
            x = draw(st.sampled_from([0, 0, 1, 1, 2, 2, 3]))
            if x == last and draw(st.integers(0, 3)):  # (mostly a new value: a new run)
                x = (x + 1) % 3
            last = x
            els.append(f"{m[x]}{draw(st.sampled_from(_QUANT))}{draw(st.sampled_from(_TAG))}")
        return " ".join(els)

    body = piece()
    if draw(st.integers(0, 4)) == 0:  # two pieces: candidate motions, masked occurrences
        body += draw(st.sampled_from([" _* ", " _+ ", " _{2,} "])) + piece()
    if body.count("$a") > 1:
        body = body.replace(" $a", "", body.count("$a") - 1)
    if "$a" in body and draw(st.booleans()):
        body += f" {m[draw(st.sampled_from([0, 1, 2]))]}+ @$a"
    lead = draw(st.sampled_from(["", "", "_* ", "_+ ", "_{2,} "]))
    trail = draw(st.sampled_from(["", "", " _*", " _+", " _{2,}"]))
    return f"{key}: {lead}{body}{trail}"


@settings(max_examples=200, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(q=single_value_chain(), which=st.integers(0, 1), blocks=st.sampled_from([None, None, 1, 7]),
       offset=st.sampled_from([0, 0, 1, 3]), limit=st.sampled_from([MAX_LIMIT, 2, 0]))
def test_single_value_chains_on_long_runs_and_wide_alphabets_are_the_oracles(long_dbs, q, which, blocks, offset,
                                                                               limit):
    """search (a page at an offset), search_json and motion_best of a single-value chain
    equal the oracle's on runs of 254..300 keyframes, uint16 and full uint8 alphabets, empty
    and one-keyframe motions; also with the starts cut into blocks of ``blocks`` (motions
    None: each block ends at a motion boundary)."""
    import index.query.chain as chain

    index, oracle = long_dbs[which]
    saved = chain.BLOCK_STARTS
    if blocks is not None:
        chain.BLOCK_STARTS = blocks
    try:
        got = _answer(index, q, limit=limit, offset=offset)
        assert got == _answer(oracle, q, limit=limit, offset=offset), q
        assert _json(index, q, limit=limit, offset=offset) == _oracle_json(oracle, q, limit=limit, offset=offset), q
        assert _best(index, q) == _best(oracle, q), q
    finally:
        chain.BLOCK_STARTS = saved
    if not isinstance(got, tuple):
        atom = index._compile(q).atoms[0]
        if len(index._compile(q).atoms) == 1 and atom.chain is not None and len(atom.chain.pieces) == 1:
            # the path under review was taken: no candidate motions, no sequence read
            stats = index.search(q).stats
            assert stats["candidates"] == 0 and stats["sequences"] == 0, q


@pytest.mark.parametrize("q", [
    "k: 1+ 2+", "k: 1 2", "k: 1{1,2} 2", "k: 1 1 2", "k: 2{255,} 0", "k: 2{256} 0", "k: 1{255,300} 2",
    "k: 0{254,256} 1+", "k: _+ 1+ 2", "k: 1+ 2 _+", "k: 1+ $a 2 @#300", "k: 1 @#0", "k: 1 1",
    "w: 255+ 254+", "w: 254 255", "w: 255{256} 253", "w: 253 @#0", "u: 253+ 252", "u: 252 253 @30s",
    "((k: 1 2)) WITHIN 1s",
])
def test_crafted_single_value_chains_on_long_runs(long_dbs, q):
    for index, oracle in long_dbs:
        assert _answer(index, q, limit=MAX_LIMIT) == _answer(oracle, q, limit=MAX_LIMIT), q
        assert _best(index, q) == _best(oracle, q), q
        assert index.search(q).stats["candidates"] == 0, q


def test_int64_suffix_arrays_and_uint32_suffix_motions(tmp_path):
    """An index whose suffix array is int64 (from 2^31 runs) and suffix motions uint32:
    the occurrences (positions and motions) are read the same way."""
    db = long_run_database(3)
    ix = open_index(build_index(db, ALPH, tmp_path / "idx"))
    try:
        widen_suffix_arrays(ix)
        oracle = Oracle(db, ALPH)
        for q in ("k: 1+ 2+", "k: 0 1{1,2}", "w: 255 254+", "k: 2+ _* 0 1", "u: 253{2,} 252"):
            # (a generous budget: the widened arrays are types no warm-up compiled, so with an
            # empty numba cache, as on a fresh clone, the first query compiles the kernels)
            page = ix.search(q, limit=MAX_LIMIT, time_budget_s=600)
            assert page.results == oracle.search(q, limit=MAX_LIMIT).results, q
        assert ix.source.run_arrays("k").occurrences((frozenset({1}),))[0].dtype == np.int64
    finally:
        ix.close()


# -- what must not take the path, limits, budgets, caches -------------------------------

@pytest.fixture
def chain_calls(monkeypatch):
    """Every ``match_chain`` call of the evaluator: whether it was asked for every motion."""
    from index.query import evaluate

    calls: list[bool] = []
    real = evaluate.match_chain

    def spy(spec, ra, motions, *a, **kw):
        calls.append(motions is None)
        return real(spec, ra, motions, *a, **kw)

    monkeypatch.setattr(evaluate, "match_chain", spy)
    return calls


@pytest.mark.parametrize("q", [
    "(k: 1+ 2+) OR (k: 0)", "(k: 1+ 2+) AND (w: 255+)", "(k: 1+) AND NOT (k: 3)", "k: 1+ 2+ ~1",
    "k: 1+ $a _* 0 @$a", "k: 1..2 0", "(k: 1 2) AND (k: 2 0)",
    "(w: 255+ 254) OR (u: 253+ 252)", "NOT (k: 1+ 2+)", "NOT k: 0 1",
])
def test_composites_and_other_chains_keep_their_candidates(long_dbs, chain_calls, monkeypatch, q):
    """OR / AND / NOT, ``~k``, several pieces with tags and a bounded first element of sets
    never start from every motion (that answer would be one atom's alone); and they still
    equal the oracle."""
    import index.query.chain as chain
    from index.query import evaluate

    monkeypatch.setattr(evaluate, "CHAIN_MIN_MOTIONS", 0)  # chain atoms as arrays in composites too
    monkeypatch.setattr(evaluate, "CHAIN_MIN_MOTIONS_ALONE", 0)
    monkeypatch.setattr(chain, "ANCHOR_MIN_RUNS", 0)  # masked occurrences in the candidate motions
    for index, oracle in long_dbs:
        assert _answer(index, q, limit=MAX_LIMIT) == _answer(oracle, q, limit=MAX_LIMIT), q
        assert _best(index, q) == _best(oracle, q), q
    assert not any(chain_calls), q
    cq = compile_query(q, ALPH)
    assert all(c is not None for c in query_candidates(cq, long_dbs[0][0].source).values()), q


@pytest.mark.parametrize("q", ["k: 1+ 2 _* 0", "k: 1+ _+ 2+ 0 _{2,} 1", "k: [1 2]+ 0", "k: (1~1)+ 0"])
def test_plain_chains_of_single_value_pieces_start_from_every_motion(long_dbs, chain_calls, q):
    """Several pieces of single values without tags are matched once over every motion, the
    later pieces searched among their occurrences (``chain.joined_starts``), and so is one
    piece of sets led by an unbounded element, from its deep anchors (``index.query.deep``):
    no candidate motions, and the oracle's answer."""
    for index, oracle in long_dbs:
        assert _answer(index, q, limit=MAX_LIMIT) == _answer(oracle, q, limit=MAX_LIMIT), q
        assert _best(index, q) == _best(oracle, q), q
    assert chain_calls and all(chain_calls), q


def test_a_single_value_chain_is_matched_once_over_every_motion(long_dbs, chain_calls):
    index, oracle = long_dbs[0]
    assert index.search("k: 1+ 2+", limit=MAX_LIMIT).results == oracle.search("k: 1+ 2+", limit=MAX_LIMIT).results
    assert chain_calls == [True]


def test_the_starts_from_index_cut_at_from_index_max(long_dbs, monkeypatch):
    """At ``FROM_INDEX_MAX`` occurrences the chain starts from them; one fewer allowed, from
    candidate motions: the same answer either way."""
    import index.query.chain as chain

    index, oracle = long_dbs[0]
    q = "k: 1 2"
    count = index.source.run_arrays("k").anchor_count((frozenset({1}), frozenset({2})))
    assert count > 0
    want = oracle.search(q, limit=MAX_LIMIT).results
    for cap, from_index in ((count, True), (count - 1, False)):
        monkeypatch.setattr(chain, "FROM_INDEX_MAX", cap)
        index.clear_caches()
        page = index.search(q, limit=MAX_LIMIT)
        assert page.results == want
        assert (page.stats["candidates"] == 0) == from_index


@pytest.mark.parametrize("how", ["search", "search_json", "motion_best"])
def test_the_time_budget_holds_on_the_path(long_dbs, how):
    index, _ = long_dbs[0]
    with pytest.raises(QueryTimeout):
        getattr(index, how)("k: 1+ 2+", time_budget_s=-1.0)


def test_the_deadline_is_checked_between_blocks_of_every_motion(long_dbs, monkeypatch):
    """Starts from every motion cut into blocks: a deadline that passes during the blocks
    stops the match (QueryTimeout), as over candidate motions."""
    import index.query.chain as chain

    index, _ = long_dbs[0]
    ca = compile_query("k: 1", ALPH).atoms[0]
    ra = index.source.run_arrays("k")
    assert chain.starts_from_index(ca.chain, ra)
    assert len(set(chain.piece_starts(ca.chain.pieces[0], ra, None, None, True, 0)[2].tolist())) >= 3  # 3+ blocks
    real = chain._match_block

    def slow(*a, **kw):
        time.sleep(0.02)
        return real(*a, **kw)

    monkeypatch.setattr(chain, "BLOCK_STARTS", 1)
    monkeypatch.setattr(chain, "_match_block", slow)
    with pytest.raises(QueryTimeout):
        chain.match_chain(ca.chain, ra, None, "k", ca._local_labels, deadline=time.monotonic() + 0.03)


@pytest.mark.parametrize("blocks", [1, 3, 1 << 18])
def test_the_result_limit_holds_on_the_path(long_dbs, monkeypatch, blocks):
    """``max_results`` one below the total refuses (QueryLimitError), at the total answers,
    for the page, the JSON page and motion_best, as the oracle."""
    import index.query.chain as chain

    monkeypatch.setattr(chain, "BLOCK_STARTS", blocks)
    index, oracle = long_dbs[0]
    q = "k: 1"  # one keyframe each: many matches
    cq = compile_query(q, ALPH)
    total = oracle.search(q).total
    assert total > 3
    for k in (total - 1, total):
        for src in (lambda: _Narrowed(index.source, query_candidates(cq, index.source)), lambda: oracle):
            for run in (lambda s: cq.evaluate_page_lazy(s, max_results=k)[1],
                        lambda s: cq.evaluate_page_json(s, limit=5, max_results=k)[1],
                        lambda s: cq.motion_best(s, max_results=k).total):
                if k < total:
                    with pytest.raises(QueryLimitError):
                        run(src())
                else:
                    assert run(src()) == total
    assert query_candidates(cq, index.source) == {id(cq.atoms[0]): None}


def test_clear_caches_between_queries_from_threads(long_dbs, monkeypatch):
    """Queries from several threads while another empties the caches (the memoised trie
    ranges are shared by every query of the index): no error, the same answers."""
    from index import engine

    index, _ = long_dbs[1]
    qs = ["k: 1+ 2+", "k: 0 1", "w: 255 254", "k: 2{2,} 0", "u: 253 252+", "k: 1 @#0 2",
          "k: (1~1)+ 0", "k: 1+ _* 2+"]  # (the deep anchors' memo; pieces joined from occurrences)
    want = {q: index.search(q, limit=MAX_LIMIT).results for q in qs}
    monkeypatch.setattr(engine, "COMPILE_CACHE", 2)  # evictions too
    errors: list = []
    stop = threading.Event()

    def ask(i):
        for n in range(40):
            q = qs[(i + n) % len(qs)]
            try:
                if index.search(q, limit=MAX_LIMIT).results != want[q]:
                    errors.append(("differs", q))
            except Exception as exc:  # noqa: BLE001 - any error is the finding
                errors.append((type(exc).__name__, str(exc)))

    def clear():
        while not stop.is_set():
            index.clear_caches()
            time.sleep(0.0005)

    threads = [threading.Thread(target=ask, args=(i,)) for i in range(3)]
    cl = threading.Thread(target=clear)
    cl.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    cl.join()
    assert errors == []


# -- random databases: the real suffix index's occurrences against the plain matcher ------

def _plain_matches(ca, symbols, offsets, times):
    out = []
    for m in range(len(offsets) - 1):
        a, b = offsets[m], offsets[m + 1]
        for x in ca.find(symbols[a:b].astype(np.int16), times[a:b]):
            out.append((m, x.start, x.end, round(x.score, 9), tuple(sorted(x.elements)), x.labels))
    return sorted(out)


def _chain_matches(cm):
    out = []
    for i in range(len(cm.motion)):
        els = tuple(sorted((p, int(s[i]), int(e[i])) for p, s, e in cm.elements if s[i] >= 0))
        labels = tuple((lab, int(s[i]), int(e[i])) for lab, s, e in cm.labels)
        out.append((int(cm.motion[i]), int(cm.start[i]), int(cm.end[i]), round(float(cm.score[i]), 9), els, labels))
    return sorted(out)


_run = st.tuples(st.sampled_from([0, 1, 1, 2, 2, 3]), st.sampled_from([1, 1, 1, 2, 2, 3, 4, 254, 255, 256, 300]))
_db_runs = st.lists(st.lists(_run, min_size=0, max_size=14), min_size=1, max_size=8)


@settings(max_examples=150, deadline=None, derandomize=True)
@given(runs=_db_runs, wide=st.booleans(), data=st.data())
def test_occurrences_of_a_real_suffix_index_start_every_match(runs, wide, data):
    """On random databases (runs of 1 to 300 keyframes, empty motions, a 4- or 300-symbol
    alphabet): ``match_chain(spec, ra, None)`` from the occurrences a suffix index built here
    lists (``suffix.ranges``, positions and motions in suffix order, as
    ``IndexSource.run_arrays`` reads them) is the plain matcher's answer in every motion."""
    from index.query.chain import RunArrays, match_chain, starts_from_index
    from index.suffix import build_key_index

    size = 300 if wide else 4
    vals = (297, 298, 299, 255) if wide else (0, 1, 2, 3)
    motions = [[vals[v] for v, n in m for _ in range(n)] for m in runs]
    symbols = np.array([x for m in motions for x in m], dtype=np.int16)
    offsets = np.r_[0, np.cumsum([len(m) for m in motions])].astype(np.int64)
    times = np.concatenate([np.arange(len(m)) * 0.1 for m in motions]) if len(symbols) else np.zeros(0)
    s = build_key_index(symbols, offsets, size)
    sa, sa_motion = np.asarray(s.sa), np.asarray(s.sa_motion)

    def occurrences(factor, mask=None, bounds=None):
        rs = s.ranges(tuple(factor))
        if bounds is not None:  # as the engine: runs too short or too long left out on the stored lengths
            from index.suffix import LEN_CAP, runs_fitting

            got = [runs_fitting(sa, np.asarray(s.run_len), sa_motion, a, b, *bounds, LEN_CAP) for a, b in rs]
            pos = np.concatenate([g[0] for g in got] or [np.zeros(0, dtype=np.int64)])
            mo = np.concatenate([g[1] for g in got] or [np.zeros(0, dtype=np.int64)])
        else:
            pos = np.concatenate([sa[a:b] for a, b in rs] or [sa[:0]])
            mo = np.concatenate([sa_motion[a:b] for a, b in rs] or [sa_motion[:0]])
        if mask is not None:
            pos, mo = pos[mask[mo]], mo[mask[mo]]
        return pos, mo

    ra = RunArrays.from_symbols(symbols, offsets, times, size, text=s.text, run_offsets=s.run_offsets,
                                run_len=s.run_len, anchors=lambda f, mask: occurrences(f, mask)[0],
                                anchor_count=lambda f: sum(b - a for a, b in s.ranges(tuple(f))),
                                occurrences=occurrences)
    key = {"k": Alphabet(0.0, float(size - 1), 1.0)}
    body = data.draw(single_value_chain("k", vals))
    try:
        ca = compile_query(body, key).atoms[0]
    except MotionkeysError:
        return
    if ca.chain is None or not starts_from_index(ca.chain, ra):
        return  # (two pieces: not this path)
    cm = match_chain(ca.chain, ra, None, ca.key, ca._local_labels)
    assert _chain_matches(cm) == _plain_matches(ca, symbols, offsets, times), body
