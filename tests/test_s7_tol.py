"""The deep descent's dense automaton (index/query/deep.py ``_automaton``) and the descent
itself held to a plain Python reading of the piece's automaton over runs: without budgets
the deep anchors are exactly the boundary anchors whose following runs the automaton
accepts (reaches the last element before it dies or the motion ends); a bound on its states
keeps a superset."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from keys.alphabet import Alphabet

from index.query import compile_query, deep
from index.suffix import build_key_index

SMALL = {"k": Alphabet(0.0, 5.0, 1.0)}  # symbols 0..5
SIZE = SMALL["k"].size


def _index(motions: list[list[int]]):
    symbols = np.array([x for m in motions for x in m], dtype=np.int16)
    offsets = np.r_[0, np.cumsum([len(m) for m in motions])].astype(np.int64)
    return build_key_index(symbols, offsets, SIZE)


def _piece(query: str):
    ca = compile_query(query, SMALL).atoms[0]
    assert ca.chain is not None and len(ca.chain.pieces) == 1, query
    return ca.chain.pieces[0]


def _step(state: frozenset, v: int, sets: list, unbounded: list) -> frozenset:
    """The automaton's move (deep.py's module docstring), from its definition: a run of ``v``
    starts in an element of the state holding ``v`` (an unbounded one then takes it whole)
    or in the next one, and a bounded element may end inside it, the next ones holding ``v``
    taking the rest."""
    E = len(sets)
    starts = set()
    for s in state:
        if v in sets[s]:
            starts.add(s)
            if unbounded[s]:
                continue
        if s + 1 < E and v in sets[s + 1]:
            starts.add(s + 1)
    out = set()
    for e in starts:
        out.add(e)
        while not unbounded[e] and e + 1 < E and v in sets[e + 1]:
            e += 1
            out.add(e)
    return frozenset(out)


def _accepted(text: np.ndarray, p: int, sets: list, unbounded: list) -> bool:
    """Whether the runs after anchor run ``p`` (element 0's set; the next run outside it) reach
    the last element before the automaton dies or the motion ends (its separator is in no
    set)."""
    E = len(sets)
    v = int(text[p + 1])
    if v in sets[0]:
        return False
    state = _step(frozenset({0}), v, sets, unbounded)
    q = p + 1
    while state and E - 1 not in state:
        q += 1
        state = _step(state, int(text[q]), sets, unbounded)
    return bool(state)


def _anchors(sx, piece, **kw) -> set:
    got = deep.deep_ranges(np.asarray(sx.text), np.asarray(sx.sa), np.asarray(sx.counts), piece, 0, **kw)
    assert got is not None
    lo, hi = got
    assert np.all(lo < hi) and np.all(hi[:-1] <= lo[1:])
    return set(deep.deep_anchors(np.asarray(sx.sa), np.asarray(sx.sa_motion), lo, hi).tolist())


def _reference(sx, piece) -> set:
    sets = [set(e.symbols) for e in piece.elements]
    unbounded = [e.max is None for e in piece.elements]
    text = np.asarray(sx.text)
    return {p for p in range(len(text) - 1)
            if int(text[p]) in sets[0] and _accepted(text, p, sets, unbounded)}


_leaf = st.one_of(
    st.integers(0, 5).map(str),
    st.tuples(st.integers(0, 5), st.integers(0, 2)).map(lambda t: f"({t[0]}~{t[1]})"),
    st.tuples(st.integers(0, 5), st.integers(0, 3)).map(lambda t: f"{t[0]}..{min(5, t[0] + t[1])}"),
    st.lists(st.integers(0, 5).map(str), min_size=1, max_size=3).map(lambda xs: "[" + " ".join(xs) + "]"),
)
_quant = st.sampled_from(["+", "+", "", "{2}", "{1,2}", "{2,}", "*", "?"])
_rest = st.lists(st.builds(lambda x, q: x + q, _leaf, _quant), min_size=1, max_size=5)
_first = st.builds(lambda x, q: x + q, _leaf, st.sampled_from(["+", "{2,}"]))
_runs = st.lists(st.tuples(st.integers(0, 5), st.integers(1, 3)), min_size=1, max_size=30)
_motions = st.lists(_runs.map(lambda rs: [v for v, n in rs for _ in range(n)]), min_size=1, max_size=6)
_scan = st.sampled_from([dict(), dict(scan_below=0), dict(scan_below=10 ** 9), dict(scan_below=2)])


@settings(max_examples=300, deadline=None)
@given(_first, _rest, _motions, _scan)
def test_the_descent_keeps_exactly_the_anchors_the_automaton_accepts(first, rest, motions, scan):
    """No budget reached (motions of at most 30 runs): the deep anchors are the reference's,
    however the intervals are finished (searched, scanned suffix by suffix, or both) and
    whether the first levels come from the factor tables; with at most 3 or 4 automaton
    states they are a superset of them."""
    try:
        piece = _piece("k: " + " ".join([first] + rest))
    except Exception:
        return  # refused (e.g. a set outside the alphabet) or not one piece
    if not deep.descends(piece):
        return
    sx = _index(motions)
    want = _reference(sx, piece)
    assert _anchors(sx, piece, **scan) == want
    # the first levels' children read from the factor tables (``KeySuffixIndex.grams``,
    # ``gram_next``) instead of searched: the same anchors
    assert _anchors(sx, piece, grams=deep._tables(sx), **scan) == want
    for cap in (3, 4):
        assert _anchors(sx, piece, max_states=cap, **scan) >= want


def _mask_moves(piece, v: int, state: frozenset) -> frozenset:
    sets = [set(e.symbols) for e in piece.elements]
    return _step(state, v, sets, [e.max is None for e in piece.elements])


@settings(max_examples=200, deadline=None)
@given(_first, _rest, st.lists(st.integers(0, 6), min_size=1, max_size=12))
def test_the_dense_automaton_moves_as_the_sets_of_elements_do(first, rest, values):
    """``_automaton``'s table, read along any run values from its start, dies, completes or
    stays alive where the automaton over sets of elements (pruned to the elements that can
    still reach the last) does; each state's listed values are those it does not die on."""
    try:
        piece = _piece("k: " + " ".join([first] + rest))
    except Exception:
        return
    if not deep.descends(piece):
        return
    luts, _, maxs, _ = piece.kernel
    syms, ptr, unbounded = deep.piece_tables(luts, maxs, SIZE)
    cls, table, cand, cptr = deep._automaton(luts, unbounded, syms, 0, deep.MAX_STATES)
    E = len(piece.elements)
    sets = [set(e.symbols) for e in piece.elements]
    # the elements from which the last can be reached (the table's pruning)
    good = {E - 1}
    grew = True
    while grew:
        grew = False
        for e in range(E):
            if e not in good and any(_mask_moves(piece, v, frozenset({e})) & good for v in range(SIZE)):
                good.add(e)
                grew = True
    sep = luts.shape[1] - 1  # (the separator: in no set)
    state = deep._START
    mask = frozenset({0})
    for i, v in enumerate(values):
        v = sep if v == SIZE else v
        nxt = set() if (i == 0 and v in sets[0]) or v == sep else set(_mask_moves(piece, v, mask)) & good
        got = int(table[state, cls[v]])
        listed = v in cand[cptr[state]:cptr[state + 1]].tolist()
        assert listed == (got != deep._DEAD)
        if not nxt:
            assert got == deep._DEAD
            return
        if E - 1 in nxt:
            assert got == deep._DONE
            return
        assert got >= deep._LIVE0
        state, mask = got, frozenset(nxt)


@settings(max_examples=100, deadline=None)
@given(_motions)
def test_the_four_and_five_run_tables_hold_each_factors_suffixes(motions):
    """``gram_next``: the suffixes whose first four (five) runs are ``r_0 .. r_3`` (``r_4``)
    are exactly those from its entry to the next (read off the suffix array and run text)."""
    sx = _index(motions)
    _, _, b4, b5 = deep._tables(sx)
    text, sa = np.asarray(sx.text), np.asarray(sx.sa)
    n = SIZE
    sep = int(np.iinfo(text.dtype).max)
    for g, table in ((4, b4), (5, b5)):
        assert len(table) == n ** (g - 1) * (n + 1) and np.all(np.diff(table) >= 0)
        for x in range(len(sa)):
            runs = [int(text[min(int(sa[x]) + t, len(text) - 1)]) for t in range(g)]
            if sep in runs:
                continue
            code = 0
            for r in runs[:-1]:
                code = code * n + r
            i = code * (n + 1) + runs[-1]
            assert table[i] <= x < table[i + 1]
