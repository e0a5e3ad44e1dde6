"""Sets of motion ids as the index intersects them, compiled (numba).

An atom's candidates are the motions that hold every one of its factors; each factor's hits
are the motion ids of its suffixes (``KeySuffixIndex.motion_hits``: unsorted, repeated, one
entry per suffix, uint16/uint32). A wide factor (tolerance and set elements) has hundreds of
thousands of hits at 350 h. numpy intersects them with one bitmap per array (zeros, a
scatter that first converts the ids to intp, a gather); here one counter per motion is
raised by each array in turn, only where every earlier array raised it: one read of each
array, no conversions, no temporary bitmaps.

``intersect_hits`` == ``sorted_unique`` of the first array kept where every other array has
it (tests/test_suffix.py holds the two equal).
"""
from __future__ import annotations

import numpy as np
from numba import njit

#: arrays shorter than this go through numpy (no dispatch into a compiled call per array)
SMALL = 2048


@njit(cache=True, nogil=True)
def _raise(counts, ids, level):  # pragma: no cover - compiled
    """counts[x] = level + 1 for every x of ``ids`` whose count is ``level``; returns how
    many motions were raised (0: the intersection is empty)."""
    raised = 0
    for i in range(ids.shape[0]):
        x = ids[i]
        if counts[x] == level:
            counts[x] = level + 1
            raised += 1
    return raised


@njit(cache=True, nogil=True)
def _mark(mask, ids):  # pragma: no cover - compiled
    """mask[x] = True for every x of ``ids``."""
    for i in range(ids.shape[0]):
        mask[ids[i]] = True


@njit(cache=True, nogil=True)
def _keep(ids, mask):  # pragma: no cover - compiled
    """The elements of ``ids`` (int64) set in ``mask``, in the order of ``ids``."""
    out = np.empty(ids.shape[0], dtype=np.int64)
    k = 0
    for i in range(ids.shape[0]):
        if mask[ids[i]]:
            out[k] = ids[i]
            k += 1
    return out[:k]


def as_bitmap(hits: np.ndarray, n: int) -> np.ndarray:
    """The motions of ``hits`` as a bool ``[n]`` bitmap (what the engine caches for a factor
    with more hits than a quarter of the motions: smaller, and intersected with one
    vectorised AND)."""
    mask = np.zeros(n, dtype=bool)
    if len(hits) < SMALL:
        mask[hits] = True
    else:
        _mark(mask, np.ascontiguousarray(hits))
    return mask


def intersect_hits(hits: list[np.ndarray], n: int) -> np.ndarray:
    """Sorted distinct motion ids (int64) present in every array of ``hits`` (ids in
    ``[0, n)``, or bool ``[n]`` bitmaps from ``as_bitmap``; at least one array)."""
    masks = [h for h in hits if h.dtype == np.bool_]
    if masks:
        m = masks[0].copy() if len(masks) > 1 else masks[0]
        for x in masks[1:]:
            m &= x
        ids = [h for h in hits if h.dtype != np.bool_]
        if not ids:
            return np.flatnonzero(m).astype(np.int64, copy=False)
        out = intersect_hits(ids, n)
        return out[m[out]]
    hits = sorted(hits, key=len)
    if len(hits) == 1 or len(hits[0]) * 16 < n:
        # one array, or a small first one: its distinct ids, then kept where the others have them
        out = sorted_unique(hits[0], n)
        for h in hits[1:]:
            if not len(out):
                break
            out = keep_members(out, h, n)
        return out
    counts = np.zeros(n, dtype=np.uint8 if len(hits) < 255 else np.int32)  # bytes: fewer cache misses
    for level, h in enumerate(hits):
        if not _raise(counts, np.ascontiguousarray(h), level):
            return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(counts == len(hits)).astype(np.int64)


def keep_members(ids: np.ndarray, members: np.ndarray, n: int) -> np.ndarray:
    """The elements of ``ids`` that occur in ``members`` (both ids in ``[0, n)``; order of
    ``ids`` kept). O(len(ids) + len(members)): a scatter into a bitmap, no sort."""
    if members.dtype == np.bool_:  # a bitmap (``as_bitmap``)
        return ids[members[ids]]
    if len(ids) == 0 or len(members) == 0:
        return ids[:0]
    mask = np.zeros(n, dtype=bool)
    if len(members) < SMALL:
        mask[members] = True
    else:
        _mark(mask, np.ascontiguousarray(members))
    if len(ids) < SMALL:
        return ids[mask[ids]]
    return _keep(np.asarray(ids, dtype=np.int64), mask).astype(ids.dtype, copy=False)


def sorted_unique(x: np.ndarray, n: int) -> np.ndarray:
    """Sorted distinct int64 values of ``x`` (all in ``[0, n)``): a sort and a comparison of
    neighbours when few (numpy's ``unique`` hashes, many times slower here), a bitmap when
    many."""
    if len(x) * 16 < n:
        y = np.sort(np.asarray(x, dtype=np.int64))
        return y[np.r_[True, y[1:] != y[:-1]]] if len(y) else y
    seen = np.zeros(n, dtype=bool)
    if len(x) < SMALL:
        seen[x] = True
    else:
        _mark(seen, np.ascontiguousarray(x))
    return np.flatnonzero(seen).astype(np.int64, copy=False)


def warm_up() -> None:
    """Compile (or load the cached compilation of) the kernels for the id types an index
    holds (uint16/uint32 suffix motions, int32 and int64 ids)."""
    mask = np.zeros(2, dtype=bool)
    for dt in (np.uint16, np.uint32, np.int32, np.int64):
        for writable in (True, False):  # hits may be read-only views of the memory map
            ids = np.zeros(1, dtype=dt)
            ids.flags.writeable = writable
            for ct in (np.uint8, np.int32):
                _raise(np.zeros(2, dtype=ct), ids, 0)
            _mark(mask, ids)
    _keep(np.zeros(1, dtype=np.int64), mask)
