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


@njit(cache=True, nogil=True, inline="always")
def _key_slice(offsets, p, first, last):  # pragma: no cover (compiled)
    """Where key ``p``'s ``symbols[first:last + 1]`` lies in the packed symbols: ``(start, count)``
    (Python's slice of a key shorter than the span)."""
    size = offsets[p + 1] - offsets[p]
    a = min(first, size)
    return offsets[p] + a, max(min(last + 1, size) - a, 0)


@njit(cache=True, nogil=True, inline="always")
def _segment_buffers(width):  # pragma: no cover (compiled)
    """Runs (value, start, end) and segments (low, high, start, end) of up to ``width`` keyframes."""
    return (np.empty(width, dtype=np.int64), np.empty(width, dtype=np.int64), np.empty(width, dtype=np.int64),
            np.empty(width, dtype=np.int64), np.empty(width, dtype=np.int64), np.empty(width, dtype=np.int64),
            np.empty(width, dtype=np.int64))


@njit(cache=True, nogil=True, inline="always")
def _rarest_start(scores, segs, max_segments, cum):  # pragma: no cover (compiled)
    """``capture.querybuild.choose_window``'s start over ``segs > max_segments`` scores: the
    window with the largest sum (cumulated in ``cum``, ``[segs + 1]``), the earliest of equal ones."""
    cum[0] = 0.0
    for j in range(segs):
        cum[j + 1] = cum[j] + scores[j]
    best, w0 = cum[max_segments] - cum[0], 0
    for j in range(1, segs - max_segments + 1):
        v = cum[j + max_segments] - cum[j]
        if v > best:
            best, w0 = v, j
    return w0


@njit(cache=True, nogil=True)
def _segment_arrays(symbols, tol, min_run):  # pragma: no cover (compiled; tested against the lists)
    m = len(symbols)
    run_value, run_start, run_end, low, high, start, end = _segment_buffers(max(m, 1))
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
    run_value, run_start, run_end, low, high, start, end = _segment_buffers(width)
    seg_bits = np.empty(width)
    cum = np.empty(width + 1)
    for p in range(n):
        r = rows[p]
        if r < 0:
            continue
        at, m = _key_slice(offsets, p, first, last)
        if m == 0:
            continue
        runs = _runs_into(symbols, at, m, run_value, run_start, run_end)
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
        if segs > max_segments:  # choose_window
            w0 = _rarest_start(seg_bits, segs, max_segments, cum)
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
        ca, cm = _key_slice(offsets, c, first, last)
        redundant = False
        for j in range(count):
            da, dm = _key_slice(offsets, chosen[j], first, last)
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


@njit(cache=True, nogil=True)
def offsets_of(lengths):  # pragma: no cover (compiled; tested through pack_symbols)
    """int64 ``[len(lengths) + 1]``: 0, then the running sum of ``lengths`` (int64): where each
    key's symbols begin in the packed layout (``capture.querybuild.pack_symbols``); one call
    instead of numpy's accumulate over a Python iterator (a fused search's plan makes it)."""
    out = np.empty(lengths.shape[0] + 1, dtype=np.int64)
    out[0] = 0
    for i in range(lengths.shape[0]):
        out[i + 1] = out[i] + lengths[i]
    return out


@njit(cache=True, nogil=True)
def packed_span(symbols, offsets, stillness):  # pragma: no cover (compiled; tested through active_span)
    """``capture.querybuild.active_span`` over packed symbols: ``(first, last)``."""
    keys = len(offsets) - 1
    present, n = 0, -1
    for k in range(keys):
        size = offsets[k + 1] - offsets[k]
        if size > 0:
            present += 1
            if n < 0 or size < n:
                n = size
    if present == 0:
        return 0, -1
    if n < 2:
        return 0, n - 1
    first, last = -1, -1
    for i in range(1, n):
        changed = 0
        for k in range(keys):
            a = offsets[k]
            if offsets[k + 1] > a and symbols[a + i] != symbols[a + i - 1]:
                changed += 1
        # the share as numpy's mean of booleans computes it (an exact count over the key count)
        if changed / present >= stillness:
            if first < 0:
                first = i - 1
            last = i - 1
    if first < 0:
        return 0, n - 1
    return first, last + 1


@njit(cache=True, nogil=True)
def typical_start(centres, scores, max_segments):  # pragma: no cover (compiled; tested against typical_window)
    """``capture.querybuild.typical_window``'s start over ``n > max_segments`` segments: the
    most frequent window of centres, then the rarer one (larger sum of scores), then the
    earliest."""
    n = len(centres)
    grams = n - max_segments + 1
    cum = np.zeros(n + 1)
    for i in range(n):
        cum[i + 1] = cum[i] + scores[i]
    best, best_count, best_sum = 0, -1, 0.0
    for i in range(grams):
        count = 0
        for j in range(grams):
            same = True
            for t in range(max_segments):
                if centres[i + t] != centres[j + t]:
                    same = False
                    break
            count += same
        total = cum[i + max_segments] - cum[i]
        # the most frequent window, then the rarer one, then the earliest (typical_window's key)
        if count > best_count or (count == best_count and total > best_sum):
            best, best_count, best_sum = i, count, total
    return best


@njit(cache=True, nogil=True)
def plan_packed(symbols, offsets, rows, stillness, key_ints, robust, tables, table_offsets, min_segments,
                single, single_bits, select_min_run, min_run, max_segments, has_stats, rarest, n_keys,
                max_overlap, min_share, typical, one_sided):  # pragma: no cover (compiled; tested against the plain path)
    """The whole of ``capture.querybuild.plan_performance``'s key selection and atom
    segmentation in one call, over packed symbols (``pack_symbols``; position ``p`` has table
    row ``rows[p]``, -1 without an alphabet): the active span (:func:`packed_span`), the key
    scores (:func:`score_packed`, again with ``min_run`` alone when nothing lasting varies),
    their order (score down, then name: ``key_ints[r, 1]``), the redundancy test
    (:func:`pick_packed`), the fill-up and the ``min_share`` cut of ``select_keys``; then per
    chosen key its segments (``min_run``), their rarity (``tables[2]``: the atom's table), the
    one-segment test, the window (typical or the rarest) and its one-sided mirror.

    Per row ``r``: ``key_ints[r]`` = (tolerance, name rank, mirror row, own row, still symbol;
    mirror row -1: no mirror test, -2: the plain ``one_sided_mirror`` decides); ``robust[r]``;
    ``tables[0..2]`` (window bits, single-band bits, atom rarities) at
    ``table_offsets[r]:table_offsets[r + 1]``.

    Returns ``(out, first, last, ok)``: ``ok`` False where only the plain path applies (a
    symbol outside its table while scoring); else int64 ``out[chosen, 4 + 2 * max_segments]``
    per chosen key, best first: its position, status (0: no atom, 1: an atom, 2: build it the
    plain way), the window's segment count, the mirror's position (-1 none), then the
    window's lows and highs."""
    first, last = packed_span(symbols, offsets, stillness)
    n = len(rows)
    tol = np.ascontiguousarray(key_ints[:, 0])
    width = 4 + 2 * max_segments
    bits, segments, ok = score_packed(symbols, offsets, rows, first, last, tol, robust, table_offsets, tables[0],
                                      tables[1], min_segments, single, single_bits, max(min_run, select_min_run),
                                      max_segments, has_stats, rarest)
    if not ok:
        return np.zeros((0, width), dtype=np.int64), first, last, False
    if select_min_run > 1:
        any_bits = False
        for p in range(n):
            if bits[p] > 0:
                any_bits = True
        if not any_bits:  # no key varies over lasting segments: every segment counts
            bits, segments, ok = score_packed(symbols, offsets, rows, first, last, tol, robust, table_offsets,
                                              tables[0], tables[1], min_segments, single, single_bits,
                                              max(min_run, 1), max_segments, has_stats, rarest)
            if not ok:
                return np.zeros((0, width), dtype=np.int64), first, last, False
    # the scored positions, best first (ties: name order); insertion sort, a few dozen keys
    order = np.empty(n, dtype=np.int64)
    scored = 0
    for p in range(n):
        if rows[p] < 0:
            continue
        j = scored
        while j > 0:
            q = order[j - 1]
            if bits[q] > bits[p] or (bits[q] == bits[p] and key_ints[rows[q], 1] < key_ints[rows[p], 1]):
                break
            order[j] = q
            j -= 1
        order[j] = p
        scored += 1
    useful_n = 0
    for i in range(scored):
        if bits[order[i]] > 0:
            useful_n += 1
    if useful_n > 0:
        useful = np.empty(useful_n, dtype=np.int64)
        k = 0
        for i in range(scored):
            if bits[order[i]] > 0:
                useful[k] = order[i]
                k += 1
    else:
        useful = order[:min(max(n_keys, 0), scored)].copy()
    picked = pick_packed(symbols, offsets, useful, first, last, n_keys, max_overlap)
    chosen = np.empty(max(min(n_keys, len(useful)), len(picked)), dtype=np.int64)
    count = len(picked)
    chosen[:count] = picked
    for cand in useful:  # fill up when redundancy removed too many
        if count == n_keys:
            break
        seen = False
        for j in range(count):
            if chosen[j] == cand:
                seen = True
        if not seen:
            chosen[count] = cand
            count += 1
    kept = min(count, 2)
    if count > 2:
        best = bits[chosen[0]]
        for j in range(2, count):
            if bits[chosen[j]] >= min_share * best:
                chosen[kept] = chosen[j]
                kept += 1
    out = np.zeros((kept, width), dtype=np.int64)
    pos_of_row = np.full(len(robust), -1, dtype=np.int64)
    for p in range(n):
        if rows[p] >= 0:
            pos_of_row[rows[p]] = p
    span_w = max(last + 1 - first, 1)
    run_value, run_start, run_end, low, high, start, end = _segment_buffers(span_w)
    scores = np.empty(span_w)
    for i in range(kept):
        p = chosen[i]
        r = rows[p]
        out[i, 0] = p
        out[i, 3] = -1
        at, m = _key_slice(offsets, p, first, last)
        if m == 0:
            continue  # no atom
        t = key_ints[r, 0]
        runs = _runs_into(symbols, at, m, run_value, run_start, run_end)
        segs = _bands_into(run_value, run_start, run_end, runs, t, min_run, low, high, start, end)
        t0 = table_offsets[r]
        t_size = table_offsets[r + 1] - t0
        inside = True
        for j in range(segs):
            if has_stats:
                c = (low[j] + high[j]) // 2
                if c < 0 or c >= t_size:
                    inside = False
                    break
                scores[j] = tables[2, t0 + c]
            else:
                scores[j] = 1.0
        if not inside:  # a symbol outside its alphabet: the plain build_atom
            out[i, 1] = 2
            continue
        if segs < min_segments and not (segs == 1 and has_stats and min_segments > 1 and scores[0] >= single_bits):
            continue  # no atom
        w0, w1 = 0, segs
        if segs > max_segments:
            if typical:
                centres = np.empty(segs, dtype=np.int64)
                for j in range(segs):
                    centres[j] = (low[j] + high[j]) // 2
                w0 = typical_start(centres, scores[:segs], max_segments)
            else:  # choose_window
                w0 = _rarest_start(scores, segs, max_segments, np.empty(segs + 1))
            w1 = w0 + max_segments
        out[i, 1] = 1
        out[i, 2] = w1 - w0
        for j in range(w0, w1):
            out[i, 4 + j - w0] = low[j]
            out[i, 4 + max_segments + j - w0] = high[j]
        if not one_sided:
            continue
        mr = key_ints[r, 2]
        if mr == -2:  # the plain one_sided_mirror decides
            out[i, 1] = 2
            continue
        if mr < 0:
            continue
        mp, op = pos_of_row[mr], pos_of_row[key_ints[r, 3]]
        if mp < 0 or op < 0:
            continue
        still = key_ints[r, 4]
        ma, mm = _key_slice(offsets, mp, first, last)
        oa, om = _key_slice(offsets, op, first, last)
        if mm == 0:
            continue
        all_still = True
        for j in range(mm):
            if symbols[ma + j] != still:
                all_still = False
                break
        own_moves = False
        for j in range(om):
            if symbols[oa + j] != still:
                own_moves = True
                break
        if all_still and own_moves:
            out[i, 3] = mp
    return out, first, last, True
