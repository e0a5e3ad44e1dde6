"""Deep anchors: a chain piece's stretch ends found by descending the suffix array along the
rest of the piece, not just its two-run boundary.

``chain._anchored_starts`` starts a piece whose elements ``0..j`` are unbounded runs of
pairwise disjoint consecutive sets from the suffix positions of the boundary factor
``(S_j, S_{j+1} - S_j)``: the last run of element ``j``'s stretch, then a run of the next
element's set outside ``S_j`` (docs/design.md, "Chain atoms"). For wide sets (tolerance
atoms: ``(4~1)+`` is ``{3, 4, 5}``) that factor is a union of nine suffix-array ranges and
holds at most places; nearly all of its anchors then fail the rest of the piece, one random
memory read after another (``walk.anchor_walk``).

Here the same trie is descended further. After the boundary run, element ``j + 1``'s block
goes on with runs of its set and must then enter the next element's, and so on: a small
automaton over *runs* whose state is the set of elements the last keyframe of the run read
so far can lie in. A run of value ``v`` starts in the element its predecessor ended in (when
that element's set holds ``v``) or in the next one, and may cover later elements as long as
they hold ``v`` too; an unbounded element whose set holds ``v`` takes the whole run
(possessive, docs/query-language.md rule 2), so the run ends in it. Run lengths, element
minimums and maximums are not consulted: the automaton accepts every run sequence a match can
cover (and more), so the suffixes it keeps are a superset of the anchors that match, and
``anchor_walk`` decides exactly as before. A suffix-array interval is kept as soon as the
last element can end in its last run (the rest of the text is then free), dropped when no
element can hold its last run, and otherwise narrowed by one more run (two binary searches
per child symbol, as ``suffix._trie_walk``). Intervals of few suffixes are finished by
reading each suffix's runs in turn (cheaper than the searches); when more than ``max_live``
intervals are alive at one depth, or the depth reaches ``max_depth``, the live ones are kept
as they are (a superset: every match passes through one of them).

The result is a set of disjoint suffix-array ranges, each inside one of the boundary
factor's ranges (same suffix positions: the anchor runs), in suffix order.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from index.suffix import _room

#: intervals alive at one depth before the descent keeps them as they are
MAX_LIVE = 4096
#: depth (runs from the anchor) at which the descent keeps the live intervals
MAX_DEPTH = 64
#: child searches and suffixes read (in intervals finished suffix by suffix) after which the
#: descent keeps the live intervals: bounds a wide piece's descent (~1 ms at 350 h)
MAX_WORK = 65_536
#: intervals of at most this many suffixes are finished suffix by suffix (reading runs on)
SCAN_BELOW = 32


def piece_tables(luts: np.ndarray, maxs: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(syms, ptr, unbounded) of a piece's elements for ``deep_walk``: element ``e``'s
    symbols (sorted, inside the alphabet) are ``syms[ptr[e]:ptr[e + 1]]``; unbounded: bool
    ``[E]``. luts: bool ``[E, width]`` (``Piece.kernel[0]``), maxs: int64 ``[E]`` (-1:
    unbounded)."""
    rows = [np.flatnonzero(luts[e, :size]) for e in range(luts.shape[0])]
    ptr = np.zeros(len(rows) + 1, dtype=np.int64)
    ptr[1:] = np.cumsum([len(r) for r in rows])
    syms = np.concatenate(rows).astype(np.int64) if rows else np.zeros(0, dtype=np.int64)
    return syms, ptr, np.asarray(maxs) < 0


@njit(cache=True, nogil=True, inline="always")
def _step(state, v, luts, unbounded, E):  # pragma: no cover - compiled
    """The automaton's move on a run of value ``v``: from ``state`` (bit ``e``: the previous
    run's last keyframe may lie in element ``e``) to the elements this run's last keyframe
    may lie in (0: none, the prefix is dead)."""
    starts = np.int64(0)
    for s in range(E):
        if (state >> s) & 1:
            if luts[s, v]:
                starts |= np.int64(1) << s
                if unbounded[s]:
                    continue  # possessive: an unbounded element takes every run of its set
            if s + 1 < E and luts[s + 1, v]:
                starts |= np.int64(1) << (s + 1)
    out = np.int64(0)
    for s in range(E):
        if (starts >> s) & 1:
            e = s
            out |= np.int64(1) << e
            # a bounded element may end inside the run: the next ones holding v take the rest
            while not unbounded[e] and e + 1 < E and luts[e + 1, v]:
                e += 1
                out |= np.int64(1) << e
    return out


@njit(cache=True, nogil=True)
def _scan(text, sa, lo, hi, depth, state, luts, unbounded, E, sep, out, nout):  # pragma: no cover - compiled
    """Finish the interval ``sa[lo:hi]`` (its suffixes share their first ``depth`` runs, read
    into ``state``) suffix by suffix, reading each one's runs on; the kept suffixes are
    appended to ``out`` (rows ``(lo, hi)``, neighbours merged). Returns (out, nout)."""
    done = np.int64(1) << (E - 1)
    for x in range(lo, hi):
        p = np.int64(sa[x]) + depth
        st = state
        while st != 0 and not st & done:
            v = text[p]
            st = 0 if v == sep else _step(st, v, luts, unbounded, E)
            p += 1
        if st == 0:
            continue
        if nout and out[nout - 1, 1] == x:
            out[nout - 1, 1] = x + 1
        else:
            out = _room(out, nout)
            out[nout, 0], out[nout, 1] = x, x + 1
            nout += 1
    return out, nout


@njit(cache=True, nogil=True)
def _child(text, sa, plo, phi, depth, c):  # pragma: no cover - compiled
    """The child ``(a, b)`` of the trie node ``sa[plo:phi]`` (depth ``depth``) whose next run
    is ``c``, empty when ``a >= b``; every suffix from ``b`` on has a larger symbol there (a
    caller asking for the children in increasing order starts the next search at ``b``).
    Reads the symbol at ``plo`` first: larger, and the child is empty for one read; else its
    start (when not at ``plo``) and its end are found by galloping from ``plo``, cheaper than
    a binary search over the node when the child is small next to it."""
    if plo >= phi or text[sa[plo] + depth] > c:
        return plo, plo
    a = _gallop(text, sa, plo, phi, depth, c - 1)  # the first suffix whose symbol is >= c
    if a >= phi or text[sa[a] + depth] != c:
        return a, a
    return a, _gallop(text, sa, a, phi, depth, c)


@njit(cache=True, nogil=True, inline="always")
def _gallop(text, sa, a, phi, depth, c):  # pragma: no cover - compiled
    """The first suffix in ``sa[a:phi]`` whose symbol at ``depth`` is above ``c``, given that
    suffix ``a``'s is not (or ``a`` itself when it is)."""
    if text[sa[a] + depth] > c:
        return a
    lo, hi, step = a, a + 1, 1  # invariant: lo's symbol <= c
    while hi < phi and text[sa[hi] + depth] <= c:
        lo = hi
        step *= 2
        hi = lo + step
    if hi > phi:
        hi = phi
    lo += 1
    while lo < hi:
        h = (lo + hi) >> 1
        if text[sa[h] + depth] <= c:
            lo = h + 1
        else:
            hi = h
    return lo


@njit(cache=True, nogil=True)
def deep_walk(text, sa, counts, luts, syms, ptr, unbounded, j, max_live, max_depth, max_work, scan_below,
              scan):  # pragma: no cover - compiled
    """The suffix-array ranges (int64 rows ``(lo, hi)``, sorted, disjoint) of the anchors of
    boundary ``j`` (a run of element ``j``'s set, then one of element ``j + 1``'s outside it)
    whose following runs the piece's automaton (``_step``) does not reject; see the module
    docstring. text/sa/counts: the key's suffix index (``KeySuffixIndex``); luts: bool
    ``[E, width]``; syms/ptr/unbounded: ``piece_tables``. Needs ``1 <= j + 1 < E <= 62`` and
    element ``j`` unbounded (``chain._anchored_starts``' boundaries). scan: finish intervals
    of at most ``scan_below`` suffixes suffix by suffix (else keep them as they are)."""
    E = luts.shape[0]
    sep = np.iinfo(text.dtype).max
    done = np.int64(1) << (E - 1)
    out = np.empty((64, 2), dtype=np.int64)
    nout = 0
    # live intervals at the current depth, rows (lo, hi, state); depth 1: the root's children
    # of element j's set (the anchor run), whose next run must leave that set
    live = np.empty((ptr[j + 1] - ptr[j] + 1, 3), dtype=np.int64)
    nl = 0
    for q in range(ptr[j], ptr[j + 1]):
        c = syms[q]
        if counts[c] < counts[c + 1]:
            live[nl, 0], live[nl, 1], live[nl, 2] = counts[c], counts[c + 1], np.int64(1) << j
            nl += 1
    depth = 1
    work = 0  # child searches and suffixes read so far
    seen = np.zeros(luts.shape[1], dtype=np.bool_)
    cand = np.empty(luts.shape[1], dtype=np.int64)
    while nl:
        if depth > 1 and (nl > max_live or depth >= max_depth or work > max_work):
            break  # too wide, too deep or out of budget: the live ones are kept as they are
        new = np.empty((4 * nl + 16, 3), dtype=np.int64)
        nn = 0
        for i in range(nl):
            lo, hi, st = live[i, 0], live[i, 1], live[i, 2]
            if depth > 1 and (work > max_work or (hi - lo <= scan_below and not scan)):
                new = _room(new, nn)  # kept as it is, with the live ones at the end
                new[nn, 0], new[nn, 1], new[nn, 2] = lo, hi, -1
                nn += 1
                continue
            if depth > 1 and hi - lo <= scan_below:
                work += hi - lo
                out, nout = _scan(text, sa, lo, hi, depth, st, luts, unbounded, E, sep, out, nout)
                continue
            # the symbols a next run may hold: the state's elements' sets and their next ones'
            nc = 0
            for s in range(E):
                if (st >> s) & 1:
                    for q in range(ptr[s], ptr[min(s + 2, E)]):
                        c = syms[q]
                        if not seen[c] and not (depth == 1 and luts[j, c]):
                            seen[c] = True
                            cand[nc] = c
                            nc += 1
            cs = np.sort(cand[:nc])
            seen[cs] = False
            plo = lo
            for q in range(nc):
                c = cs[q]
                nst = _step(st, c, luts, unbounded, E)
                if nst == 0:
                    continue
                a, b = _child(text, sa, plo, hi, depth, c)
                work += 1
                plo = b
                if a < b:
                    new = _room(new, nn)
                    new[nn, 0], new[nn, 1], new[nn, 2] = a, b, 0 if nst & done else nst
                    nn += 1
        # children the last run completed (state 0) or kept as they were (-1) are finished
        nl = 0
        for i in range(nn):
            if new[i, 2] > 0:
                new[nl] = new[i]
                nl += 1
            else:
                out = _room(out, nout)
                out[nout, 0], out[nout, 1] = new[i, 0], new[i, 1]
                nout += 1
        live = new
        depth += 1
    for i in range(nl):
        out = _room(out, nout)
        out[nout, 0], out[nout, 1] = live[i, 0], live[i, 1]
        nout += 1
    res = out[:nout]
    return res[np.argsort(res[:, 0])]


@njit(cache=True, nogil=True)
def range_positions(sa, sa_motion, lo, hi, mask, use_mask):  # pragma: no cover - compiled
    """The suffix positions (``sa``'s dtype) of the ranges ``sa[lo[i]:hi[i]]``, in suffix
    order, only those whose motion (``sa_motion``) is in ``mask`` (bool ``[M]``) when
    ``use_mask``: ``IndexSource.run_arrays``' ``anchors`` for many small ranges at once."""
    total = 0
    for i in range(lo.shape[0]):
        total += hi[i] - lo[i]
    out = np.empty(total, dtype=sa.dtype)
    n = 0
    for i in range(lo.shape[0]):
        for x in range(lo[i], hi[i]):
            if use_mask and not mask[sa_motion[x]]:
                continue
            out[n] = sa[x]
            n += 1
    return out[:n]


def deep_ranges(text: np.ndarray, sa: np.ndarray, counts: np.ndarray, piece, j: int, *,
                max_live: int = MAX_LIVE, max_depth: int = MAX_DEPTH, max_work: int = MAX_WORK,
                scan_below: int = SCAN_BELOW, scan: bool = True) -> tuple[np.ndarray, np.ndarray] | None:
    """The deep anchors of boundary ``j`` of ``piece`` (``chain.Piece``) as suffix-array
    ranges ``(lo, hi)`` (int64 ``[k]`` each, sorted, disjoint; each inside one of the ranges
    of ``suffix.ranges((S_j, S_{j+1} - S_j))``), or None when the piece is not one this
    descends (``j + 1`` must be an element, element ``j`` unbounded, at most 62 elements:
    then use the boundary factor's ranges). text/sa/counts: the key's suffix index's arrays
    (plain ndarrays). Every anchor of the boundary from which the piece matches is in them."""
    luts, _, maxs, _ = piece.kernel
    E = luts.shape[0]
    if not (0 <= j and j + 1 < E <= 62) or maxs[j] >= 0:
        return None
    size = len(counts) - 1
    syms, ptr, unbounded = piece_tables(luts, maxs, size)
    rows = deep_walk(text, sa, np.asarray(counts, dtype=np.int64), luts, syms, ptr, unbounded, j,
                     max_live, max_depth, max_work, scan_below, scan)
    return np.ascontiguousarray(rows[:, 0]), np.ascontiguousarray(rows[:, 1])


def deep_anchors(sa: np.ndarray, sa_motion: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 mask: np.ndarray | None = None) -> np.ndarray:
    """The anchor positions of ``deep_ranges``' ranges (``sa``'s dtype, suffix order), only
    those in the motions of ``mask`` (bool ``[M]``) when given."""
    use = mask is not None
    m = mask if use else np.zeros(1, dtype=bool)
    return range_positions(sa, sa_motion, lo, hi, m, use)


def piece_key(piece) -> tuple:
    """What ``deep_walk`` reads of a piece: its elements' sets and which are unbounded."""
    return tuple((e.symbols, e.max is None) for e in piece.elements)


class DeepAnchors:
    """One key's deep anchors (``deep_ranges`` at boundary 0), memoised per piece.

    suffix: the key's ``index.suffix.KeySuffixIndex``. ``RunArrays.deep`` in the engine
    (``IndexSource.run_arrays``); ``clear`` forgets the memo (``Index.clear_caches``)."""

    def __init__(self, suffix, cache_size: int = 256):
        from collections import OrderedDict

        self._text = np.asarray(suffix.text).view(np.ndarray)
        self._sa = np.asarray(suffix.sa).view(np.ndarray)
        self._sa_motion = np.asarray(suffix.sa_motion).view(np.ndarray)
        self._counts = np.asarray(suffix.counts, dtype=np.int64).view(np.ndarray)
        self._memo: OrderedDict = OrderedDict()
        self._size = cache_size

    def clear(self) -> None:
        self._memo.clear()

    def ranges(self, piece) -> tuple[np.ndarray, np.ndarray, int] | None:
        """(lo, hi, anchors in them) of ``piece``'s deep anchors at boundary 0, or None when
        the piece is not one to descend (``deep_ranges``)."""
        k = piece_key(piece)
        hit = self._memo.get(k)
        if hit is not None:
            self._memo.move_to_end(k)
            return hit
        r = deep_ranges(self._text, self._sa, self._counts, piece, 0)
        hit = (np.zeros(0, np.int64), np.zeros(0, np.int64), -1) if r is None else (r[0], r[1], int((r[1] - r[0]).sum()))
        self._memo[k] = hit
        if len(self._memo) > self._size:
            self._memo.popitem(last=False)
        return None if hit[2] < 0 else hit

    def count(self, piece) -> int | None:
        """How many deep anchors ``piece`` has in every motion (None: not descended)."""
        r = self.ranges(piece)
        return None if r is None else r[2]

    def anchors(self, piece, mask: np.ndarray | None = None) -> np.ndarray | None:
        """The deep anchor positions (the suffix array's dtype, suffix order), in the motions
        of ``mask`` (bool ``[M]``) when given; None: not descended."""
        r = self.ranges(piece)
        if r is None:
            return None
        return deep_anchors(self._sa, self._sa_motion, r[0], r[1], mask)


def descends(piece) -> bool:
    """Whether ``piece`` has deep anchors: an unbounded first element, then at least one
    more, at most 62 in all (``deep_ranges``)."""
    els = piece.elements
    return 2 <= len(els) <= 62 and els[0].max is None


def anchored_starts(piece, ra, mask: np.ndarray | None, nruns: int | None) -> np.ndarray | None:
    """``chain._anchored_starts`` from deep anchors (``ra.deep``, a ``DeepAnchors``): the
    stretch starts (runs, int64, sorted, distinct) of ``piece``'s unbounded first element from
    which the piece may match, in the motions of ``mask`` (None: every motion); None when
    this does not apply (no ``ra.deep``, a piece that does not descend) or the anchors are
    more than ``nruns`` (the candidate motions' runs: walking those costs less).

    Boundary 0 is always an anchor of such a piece (no condition on the later elements):
    every anchor that matches is among the deep ones, so walking them back to their
    stretch's start (``walk.anchor_walk``, as ``chain._anchored_starts``) gives every start
    the boundary's anchors give from which the piece matches."""
    from index.query.chain import ANCHOR_FORWARD_MIN
    from index.query.sets import sorted_unique
    from index.query.walk import anchor_walk

    deep = getattr(ra, "deep", None)
    if deep is None or not descends(piece):
        return None
    els = piece.elements
    if not (els[1].symbols - els[0].symbols):
        return np.zeros(0, dtype=np.int64)  # the next element can never start (rule 2)
    n = deep.count(piece)
    if n is None or (nruns is not None and n > nruns):
        return None
    cand = deep.anchors(piece, mask)
    if len(cand) > 4096:
        cand = np.sort(cand)  # the walk's reads then go forward through memory
    luts, mins, maxs, _ = piece.kernel
    cur = anchor_walk(cand, ra.sym, ra.start, luts, mins, maxs, 0, len(cand) >= ANCHOR_FORWARD_MIN)
    return sorted_unique(cur, ra.sym.shape[0])


#: a chain of one piece with at most this many deep anchors in the whole key is started from
#: them in every motion, with no candidate motions (``starts_from_index``)
FROM_INDEX_MAX = 1 << 18


def starts_from_index(spec, ra) -> bool:
    """Whether ``spec`` (``chain.ChainSpec``) is one piece started from its deep anchors in
    every motion (``piece_starts_everywhere``), with no candidate motions: it descends, and
    has at most ``FROM_INDEX_MAX`` deep anchors. The deep anchors are nearly the matches'
    own stretch ends, so candidate motions, which need every factor of the atom looked up,
    would cost more than they could leave out."""
    if len(spec.pieces) != 1 or getattr(ra, "deep", None) is None or not descends(spec.pieces[0]):
        return False
    n = ra.deep.count(spec.pieces[0])
    return n is not None and n <= FROM_INDEX_MAX


def piece_starts_everywhere(piece, ra) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``chain.piece_starts(piece, ra, None, ...)`` for a piece ``starts_from_index`` took:
    (keyframes, runs, motions) int64 of its stretch starts in every motion, sorted."""
    runs = anchored_starts(piece, ra, None, None)
    if runs is None:
        raise ValueError("the piece has no deep anchors (deep.starts_from_index)")
    runs = runs.astype(np.int64, copy=False)
    return ra.run_start(runs), runs, ra.motion_of(runs)


def warm_up(kinds=None) -> None:
    """Compile (or load the cached compilation of) the descent for the run text types asked
    for (``(text dtype, writable)`` pairs, as ``suffix.warm_up``; default: uint8 and uint16,
    both)."""
    if kinds is None:
        kinds = [(dt, w) for dt in (np.uint8, np.uint16) for w in (True, False)]
    for dt, writable in kinds:
        sep = np.iinfo(dt).max
        text = np.array([0, 1, sep], dtype=dt)
        sa = np.array([0, 1], dtype=np.int32)
        counts = np.array([0, 1, 2], dtype=np.int64)
        luts = np.zeros((2, int(sep) + 1), dtype=bool)
        luts[0, 0] = luts[1, 1] = True
        for a in (text, sa, counts):
            a.flags.writeable = writable
        syms, ptr, unb = np.array([0, 1], dtype=np.int64), np.array([0, 1, 2], dtype=np.int64), np.ones(2, dtype=bool)
        rows = deep_walk(text, sa, counts, luts, syms, ptr, unb, 0, MAX_LIVE, MAX_DEPTH, MAX_WORK, SCAN_BELOW, True)
        lo, hi = np.ascontiguousarray(rows[:, 0]), np.ascontiguousarray(rows[:, 1])
        for mdt in (np.uint16, np.uint32):
            sam = np.zeros(2, dtype=mdt)
            sam.flags.writeable = writable
            deep_anchors(sa, sam, lo, hi, None)
            deep_anchors(sa, sam, lo, hi, np.ones(1, dtype=bool))
