"""The compiled loops of key selection and atom building over a performance's symbols.

One key's runs and value bands (``capture.querybuild.run_segments`` then ``drop_jitter``,
:func:`segment_arrays`), the key scores (:func:`score_packed`, ``capture.keyselect``'s
plain loop ``_score_keys_python`` in the same floating-point steps) and the redundancy test
(:func:`pick_packed`, ``_select_keys_python``'s). They live in this one file because they
inline one another and numba's on-disk cache is invalidated by a function's own file only: a
loop inlined from another module would stay stale in the cache when that module changed.
Their oracles are the plain loops in ``capture.keyselect`` and ``capture.querybuild``
(tests/test_keyselect.py, tests/test_querybuild.py).
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, inline="always")
def _runs_into(symbols, base, m, run_value, run_start, run_end):  # pragma: no cover (compiled)
    """Runs of equal symbols in ``symbols[base:base + m]`` into the three arrays; their count."""
    runs = 0
    for i in range(m):
        v = symbols[base + i]
        if runs == 0 or v != run_value[runs - 1]:
            run_value[runs] = v
            run_start[runs] = i
            runs += 1
        run_end[runs - 1] = i
    return runs


@njit(cache=True, nogil=True, inline="always")
def _bands_into(run_value, run_start, run_end, runs, tol, min_run, low, high, start, end):  # pragma: no cover
    """``run_segments`` over ``runs`` runs, then ``drop_jitter`` with ``min_run``, into
    ``low, high, start, end``; the segments' count (compiled, the same integer steps)."""
    segs = 0
    i = 0
    while i < runs:  # greedy bands of width 2 * tol over the runs
        lo = run_value[i]
        hi = lo
        j = i + 1
        while j < runs and tol > 0 and max(hi, run_value[j]) - min(lo, run_value[j]) <= 2 * tol:
            lo = min(lo, run_value[j])
            hi = max(hi, run_value[j])
            j += 1
        low[segs], high[segs], start[segs], end[segs] = lo, hi, run_start[i], run_end[j - 1]
        segs += 1
        i = j
    if min_run <= 1 or segs == 0:
        return segs
    kept = 0
    longest = 0
    for j in range(segs):
        if end[j] - start[j] + 1 >= min_run:
            kept += 1
        if end[j] - start[j] > end[longest] - start[longest]:
            longest = j
    if kept == 0:  # nothing lasts: the (first) longest alone
        low[0], high[0], start[0], end[0] = low[longest], high[longest], start[longest], end[longest]
        return 1
    k = 0
    for j in range(segs):
        if end[j] - start[j] + 1 < min_run:
            continue
        if k > 0 and max(high[k - 1], high[j]) - min(low[k - 1], low[j]) <= 2 * tol:
            low[k - 1] = min(low[k - 1], low[j])
            high[k - 1] = max(high[k - 1], high[j])
            end[k - 1] = end[j]
            continue
        low[k], high[k], start[k], end[k] = low[j], high[j], start[j], end[j]
        k += 1
    return k


@njit(cache=True, nogil=True)
def _segment_arrays(symbols, tol, min_run):  # pragma: no cover (compiled; tested against the lists)
    m = len(symbols)
    w = max(m, 1)
    run_value = np.empty(w, dtype=np.int64)
    run_start = np.empty(w, dtype=np.int64)
    run_end = np.empty(w, dtype=np.int64)
    low = np.empty(w, dtype=np.int64)
    high = np.empty(w, dtype=np.int64)
    start = np.empty(w, dtype=np.int64)
    end = np.empty(w, dtype=np.int64)
    runs = _runs_into(symbols, 0, m, run_value, run_start, run_end)
    segs = _bands_into(run_value, run_start, run_end, runs, tol, min_run, low, high, start, end)
    return low[:segs], high[:segs], start[:segs], end[:segs]


def segment_arrays(symbols: np.ndarray, tolerance: int = 0, min_run: int = 1):
    """``capture.querybuild.drop_jitter(run_segments(symbols, tolerance), min_run, tolerance)`` as four int64
    arrays ``(low, high, start, end)`` (one entry per segment), compiled: no ``Segment`` per
    band (building the atoms' segments was most of an atom's time)."""
    return _segment_arrays(np.asarray(symbols), int(tolerance), int(min_run))


@njit(cache=True, nogil=True)
def score_packed(symbols, offsets, rows, first, last, tolerance, robust, bits_offsets, bits_table,
                  single_table, min_segments, single, single_bits, min_run, max_segments, has_stats,
                  rarest):  # pragma: no cover (compiled; tested against _score_keys_python)
    """:func:`_score_keys_python`'s loop over packed symbols (``pack_symbols``), key ``p``
    scored with table row ``rows[p]`` (-1: no alphabet, left 0): per key the runs over the
    span, their bands (``run_segments``), ``drop_jitter``, then the single-band or window
    score (``choose_window``) in the same floating-point operations in the same order.
    Returns ``(bits, segments, ok)``; not ok when a segment's centre lies outside its table."""
    n = len(rows)
    out_bits = np.zeros(n)
    out_segs = np.zeros(n, dtype=np.int64)
    width = max(last + 1 - first, 1)
    run_value = np.empty(width, dtype=np.int64)
    run_start = np.empty(width, dtype=np.int64)
    run_end = np.empty(width, dtype=np.int64)
    low = np.empty(width, dtype=np.int64)
    high = np.empty(width, dtype=np.int64)
    start = np.empty(width, dtype=np.int64)
    end = np.empty(width, dtype=np.int64)
    seg_bits = np.empty(width)
    cum = np.empty(width + 1)
    for p in range(n):
        r = rows[p]
        if r < 0:
            continue
        base = offsets[p]
        size = offsets[p + 1] - base
        a = min(first, size)
        m = max(min(last + 1, size) - a, 0)  # symbols[first:last + 1]
        if m == 0:
            continue
        runs = _runs_into(symbols, base + a, m, run_value, run_start, run_end)
        out_segs[p] = runs
        if runs < min_segments and not single:
            continue
        rb = robust[r]
        if rb <= 0.0:
            continue
        tol = tolerance[r]
        segs = _bands_into(run_value, run_start, run_end, runs, tol, min_run, low, high, start, end)
        out_segs[p] = segs
        t0 = bits_offsets[r]
        t_size = bits_offsets[r + 1] - t0
        if segs < min_segments:
            b = 0.0
            if single and segs == 1 and end[0] - start[0] + 1 >= min_run:
                c = (low[0] + high[0]) // 2
                if c < 0 or c >= t_size:
                    return out_bits, out_segs, False
                b = single_table[t0 + c]
                b = b * rb if b >= single_bits else 0.0
            out_bits[p] = b
            continue
        for j in range(segs):
            if has_stats:
                c = (low[j] + high[j]) // 2
                if c < 0 or c >= t_size:
                    return out_bits, out_segs, False
                seg_bits[j] = bits_table[t0 + c]
            else:
                seg_bits[j] = 1.0
        w0, w1 = 0, segs
        if segs > max_segments:  # choose_window: the largest sum, the earliest of equal ones
            cum[0] = 0.0
            for j in range(segs):
                cum[j + 1] = cum[j] + seg_bits[j]
            best = cum[max_segments] - cum[0]
            for j in range(1, segs - max_segments + 1):
                v = cum[j + max_segments] - cum[j]
                if v > best:
                    best, w0 = v, j
            w1 = w0 + max_segments
        info = 0.0
        if rarest and has_stats:
            info = seg_bits[w0]
            for j in range(w0 + 1, w1):
                if seg_bits[j] > info:
                    info = seg_bits[j]
        else:
            for j in range(w0, w1):
                info += seg_bits[j]
        out_bits[p] = info * rb
        out_segs[p] = w1 - w0
    return out_bits, out_segs, True


@njit(cache=True, nogil=True)
def pick_packed(symbols, offsets, candidates, first, last, n_keys,
                 max_overlap):  # pragma: no cover (compiled; tested against _select_keys_python)
    """Greedy choice over ``candidates`` (positions in packed order, best first): a candidate
    joins unless its symbol changes over the span coincide with a chosen key's for more than
    ``max_overlap`` of either's (Jaccard), until ``n_keys`` are chosen."""
    chosen = np.empty(max(min(n_keys, len(candidates)), 0), dtype=np.int64)
    count = 0
    for c in candidates:
        if count >= n_keys:
            break
        ca = offsets[c] + min(first, offsets[c + 1] - offsets[c])
        cm = max(min(last + 1, offsets[c + 1] - offsets[c]) - min(first, offsets[c + 1] - offsets[c]), 0)
        redundant = False
        for j in range(count):
            d = chosen[j]
            da = offsets[d] + min(first, offsets[d + 1] - offsets[d])
            dm = max(min(last + 1, offsets[d + 1] - offsets[d]) - min(first, offsets[d + 1] - offsets[d]), 0)
            union = 0
            both = 0
            for i in range(1, min(cm, dm)):
                x = symbols[ca + i] != symbols[ca + i - 1]
                y = symbols[da + i] != symbols[da + i - 1]
                union += x or y
                both += x and y
            if union > 0 and both / union > max_overlap:
                redundant = True
                break
        if not redundant:
            chosen[count] = c
            count += 1
    return chosen[:count]
