"""The chain matcher's inner loop, compiled (numba): walk the elements of one piece from many
starts over a key's run text.

One row per start; for each element in turn the row takes keyframes run by run while the
run's value is in the element's set, at most ``max`` of them (possessive, docs/query-language.md
rule 2), and fails when it took fewer than ``min``. A separator (the value ``size``, in no
set) ends every walk at its motion's end. This is the per-row loop that numpy can only
express as one pass per step over all rows; compiled, a row costs a few nanoseconds per run.
The first call compiles it (about a second; cached on disk next to this file afterwards).
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def walk_rows(sym, start, luts, mins, maxs, tol_center, p0, r0):  # pragma: no cover - compiled
    """Walk ``len(mins)`` elements from keyframes ``p0`` in runs ``r0``; keep the rows that
    match.

    sym: int16 ``[T]`` run values (``size`` at separators); start: int64 ``[T + 1]`` each
    run's first keyframe; luts: bool ``[E, size + 1]`` element sets; mins/maxs: int64 ``[E]``
    (max -1: unbounded); tol_center: int64 ``[E]`` (-1: no tolerance measured).
    Returns, for the ``k`` rows that match (in order): their indices into ``p0`` ``[k]``, end
    keyframe ``[k]``, end run ``[k]``, and per element where it started, how many keyframes
    it took and the sum of |value - center| over them (int64 ``[E, k]`` each). A failing
    row's values are overwritten by the next row's, so nothing is gathered afterwards.
    """
    n = p0.shape[0]
    E = mins.shape[0]
    alive = np.empty(n, dtype=np.int64)
    end = np.empty(n, dtype=np.int64)
    end_r = np.empty(n, dtype=np.int64)
    starts = np.empty((E, n), dtype=np.int64)
    taken = np.empty((E, n), dtype=np.int64)
    dev = np.empty((E, n), dtype=np.int64)
    k = 0
    for i in range(n):
        p = p0[i]
        r = r0[i]
        good = True
        for e in range(E):
            starts[e, k] = p
            t = 0
            d = 0
            mx = maxs[e]
            c = tol_center[e]
            while luts[e, sym[r]]:
                rend = start[r + 1]
                take = rend - p
                if mx >= 0 and take > mx - t:
                    take = mx - t
                if c >= 0:
                    v = sym[r] - c
                    d += take * (v if v >= 0 else -v)
                t += take
                p += take
                if p == rend:
                    r += 1
                else:
                    break
                if mx >= 0 and t >= mx:
                    break
            taken[e, k] = t
            dev[e, k] = d
            if t < mins[e]:
                good = False
                break
        if good:
            alive[k] = i
            end[k] = p
            end_r[k] = r
            k += 1
    return alive[:k], end[:k], end_r[:k], starts[:, :k], taken[:, :k], dev[:, :k]


@njit(cache=True, nogil=True, inline="always")
def _fits(sym, start, luts, mins, maxs, k0, p, r):  # pragma: no cover - compiled
    """``walk_rows``'s walk of one row over elements ``k0..`` from keyframe ``p`` in run
    ``r``, only for whether it matches. (The loop is written out here and there on purpose:
    one inline helper returning a tuple, shared by both, made both 4-6x slower.)"""
    for k in range(k0, mins.shape[0]):
        t = 0
        mx = maxs[k]
        while luts[k, sym[r]]:
            rend = start[r + 1]
            take = rend - p
            if mx >= 0 and take > mx - t:
                take = mx - t
            t += take
            p += take
            if p == rend:
                r += 1
            else:
                break
            if mx >= 0 and t >= mx:
                break
        if t < mins[k]:
            return False
    return True


@njit(cache=True, nogil=True)
def anchor_walk(cand, sym, start, luts, mins, maxs, j, forward=True):  # pragma: no cover - compiled
    """The stretch starts of a piece whose elements ``0..j`` are unbounded runs of pairwise
    disjoint consecutive sets, from the runs ``cand`` where element ``j``'s stretch may end
    (suffix-index anchors: a run of its set followed by one of the next element's set outside
    it; chain.py ``_anchored_starts``).

    A candidate is kept when it is the last run of a stretch of
    element ``j``'s set, and the elements after ``j`` match from the next run; it is then
    walked back, element by element, to the first run of element 0's stretch (each earlier
    stretch must end just before the later one begins). Returns those first runs (int64,
    unsorted, possibly repeated). luts/mins/maxs: the piece's ``kernel``.
    """
    n = cand.shape[0]
    E = mins.shape[0]
    last = sym.shape[0] - 1
    out = np.empty(n, dtype=np.int64)
    k = 0
    for i in range(n):
        c = np.int64(cand[i])
        if not luts[j, sym[c]]:
            continue
        nx = c + 1 if c < last else last  # a separator is in no set: a motion's end ends a stretch
        if luts[j, sym[nx]]:
            continue
        if forward and j + 1 < E and not _fits(sym, start, luts, mins, maxs, j + 1, start[c + 1], c + 1):
            continue
        cur = c
        good = True
        for e in range(j, -1, -1):
            while cur > 0 and luts[e, sym[cur - 1]]:
                cur -= 1
            if e:
                if cur > 0 and luts[e - 1, sym[cur - 1]]:
                    cur -= 1
                else:
                    good = False
                    break
        if good:
            out[k] = cur
            k += 1
    return out[:k]


@njit(cache=True, nogil=True)
def greedy_rows(motion, start, end, hi):  # pragma: no cover - compiled
    """Rule 1 (leftmost, non-overlapping) over accepted matches sorted by motion and start:
    a match whose interval of starts ``[start, hi]`` lies before the previous taken match's
    ``end`` is skipped; one that reaches past it is taken, starting at that end. Returns
    (taken bool ``[n]``, the start each taken match gets ``[n]``). For chains whose first
    element carries no constraint (its span may shrink without changing acceptance)."""
    n = start.shape[0]
    take = np.zeros(n, dtype=np.bool_)
    q = start.copy()
    prev_m = -1
    prev_end = -1
    for i in range(n):
        if motion[i] != prev_m:
            prev_m = motion[i]
            prev_end = -1
        if start[i] >= prev_end:
            take[i] = True
            prev_end = end[i]
        elif hi[i] >= prev_end:
            take[i] = True
            q[i] = prev_end
            prev_end = end[i]
    return take, q


def warm_up() -> None:
    """Compile (or load the cached compilation of) the kernels now, for the argument types
    the chain matcher passes (numba compiles one version per signature on its first call)."""
    luts = np.zeros((1, 2), dtype=np.bool_)
    luts[0, 0] = True
    one = np.zeros(1, dtype=np.int64)
    sym, start = np.zeros(2, dtype=np.int16), np.array([0, 1, 1], dtype=np.int64)
    walk_rows(sym, start, luts, one + 1, one - 1, one - 1, one, one)
    greedy_rows(np.zeros(1, dtype=np.int32), one, one, one)
    ro = np.zeros(1, dtype=np.int32)
    ro.flags.writeable = False  # a view of the memory-mapped suffix array
    for cand in (one, np.zeros(1, dtype=np.int32), ro):  # anchors: int32 suffix-array slices or int64
        for forward in (True, False):
            anchor_walk(cand, sym, start, luts, one + 1, one - 1, 0, forward)
