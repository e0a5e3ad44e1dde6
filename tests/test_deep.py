"""Deep anchors (index/query/deep.py): a subset of the boundary factor's anchors that loses
none from which the piece matches, and chains started from them (index/query/chain.py, with
candidate motions or from the index alone) match exactly what the plain matcher does."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from keys.alphabet import Alphabet

import index.query.chain as chain
from index.query import compile_query, deep
from index.query.chain import RunArrays, match_chain
from index.query.walk import anchor_walk
from index.suffix import build_key_index

SMALL = {"k": Alphabet(0.0, 5.0, 1.0)}  # symbols 0..5
SIZE = SMALL["k"].size


def _db(motions: list[list[int]]):
    symbols = np.array([x for m in motions for x in m], dtype=np.int16)
    offsets = np.r_[0, np.cumsum([len(m) for m in motions])].astype(np.int64)
    times = np.concatenate([np.arange(len(m)) / 10.0 for m in motions]) if symbols.size else np.zeros(0)
    return symbols, offsets, times


def _arrays(motions):
    """(suffix index, run arrays with suffix-index anchors and deep anchors) of a database."""
    symbols, offsets, times = _db(motions)
    sx = build_key_index(symbols, offsets, SIZE)
    sa, sa_motion = np.asarray(sx.sa), np.asarray(sx.sa_motion)

    def anchors(factor, mask):
        parts = [sa[a:b][mask[sa_motion[a:b]]] for a, b in sx.ranges(factor)]
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int32)

    def occurrences(factor, mask=None, bounds=None):  # (bounds may leave none out)
        rs = sx.ranges(factor)
        pos = np.concatenate([sa[a:b] for a, b in rs] or [sa[:0]])
        mo = np.concatenate([sa_motion[a:b] for a, b in rs] or [sa_motion[:0]])
        keep = np.ones(len(pos), dtype=bool) if mask is None else mask[mo]
        return pos[keep], mo[keep]

    ra = RunArrays.from_symbols(symbols, offsets, times, SIZE, text=sx.text, run_offsets=sx.run_offsets,
                                run_len=sx.run_len, anchors=anchors, occurrences=occurrences,
                                anchor_count=lambda f: sum(b - a for a, b in sx.ranges(f)),
                                deep=deep.DeepAnchors(sx))
    return sx, ra, symbols, offsets, times


def _piece(query: str):
    ca = compile_query(query, SMALL).atoms[0]
    assert ca.chain is not None and len(ca.chain.pieces) == 1, query
    return ca, ca.chain.pieces[0]


def _boundary_anchors(sx, piece) -> np.ndarray:
    """Every suffix position of boundary 0's factor (S_0, S_1 - S_0): today's anchors."""
    els = piece.elements
    rs = sx.ranges((els[0].symbols, frozenset(els[1].symbols - els[0].symbols)))
    sa = np.asarray(sx.sa)
    return np.concatenate([sa[a:b] for a, b in rs] or [sa[:0]]).astype(np.int64)


def _walked(ra, piece, cand) -> np.ndarray:
    luts, mins, maxs, _ = piece.kernel
    return np.unique(anchor_walk(np.sort(np.asarray(cand, dtype=np.int64)), ra.sym, ra.start, luts, mins, maxs, 0, True))


_leaf = st.one_of(
    st.integers(0, 5).map(str),
    st.tuples(st.integers(0, 5), st.integers(0, 2)).map(lambda t: f"({t[0]}~{t[1]})"),
    st.tuples(st.integers(0, 5), st.integers(0, 3)).map(lambda t: f"{t[0]}..{min(5, t[0] + t[1])}"),
    st.lists(st.integers(0, 5).map(str), min_size=1, max_size=3).map(lambda xs: "[" + " ".join(xs) + "]"),
)
_quant = st.sampled_from(["+", "+", "+", "", "{2}", "{1,2}", "{2,}"])
_rest = st.lists(st.builds(lambda x, q: x + q, _leaf, _quant), min_size=1, max_size=3)
_first = st.builds(lambda x, q: x + q, _leaf, st.sampled_from(["+", "{2,}"]))
_runs = st.lists(st.tuples(st.integers(0, 5), st.integers(1, 3)), min_size=1, max_size=50)
_motions = st.lists(_runs.map(lambda rs: [v for v, n in rs for _ in range(n)]), min_size=1, max_size=6)
#: budgets small enough to cut the descent short at every point it checks one
_budgets = st.sampled_from([{}, dict(max_live=1), dict(max_depth=3), dict(max_work=3), dict(scan_below=0),
                            dict(scan_below=10 ** 9), dict(scan=False), dict(max_live=2, scan_below=1),
                            dict(max_states=3), dict(max_states=4, scan_below=0)])


@settings(max_examples=300, deadline=None)
@given(_first, _rest, _motions, _budgets)
def test_deep_anchors_keep_every_anchor_that_matches(first, rest, motions, budget):
    """The deep ranges are disjoint, sorted, a subset of boundary 0's anchors, and walked
    (``anchor_walk``, the rest of the piece checked) give the same stretch starts."""
    try:
        _, piece = _piece("k: " + " ".join([first] + rest))
    except Exception:
        return  # refused (e.g. a set outside the alphabet)
    sx, ra, *_ = _arrays(motions)
    got = deep.deep_ranges(np.asarray(sx.text), np.asarray(sx.sa), np.asarray(sx.counts), piece, 0, **budget)
    assert got is not None
    lo, hi = got
    assert np.all(lo < hi) and np.all(hi[:-1] <= lo[1:])
    pos = deep.deep_anchors(np.asarray(sx.sa), np.asarray(sx.sa_motion), lo, hi)
    everything = _boundary_anchors(sx, piece)
    assert set(pos.tolist()) <= set(everything.tolist())
    assert np.array_equal(_walked(ra, piece, pos), _walked(ra, piece, everything))
    if not budget:  # the stretch starts with their motions, in every motion and in some
        lut0 = piece.elements[0].lut
        for mask in (None, np.arange(len(motions)) % 2 == 0):
            pos, runs, mo = ra.deep.starts(piece, mask, ra.sym, lut0, ra.start)
            assert np.all(np.diff(runs) > 0) and np.array_equal(mo, ra.motion_of(runs))
            assert np.array_equal(pos, ra.run_start(runs))
            luts, mins, maxs, _ = piece.kernel
            unchecked = set(anchor_walk(everything, ra.sym, ra.start, luts, mins, maxs, 0, False).tolist())
            matching = set(_walked(ra, piece, everything).tolist())
            if mask is not None:
                unchecked = {r for r in unchecked if mask[ra.motion_of(np.array([r]))[0]]}
                matching = {r for r in matching if mask[ra.motion_of(np.array([r]))[0]]}
            assert matching <= set(runs.tolist()) <= unchecked


def test_the_descent_follows_the_whole_piece():
    """``(1~1)+ (4~1)+ (1~1)+``: of the boundary's anchors only those whose runs go on into
    the third block are kept; a piece whose next element can never start has none."""
    motions = [[0, 4, 4, 2, 1], [1, 3, 5], [2, 5, 3, 1, 0, 5], [1, 4, 1, 3]]
    sx, ra, *_ = _arrays(motions)
    _, piece = _piece("k: (1~1)+ (4~1)+ (1~1)+")
    lo, hi = deep.deep_ranges(np.asarray(sx.text), np.asarray(sx.sa), np.asarray(sx.counts), piece, 0)
    pos = sorted(deep.deep_anchors(np.asarray(sx.sa), np.asarray(sx.sa_motion), lo, hi).tolist())
    starts = [int(x) for x in np.asarray(sx.run_offsets)[:-1]]
    # motion 0: runs 0 4 2 1 (anchor at run 0), motion 2: 2 5 3 1 0 5 (run 0), motion 3: 1 4 1 3 (run 0)
    assert pos == [starts[0], starts[2], starts[3]]
    # the boundary's anchors also hold 1 3 (motion 1, motion 3's last runs) and 0 5 (motion
    # 2), whose blocks end with their motion before a third one begins
    assert len(_boundary_anchors(sx, piece)) == 6
    _, never = _piece("k: (2~1)+ (1~1)+ (0~1)+")  # (1~1)+ takes every 0: (0~1)+ cannot start
    lo, hi = deep.deep_ranges(np.asarray(sx.text), np.asarray(sx.sa), np.asarray(sx.counts), never, 0)
    assert len(lo) == 0
    # the middle element takes every run the last could start with: nothing, from depth 1 on
    _, stuck = _piece("k: (2~1)+ (2~2)+ (2~1)+")
    for scan_below in (0, 10 ** 9):
        lo, hi = deep.deep_ranges(np.asarray(sx.text), np.asarray(sx.sa), np.asarray(sx.counts), stuck, 0,
                                  scan_below=scan_below, max_work=0)
        assert len(lo) == 0


def test_pieces_that_do_not_descend():
    sx, ra, *_ = _arrays([[0, 1, 2]])
    for q in ("k: 1+", "k: 1 2+", "k: 1{1,2} 2+"):
        _, piece = _piece(q)
        assert not deep.descends(piece)
        assert deep.anchored_starts(piece, ra, None, None) is None
    _, piece = _piece("k: 1+ 2+")
    assert deep.deep_ranges(np.asarray(sx.text), np.asarray(sx.sa), np.asarray(sx.counts), piece, 1) is None
    ra.deep = None
    assert deep.anchored_starts(piece, ra, None, None) is None


@pytest.fixture
def anchors_at_any_size(monkeypatch):
    """Suffix-index anchors whenever the test gives them (the engine looks them up only from
    ``ANCHOR_MIN_RUNS`` runs of candidate motions, more than these databases hold)."""
    monkeypatch.setattr(chain, "ANCHOR_MIN_RUNS", 0)


def _rows(cm):
    return sorted((int(cm.motion[i]), int(cm.start[i]), int(cm.end[i]), round(float(cm.score[i]), 9),
                   tuple(sorted((p, int(s[i]), int(e[i])) for p, s, e in cm.elements if s[i] >= 0)))
                  for i in range(len(cm.motion)))


def _plain(ca, symbols, offsets, times, motions):
    out = []
    for m in motions:
        a, b = offsets[m], offsets[m + 1]
        for x in ca.find(symbols[a:b].astype(np.int16), times[a:b]):
            out.append((m, x.start, x.end, round(x.score, 9), tuple(sorted((p, s, e) for p, s, e in x.elements))))
    return sorted(out)


_tag = st.sampled_from([""] * 6 + [" $a", " @#2"])


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(_first, _rest, _motions, st.booleans(), st.sampled_from(["", "_+ ", "_{2,} "]),
       st.sampled_from(["", " _+", " _{2,}"]), _tag, st.sampled_from([0, 10 ** 9]))
def test_chains_from_deep_anchors_are_the_plain_matcher(anchors_at_any_size, first, rest, motions, everywhere, lead, trail,
                                                        tag, forward_min):
    """Through chain.py's use of them (``_anchored_starts``, ``starts_from_index``,
    ``piece_starts``), with candidate motions (every motion, or every other one)
    or from the index in every motion; with open ends, a tag on the last element, and the
    rest of the piece checked from every anchor or never (``ANCHOR_FORWARD_MIN``)."""
    query = "k: " + lead + " ".join([first] + rest) + tag + trail
    try:
        ca, _ = _piece(query)
    except Exception:
        return
    sx, ra, symbols, offsets, times = _arrays(motions)
    n = len(motions)
    ids = np.arange(n, dtype=np.int64) if everywhere else np.arange(0, n, 2, dtype=np.int64)
    saved = chain.ANCHOR_FORWARD_MIN
    chain.ANCHOR_FORWARD_MIN = forward_min
    try:
        if everywhere and chain.starts_from_index(ca.chain, ra):
            cm = match_chain(ca.chain, ra, None, "k", ca._local_labels)
        else:
            cm = match_chain(ca.chain, ra, ids, "k", ca._local_labels)
    finally:
        chain.ANCHOR_FORWARD_MIN = saved
    assert _rows(cm) == _plain(ca, symbols, offsets, times, ids.tolist()), query


def test_memo_and_clear():
    sx, ra, *_ = _arrays([[0, 1, 2, 1, 0], [1, 2, 1]])
    _, piece = _piece("k: 1+ 2+ 1+")
    d = ra.deep
    assert d.count(piece) == 2
    assert d.ranges(piece) is d.ranges(piece)  # memoised
    mask = np.array([False, True])
    assert d.anchors(piece, mask).tolist() == [int(np.asarray(sx.run_offsets)[1])]
    d.clear()
    assert d.count(piece) == 2
    _, flat = _piece("k: 1 2+")  # (not descended: None, from the memo as well)
    assert d.ranges(flat) is None and d.ranges(flat) is None and d.count(flat) is None
    small = deep.DeepAnchors(sx, cache_size=1)
    small.count(piece), small.count(flat)
    assert len(small._memo) == 1
    deep.warm_up([(np.uint8, False)])


def _random_query(rng) -> str:
    def leaf():
        kind = rng.integers(4)
        v = int(rng.integers(6))
        if kind == 0:
            return str(v)
        if kind == 1:
            return f"({v}~{int(rng.integers(0, 3))})"
        if kind == 2:
            return f"{v}..{min(5, v + int(rng.integers(0, 3)))}"
        return "[" + " ".join(str(int(x)) for x in rng.choice(6, size=int(rng.integers(1, 4)), replace=False)) + "]"

    quants = ["+", "+", "+", "", "{2}", "{1,2}", "{2,}"]
    els = [leaf() + rng.choice(["+", "+", "{2,}"])]
    els += [leaf() + quants[int(rng.integers(len(quants)))] for _ in range(int(rng.integers(1, 5)))]
    return "k: " + " ".join(els)


def test_a_seeded_database_of_many_matches(anchors_at_any_size):
    """Forty random pieces over 40 motions of ~150 keyframes: deep anchors walk to the
    boundary's stretch starts, and chains from them (candidates or the index) are the plain
    matcher; most of the pieces match somewhere, most have fewer deep anchors."""
    rng = np.random.default_rng(7)
    motions = []
    for _ in range(40):
        vals = np.cumsum(rng.choice([-2, -1, 1, 2], size=60)) % 6  # a walk: neighbours differ
        motions.append(np.repeat(vals, rng.integers(1, 4, size=60)).tolist())
    sx, ra, symbols, offsets, times = _arrays(motions)
    ids = np.arange(len(motions), dtype=np.int64)
    matched = fewer = tried = 0
    for _ in range(40):
        try:
            ca, piece = _piece(_random_query(rng))
        except Exception:
            continue
        tried += 1
        lo, hi = deep.deep_ranges(np.asarray(sx.text), np.asarray(sx.sa), np.asarray(sx.counts), piece, 0)
        pos = deep.deep_anchors(np.asarray(sx.sa), np.asarray(sx.sa_motion), lo, hi)
        everything = _boundary_anchors(sx, piece)
        assert np.array_equal(_walked(ra, piece, pos), _walked(ra, piece, everything))
        fewer += len(pos) < len(everything)
        want = _plain(ca, symbols, offsets, times, ids.tolist())
        matched += bool(want)
        assert _rows(match_chain(ca.chain, ra, ids, "k", ca._local_labels)) == want
        if chain.starts_from_index(ca.chain, ra):
            assert _rows(match_chain(ca.chain, ra, None, "k", ca._local_labels)) == want
    assert tried >= 30 and matched >= tried // 2 and fewer >= tried // 3, (tried, matched, fewer)
