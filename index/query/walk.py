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


@njit(cache=True, nogil=True)
def single_piece(sym, start, symbols, offsets, luts, mins, maxs, tol_center, tol_eps, p0, r0, m0,
                 gap_weight, tol_weight):  # pragma: no cover - compiled
    """Every match of a chain that is one piece with no constraints, labels or open-end
    minimums, from its sorted candidate starts ``p0`` (runs ``r0``, motions ``m0``): what
    ``chain._match_block`` makes of such a chain with one pass per step over all rows, in one
    compiled pass (``walk_rows``'s walk, ``greedy_rows``' rule 1, the score and the element
    spans). tol_eps: float64 ``[E]`` each element's tolerance (0: none measured); the weights
    are the score's (``chain.GAP_WEIGHT``, ``TOLERANCE_WEIGHT``).

    Returns (motion ``[k]``, start and end keyframes within the motion (end inclusive)
    ``[k]``, score ``[k]``, element starts and ends within the motion ``[E, k]``) of the
    taken matches, in order. The score is computed in the same order of operations as
    ``_match_block``'s arrays, so it is the same float. (The walk and rule 1 are written out
    here, not shared with ``plain_chain`` through inline helpers returning tuples: those made
    this pass 2.5x slower, 16.8 -> 42.4 ms over 1M starts; ``_fits`` says the same.)"""
    n = p0.shape[0]
    E = mins.shape[0]
    motion = np.empty(n, dtype=np.int64)
    st = np.empty(n, dtype=np.int64)
    en = np.empty(n, dtype=np.int64)
    score = np.empty(n, dtype=np.float64)
    es = np.empty((E, n), dtype=np.int64)
    ee = np.empty((E, n), dtype=np.int64)
    dev = np.empty(E, dtype=np.int64)
    k = 0
    prev_m = -1
    prev_end = -1
    unbounded0 = maxs[0] < 0
    for i in range(n):
        p = p0[i]
        r = r0[i]
        lo = p
        good = True
        for e in range(E):
            es[e, k] = p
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
            ee[e, k] = es[e, k] + t
            dev[e] = d
            if t < mins[e]:
                good = False
                break
        if not good:
            continue
        m = m0[i]
        # rule 1: leftmost, non-overlapping; a match whose interval of starts [lo, hi]
        # reaches past the previous match's end starts there (its first element shrinks)
        hi = lo + (ee[0, k] - es[0, k]) - mins[0] if unbounded0 else lo
        if m != prev_m:
            prev_m = m
            prev_end = -1
        q = lo
        if lo < prev_end:
            if hi < prev_end:
                continue
            q = prev_end
            es[0, k] = q
            if tol_center[0] >= 0:
                d = 0
                for x in range(q, ee[0, k]):
                    v = np.int64(symbols[x]) - tol_center[0]
                    d += v if v >= 0 else -v
                dev[0] = d
        prev_end = p
        tol = 0.0
        for e in range(E):
            if tol_eps[e] > 0:
                tol = tol + dev[e] / tol_eps[e]
        penalty = gap_weight * 0 + tol_weight * tol + 0.0
        s = 1.0 - penalty / (p - q)
        score[k] = s if s > 0.0 else 0.0
        base = offsets[m]
        motion[k] = m
        st[k] = q - base
        en[k] = p - 1 - base
        for e in range(E):
            es[e, k] -= base
            ee[e, k] -= base + 1
        k += 1
    return motion[:k], st[:k], en[:k], score[:k], es[:, :k], ee[:, :k]


@njit(cache=True, nogil=True, inline="always")
def _seek(occ, lo, hi, a, r):  # pragma: no cover - compiled
    """The first place in ``occ[lo:hi]`` (listed runs, sorted) whose run is ``r`` or later,
    from ``a``, the answer for an earlier row: forward from it (rows come in order, so this is
    a merge, O(rows + runs listed) in all), or a binary search from ``lo`` when ``a`` is
    already past ``r`` (``plain_chain``'s and ``runs_chain``'s later pieces)."""
    if a > lo and occ[a - 1] >= r:
        a, b = lo, a
        while a < b:
            mid = (a + b) >> 1
            if occ[mid] < r:
                a = mid + 1
            else:
                b = mid
    while a < hi and occ[a] < r:
        a += 1
    return a


@njit(cache=True, nogil=True, inline="always")
def _walk_into(sym, start, luts, mins, maxs, tol_center, e0, e1, p, r, es, ee, dev, k):  # pragma: no cover - compiled
    """Walk elements ``e0..e1-1`` from keyframe ``p`` in run ``r`` (``walk_rows``' walk of one
    row), writing each element's span into column ``k`` of ``es``/``ee`` and its deviation
    into ``dev``; returns (matched, end keyframe, end run)."""
    for e in range(e0, e1):
        es[e, k] = p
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
        ee[e, k] = es[e, k] + t
        dev[e] = d
        if t < mins[e]:
            return False, p, r
    return True, p, r


@njit(cache=True, nogil=True)
def plain_chain(sym, start, symbols, offsets, luts, mins, maxs, tol_center, tol_eps, bounds, gap_min, occ, ob, p0, r0,
                m0, gap_weight, tol_weight):  # pragma: no cover - compiled
    """Every match of a chain of pieces with no constraints, labels or open-end minimums
    (``single_piece`` for several pieces): from each of the first piece's sorted candidate
    starts ``p0`` (runs ``r0``, motions ``m0``) the first piece is walked, then each later
    piece is placed at its first match at or after the previous piece's end plus its gap's
    minimum (rule 3; a search that failed from a place fails from every later place in the
    motion, and one that found a match answers every search from before it: the scans stay
    near-linear, as ``CompiledAtomic._chains``), then rule 1 and the score as ``_match_block``.

    The pieces' elements are concatenated: piece ``i`` is elements ``bounds[i]..bounds[i + 1]``
    of ``luts``/``mins``/``maxs``/``tol_center``/``tol_eps``; ``gap_min[i]``: the gap before
    piece ``i`` (0 for the first). ``occ``/``ob``: when ``ob`` is not empty, the runs where
    each later piece can start, sorted (piece ``i``'s: ``occ[ob[i]:ob[i + 1]]``, its run
    factor's occurrences, ``chain.joined_starts``): the search for piece ``i`` tries those runs
    only, instead of stepping through every run after the previous piece (the same places:
    a piece of single values matches only in the first run of its run factor's occurrences).
    Returns (motion, start, end (inclusive) ``[k]``, score
    ``[k]``, element starts and ends ``[E, k]``, gap starts and ends ``[P - 1, k]`` (-1 where
    a gap is empty)), positions within the motion."""
    n = p0.shape[0]
    E = mins.shape[0]
    P = bounds.shape[0] - 1
    motion = np.empty(n, dtype=np.int64)
    st = np.empty(n, dtype=np.int64)
    en = np.empty(n, dtype=np.int64)
    score = np.empty(n, dtype=np.float64)
    es = np.empty((E, n + 1), dtype=np.int64)
    ee = np.empty((E, n + 1), dtype=np.int64)
    gs = np.empty((max(P - 1, 0), n), dtype=np.int64)
    ge = np.empty((max(P - 1, 0), n), dtype=np.int64)
    dev = np.empty(E, dtype=np.int64)
    # per later piece, within the current motion: where a search failed, and the last search
    # (from, found at, its end and end run, its elements' spans and deviations)
    fail = np.empty(P, dtype=np.int64)
    c_from = np.empty(P, dtype=np.int64)
    c_q = np.empty(P, dtype=np.int64)
    c_end = np.empty(P, dtype=np.int64)
    c_r = np.empty(P, dtype=np.int64)
    c_es = np.empty(E, dtype=np.int64)
    c_ee = np.empty(E, dtype=np.int64)
    c_dev = np.empty(E, dtype=np.int64)
    k = 0
    cur_m = -1
    prev_end = -1
    unbounded0 = maxs[0] < 0
    has_occ = ob.shape[0] > 0
    # the places the walk reads, touched first in loops whose loads are independent (the
    # memory system serves many at once; in the walk's loop, each waits on the last)
    touched = 0
    for i in range(n):
        touched += sym[r0[i]] + offsets[m0[i] + 1]
    if has_occ:
        for a in range(ob[1], ob[P]):
            touched += sym[occ[a]] + start[occ[a]]
    if touched < 0:
        n = 0
    ptr = ob[:-1].copy() if has_occ else np.zeros(1, dtype=np.int64)  # per piece: where its search left off
    for i in range(n):
        m = m0[i]
        mend = offsets[m + 1]
        if m != cur_m:
            cur_m = m
            prev_end = -1
            for j in range(P):
                fail[j] = mend + 1
                c_from[j] = -1
        lo = p0[i]
        if lo < prev_end and (not unbounded0 or (has_occ and start[r0[i] + 1] - mins[0] < prev_end)):
            # rule 1 drops it whatever the walk finds (below): every start it has is inside the
            # previous match (a bounded first element starts at lo only; an unbounded one of
            # a listed row's single value, anywhere up to its run's end less its minimum)
            continue
        ok, p, r = _walk_into(sym, start, luts, mins, maxs, tol_center, 0, bounds[1], lo, r0[i], es, ee, dev, k)
        if not ok:
            continue
        gaps = 0
        for j in range(1, P):
            b0, b1 = bounds[j], bounds[j + 1]
            x = p + gap_min[j]
            if x >= fail[j] or x >= mend:
                ok = False
                break
            if c_from[j] >= 0 and c_from[j] <= x and x <= c_q[j]:
                q = c_q[j]
                for e in range(b0, b1):
                    es[e, k] = c_es[e]
                    ee[e, k] = c_ee[e]
                    dev[e] = c_dev[e]
                pe, pr = c_end[j], c_r[j]
            else:
                while start[r + 1] <= x:  # the run holding x (a separator starts at mend > x)
                    r += 1
                q = x
                found = False
                if has_occ:
                    # the first listed run at or after x's (rows come in order, so this moves
                    # forward from the last one: a merge, O(rows + runs listed) in all; back
                    # to a binary search from the start when it does not), then the next ones
                    a = ptr[j] = _seek(occ, ob[j], ob[j + 1], ptr[j], r)
                    while not found and a < ob[j + 1]:
                        ro = occ[a]
                        q = start[ro] if start[ro] > x else x
                        if q >= mend:  # (a run of a later motion)
                            break
                        while True:
                            good, pe, pr = _walk_into(sym, start, luts, mins, maxs, tol_center, b0, b1, q, ro, es,
                                                      ee, dev, k)
                            if good:
                                found = True
                                break
                            q += 1
                            if maxs[b0] < 0 or q == start[ro + 1]:  # (bounded: every keyframe a start)
                                break
                        a += 1
                while not has_occ and q < mend:
                    if luts[b0, sym[r]]:
                        good, pe, pr = _walk_into(sym, start, luts, mins, maxs, tol_center, b0, b1, q, r, es, ee,
                                                  dev, k)
                        if good:
                            found = True
                            break
                        if maxs[b0] >= 0:  # a bounded first element: every keyframe is a start
                            q += 1
                            if q == start[r + 1]:
                                r += 1
                            continue
                        while luts[b0, sym[r]]:  # past this stretch of the set
                            r += 1
                    while start[r] < mend and not luts[b0, sym[r]]:
                        r += 1
                    q = start[r] if start[r] < mend else mend
                if not found:
                    fail[j] = x
                    ok = False
                    break
                c_from[j], c_q[j], c_end[j], c_r[j] = x, q, pe, pr
                for e in range(b0, b1):
                    c_es[e] = es[e, k]
                    c_ee[e] = ee[e, k]
                    c_dev[e] = dev[e]
            if q > p:
                gs[j - 1, k] = p
                ge[j - 1, k] = q
            else:
                gs[j - 1, k] = -1
                ge[j - 1, k] = -1
            gaps += q - p
            p, r = pe, pr
        if not ok:
            continue
        # rule 1, as ``single_piece``
        hi = lo + (ee[0, k] - es[0, k]) - mins[0] if unbounded0 else lo
        q0 = lo
        if lo < prev_end:
            if hi < prev_end:
                continue
            q0 = prev_end
            es[0, k] = q0
            if tol_center[0] >= 0:
                d = 0
                for x in range(q0, ee[0, k]):
                    v = np.int64(symbols[x]) - tol_center[0]
                    d += v if v >= 0 else -v
                dev[0] = d
        prev_end = p
        tol = 0.0
        for e in range(E):
            if tol_eps[e] > 0:
                tol = tol + dev[e] / tol_eps[e]
        penalty = gap_weight * gaps + tol_weight * tol + 0.0
        sc = 1.0 - penalty / (p - q0)
        score[k] = sc if sc > 0.0 else 0.0
        base = offsets[m]
        motion[k] = m
        st[k] = q0 - base
        en[k] = p - 1 - base
        for e in range(E):
            es[e, k] -= base
            ee[e, k] -= base + 1
        for j in range(P - 1):
            if gs[j, k] >= 0:
                gs[j, k] -= base
                ge[j, k] -= base + 1
        k += 1
    return motion[:k], st[:k], en[:k], score[:k], es[:, :k], ee[:, :k], gs[:, :k], ge[:, :k]


@njit(cache=True, nogil=True)
def runs_chain(start, offsets, key, runs, occ, ob, gap_min, gap_weight):  # pragma: no cover - compiled
    """``plain_chain`` for a chain whose every element is one run of one value (``v+``, each
    piece's values all different from their neighbours: ``chain.ChainSpec.whole_runs``),
    started from its pieces' run factor occurrences: the same rows, scores and spans.

    Such a piece matches at every occurrence of its run factor and nowhere else, element
    ``e`` taking run ``e`` of the occurrence whole (the occurrence's values are the elements'
    and each run ends where the value changes), so no run value is read: the spans are run
    starts. key: the first piece's occurrences, sorted ``run << 32 | motion``; runs: int64
    ``[P]`` each piece's runs; occ/ob: the later pieces' occurrence runs (int32), sorted per
    piece (``plain_chain``'s; ``chain.joined_keys``). A later piece goes at its first occurrence at or after the run
    holding the previous piece's end plus its gap (from there if inside it); rule 1 and the
    score are ``plain_chain``'s (no tolerance measured)."""
    n = key.shape[0]
    P = runs.shape[0]
    E = 0
    for j in range(P):
        E += runs[j]
    motion = np.empty(n, dtype=np.int64)
    st = np.empty(n, dtype=np.int64)
    en = np.empty(n, dtype=np.int64)
    score = np.empty(n, dtype=np.float64)
    es = np.empty((E, n), dtype=np.int64)
    ee = np.empty((E, n), dtype=np.int64)
    gs = np.empty((max(P - 1, 0), n), dtype=np.int64)
    ge = np.empty((max(P - 1, 0), n), dtype=np.int64)
    fail = np.empty(P, dtype=np.int64)  # per later piece, in this motion: from where it failed
    ptr = np.empty(P, dtype=np.int64)  # per later piece: where its merge left off
    where = np.empty(P, dtype=np.int64)  # per piece of this row: its occurrence's first run
    qs = np.empty(P, dtype=np.int64)  # and its first keyframe
    for j in range(P):
        ptr[j] = ob[j]
    # the run starts the rows read, touched first in independent loads (the memory system
    # serves many at once; in the row loop each waits on the last)
    touched = 0
    for i in range(n):
        touched += start[key[i] >> 32] + offsets[(key[i] & 0xFFFFFFFF) + 1]
    if P > 1:
        for a in range(ob[1], ob[P]):
            touched += start[occ[a]]
    if touched < 0:
        n = 0
    k = 0
    cur_m = -1
    prev_end = -1
    k0 = runs[0]
    for i in range(n):
        r = key[i] >> 32
        m = key[i] & 0xFFFFFFFF
        if m != cur_m:
            cur_m = m
            prev_end = -1
            for j in range(P):
                fail[j] = offsets[m + 1] + 1
        lo = np.int64(start[r])
        if lo < prev_end and start[r + 1] - 1 < prev_end:
            continue  # rule 1: every start of its first run lies inside the previous match
        mend = offsets[m + 1]
        where[0] = r
        qs[0] = lo
        p = np.int64(start[r + k0])
        rr = r + k0  # the run after the piece (its end keyframe's run)
        ok = True
        gaps = 0
        for j in range(1, P):
            x = p + gap_min[j]
            if x >= fail[j] or x >= mend:
                ok = False
                break
            while start[rr + 1] <= x:  # the run holding x (a separator starts at mend > x)
                rr += 1
            a = ptr[j] = _seek(occ, ob[j], ob[j + 1], ptr[j], rr)
            if a == ob[j + 1] or start[occ[a]] >= mend:  # (none left in this motion)
                fail[j] = x
                ok = False
                break
            ro = occ[a]
            q = np.int64(start[ro])
            if q < x:
                q = x
            where[j] = ro
            qs[j] = q
            gaps += q - p
            p = np.int64(start[ro + runs[j]])
            rr = ro + runs[j]
        if not ok:
            continue
        # rule 1, as ``plain_chain``: the first element's interval of starts is its run's
        hi = np.int64(start[r + 1]) - 1
        q0 = lo
        if lo < prev_end:
            if hi < prev_end:
                continue
            q0 = prev_end
            qs[0] = q0
        prev_end = p
        tol = 0.0
        penalty = gap_weight * gaps + tol * 0.5 + 0.0
        sc = 1.0 - penalty / (p - q0)
        score[k] = sc if sc > 0.0 else 0.0
        base = offsets[m]
        motion[k] = m
        st[k] = q0 - base
        en[k] = p - 1 - base
        e = 0
        for j in range(P):
            w = where[j]
            for t in range(runs[j]):
                es[e, k] = (qs[j] if t == 0 else np.int64(start[w + t])) - base
                ee[e, k] = np.int64(start[w + t + 1]) - base - 1
                e += 1
            if j:
                prev = np.int64(start[where[j - 1] + runs[j - 1]])
                if qs[j] > prev:
                    gs[j - 1, k] = prev - base
                    ge[j - 1, k] = qs[j] - base - 1
                else:
                    gs[j - 1, k] = -1
                    ge[j - 1, k] = -1
        k += 1
    return motion[:k], st[:k], en[:k], score[:k], es[:, :k], ee[:, :k], gs[:, :k], ge[:, :k]


@njit(cache=True, nogil=True)
def set_runs(run_offsets, sym, start, lut, motions, unbounded):  # pragma: no cover - compiled
    """The places where a piece whose first element has the set ``lut`` can start, in the
    runs of ``motions`` (sorted int64): with ``unbounded`` the first run of every stretch of
    the set (a run of it whose previous run in the motion is not), else every keyframe of
    every run of it. Returns (keyframes, their runs, their motions), int64, in order: one
    pass over the motions' runs (``chain.piece_starts``), counted first, then filled."""
    n = 0
    for i in range(motions.shape[0]):
        m = motions[i]
        prev = False
        for r in range(run_offsets[m], run_offsets[m + 1] - 1):
            inn = lut[sym[r]]
            if inn and not (unbounded and prev):
                n += 1 if unbounded else start[r + 1] - start[r]
            prev = inn
    pos = np.empty(n, dtype=np.int64)
    runs = np.empty(n, dtype=np.int64)
    mo = np.empty(n, dtype=np.int64)
    k = 0
    for i in range(motions.shape[0]):
        m = motions[i]
        prev = False
        for r in range(run_offsets[m], run_offsets[m + 1] - 1):
            inn = lut[sym[r]]
            if inn and not (unbounded and prev):
                a = np.int64(start[r])
                b = a + 1 if unbounded else np.int64(start[r + 1])
                for x in range(a, b):
                    pos[k] = x
                    runs[k] = r
                    mo[k] = m
                    k += 1
            prev = inn
    return pos, runs, mo


@njit(cache=True, nogil=True)
def split_keys(key, start, sym, lut0):  # pragma: no cover - compiled
    """(keyframes, runs, motions), int64, of sorted ``run << 32 | motion`` keys
    (``suffix.occurrence_rows``: ``chain._listed``, the deep anchors), in one pass: each
    key's run, walked back over the run text ``sym`` while the run before it holds a value
    of ``lut0``'s set (empty ``lut0``: not walked back; the deep anchors' runs end a stretch
    of the first element's set, walked back to the stretch's first run, as
    ``anchor_walk`` does), and that run's first keyframe ``start[run]``. Sorted keys give
    runs in order (the stretches of distinct anchors are disjoint)."""
    n = key.shape[0]
    back = lut0.shape[0] > 0
    pos = np.empty(n, dtype=np.int64)
    runs = np.empty(n, dtype=np.int64)
    mo = np.empty(n, dtype=np.int64)
    for i in range(n):
        r = key[i] >> 32
        while back and r > 0 and lut0[sym[r - 1]]:  # (a separator is in no set)
            r -= 1
        runs[i] = r
        mo[i] = key[i] & 0xFFFFFFFF
        pos[i] = start[r]
    return pos, runs, mo


@njit(cache=True, nogil=True)
def marked_keys(key, mark):  # pragma: no cover - compiled
    """The ``run << 32 | motion`` keys (int64) whose motion is set in ``mark`` (bool ``[M]``),
    in their order: a piece's occurrences cut to the motions that hold every piece of its
    chain (``chain.joined_starts``), before they are sorted."""
    out = np.empty(key.shape[0], dtype=np.int64)
    k = 0
    for i in range(key.shape[0]):
        if mark[key[i] & 0xFFFFFFFF]:
            out[k] = key[i]
            k += 1
    return out[:k]


@njit(cache=True, nogil=True)
def marked_runs(key, mark):  # pragma: no cover - compiled
    """``marked_keys``' runs alone, as int32 (``key >> 32``: a run position, below 2^31):
    a later piece's occurrences, which sort twice as fast so (``chain.joined_starts``)."""
    out = np.empty(key.shape[0], dtype=np.int32)
    k = 0
    for i in range(key.shape[0]):
        if mark[key[i] & 0xFFFFFFFF]:
            out[k] = key[i] >> 32
            k += 1
    return out[:k]


@njit(cache=True, nogil=True)
def scan_single_piece(run_offsets, sym, start, symbols, offsets, luts, mins, maxs, tol_center, tol_eps, motions,
                      gap_weight, tol_weight):  # pragma: no cover - compiled
    """``single_piece`` from the starts ``set_runs`` finds in the runs of ``motions`` (the
    piece's first element unbounded: a stretch start per row), in one compiled call: what
    ``chain.match_chain`` does for a one-piece chain over few runs (a small key's every motion)."""
    p0, r0, m0 = set_runs(run_offsets, sym, start, luts[0], motions, True)
    return single_piece(sym, start, symbols, offsets, luts, mins, maxs, tol_center, tol_eps, p0, r0, m0,
                        gap_weight, tol_weight)


@njit(cache=True, nogil=True)
def best_per_motion(motion, start, end, neg):  # pragma: no cover - compiled
    """Per motion of rows sorted by motion (int64 ``[n]`` each; ``neg``: float64 ranking
    score, lower first): the row that ranks first there by (``neg``, longer, earlier start),
    ties to the earlier row (a stable sort's first), and the keyframes all its rows span
    (``end - start + 1`` summed). Returns (rows ``[m]``, covered ``[m]``), int64, in motion
    order: what ``np.lexsort((start, start - end, neg, motion))`` and a sum per motion give,
    in one pass."""
    n = motion.shape[0]
    m = 0
    for i in range(n):
        if i == 0 or motion[i] != motion[i - 1]:
            m += 1
    rows = np.empty(m, dtype=np.int64)
    covered = np.zeros(m, dtype=np.int64)
    g = -1
    for i in range(n):
        if i == 0 or motion[i] != motion[i - 1]:
            g += 1
            rows[g] = i
        else:
            b = rows[g]
            if neg[i] < neg[b] or (neg[i] == neg[b] and (start[i] - end[i] < start[b] - end[b] or (
                    start[i] - end[i] == start[b] - end[b] and start[i] < start[b]))):
                rows[g] = i
        covered[g] += end[i] - start[i] + 1
    return rows, covered


@njit(cache=True, nogil=True, inline="always")
def _first(na, la, ma, sa, a, nb, lb, mb, sb, b):  # pragma: no cover - compiled
    """Whether row ``a`` ranks before row ``b``, from their (negated rounded score, start -
    end, motion, start): lower ``neg``, then longer, then lower motion, then earlier start,
    then the earlier row. (Scalars, not the arrays: an array passed to a helper is counted
    in and out per call, 30 ns a comparison.)"""
    return na < nb or (na == nb and (la < lb or (la == lb and (ma < mb or (ma == mb and (
        sa < sb or (sa == sb and a < b)))))))


@njit(cache=True, nogil=True)
def rank_rows(neg, start, end, motion, k):  # pragma: no cover - compiled
    """The first ``k`` rows (int64 ``[min(k, n)]``) of ``n`` matches in rank order:
    ``np.lexsort((start, motion, start - end, neg))[:k]`` (a stable sort: the row itself is
    the last key), found by keeping the ``k`` best seen in a heap whose top is the worst of
    them (``n log k``), then ordering those (``k log k``), instead of sorting every row: the
    ranking of a chain atom's page (``evaluate.CompiledQuery._chain_rows``)."""
    n = neg.shape[0]
    k = max(min(k, n), 0)
    length = np.empty(n, dtype=np.int64)
    for i in range(n):
        length[i] = start[i] - end[i]
    heap = np.empty(k, dtype=np.int64)  # a max-heap: its top ranks last of the rows kept
    if k <= 0:
        return heap
    size = 0
    # steps 0..n-1 offer each row (while there is room it goes in at the bottom and up, else
    # it replaces the top if it ranks before it); steps n.. then take the top (the worst left)
    # to the back of the heap one at a time, which leaves the rows in rank order. Both end in
    # the same sift down of a row ``x`` from the top of ``heap[:top]``, written once.
    for step in range(n + k - 1):
        if step < n:
            i = step
            ni, li, mi, si = neg[i], length[i], motion[i], start[i]
            if size < k:
                c = size
                size += 1
                while c > 0:
                    p = (c - 1) >> 1
                    h = heap[p]
                    if _first(neg[h], length[h], motion[h], start[h], h, ni, li, mi, si, i):
                        heap[c] = h
                        c = p
                    else:
                        break
                heap[c] = i
                continue
            h = heap[0]
            if not _first(ni, li, mi, si, i, neg[h], length[h], motion[h], start[h], h):
                continue
            x, top, out = i, size, -1
        else:
            top = k - 1 - (step - n)  # (the back of what is left: k - 1 down to 1)
            x, out = heap[top], heap[0]
        c = 0
        while True:
            a = 2 * c + 1
            if a >= top:
                break
            w = a
            if a + 1 < top:
                ha, hb = heap[a], heap[a + 1]
                if _first(neg[ha], length[ha], motion[ha], start[ha], ha, neg[hb], length[hb], motion[hb],
                          start[hb], hb):
                    w = a + 1
            hw = heap[w]
            if _first(neg[x], length[x], motion[x], start[x], x, neg[hw], length[hw], motion[hw], start[hw], hw):
                heap[c] = hw
                c = w
            else:
                break
        heap[c] = x
        if out >= 0:
            heap[top] = out
    return heap


@njit(cache=True, nogil=True, inline="always")
def _run_places(start, r, least, most):  # pragma: no cover - compiled
    """[a, b): the keyframes of run ``r`` that leave at least ``least`` and at most ``most``
    (-1: any number) keyframes to the run's end (``run_keyframes``)."""
    end = np.int64(start[r + 1])
    a, b = np.int64(start[r]), end - least + 1
    if most >= 0 and end - most > a:
        a = end - most
    return a, b


@njit(cache=True, nogil=True)
def run_keyframes(start, runs, motions, least, most):  # pragma: no cover - compiled
    """The keyframes of the runs ``runs`` (sorted int64, of ``motions``) that lie at least
    ``least`` (>= 1) and at most ``most`` (-1: any number) keyframes before their run's end:
    (keyframes, their runs, their motions), int64, in order; ``set_runs`` for a bounded
    first element, over the runs given instead of a set's runs in some motions, without the
    places from which the first value's elements cannot end with the run
    (``Piece.lead_span``)."""
    n = 0
    for i in range(runs.shape[0]):
        a, b = _run_places(start, runs[i], least, most)
        if b > a:
            n += b - a
    pos = np.empty(n, dtype=np.int64)
    rr = np.empty(n, dtype=np.int64)
    mo = np.empty(n, dtype=np.int64)
    k = 0
    for i in range(runs.shape[0]):
        r = runs[i]
        a, b = _run_places(start, r, least, most)
        for x in range(a, b):
            pos[k] = x
            rr[k] = r
            mo[k] = motions[i]
            k += 1
    return pos, rr, mo


@njit(cache=True, nogil=True)
def run_starts(text, run_len, symbols, offsets, out, counts):  # pragma: no cover - compiled
    """Fill ``out`` (``[T + 1]``) with the first keyframe of every run position of a run
    text ``[T]`` (a separator: its motion's end, which is where the next motion's first run
    starts; ``out[T]`` the total keyframes) and ``counts`` (``[size]``, zeroed) with the
    keyframes holding each value; returns -1, or the first motion whose runs do not add up
    to its keyframes (the run text is not that of ``symbols``).

    The starts are the running sum of the stored run lengths (``run_len``: 0 at
    separators, 255 for 255 or more keyframes): one pass over the runs. A run stored as
    255 is measured on the keyframe symbols (only there are they read)."""
    acc = 0
    m = 0
    cap = 255
    size = counts.shape[0]
    for t in range(text.shape[0]):
        out[t] = acc
        n = np.int64(run_len[t])
        if n == 0:  # a separator: the motion must end here
            if m + 1 >= offsets.shape[0] or acc != offsets[m + 1]:
                return m
            m += 1
            continue
        if n >= cap:
            lim = offsets[m + 1] if m + 1 < offsets.shape[0] else symbols.shape[0]
            e = acc + cap
            v = symbols[acc]
            while e < lim and symbols[e] == v:
                e += 1
            n = e - acc
        c = text[t]
        if c < size:
            counts[c] += n
        acc += n
    out[text.shape[0]] = acc
    if m != offsets.shape[0] - 1 or acc != symbols.shape[0]:
        return m
    return -1


@njit(cache=True, nogil=True)
def motion_of(run_offsets, runs):  # pragma: no cover - compiled
    """The motion of each run position ``runs`` (int64 ``[n]``): the largest ``m`` with
    ``run_offsets[m] <= r`` (a separator belongs to the motion it ends). Sorted input (the
    chain matcher's) is found by galloping from the previous answer, so a sorted array
    costs about one comparison per row where rows share motions; out-of-order rows search
    from the start. ``run_offsets[-1]`` must exceed every position (it is the text length)."""
    n = runs.shape[0]
    last = run_offsets.shape[0] - 1
    out = np.empty(n, dtype=np.int64)
    lo = 0
    for i in range(n):
        r = runs[i]
        if r < run_offsets[lo]:
            lo = 0
        hi = lo + 1
        step = 1
        while hi < last and run_offsets[hi] <= r:
            lo = hi
            step *= 2
            hi = lo + step
            if hi > last:
                hi = last
        while hi - lo > 1:
            mid = (lo + hi) >> 1
            if run_offsets[mid] <= r:
                lo = mid
            else:
                hi = mid
        out[i] = lo
    return out


@njit(cache=True, nogil=True)
def symbol_counts(symbols, size):  # pragma: no cover - compiled
    """Keyframes holding each symbol ``0..size-1`` (int64 ``[size]``; values outside are not
    counted). ``np.bincount`` of a uint8 memory map took 35 ms per 350 h key (it converts to
    intp first)."""
    out = np.zeros(size, dtype=np.int64)
    for i in range(symbols.shape[0]):
        v = symbols[i]
        if v < size:
            out[v] += 1
    return out


def warm_up(kinds=None) -> None:
    """Compile (or load the cached compilation of) the kernels now, for the argument types
    the chain matcher passes (numba compiles one version per signature on its first call).

    kinds: ``(run text dtype, keyframe symbols dtype, writable)`` triples (default: uint8 and
    uint16 for both, each writable and read-only); a memory-mapped index's run text, keyframe
    symbols and run offsets are read-only (``Index.warm`` asks for its own kinds), and its run
    starts are built in memory (int32, writable)."""
    if kinds is None:
        kinds = [(dt, dt, w) for dt in (np.uint8, np.uint16) for w in (True, False)]
    luts = np.zeros((1, 2), dtype=np.bool_)
    luts[0, 0] = True
    one = np.zeros(1, dtype=np.int64)
    start = np.array([0, 1, 1], dtype=np.int32)
    greedy_rows(one, one, one, one)
    run_keyframes(start, one, one, 1, -1)  # (run starts are built in memory: always int32, writable)
    best_per_motion(one, one, one, np.zeros(1))
    rank_rows(np.zeros(1), one, one, one, 1)
    marked_keys(one, np.ones(1, dtype=np.bool_))
    marked_runs(one, np.ones(1, dtype=np.bool_))
    ro = np.zeros(1, dtype=np.int32)
    ro.flags.writeable = False  # a view of the memory-mapped suffix array
    for dt, sdt, writable in kinds:
        sym, symbols = np.zeros(2, dtype=dt), np.zeros(1, dtype=sdt)
        offsets = np.array([0, 1], dtype=np.int64)
        run_offsets = np.array([0, 2], dtype=np.int64)
        for a in (sym, symbols, offsets, run_offsets):
            a.flags.writeable = writable
        walk_rows(sym, start, luts, one + 1, one - 1, one - 1, one, one)
        single_piece(sym, start, symbols, offsets, luts, one + 1, one - 1, one - 1, np.zeros(1), one, one, one,
                     0.5, 0.5)
        for cand in (one, np.zeros(1, dtype=np.int32), ro):  # anchors: int32 suffix-array slices or int64
            anchor_walk(cand, sym, start, luts, one + 1, one - 1, 0, True)
        run_len = np.array([1, 0], dtype=np.uint8)
        run_len.flags.writeable = writable
        run_starts(sym, run_len, symbols, offsets, np.zeros(3, dtype=np.int32), np.zeros(1, dtype=np.int64))
        motion_of(run_offsets, one)
        bounds = np.array([0, 1], dtype=np.int64)
        plain_chain(sym, start, symbols, offsets, luts, one + 1, one - 1, one - 1, np.zeros(1), bounds, one, one,
                    one[:0], one, one, one, 0.5, 0.5)
        for st in (start, start.astype(np.int64)):  # run starts: int32 below 2^31 keyframes
            runs_chain(st, offsets, one[:0], one, np.zeros(1, dtype=np.int32), bounds, one, 0.5)
        for unbounded in (True, False):
            set_runs(run_offsets, sym, start, luts[0], one, unbounded)
        scan_single_piece(run_offsets, sym, start, symbols, offsets, luts, one + 1, one - 1, one - 1, np.zeros(1), one,
                          0.5, 0.5)
        symbol_counts(symbols, 1)
        for lut0 in (luts[0][:0], luts[0]):  # (not walked back: chain._listed; walked back: deep anchors)
            for st in (start, start.astype(np.int64)):  # run starts: int32 below 2^31 keyframes
                split_keys(one, st, sym, lut0)
