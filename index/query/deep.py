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
cover (and more), so the suffixes it keeps are a superset of the anchors that match, and the
piece's own walk decides as before. A suffix-array interval is kept as soon as the last
element can end in its last run (the rest of the text is then free), dropped when no element
can hold its last run, and otherwise narrowed by one more run (its first and last suffix's
next runs read; one value: the interval is its one child; else, per value the state can
move on between those two, a gallop to each end of its child). Intervals of few suffixes
are finished by reading each suffix's runs in turn (cheaper than the searches; all of them
at the end, their first runs read in one pass). The automaton is made deterministic and
dense first (``_automaton``: its states are sets of elements, numbered; a move is one table
read, and each state lists the run values it can move on). When more than ``max_live`` intervals are alive
at one depth, the depth reaches ``max_depth`` or the work ``max_work``, the live ones are
kept as they are (a superset: every match passes through one of them).

The result is a set of disjoint suffix-array ranges, each inside one of the boundary
factor's ranges (same suffix positions: the anchor runs), in suffix order. At 350 h
(benchmarks/query.py's tolerance atoms ``(a~1)+ x5``) boundary 0's ~150,000-250,000 anchors
become ~3,300 (median; the matches' stretches are ~3,300) in ~0.4 ms.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from index.query.walk import split_keys

#: ``suffix.occurrence_rows``' "none" arguments: no run bounds, no mask or marks, no run lengths
_NO_INTS = np.zeros(0, dtype=np.int64)
_NO_FLAGS = np.zeros(0, dtype=bool)
_NO_LEN = np.zeros(0, dtype=np.uint8)


#: intervals alive at one depth before the descent keeps them as they are
MAX_LIVE = 4096
#: depth (runs from the anchor) at which the descent keeps the live intervals
MAX_DEPTH = 64
#: child searches and suffixes read (in intervals finished suffix by suffix) after which the
#: descent keeps the live intervals: bounds a wide piece's descent (~1 ms at 350 h)
MAX_WORK = 65_536
#: runs the suffix-by-suffix finish may read per unit of ``MAX_WORK`` (then it keeps the rest)
SCAN_READS_PER_WORK = 16
#: intervals of at most this many suffixes are finished suffix by suffix (reading runs on)
SCAN_BELOW = 128


def piece_tables(luts: np.ndarray, maxs: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(syms, ptr, unbounded) of a piece's elements for ``deep_walk``: element ``e``'s
    symbols (sorted, inside the alphabet) are ``syms[ptr[e]:ptr[e + 1]]``; unbounded: bool
    ``[E]``. luts: bool ``[E, width]`` (``Piece.kernel[0]``), maxs: int64 ``[E]`` (-1:
    unbounded)."""
    syms, ptr = _symbol_lists(luts, size)
    return syms, ptr, np.asarray(maxs) < 0


@njit(cache=True, nogil=True)
def _symbol_lists(luts, size):  # pragma: no cover - compiled
    """``piece_tables``' (syms, ptr), in one pass over the tables' first ``size`` columns."""
    E = luts.shape[0]
    ptr = np.zeros(E + 1, dtype=np.int64)
    syms = np.empty(E * size, dtype=np.int64)
    n = 0
    for e in range(E):
        for v in range(size):
            if luts[e, v]:
                syms[n] = v
                n += 1
        ptr[e + 1] = n
    return syms[:n], ptr


@njit(cache=True, nogil=True)
def _room(rows, n):  # pragma: no cover - compiled
    """``rows`` (2-D) with room for row ``n``: twice as many rows when it is full. (Here, not
    ``suffix._room``: index.suffix imports the query package, which imports this module.)"""
    if n < rows.shape[0]:
        return rows
    grown = np.empty((2 * rows.shape[0], rows.shape[1]), dtype=rows.dtype)
    grown[:n] = rows[:n]
    return grown


@njit(cache=True, nogil=True, inline="always")
def _step1(e, v, luts, unbounded, E):  # pragma: no cover - compiled
    """The automaton's move on a run of value ``v`` from element ``e`` alone (the previous
    run's last keyframe lies in ``e``): the elements this run's last keyframe may lie in, a
    bitmask (0: none, the prefix is dead). The run starts in ``e`` (when its set holds ``v``)
    or in ``e + 1`` (unless ``e`` is unbounded and takes it), and a bounded element may end
    inside it, the next ones holding ``v`` taking the rest. A state's move is the union of
    its elements' (``_moves``)."""
    out = np.int64(0)
    for s in (e, e + 1):
        if s >= E or not luts[s, v]:
            continue
        if s == e + 1 and luts[e, v] and unbounded[e]:
            continue  # possessive: an unbounded element takes every run of its set
        x = s
        out |= np.int64(1) << x
        # a bounded element may end inside the run: the next ones holding v take the rest
        while not unbounded[x] and x + 1 < E and luts[x + 1, v]:
            x += 1
            out |= np.int64(1) << x
    return out


@njit(cache=True, nogil=True)
def _moves(luts, unbounded, vals):  # pragma: no cover - compiled
    """int64 ``[E, len(vals)]``: ``_step1`` from each element alone on each value ``vals[q]``
    (the distinct values of the elements' sets; the automaton's move from a state is the
    union of its elements' moves; any other value, the separator included, kills every
    prefix), without the elements that cannot lead to the last one. ``E * len(vals)`` steps
    of a few elements each (not ``E`` per step, nor once per set holding a value)."""
    E = luts.shape[0]
    V = vals.shape[0]
    out = np.zeros((E, V), dtype=np.int64)
    for e in range(E):
        for q in range(V):
            out[e, q] = _step1(e, vals[q], luts, unbounded, E)
    # only elements from which the last can still be reached are kept in a state: a prefix
    # that can never complete dies at once (``(5~1)+ (5~2)+ (5~1)+``: the middle element takes
    # every run the last could start with), instead of being read to its motion's end. A move
    # only goes forward (to ``e`` or later), so one pass from the last element back decides
    good = np.int64(1) << (E - 1)
    for e in range(E - 2, -1, -1):
        for q in range(V):
            if out[e, q] & good:
                good |= np.int64(1) << e
                break
    for e in range(E):
        for q in range(V):
            out[e, q] &= good
    return out


#: live states of the dense automaton (``_automaton``) beyond which a new state is kept as
#: "done" (its intervals kept as they are: a superset; only pieces of many bounded elements of
#: overlapping sets reach it, whose states are sets of elements)
MAX_STATES = 256

#: the dense automaton's states: no element can hold the runs read (dropped), the last element
#: can end in the last run (kept), the start (after the anchor run: the next run must leave
#: element ``j``'s set); live states are numbered from ``_LIVE0`` on
_DEAD, _DONE, _START, _LIVE0 = 0, 1, 2, 3


@njit(cache=True, nogil=True)
def _automaton(luts, unbounded, syms, j, max_states):  # pragma: no cover - compiled
    """The piece's automaton over runs (``_moves``) made deterministic and dense, from the
    start state (boundary ``j``'s anchor run read), for ``deep_walk``'s inner loops: a move is
    one table read ``table[state, cls[v]]`` instead of a loop over the state's elements.

    Returns (cls int32 ``[width]``: each run value's class (values whose table column is the
    same share one; 0: in no element's set, the separator included); table int32
    ``[states, classes]``: the next state (``_DEAD``, ``_DONE`` or a live one); cand int64 and
    cptr int64 ``[states + 1]``: per state the run values with a move that is not
    ``_DEAD``, increasing, at ``cand[cptr[s]:cptr[s + 1]]``). A state is the set of elements
    the last run read can end in (a bitmask), numbered as first reached; past
    ``max_states`` states a new one is ``_DONE``."""
    E, width = luts.shape
    done = np.int64(1) << (E - 1)
    # the distinct values of the sets, increasing, and their classes (distinct move columns,
    # found by sorting the columns' hashes: values times classes would be quadratic)
    mark = np.zeros(width, dtype=np.bool_)
    for q in range(syms.shape[0]):
        mark[syms[q]] = True
    vals = np.flatnonzero(mark)
    V = vals.shape[0]
    moves = _moves(luts, unbounded, vals)
    h = np.empty(V, dtype=np.int64)
    for q in range(V):
        x = np.int64(1469598103934665603) ^ np.int64(luts[j, vals[q]])
        for e in range(E):
            x = (x ^ moves[e, q]) * np.int64(1099511628211)
        h[q] = x
    order = np.argsort(h)
    cls = np.zeros(width, dtype=np.int32)
    rep = np.empty(V + 1, dtype=np.int64)  # a column of each class (class 0: none)
    ncls = 1
    first = 1  # the first class of the current run of equal hashes
    for z in range(V):
        q = order[z]
        if z and h[q] != h[order[z - 1]]:
            first = ncls
        k = first
        while k < ncls:  # (equal hashes: compare the columns)
            u = rep[k]
            same = luts[j, vals[u]] == luts[j, vals[q]]
            for e in range(E):
                if moves[e, u] != moves[e, q]:
                    same = False
                    break
            if same:
                break
            k += 1
        if k == ncls:
            rep[ncls] = q
            ncls += 1
        cls[vals[q]] = k
    # the states, numbered as first reached; a hash of their masks finds a state's number
    slots = 1
    while slots < 4 * max_states:
        slots *= 2
    key = np.zeros(slots, dtype=np.int64)  # (a mask is never 0: 0 is an empty slot)
    num = np.zeros(slots, dtype=np.int64)
    masks = np.empty(16, dtype=np.int64)
    masks[_START] = np.int64(1) << j
    table = np.zeros((16, ncls), dtype=np.int32)
    n = _LIVE0
    i = _START
    while i < n:
        for k in range(1, ncls):
            c = rep[k]
            if i == _START and luts[j, vals[c]]:
                continue  # the anchor run is the last of element j's stretch
            out = np.int64(0)
            st = masks[i]
            e = 0
            while st:
                if st & 1:
                    out |= moves[e, c]
                st >>= 1
                e += 1
            if out == 0:
                continue
            if out & done:
                table[i, k] = _DONE
                continue
            slot = (out * np.int64(-7046029254386353131)) & (slots - 1)
            while key[slot] != 0 and key[slot] != out:
                slot = (slot + 1) & (slots - 1)
            if key[slot] == out:
                table[i, k] = num[slot]
                continue
            if n >= max_states:
                table[i, k] = _DONE  # (too many states: kept as they are, a superset)
                continue
            if n == masks.shape[0]:
                grown = np.empty(2 * n, dtype=np.int64)
                grown[:n] = masks
                masks = grown
                gt = np.zeros((2 * n, ncls), dtype=np.int32)
                gt[:n] = table[:n]
                table = gt
            masks[n] = out
            key[slot], num[slot] = out, n
            table[i, k] = n
            n += 1
        i += 1
    cptr = np.zeros(n + 1, dtype=np.int64)
    cand = np.empty(max(1, n * vals.shape[0]), dtype=np.int64)
    m = 0
    for i in range(n):
        if i >= _START:
            for q in range(vals.shape[0]):
                if table[i, cls[vals[q]]] != _DEAD:
                    cand[m] = vals[q]
                    m += 1
        cptr[i + 1] = m
    return cls, table[:n], cand[:m], cptr


@njit(cache=True, nogil=True)
def _scan(text, sa, small, ns, cls, table, out, nout, max_depth, max_reads):  # pragma: no cover - compiled
    """Finish the intervals ``small[:ns]`` (rows ``(lo, hi, state, depth)``: the suffixes
    ``sa[lo:hi]`` share their first ``depth`` runs, read into ``state``) suffix by suffix,
    reading each one's runs on; the kept suffixes are appended to ``out`` (rows ``(lo, hi)``,
    neighbours merged). Returns (out, nout). The first run of every suffix is read in one
    pass of independent loads (each a cache miss at a random place of the text, which then
    overlap), the rest of each suffix's runs after it (the same cache lines). A suffix still
    alive at ``max_depth`` runs is kept, and once ``max_reads`` runs have been read every
    suffix left is kept as it is (a superset, as the descent's own budgets: the automaton
    ignores element maximums, so a bounded element of a wide set, ``[0 1 2]{1,3}``, could
    otherwise keep a suffix alive to its motion's end). cls/table: ``_automaton``'s (a row's
    state is one of its live states)."""
    reads = 0
    total = 0
    for i in range(ns):
        total += small[i, 1] - small[i, 0]
    first = np.empty(total, dtype=np.int64)
    k = 0
    for i in range(ns):
        d = small[i, 3]
        for x in range(small[i, 0], small[i, 1]):
            first[k] = np.int64(sa[x]) + d
            k += 1
    v0 = np.empty(total, dtype=text.dtype)
    for k in range(total):
        v0[k] = text[first[k]]
    if out.shape[0] < nout + total:  # room for every suffix at once (no check per row kept)
        grown = np.empty((nout + total, 2), dtype=out.dtype)
        grown[:nout] = out[:nout]
        out = grown
    k = 0
    for i in range(ns):
        state = small[i, 2]
        for x in range(small[i, 0], small[i, 1]):
            p = first[k]
            st = table[state, cls[v0[k]]]
            k += 1
            d = small[i, 3] + 1
            while st >= _LIVE0 and d < max_depth and reads < max_reads:
                p += 1
                st = table[st, cls[text[p]]]
                d += 1
                reads += 1
            if st == _DEAD:
                continue
            if nout and out[nout - 1, 1] == x:
                out[nout - 1, 1] = x + 1
            else:
                out[nout, 0], out[nout, 1] = x, x + 1
                nout += 1
    return out, nout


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
              scan, max_states, b2, b3, b4, b5):  # pragma: no cover - compiled
    """The suffix-array ranges (int64 rows ``(lo, hi)``, sorted, disjoint) of the anchors of
    boundary ``j`` (a run of element ``j``'s set, then one of element ``j + 1``'s outside it)
    whose following runs the piece's automaton (``_step1``, ``_automaton``) does not reject; see the module
    docstring. text/sa/counts: the key's suffix index (``KeySuffixIndex``); luts: bool
    ``[E, width]``; syms/ptr/unbounded: ``piece_tables``. Needs ``1 <= j + 1 < E <= 62`` and
    element ``j`` unbounded (``chain._anchored_starts``' boundaries). scan: finish intervals
    of at most ``scan_below`` suffixes suffix by suffix (else keep them as they are).
    max_states: ``_automaton``'s bound on its live states. b2/b3/b4/b5: tables of every two-
    to five-run factor's range (``KeySuffixIndex.grams``, ``gram_next``; empty: none), from
    which the children at depths 1 to 4 are read instead of searched (the same children: the
    searches there gallop over the widest intervals, a cache miss per step)."""
    cls, table, cand, cptr = _automaton(luts, unbounded, syms, j, max_states)
    size = counts.shape[0] - 1
    out = np.empty((64, 2), dtype=np.int64)
    nout = 0
    # live intervals at the current depth, rows (lo, hi, state, runs read: their first four
    # as a prefix code, ``gram_next``, while the tables can use them); depth 1: the root's children of element
    # j's set (the anchor run), whose next run must leave that set (``_START``)
    live = np.empty((ptr[j + 1] - ptr[j] + 1, 4), dtype=np.int64)
    nl = 0
    for q in range(ptr[j], ptr[j + 1]):
        c = syms[q]
        if counts[c] < counts[c + 1]:
            live[nl, 0], live[nl, 1], live[nl, 2], live[nl, 3] = counts[c], counts[c + 1], _START, c
            nl += 1
    depth = 1
    work = 0  # child searches and suffixes read so far
    small = np.empty((64, 4), dtype=np.int64)
    ns = 0
    while nl:
        if depth > 1 and (nl > max_live or depth >= max_depth or work > max_work):
            break  # too wide, too deep or out of budget: the live ones are kept as they are
        new = np.empty((4 * nl + 16, 4), dtype=np.int64)
        nn = 0
        # (the two tables index runs below ``size``: a set's values, never the separator)
        gram = (depth == 1 and b2.shape[0] > 0) or (depth == 2 and b3.shape[0] > 0) or (
            depth == 3 and b4.shape[0] > 0) or (depth == 4 and b5.shape[0] > 0)
        for i in range(nl):
            lo, hi, st, path = live[i, 0], live[i, 1], live[i, 2], live[i, 3]
            if depth > 1 and (work > max_work or (hi - lo <= scan_below and not scan)):
                new = _room(new, nn)  # kept as it is, with the live ones at the end
                new[nn, 0], new[nn, 1], new[nn, 2] = lo, hi, -1
                nn += 1
                continue
            if depth > 1 and hi - lo <= scan_below:
                work += hi - lo
                small = _room(small, ns)  # finished suffix by suffix at the end, all at once
                small[ns, 0], small[ns, 1], small[ns, 2], small[ns, 3] = lo, hi, st, depth
                ns += 1
                continue
            # a child per run value the state can move on (increasing), searched between the
            # node's first and last suffix's values (the others are empty: not searched)
            c0, c1 = cptr[st], cptr[st + 1]
            work += c1 - c0
            if gram:
                row = path * (size + 1)
                for q in range(c0, c1):
                    c = cand[q]
                    if depth == 1:
                        a, b = b2[row + c], b2[row + c + 1]
                    elif depth == 2:
                        a, b = b3[row + c], b3[row + c + 1]
                    elif depth == 3:
                        a, b = b4[row + c], b4[row + c + 1]
                    else:
                        a, b = b5[row + c], b5[row + c + 1]
                    if a < b:
                        nst = table[st, cls[c]]
                        new = _room(new, nn)
                        new[nn, 0], new[nn, 1], new[nn, 2] = a, b, 0 if nst == _DONE else nst
                        new[nn, 3] = path * size + c if depth < 5 else 0
                        nn += 1
                continue
            f = text[sa[lo] + depth]
            last = text[sa[hi - 1] + depth]
            if f == last:  # one child: the whole node
                nst = table[st, cls[f]]
                if nst != _DEAD:
                    new = _room(new, nn)
                    new[nn, 0], new[nn, 1], new[nn, 2] = lo, hi, 0 if nst == _DONE else nst
                    new[nn, 3] = path * size + f if depth < 5 else 0
                    nn += 1
                continue
            plo = lo
            for q in range(c0, c1):
                c = cand[q]
                if c < f:
                    continue
                if c > last:
                    break
                if c == f:
                    a = lo
                else:
                    a = _gallop(text, sa, plo, hi, depth, c - 1)  # the first suffix at or above c
                    if a >= hi:
                        break
                    if text[sa[a] + depth] != c:
                        plo = a
                        continue
                b = hi if c == last else _gallop(text, sa, a, hi, depth, c)
                plo = b
                nst = table[st, cls[c]]
                new = _room(new, nn)
                new[nn, 0], new[nn, 1], new[nn, 2] = a, b, 0 if nst == _DONE else nst
                new[nn, 3] = path * size + c if depth < 5 else 0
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
    out, nout = _scan(text, sa, small, ns, cls, table, out, nout, max_depth, SCAN_READS_PER_WORK * max_work)
    res = out[:nout]
    return res[np.argsort(res[:, 0])]


#: alphabets up to these sizes get a table of every four-run (five-run) factor's suffix range
#: (``gram_next``: size**(g - 1) * (size + 1) int64: 88 KB (880 KB) at 10 symbols)
GRAM4_MAX_SIZE = 16
GRAM5_MAX_SIZE = 10


@njit(cache=True, nogil=True)
def gram_next(text, sa, prev, size, g):  # pragma: no cover - compiled
    """The suffix ranges of every factor of ``g + 1`` runs, one level below the table ``prev``
    of ``g``-run factors (``KeySuffixIndex.grams``' layout, ``g`` >= 2): the suffixes starting
    with runs ``r_0 .. r_g`` (each below ``size``; prefix code ``P = (..(r_0 * size + r_1)..) *
    size + r_{g-1}``) begin at ``out[P * (size + 1) + r_g]`` and end at the next entry
    (``r_g = size``: where the prefix followed by its motion's separator begins). One binary
    search per entry inside its prefix's range."""
    n = 1
    for _ in range(g):
        n *= size
    out = np.zeros(n * (size + 1), dtype=np.int64)
    for code in range(n):
        i = (code // size) * (size + 1) + code % size  # (the prefix in ``prev``)
        lo, hi = prev[i], prev[i + 1]
        for d in range(size + 1):
            # the first suffix of [lo, hi) whose run at depth g is d or above (the separator,
            # the dtype's maximum, above every value)
            a, b = lo, hi
            while a < b:
                h = (a + b) >> 1
                if np.int64(text[np.int64(sa[h]) + g]) < d:
                    a = h + 1
                else:
                    b = h
            lo = a
            out[code * (size + 1) + d] = lo
    return out


def deep_ranges(text: np.ndarray, sa: np.ndarray, counts: np.ndarray, piece, j: int, *,
                max_live: int = MAX_LIVE, max_depth: int = MAX_DEPTH, max_work: int = MAX_WORK,
                scan_below: int = SCAN_BELOW, scan: bool = True, max_states: int = MAX_STATES,
                grams: tuple | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """The deep anchors of boundary ``j`` of ``piece`` (``chain.Piece``) as suffix-array
    ranges ``(lo, hi)`` (int64 ``[k]`` each, sorted, disjoint; each inside one of the ranges
    of ``suffix.ranges((S_j, S_{j+1} - S_j))``), or None when the piece is not one this
    descends (``j + 1`` must be an element, element ``j`` unbounded, at most 62 elements:
    then use the boundary factor's ranges). text/sa/counts: the key's suffix index's arrays
    (plain ndarrays); grams: its ``KeySuffixIndex.grams`` and the tables below them
    (``_tables``: b2 to b5, the same ranges found with fewer reads of the suffix array). Every anchor of the boundary from which the piece matches is
    in them."""
    luts, _, maxs, _ = piece.kernel
    E = luts.shape[0]
    if not (0 <= j and j + 1 < E <= 62) or maxs[j] >= 0:
        return None
    size = len(counts) - 1
    syms, ptr, unbounded = piece_tables(luts, maxs, size)
    rows = deep_walk(text, sa, np.asarray(counts, dtype=np.int64), luts, syms, ptr, unbounded, j,
                     max_live, max_depth, max_work, scan_below, scan, max_states,
                     *(grams if grams is not None else (_NO_INTS,) * 4))
    return np.ascontiguousarray(rows[:, 0]), np.ascontiguousarray(rows[:, 1])


def anchor_keys(sa: np.ndarray, sa_motion: np.ndarray, lo: np.ndarray, hi: np.ndarray, mask: np.ndarray | None,
                run_len: np.ndarray | None = None, packed: bool = True) -> np.ndarray:
    """The suffixes of ``deep_ranges``' ranges in the motions of ``mask`` (bool ``[M]``; None:
    every motion), in suffix order, as ``suffix.occurrence_rows`` gives them: packed
    (``position << 32 | motion``) or positions (int64). run_len: the suffix index's (never
    read here: no run bounds; given, it keeps the kernel at the index's own signature)."""
    from index.suffix import LEN_CAP, occurrence_rows  # (index.suffix imports this package)

    return occurrence_rows(sa, _NO_LEN if run_len is None else run_len, sa_motion, lo, hi, _NO_INTS, _NO_INTS,
                           LEN_CAP, _NO_FLAGS if mask is None else mask, _NO_FLAGS, packed)


def deep_anchors(sa: np.ndarray, sa_motion: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                 mask: np.ndarray | None = None, run_len: np.ndarray | None = None) -> np.ndarray:
    """The anchor positions (int64, suffix order) of ``deep_ranges``' ranges, only those in
    the motions of ``mask`` (bool ``[M]``) when given."""
    return anchor_keys(sa, sa_motion, lo, hi, mask, run_len, False)


def piece_key(piece) -> tuple:
    """What ``deep_walk`` reads of a piece: its elements' sets and which are unbounded."""
    return tuple((e.symbols, e.max is None) for e in piece.elements)


def _tables(suffix) -> tuple | None:
    """(b2, b3, b4, b5) for ``deep_walk``: the suffix index's two- and three-run factor
    tables (``KeySuffixIndex.grams``) and the four- and five-run ones made from them
    (``gram_next``: 1-2 and ~10 ms a key at 350 h; above ``GRAM4_MAX_SIZE`` /
    ``GRAM5_MAX_SIZE`` symbols, or without the level above, empty)."""
    grams = getattr(suffix, "grams", None)
    if grams is None:
        return None
    b2, b3 = grams
    size = len(suffix.counts) - 1
    text, sa = np.asarray(suffix.text).view(np.ndarray), np.asarray(suffix.sa).view(np.ndarray)
    b4 = gram_next(text, sa, b3, size, 3) if len(b3) and size <= GRAM4_MAX_SIZE else _NO_INTS
    b5 = gram_next(text, sa, b4, size, 4) if len(b4) and size <= GRAM5_MAX_SIZE else _NO_INTS
    return b2, b3, b4, b5


class DeepAnchors:
    """One key's deep anchors (``deep_ranges`` at boundary 0), memoised per piece.

    suffix: the key's ``index.suffix.KeySuffixIndex``. ``RunArrays.deep`` in the engine
    (``IndexSource.run_arrays``); ``clear`` forgets the memo (``Index.clear_caches``)."""

    def __init__(self, suffix, cache_size: int = 256):
        from collections import OrderedDict

        self._text = np.asarray(suffix.text).view(np.ndarray)
        self._sa = np.asarray(suffix.sa).view(np.ndarray)
        self._sa_motion = np.asarray(suffix.sa_motion).view(np.ndarray)
        self._run_len = np.asarray(suffix.run_len).view(np.ndarray)
        self._counts = np.asarray(suffix.counts, dtype=np.int64).view(np.ndarray)
        self._grams = _tables(suffix)
        self._memo: OrderedDict = OrderedDict()
        self._size = cache_size

    def clear(self) -> None:
        self._memo.clear()


    def ranges(self, piece) -> tuple[np.ndarray, np.ndarray, int] | None:
        """(lo, hi, anchors in them) of ``piece``'s deep anchors at boundary 0, or None when
        the piece is not one to descend (``deep_ranges``)."""
        k = piece_key(piece)
        hit = self._memo.get(k)
        if hit is None:
            r = deep_ranges(self._text, self._sa, self._counts, piece, 0, grams=self._grams)
            hit = (np.zeros(0, np.int64), np.zeros(0, np.int64), -1) if r is None else (r[0], r[1], int((r[1] - r[0]).sum()))
            self._memo[k] = hit
        # (least recently used first out; another thread may empty the memo meanwhile: ``clear``)
        try:
            self._memo.move_to_end(k)
            while len(self._memo) > self._size:
                self._memo.popitem(last=False)
        except KeyError:
            pass
        return None if hit[2] < 0 else hit

    def count(self, piece) -> int | None:
        """How many deep anchors ``piece`` has in every motion (None: not descended)."""
        r = self.ranges(piece)
        return None if r is None else r[2]

    def anchors(self, piece, mask: np.ndarray | None = None) -> np.ndarray | None:
        """The deep anchor positions (int64, suffix order), in the motions of ``mask`` (bool
        ``[M]``) when given; None: not descended."""
        r = self.ranges(piece)
        if r is None:
            return None
        return deep_anchors(self._sa, self._sa_motion, r[0], r[1], mask, self._run_len)

    def starts(self, piece, mask: np.ndarray | None, sym: np.ndarray, lut0: np.ndarray,
               start: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(keyframes, runs, motions) int64, sorted: where the stretches of element 0's set
        (``lut0``) that end at ``piece``'s deep anchors begin (``walk.split_keys``; ``sym``,
        ``start``: the run text and each run's first keyframe), in the motions of ``mask``
        when given. ``piece`` must descend."""
        lo, hi, _ = self.ranges(piece)
        key = anchor_keys(self._sa, self._sa_motion, lo, hi, mask, self._run_len)
        key.sort()  # (numpy's sort: several times numba's at 20,000 keys)
        return split_keys(key, start, sym, lut0)


def descends(piece) -> bool:
    """Whether ``piece`` has deep anchors: an unbounded first element, then at least one
    more, at most 62 in all (``deep_ranges``)."""
    els = piece.elements
    return 2 <= len(els) <= 62 and els[0].max is None


def anchored_starts(piece, ra, mask: np.ndarray | None, nruns: int | None, full: bool = False):
    """``chain._anchored_starts`` from deep anchors (``ra.deep``, a ``DeepAnchors``): the
    stretch starts (runs, int64, sorted, distinct) of ``piece``'s unbounded first element from
    which the piece may match, in the motions of ``mask`` (None: every motion); None when this does not apply (no
    ``ra.deep``, a piece that does not descend) or the anchors are more than ``nruns`` (the
    candidate motions' runs: walking those costs less). full: (keyframes, runs, motions) of
    the starts instead (``walk.split_keys``).

    Boundary 0 is an anchor of every such piece (no condition on the later elements), and
    every deep anchor is one of its anchors: the last run of a stretch of element 0's set
    (``walk.split_keys`` walks it back to the stretch's first run, as ``walk.anchor_walk``
    does), a different stretch for each. The rest of the piece is not checked again here:
    the deep anchors are those the automaton let through (nearly the matches' own), and the
    piece's walk decides."""
    deep = getattr(ra, "deep", None)
    if deep is None or not descends(piece):
        return None
    els = piece.elements
    if not (els[1].symbols - els[0].symbols):
        z = np.zeros(0, dtype=np.int64)
        return (z, z, z) if full else z  # the next element can never start (rule 2)
    n = deep.count(piece)
    if n is None or (nruns is not None and n > nruns):
        return None
    pos, runs, mo = deep.starts(piece, mask, ra.sym, els[0].lut, ra.start)
    return (pos, runs, mo) if full else runs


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
    got = anchored_starts(piece, ra, None, None, full=True)
    if got is None:
        raise ValueError("the piece has no deep anchors (deep.starts_from_index)")
    return got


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
        syms, ptr, unb = piece_tables(luts, np.array([-1, -1], dtype=np.int64), 2)
        deep_walk(text, sa, counts, luts, syms, ptr, unb, 0, MAX_LIVE, MAX_DEPTH, MAX_WORK, SCAN_BELOW, True,
                  MAX_STATES, _NO_INTS, _NO_INTS, _NO_INTS, _NO_INTS)
        gram_next(text, sa, np.zeros(2 * 2 * 3, dtype=np.int64), 2, 3)
        # (the anchors' own passes are suffix.occurrence_rows and walk.split_keys, warmed by
        # suffix.warm_up and walk.warm_up)
