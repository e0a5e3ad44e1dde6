"""The vectorised chain matcher (index/query/chain.py) against the plain matcher
(``CompiledAtomic.find``): the same matches, scores, elements, labels and refs."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from keys.alphabet import Alphabet

from index.query import compile_query
from index.query.chain import RunArrays, match_chain, starts_from_index

SMALL = {"k": Alphabet(0.0, 3.0, 1.0)}  # symbols 0..3
SIZE = SMALL["k"].size


@pytest.fixture(autouse=True)
def anchors_from_any_size(monkeypatch):
    """Suffix-index anchors whenever the test gives them (the engine looks them up only from
    ``ANCHOR_MIN_RUNS`` runs of candidate motions, more than these databases hold)."""
    import index.query.chain as chain_module

    monkeypatch.setattr(chain_module, "ANCHOR_MIN_RUNS", 0)


def _db(motions: list[list[int]], fps: float = 10.0):
    symbols = np.array([x for m in motions for x in m], dtype=np.int16)
    offsets = np.r_[0, np.cumsum([len(m) for m in motions])].astype(np.int64)
    times = np.concatenate([np.arange(len(m)) / fps for m in motions]) if symbols.size else np.zeros(0)
    return symbols, offsets, times


def _anchors(symbols, offsets):
    """A brute-force ``anchors``: every run where a factor of run sets starts."""
    ra = RunArrays.from_symbols(symbols, offsets, np.zeros(len(symbols)), SIZE)
    T = len(ra.sym)
    motion = np.repeat(np.arange(len(offsets) - 1), np.diff(ra.run_offsets))  # of every run position

    def runs(factor, mask=None):  # (a separator holds no symbol of any set)
        out = [r for r in range(T) if all(r + i < T and int(ra.sym[r + i]) in s for i, s in enumerate(factor))
               and (mask is None or mask[motion[r]])]
        return np.array(out, dtype=np.int64)

    def occurrences(factor, mask=None, bounds=None):  # in an order that is not text order
        r = runs(factor, mask)[::-1]  # (bounds may leave out runs that cannot fit: none left out here)
        return r.astype(np.int32), motion[r]

    return runs, (lambda factor: len(runs(factor))), occurrences  # (the count never exceeds the runs)


def _plain(ca, symbols, offsets, times, motions):
    out = []
    for m in motions:
        a, b = offsets[m], offsets[m + 1]
        for x in ca.find(symbols[a:b].astype(np.int16), times[a:b]):
            out.append((m, x.start, x.end, round(x.score, 9), tuple(sorted(x.elements)), x.labels, x.refs))
    return out


def _chain(ca, symbols, offsets, times, motions, anchors: bool | str):
    """anchors "index": every motion is asked for, and a chain whose first piece is single
    values starts from that piece's occurrences (``starts_from_index``), with no motions."""
    kw = {}
    if anchors:
        kw["anchors"], kw["anchor_count"], occ = _anchors(symbols, offsets)
        if anchors == "index":
            kw["occurrences"] = occ
    ra = RunArrays.from_symbols(symbols, offsets, times, SIZE, **kw)
    ids = np.asarray(motions, dtype=np.int64)
    if anchors == "index" and starts_from_index(ca.chain, ra):
        assert len(ids) == len(offsets) - 1  # (only a query over every motion starts so)
        ids = None
    cm = match_chain(ca.chain, ra, ids, ca.key, ca._local_labels)
    out = []
    for i in range(len(cm.motion)):
        els = tuple(sorted((p, int(s[i]), int(e[i])) for p, s, e in cm.elements if s[i] >= 0))
        labels = tuple((lab, int(s[i]), int(e[i])) for lab, s, e in cm.labels)
        refs = tuple((lab, int(s[i]), int(e[i])) for lab, s, e in cm.refs)
        out.append((int(cm.motion[i]), int(cm.start[i]), int(cm.end[i]), round(float(cm.score[i]), 9), els, labels, refs))
    return sorted(out)


def check(query: str, motions: list[list[int]], anchors: bool | str = False):
    cq = compile_query(query, SMALL)
    ca = cq.atoms[0]
    assert ca.chain is not None, query
    symbols, offsets, times = _db(motions)
    ids = list(range(len(motions)))
    want = sorted(_plain(ca, symbols, offsets, times, ids))
    got = _chain(ca, symbols, offsets, times, ids, anchors)
    assert got == want, query
    return got


@pytest.mark.parametrize("anchors", [False, True, "index"])
@pytest.mark.parametrize("query,motions,spans", [
    ("k: 1+", [[1, 1, 2, 1, 0, 1, 1]], [(0, 0, 1), (0, 3, 3), (0, 5, 6)]),
    ("k: 1+ 2+", [[1, 1, 2, 2, 0, 1, 2], [2, 1]], [(0, 0, 3), (0, 5, 6)]),
    ("k: 1{2,3}", [[1, 1, 1, 1, 1]], [(0, 0, 2), (0, 3, 4)]),
    ("k: (1~1)+ 3+", [[0, 1, 2, 3, 3, 2, 3]], [(0, 0, 4), (0, 5, 6)]),
    ("k: 1+ _* 3+", [[1, 0, 0, 3, 1, 3], [3, 1]], [(0, 0, 3), (0, 4, 5)]),
    ("k: _+ 1+ _{2,}", [[1, 1, 0, 1, 0, 0, 1]], [(0, 1, 1), (0, 3, 3)]),
    ("k: 1+ @#3 2", [[1, 2, 1, 1, 2, 1, 2]], [(0, 2, 4)]),
    ("k: 0..1+ 2", [[0, 1, 2, 3, 1, 2]], [(0, 0, 2), (0, 4, 5)]),
    # single values started from their runs' occurrences: the first value's elements end with
    # their run (``Piece.lead_span``), a bounded one anywhere in its last keyframes
    ("k: 1 1 2", [[1, 1, 1, 2, 1, 2, 1, 1, 2, 2]], [(0, 1, 3), (0, 6, 8)]),
    ("k: 1{1,2} 2 1{1,2}", [[1, 2, 1, 1, 1, 2, 1]], [(0, 0, 3), (0, 4, 6)]),
    ("k: 1 1+ 2+", [[1, 2, 1, 1, 2, 2]], [(0, 2, 5)]),
])
def test_examples(query, motions, spans, anchors):
    got = check(query, motions, anchors)
    assert [g[:3] for g in got] == spans


def test_few_candidate_runs_are_walked_without_looking_up_anchors(monkeypatch):
    """Below ``ANCHOR_MIN_RUNS`` runs of candidate motions neither the anchors nor their
    counts are asked for (each is a trie walk); the matches are the same."""
    import index.query.chain as chain_module

    monkeypatch.setattr(chain_module, "ANCHOR_MIN_RUNS", 4096)
    motions = [[1, 1, 2, 2, 0, 1, 2], [2, 1], [1, 2, 3, 1, 2]]
    symbols, offsets, times = _db(motions)
    asked = []
    runs, count, _ = _anchors(symbols, offsets)
    ra = RunArrays.from_symbols(symbols, offsets, times, SIZE, anchors=lambda f, m: asked.append(f) or runs(f, m),
                                anchor_count=lambda f: asked.append(f) or count(f))
    for q in ("k: 1+ 2+", "k: 1+ _* 2+ 3", "k: [1 2]+ 1"):
        ca = compile_query(q, SMALL).atoms[0]
        cm = match_chain(ca.chain, ra, np.arange(3), ca.key, ca._local_labels)
        want = _plain(ca, symbols, offsets, times, range(3))
        assert [(int(m), int(a), int(b)) for m, a, b in zip(cm.motion, cm.start, cm.end)] == [w[:3] for w in want]
    assert asked == []
    monkeypatch.setattr(chain_module, "ANCHOR_MIN_RUNS", 0)
    match_chain(ca.chain, ra, np.arange(3), ca.key, ca._local_labels)
    assert asked  # (from any size they are)


def test_a_match_starting_inside_the_previous_one():
    # overlapping sets: the second stretch of [0 1] begins inside the first match, so the
    # second match starts where the first ended (5), not where the stretch began (3)
    assert [g[:3] for g in check("k: [0 1]+ [1 2]+", [[0, 1, 2, 1, 1, 0, 1, 2]])] == [(0, 0, 4), (0, 5, 7)]
    assert [g[:3] for g in check("k: (1~1)+ @#5 0", [[1, 2, 0, 1, 2, 0, 1, 1, 0]])] == []
    check("k: [1 2]+ 0+ [0 1]+", [[1, 0, 1, 2, 0, 0, 1, 2, 0, 1]])


def test_labels_refs_and_times():
    check("k: 1+ $a 2+ @$b AND k: 2+ $b", [[1, 1, 2, 3, 1, 2, 2]])
    check("k: 1+ $a 2+ @$a", [[1, 1, 2, 3, 1, 2, 2]])
    check("k: 1+ @0.3s 2+", [[1, 1, 1, 1, 2, 1, 2]])


_val = st.integers(0, 3).map(str)
_leaf = st.one_of(
    _val,
    st.builds(lambda a, b: f"{min(a, b)}..{max(a, b)}", st.integers(0, 3), st.integers(0, 3)),
    st.builds(lambda c, e: f"({c}~{e})", st.integers(0, 3), st.integers(0, 2)),
    st.lists(_val, min_size=1, max_size=3).map(lambda xs: "[" + " ".join(xs) + "]"),
    st.lists(_val, min_size=1, max_size=2).map(lambda xs: "[^" + " ".join(xs) + "]"),
)
_quant = st.sampled_from(["", "", "+", "+", "+", "+", "{2}", "{1,2}", "{2,}", "{1,3}"])
_tag = st.sampled_from([""] * 8 + [" $a", " @#2", " @0.3s", " @$z", " @$a"])
_el = st.builds(lambda x, q, t: x + q + t, _leaf, _quant, _tag)
_piece = st.lists(_el, min_size=1, max_size=3).map(" ".join)
_gap = st.sampled_from([" _* ", " _+ ", " _{2,} ", " _* _{1} "])
_lead = st.sampled_from(["", "", "_* ", "_+ ", "_{2,} "])
_trail = st.sampled_from(["", "", " _*", " _+", " _{2,}"])
_runs = st.lists(st.tuples(st.integers(0, 3), st.integers(1, 4)), min_size=2, max_size=25)
_motions = st.lists(_runs.map(lambda rs: [v for v, n in rs for _ in range(n)]), min_size=1, max_size=4)
#: with empty and one-keyframe motions among them (the compiled passes' edge cases)
_motions_edge = st.lists(st.one_of(_runs.map(lambda rs: [v for v, n in rs for _ in range(n)]), st.just([]),
                                   st.integers(0, 3).map(lambda v: [v])), min_size=1, max_size=5)


@settings(max_examples=300, deadline=None)  # brute-force anchors are slow on a loaded machine
@given(st.lists(_piece, min_size=1, max_size=3), st.lists(_gap, min_size=2, max_size=2), _lead, _trail,
       _motions, st.sampled_from([False, 0, 10 ** 9, "index"]))
def test_chain_equals_the_plain_matcher(pieces, gaps, lead, trail, motions, anchors):
    """anchors: False = starts from the motions' runs; "index" = a first piece of single
    values from its run factor's occurrences in every motion (``starts_from_index``); else
    from suffix-index anchors with ``ANCHOR_FORWARD_MIN`` = anchors (0: the rest of the piece
    checked from every anchor before walking back; 10 ** 9: never)."""
    import index.query.chain as chain_module

    body = pieces[0]
    for i, p in enumerate(pieces[1:]):
        body += gaps[i % len(gaps)] + p
    query = f"k: {lead}{body}{trail}"
    if "@$z" in body:
        query += " AND k: 0 $z"  # a label of another atom: the chain reports the ref
    if body.count("$a") > 1:
        return  # a label is bound once per atom
    try:
        cq = compile_query(query, SMALL)
    except Exception:
        return  # refused (e.g. ``@$a`` without ``$a`` is fine, a label in a repetition is not)
    assert all(a.is_chain == (a.chain is not None) for a in cq.atoms)  # the cheap test agrees
    if cq.atoms[0].chain is None:
        return
    saved = chain_module.ANCHOR_FORWARD_MIN
    chain_module.ANCHOR_FORWARD_MIN = saved if anchors in (False, "index") else anchors
    try:
        check(query, motions, anchors if anchors == "index" else anchors is not False)
    finally:
        chain_module.ANCHOR_FORWARD_MIN = saved


_value_piece = st.lists(st.builds(lambda v, q: v + q, _val, _quant), min_size=1, max_size=3).map(" ".join)


@settings(max_examples=300, deadline=None)
@given(st.lists(_value_piece, min_size=2, max_size=3), st.lists(_gap, min_size=2, max_size=2),
       st.sampled_from(["", "_* "]), st.sampled_from(["", " _*"]), _motions_edge)
def test_a_chain_of_single_value_pieces_joins_their_occurrences(pieces, gaps, lead, trail, motions):
    """A plain chain of several pieces of single values over every motion starts from the
    index (``starts_from_index``): the first piece at its run factor's occurrences in the
    motions holding every piece, each later piece searched among its own occurrences
    (``joined_starts``, ``walk.plain_chain``'s ``occ``) instead of stepping through the runs —
    the plain matcher's matches, including later pieces placed inside a run by a gap's
    minimum and bounded first elements."""
    body = pieces[0]
    for i, p in enumerate(pieces[1:]):
        body += gaps[i % len(gaps)] + p
    query = f"k: {lead}{body}{trail}"
    ca = compile_query(query, SMALL).atoms[0]
    assert ca.chain is not None and ca.chain.plain and len(ca.chain.pieces) >= 2, query
    symbols, offsets, _ = _db(motions)
    ra = RunArrays.from_symbols(symbols, offsets, np.zeros(len(symbols)), SIZE,
                                **dict(zip(("anchors", "anchor_count", "occurrences"), _anchors(symbols, offsets))))
    assert starts_from_index(ca.chain, ra), query  # (the path under test is taken)
    check(query, motions, "index")


def test_joined_pieces_examples():
    """The occurrence search of later pieces on hand-made cases: the first later occurrence
    fails its walk and the next one matches; a gap minimum that lands inside the later
    piece's run; a motion where the later piece occurs only before the first."""
    assert [r[:4] for r in check("k: 1+ _* 2+ 3+", [[1, 2, 0, 2, 3]], "index")] == [(0, 0, 4, 0.8)]
    assert [r[:3] for r in check("k: 1+ _{2,} 2+", [[1, 2, 2, 2, 2]], "index")] == [(0, 0, 4)]
    assert check("k: 1+ _* 2+", [[2, 1], [1, 0, 2]], "index")[0][:3] == (1, 0, 2)
    assert [r[:3] for r in check("k: 1 _* 2{1,2} 3", [[1, 2, 2, 2, 3, 1, 2, 3]], "index")] == [(0, 0, 4), (0, 5, 7)]


_plain_el = st.builds(lambda x, q: x + q, _leaf, _quant)


_plain_piece = st.lists(_plain_el, min_size=1, max_size=3).map(" ".join)


@settings(max_examples=300, deadline=None)
@given(st.lists(_plain_piece, min_size=1, max_size=3), st.lists(_gap, min_size=2, max_size=2),
       st.sampled_from(["", "_* "]), st.sampled_from(["", " _*"]), _motions_edge, st.booleans())
def test_a_plain_chain_in_one_pass_is_the_general_path(pieces, gaps, lead, trail, motions, anchors):
    """A chain without tags or open-end minimums is matched in one compiled pass
    (``walk.single_piece`` for one piece, ``walk.plain_chain`` for several): the same rows,
    spans and bit-identical scores as the general array path (``_match_block``'s passes over
    all rows), from the motions' runs or anchors, empty and one-keyframe motions among them."""
    body = pieces[0]
    for i, p in enumerate(pieces[1:]):
        body += gaps[i % len(gaps)] + p
    query = f"k: {lead}{body}{trail}"
    try:
        ca = compile_query(query, SMALL).atoms[0]
    except Exception:
        return
    spec = ca.chain
    if spec is None:
        return
    piece = spec.pieces[0]
    assert spec.plain
    symbols, offsets, times = _db(motions)
    kw = dict(zip(("anchors", "anchor_count"), _anchors(symbols, offsets)[:2])) if anchors else {}
    ra = RunArrays.from_symbols(symbols, offsets, times, SIZE, **kw)
    ids = np.arange(len(motions), dtype=np.int64)
    fast = match_chain(spec, ra, ids, ca.key, ca._local_labels)
    object.__setattr__(piece, "plain", False)  # the general path for the same chain
    try:
        slow = match_chain(spec, ra, ids, ca.key, ca._local_labels)
    finally:
        object.__setattr__(piece, "plain", True)
    for a, b in ((fast.motion, slow.motion), (fast.start, slow.start), (fast.end, slow.end)):
        assert np.array_equal(a, b), query
    assert fast.score.tobytes() == slow.score.tobytes(), query  # the same floats, not close ones
    assert [p for p, _, _ in fast.elements] == [p for p, _, _ in slow.elements]
    for (_, s1, e1), (_, s2, e2) in zip(fast.elements, slow.elements):
        assert np.array_equal(s1, s2) and np.array_equal(e1, e2), query
    assert fast.labels == slow.labels == [] and fast.refs == slow.refs == []


def _fast_and_general(query: str, motions: list[list[int]]):
    """``match_chain`` of a plain chain by its compiled pass and by the general array path."""
    ca = compile_query(query, SMALL).atoms[0]
    spec = ca.chain
    assert spec is not None and spec.plain, query
    symbols, offsets, times = _db(motions)
    ra = RunArrays.from_symbols(symbols, offsets, times, SIZE)
    ids = np.arange(len(motions), dtype=np.int64)
    fast = match_chain(spec, ra, ids, ca.key, ca._local_labels)
    object.__setattr__(spec.pieces[0], "plain", False)
    try:
        slow = match_chain(spec, ra, ids, ca.key, ca._local_labels)
    finally:
        object.__setattr__(spec.pieces[0], "plain", True)
    return fast, slow


def test_a_plain_match_starting_inside_the_previous_one_rescores_its_tolerance():
    """Rule 1 in the compiled passes: a match whose first (tolerance) element starts inside
    the previous match starts where that one ended, and its deviation is counted from there
    (the branch the random chains above rarely reach)."""
    got = check("k: (1~1)+ 3 0", [[0, 3, 0, 1, 2, 3, 0]])  # the second stretch of 0..2 starts at 2
    assert [g[:4] for g in got] == [(0, 0, 2, round(1 - 0.5 * 1 / 3, 9)), (0, 3, 6, round(1 - 0.5 * 1 / 4, 9))]
    got = check("k: (1~1)+ 3 _* 0", [[0, 3, 0, 1, 2, 3, 0]])  # the same through ``walk.plain_chain``
    assert [g[:4] for g in got] == [(0, 0, 2, round(1 - 0.5 * 1 / 3, 9)), (0, 3, 6, round(1 - 0.5 * 1 / 4, 9))]
    fast, slow = _fast_and_general("k: (1~1)+ 3 _* 0", [[0, 3, 0, 1, 2, 3, 0]])
    assert list(fast.start) == [0, 3] and fast.score.tobytes() == slow.score.tobytes()


_tol_first = st.builds(lambda c, e, q: f"({c}~{e}){q}", st.integers(0, 3), st.integers(1, 2), st.sampled_from(["+", "{2,}"]))


@settings(max_examples=200, deadline=None)
@given(_tol_first, st.lists(_plain_el, min_size=1, max_size=2).map(" ".join), st.sampled_from(["", " _* ", " _+ "]),
       st.lists(_plain_el, min_size=1, max_size=2).map(" ".join), _motions_edge)
def test_plain_chains_led_by_a_tolerance_are_the_general_path(first, rest, gap, later, motions):
    """Plain chains led by an unbounded tolerance over overlapping sets: matches that start
    inside the previous one (rule 1) are common here, their deviations counted again from
    the new start; the compiled pass gives the general path's rows and bit-identical scores,
    and the plain matcher's rows."""
    query = f"k: {first} {rest}" + (gap + later if gap else "")
    try:
        ca = compile_query(query, SMALL).atoms[0]
    except Exception:
        return
    if ca.chain is None:
        return
    fast, slow = _fast_and_general(query, motions)
    for a, b in ((fast.motion, slow.motion), (fast.start, slow.start), (fast.end, slow.end)):
        assert np.array_equal(a, b), query
    assert fast.score.tobytes() == slow.score.tobytes(), query
    for (_, s1, e1), (_, s2, e2) in zip(fast.elements, slow.elements):
        assert np.array_equal(s1, s2) and np.array_equal(e1, e2), query
    check(query, motions)


def test_blocks_of_starts_give_the_same_matches(monkeypatch):
    """Many starts are walked in blocks of whole motions: the same matches as in one."""
    from index.query import chain

    rng = np.random.default_rng(3)
    motions = [rng.integers(0, 4, size=int(rng.integers(5, 60))).tolist() for _ in range(40)]
    whole = check("k: (1~1)+ [2 3]+ _* 0+", motions)
    monkeypatch.setattr(chain, "BLOCK_STARTS", 7)
    assert check("k: (1~1)+ [2 3]+ _* 0+", motions) == whole
    assert len(whole) > 20


def test_past_the_deadline_is_a_timeout():
    from index.query import QueryTimeout

    ca = compile_query("k: 1+ 2+", SMALL).atoms[0]
    symbols, offsets, times = _db([[1, 2, 1, 2]])
    with pytest.raises(QueryTimeout):
        match_chain(ca.chain, RunArrays.from_symbols(symbols, offsets, times, SIZE), np.array([0]), "k", deadline=0.0)


def test_too_many_matches_is_refused_between_blocks(monkeypatch):
    from index.query import QueryLimitError, chain

    rng = np.random.default_rng(5)
    motions = [rng.integers(0, 2, size=40).tolist() for _ in range(30)]
    ca = compile_query("k: 1", SMALL).atoms[0]
    symbols, offsets, times = _db(motions)
    ra = RunArrays.from_symbols(symbols, offsets, times, SIZE)
    monkeypatch.setattr(chain, "BLOCK_STARTS", 16)
    ids = np.arange(len(motions))
    assert len(match_chain(ca.chain, ra, ids, "k").motion) == int((symbols == 1).sum())
    with pytest.raises(QueryLimitError, match="more than 100"):
        match_chain(ca.chain, ra, ids, "k", max_matches=100)


def _long_runs_db(seed: int):
    """Motions with runs of every length around the stored cap (255), empty motions too."""
    rng = np.random.default_rng(seed)
    motions = []
    for _ in range(12):
        m = []
        for _ in range(int(rng.integers(0, 6))):
            v = int(rng.integers(0, SIZE))
            if m and m[-1] == v:
                v = (v + 1) % SIZE
            m += [v] * int(rng.choice([1, 2, 254, 255, 256, 600]))
        motions.append(m)
    return _db(motions)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_run_arrays_are_the_suffix_index_runs(seed):
    """``RunArrays`` of keyframe symbols: run values and offsets are the suffix index's text
    and run offsets (given or built alike), run starts the first keyframe of every run (the
    motion's end at a separator), counts the keyframes of each value, also past runs of
    255 keyframes (stored as 255) and in empty motions; the motion of any position is
    found sorted or not."""
    from index.suffix import build_key_index

    symbols, offsets, times = _long_runs_db(seed)
    sx = build_key_index(symbols, offsets, SIZE)
    built = RunArrays.from_symbols(symbols, offsets, times, SIZE)
    given = RunArrays.from_symbols(symbols, offsets, times, SIZE, text=sx.text, run_offsets=sx.run_offsets,
                                   run_len=sx.run_len)
    assert given.sym is sx.text and given.run_offsets is sx.run_offsets
    n = len(symbols)
    first = np.r_[True, symbols[1:] != symbols[:-1]] if n else np.zeros(0, dtype=bool)
    first[offsets[(offsets > 0) & (offsets < n)]] = True
    want = []
    for m in range(len(offsets) - 1):
        want += [i for i in range(offsets[m], offsets[m + 1]) if first[i]] + [int(offsets[m + 1])]
    want.append(n)
    motion = np.repeat(np.arange(len(offsets) - 1), np.diff(sx.run_offsets))
    for ra in (built, given):
        assert np.array_equal(ra.sym, sx.text) and np.array_equal(ra.run_offsets, sx.run_offsets)
        assert ra.start.dtype == np.int32 and ra.start.tolist() == want
        assert ra.counts.tolist() == np.bincount(symbols, minlength=SIZE).tolist()
        pos = np.random.default_rng(seed).integers(0, len(ra.sym), 50)
        assert np.array_equal(ra.motion_of(np.sort(pos)), motion[np.sort(pos)])
        assert np.array_equal(ra.motion_of(pos), motion[pos])
    assert any(x == 255 for x in sx.run_len) and max(np.diff(want)) > 255  # long runs were made


def test_run_arrays_refuse_run_lengths_of_other_symbols():
    from index.suffix import build_key_index

    symbols, offsets, times = _long_runs_db(4)
    sx = build_key_index(symbols, offsets, SIZE)
    bad = sx.run_len.copy()
    bad[np.flatnonzero((bad > 0) & (bad < 255))[0]] += 1
    with pytest.raises(ValueError, match="do not add up"):
        RunArrays.from_symbols(symbols, offsets, times, SIZE, text=sx.text, run_offsets=sx.run_offsets, run_len=bad)
    with pytest.raises(ValueError, match="run text"):
        RunArrays.from_symbols(symbols, offsets, times, SIZE, text=sx.text, run_offsets=sx.run_offsets)


@settings(deadline=None, max_examples=60)
@given(st.lists(st.integers(0, 5), min_size=1, max_size=40), st.lists(st.integers(0, 10_000), max_size=60),
       st.booleans())
def test_motion_of_is_a_search_of_the_run_offsets(sizes, picks, ordered):
    """``walk.motion_of`` (galloping from the previous answer) == ``np.searchsorted``."""
    from index.query.walk import motion_of

    run_offsets = np.r_[0, np.cumsum(np.array(sizes) + 1)].astype(np.int64)  # each motion: its runs + separator
    pos = np.array(picks, dtype=np.int64) % run_offsets[-1]
    if ordered:
        pos = np.sort(pos)
    assert np.array_equal(motion_of(run_offsets, pos), np.searchsorted(run_offsets, pos, side="right") - 1)


@settings(deadline=None, max_examples=80)
@given(_runs, st.integers(1, 4), st.sampled_from([-1, 1, 2, 3, 5]), st.data())
def test_run_keyframes_are_the_places_that_end_with_their_run(runs, least, most, data):
    """``walk.run_keyframes``: of each run given, the keyframes from which at least ``least``
    and at most ``most`` keyframes are left in the run, in order (a plain loop's answer)."""
    from index.query.walk import run_keyframes

    symbols = np.array([v for v, n in runs for _ in range(n)], dtype=np.int16)
    ra = RunArrays.from_symbols(symbols, np.array([0, len(symbols)]), np.zeros(len(symbols)), SIZE)
    n_runs = len(ra.sym) - 1  # (the last position is the motion's separator)
    picked = np.array(sorted(data.draw(st.sets(st.integers(0, n_runs - 1)))), dtype=np.int64)
    pos, rr, mo = run_keyframes(ra.start, picked, picked * 0 + 7, least, most)
    want = [(x, r) for r in picked.tolist() for x in range(int(ra.start[r]), int(ra.start[r + 1]))
            if least <= int(ra.start[r + 1]) - x and (most < 0 or int(ra.start[r + 1]) - x <= most)]
    assert list(zip(pos.tolist(), rr.tolist())) == want
    assert (mo == 7).all()


@pytest.mark.parametrize("query,factor,span", [
    ("k: 1+ 2+ 3+", (1, 2, 3), (1, -1)),
    ("k: 1 1 2 3 3", (1, 2, 3), (2, 2)),
    ("k: 1{1,2} 1 2", (1, 2), (2, 3)),
    ("k: 1 1+ 2", (1, 2), (2, -1)),
    ("k: 2{2,3}", (2,), (2, -1)),  # one value: anywhere that leaves two keyframes in its run
    ("k: 2 2+ 2{3}", (2,), (5, -1)),
    ("k: 1+ [1 2] 3", None, (1, -1)),  # a set of two values: not single values
])
def test_run_factor_and_lead_span_of_a_piece(query, factor, span):
    piece = compile_query(query, SMALL).atoms[0].chain.pieces[0]
    assert piece.run_factor == (None if factor is None else tuple(frozenset({v}) for v in factor))
    assert piece.lead_span == span
