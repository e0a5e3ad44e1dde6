"""Fused search: several atomic queries, one ranked list of motions (docs/querybuild.md,
"Fused search"; the server's ``fuse`` op, docs/protocol.md).

Query by performance sends one atom per selected key (``capture.querybuild.plan_performance``)
and ranks motions by a per-motion soft AND of the atoms' results: a motion scores the mean
over atoms of its best match (0 where an atom did not match), motions longer than the
database's median are discounted, and equal scores go to the motion that matched more
atoms, then to the shorter one (:func:`fuse_results`). This module is that fusion, over any ``index.api.Searcher``
(``index.engine.Index``, ``index.oracle.Oracle``, a fake) or any ``search(text, limit)``
callable (a server client's ``query``), so that the server can fuse where the data is and
the client-side path, the benchmarks and the tests run the very same code. Where the data is
(an Index, the oracle) :func:`fuse_search` fuses each atom's per-motion best matches
(their ``motion_best``, :func:`fuse_best`) instead of its whole result list: the same ranking,
without a ``Result`` per match.
"""
from __future__ import annotations

import heapq
import time
from dataclasses import replace
from functools import partial
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np
from numba import njit

from index.api import ElementMatch, Result, SearchPage, Searcher, make_element_match, make_result
from keys.errors import MotionkeysError

if TYPE_CHECKING:
    from index.query.evaluate import MotionBest

#: a motion longer than the median is divided by ``(keyframes / median) ** LENGTH_ALPHA``: a
#: long clip holds every short pattern somewhere (on Bandai the one long dance clip was the
#: first result of 108 of 171 queries without it)
LENGTH_ALPHA = 0.5

#: results asked per atom before fusing, by default: fusion needs each atom's matches beyond
#: the few shown (the server's ``max_limit``, docs/protocol.md)
DEFAULT_ATOM_LIMIT = 1000

#: bounds of one ``fuse`` request (docs/protocol.md): atoms per request, results per atom
MAX_ATOMS = 16
MAX_ATOM_LIMIT = 10_000

SearchFn = Callable[[Any, int], "SearchPage | None"]  # (atom query, limit) -> page; None = no results


class AtomError(MotionkeysError):
    """One atom of a fused search failed: ``atom`` (0-based), its ``query`` and the ``cause``
    (the engine's error, whose class gives the reply's error code)."""

    def __init__(self, atom: int, atoms: int, query: Any, cause: BaseException):
        self.atom = atom
        self.query = query
        self.cause = cause
        text = query if isinstance(query, str) else "(a JSON tree)"
        super().__init__(f"atom {atom + 1} of {atoms} ({text[:80]!r}): {cause}")


def _atom_path(atom: int, p: str) -> str:
    """Element path ``p`` of an atom's own result moved under atom ``atom`` of a fusion."""
    if p == "0":
        return str(atom)
    return f"{atom}.{p[2:]}" if p.startswith("0.") else f"{atom}.{p}"


def _atom_matches(atom: int, r: Result, paths: dict | None = None) -> list[ElementMatch]:
    """``r``'s element matches with their paths moved under atom ``atom``: the atom's own
    top element (path ``"0"``) becomes ``"<atom>"``, ``"0.2"`` becomes ``"<atom>.2"``.
    Built with ``index.api.make_element_match`` (``dataclasses.replace`` per match was most
    of the fusion's time); where no path changes (atom 0) the frozen matches are shared, not
    copied. ``paths``: a memo ``{(atom, old paths): new paths or None (unchanged)}`` shared
    by one fusion's calls (an atom's results repeat the same few path lists)."""
    ms = r.matches
    sig = (atom, tuple([m.path for m in ms]))
    if paths is not None and sig in paths:
        new = paths[sig]
    else:
        new = tuple([_atom_path(atom, p) for p in sig[1]])
        new = None if new == sig[1] else new
        if paths is not None:
            paths[sig] = new
    if new is None:
        return list(ms)
    mk = make_element_match
    return [mk(m.key, p, m.start_keyframe, m.end_keyframe, m.start_time, m.end_time) for p, m in zip(new, ms)]


#: rank key of a motion whose length is unknown (no ``keyframes``, or its id beyond them)
_UNKNOWN_LENGTH = 2 ** 62


def fuse_results(result_lists: Sequence[Sequence[Result]], limit: int = 100,
                 keyframes: np.ndarray | None = None, alpha: float = LENGTH_ALPHA,
                 rank_keys: list | None = None) -> list[Result]:
    """Per-motion soft AND of several atoms' ranked results (one ``Result`` list per atom).

    A motion scores the mean over atoms of its best match score (0 where an atom did not
    match), so motions that match more of the performance's keys, and more closely, rank
    first; with ``keyframes`` (int ``[motions]``, keyframes per motion id) motions longer than
    the median are discounted by ``(length / median) ** alpha``. Each fused result keeps the
    span of the motion's best single match, and its ``matches`` hold, for every atom that
    matched the motion, that atom's best match there (paths ``"<atom>"``, ``"<atom>.<k>"``, by
    atom index). Scores are rounded to 6 places, and the rounded score is what ranks.

    Ties (equal scores are common: every motion that holds an atom's pattern exactly scores 1
    on it), label-free and in this order: more atoms matched; with ``keyframes``, the shorter
    motion (the same reason as the length discount: the longer a motion, the likelier it
    holds a pattern by chance, so a match in a shorter one is more evidence), then the motion
    whose atoms' matches span more keyframes (summed over atoms and matches: more of the
    motion does what the performance did); last, the lower motion id. ``rank_keys``, when a
    list, receives per returned result ``(score, atoms matched, keyframes or None, matched
    keyframes)``: results with equal keys were ordered by motion id alone.
    """
    covered: dict[int, int] = {}
    per_atom: list[dict[int, Result]] = []
    for results in result_lists:
        seen: dict[int, Result] = {}  # motion -> the atom's first result with its best score there
        for r in results:
            m = r.motion_id
            prev = seen.get(m)
            if prev is None or r.score > prev.score:
                seen[m] = r
            covered[m] = covered.get(m, 0) + (r.end_keyframe - r.start_keyframe + 1)
        per_atom.append(seen)
    scores = [{m: r.score for m, r in seen.items()} for seen in per_atom]
    order, score, best = _rank(scores, covered, limit, keyframes, alpha, rank_keys)
    return [_fused(per_atom[best[m]][m], score[m], per_atom, m) for m in order]


def _fused(b: Result, score: float, per_atom: Sequence[dict[int, Result]], m: int) -> Result:
    """The fused result of motion ``m``: the span of ``b`` (its best single match), ``score``,
    and every atom's best match there (``per_atom``: per atom, motion -> its Result)."""
    matches: list[ElementMatch] = []
    for atom, seen in enumerate(per_atom):
        r = seen.get(m)
        if r is not None:
            matches += _atom_matches(atom, r)
    return make_result(b.motion_id, b.motion_name, b.start_keyframe, b.end_keyframe, b.start_time,
                       b.end_time, score, tuple(matches))


def _rank(per_atom: Sequence[dict[int, float]], covered: dict[int, int], limit: int,
          keyframes: np.ndarray | None, alpha: float, rank_keys: list | None) -> tuple[list[int], dict, dict]:
    """The fusion's ranking (:func:`fuse_results`) from per atom ``{motion: best score}`` (in
    atom order) and per motion the keyframes its matches span: ``(the best limit motions,
    {motion: fused score}, {motion: the atom whose best match is the motion's best})``."""
    n = max(len(per_atom), 1)
    total: dict[int, float] = {}
    hits: dict[int, int] = {}
    top: dict[int, float] = {}
    best: dict[int, int] = {}
    for atom, seen in enumerate(per_atom):
        for m, sc in seen.items():
            # atoms in order, so the sums add up in one order wherever this runs
            total[m] = total.get(m, 0.0) + sc
            hits[m] = hits.get(m, 0) + 1
            if m not in top or sc > top[m]:  # ties: the earliest atom's match
                top[m], best[m] = sc, atom
    length: dict[int, int] = {}
    if keyframes is not None and len(keyframes) and total:
        median = max(float(np.median(keyframes)), 1.0)
        kf = np.asarray(keyframes)
        motions = [m for m in total if 0 <= m < len(kf)]
        # one gather to Python numbers: the same IEEE division and libm pow() as numpy scalars
        # give, without a numpy scalar operation per motion (most of the fusion's time before)
        for m, k in zip(motions, kf[motions].tolist()):
            total[m] /= max(1.0, k / median) ** alpha
            length[m] = int(k)
    score = {m: round(t / n, 6) for m, t in total.items()}
    if length:
        def key(m: int) -> tuple:
            return -score[m], -hits[m], length.get(m, _UNKNOWN_LENGTH), -covered[m], m
    else:  # lengths unknown: matched keyframes alone would favour long motions
        def key(m: int) -> tuple:
            return -score[m], -hits[m], m
    order = heapq.nsmallest(limit, total, key=key) if limit > 0 else []
    if rank_keys is not None:
        rank_keys.extend((score[m], hits[m], length.get(m), covered[m]) for m in order)
    return order, score, best


@njit(cache=True, nogil=True, inline="always")
def _round6(v):  # pragma: no cover (compiled; tested against Python's round)
    """``(round(v, 6), True)`` as Python rounds (the exact binary value of ``v`` rounded half
    to even at the 6th decimal, then the nearest double), or ``(0.0, False)`` out of range
    (negative, NaN, 1e9 or more: the caller's Python ``round`` decides). ``v * 1e6`` is
    split exactly into ``y + err`` (Dekker's product: 1e6 has 14 significant bits, so only
    ``v`` is split), so a value next to a rounding midpoint goes the way its exact value
    lies; ``k / 1e6`` is the nearest double to the decimal, as Python's string conversion."""
    if not (0.0 <= v < 1e9):
        return 0.0, False
    y = v * 1e6
    c = 134217729.0 * v  # 2 ** 27 + 1: v = hi + lo, 26 and 27 significant bits
    hi = c - (c - v)
    lo = v - hi
    err = (hi * 1e6 - y) + lo * 1e6  # y + err == v * 1e6 exactly
    k = float(int(y))  # y >= 0: its floor
    if k == y and err < 0.0:  # an integer from above or below: the exact value's floor
        k -= 1.0
    d = (y - (k + 0.5)) + err  # the sign of the exact v * 1e6 - (k + 1/2) (y - (k + 1/2) is exact)
    if d > 0.0 or (d == 0.0 and k % 2.0 == 1.0):
        k += 1.0
    return k / 1e6, True


@njit(cache=True, nogil=True)
def _round6_rows(values):  # pragma: no cover (compiled; tested against Python's round)
    """``([round(v, 6) for v in values], True)`` as an array (:func:`_round6` per value), or
    ``(.., False)`` when a value is out of its range (the caller rounds in Python then)."""
    out = np.empty(len(values))
    for i in range(len(values)):
        v = values[i]
        if v == 0.0:  # (-0.0 stays -0.0, as round keeps it)
            out[i] = v
            continue
        r, ok = _round6(v)
        if not ok:
            return out, False
        out[i] = r
    return out, True


def round_scores(values: np.ndarray) -> np.ndarray:
    """float64 ``[n]``: every value rounded to 6 places exactly as Python's ``round(v, 6)``
    rounds it (the scores a ``Result`` reports; ``MotionBest.score``), in one compiled pass
    instead of a Python ``round`` per value (~0.25 us each: a chain atom's 30-60 motions on
    bandai1 were a tenth of its ``motion_best``); values outside the compiled rounding's range
    (negative, NaN, 1e9 or more) fall back to Python's ``round``."""
    v = np.ascontiguousarray(values, dtype=np.float64)
    out, ok = _round6_rows(v)
    if ok:
        return out
    return np.array([round(x, 6) for x in v.tolist()], dtype=np.float64)


@njit(cache=True, nogil=True, inline="always")
def _before(i, j, rounded, ints, lengths):  # pragma: no cover (compiled)
    """Whether group ``i`` ranks before group ``j``: :func:`rank_best`'s order (score down,
    atoms matched down, then with ``lengths`` the shorter motion (unknown last) and more
    matched keyframes; last the lower id). ``ints``: :func:`_rank_rows`' rows."""
    if rounded[i] != rounded[j]:
        return rounded[i] > rounded[j]
    if ints[1, i] != ints[1, j]:
        return ints[1, i] > ints[1, j]
    if lengths:
        li = ints[4, i] if ints[4, i] >= 0 else 2 ** 62
        lj = ints[4, j] if ints[4, j] >= 0 else 2 ** 62
        if li != lj:
            return li < lj
        if ints[3, i] != ints[3, j]:
            return ints[3, i] > ints[3, j]
    return ints[0, i] < ints[0, j]


@njit(cache=True, nogil=True)
def _median_of(keyframes):  # pragma: no cover (compiled; tested against np.median)
    """``float(np.median(keyframes))`` (int64, not empty) in plain loops: a quickselect of the
    middle order statistic on a copy (median-of-three pivot, Hoare's partition), and for an
    even count the largest value before it; the two middle values' mean as numpy's mean adds
    them in float64. (numba's own sorts and partitions take ten seconds to compile.)"""
    a = keyframes.copy()
    n = len(a)
    k = n // 2
    lo, hi = 0, n - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if a[mid] < a[lo]:
            a[mid], a[lo] = a[lo], a[mid]
        if a[hi] < a[lo]:
            a[hi], a[lo] = a[lo], a[hi]
        if a[hi] < a[mid]:
            a[hi], a[mid] = a[mid], a[hi]
        pivot = a[mid]
        i, j = lo, hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break  # a[k] equals the pivot, and a[:k] holds nothing larger
    upper = a[k]
    if n % 2:
        return float(upper)
    lower = a[0]
    for t in range(1, k):  # everything before position k is at most a[k]
        if a[t] > lower:
            lower = a[t]
    return (float(lower) + float(upper)) / 2


@njit(cache=True, nogil=True)
def _rank_rows(motion, score, covered, starts, n_atoms, keyframes, median, alpha):  # pragma: no cover
    """The whole of :func:`rank_best` over every atom's per-motion rows (concatenated in atom
    order; atom ``a`` at ``starts[a]:starts[a + 1]``, its motions ascending and unique): the
    atoms merged by motion, each motion's rows in atom order (so that its scores add up in
    :func:`_rank`'s order): per motion its summed score, discounted by
    ``max(1, length / median) ** alpha`` (``keyframes`` empty: no discount; ``median`` below 0:
    ``max(median of keyframes, 1)``, :func:`_median_of`, worked out here) and divided by
    ``n_atoms``, rounded to 6 places as Python rounds (:func:`_round6`), and ranked (a merge
    sort on :func:`_before`).

    Returns ``(ints, floats, ok)``: int64 ``[6 + atoms, motions]`` rows id, atoms matched,
    first atom with the motion's best score, matched keyframes, length (-1 unknown), rounded
    here (1) or not (0), then per atom the motion's row among that atom's own (-1: the atom
    did not match it; what the page reads its fields from); float64 ``[2, motions]`` the
    rounded score and the unrounded one. ``ok``: every
    score rounded here and the columns in rank order; else (a score out of :func:`_round6`'s
    range) they are in motion order, for the caller to round and rank. Three objects back:
    boxing each returned array was a large part of a call. Plain loops only: numba compiles
    this in about a second (its sorts took ten)."""
    atoms = len(starts) - 1
    rows = starts[atoms]
    if median < 0.0:
        median = max(_median_of(keyframes), 1.0)
    at = starts[:atoms].copy()
    ints = np.zeros((6 + atoms, rows), dtype=np.int64)
    floats = np.zeros((2, rows))
    ok = True
    has_length = False
    g = 0
    while True:
        m = -1
        for a in range(atoms):  # the smallest motion at the atoms' heads
            if at[a] < starts[a + 1] and (m < 0 or motion[at[a]] < m):
                m = motion[at[a]]
        if m < 0:
            break
        total = 0.0
        top = 0.0
        hits = 0
        matched = 0
        best = 0
        for a in range(atoms):  # its rows, in atom order
            r = at[a]
            ints[6 + a, g] = -1
            if r < starts[a + 1] and motion[r] == m:
                ints[6 + a, g] = r - starts[a]
                sc = score[r]
                if hits == 0 or sc > top:  # ties: the earliest atom's match
                    top = sc
                    best = a
                total += sc
                hits += 1
                matched += covered[r]
                at[a] = r + 1
        length = -1
        if len(keyframes) and 0 <= m < len(keyframes):
            k = keyframes[m]
            total /= max(1.0, k / median) ** alpha
            length = k
            has_length = True
        v = total / n_atoms
        rounded, exact = _round6(v)
        ok = ok and exact
        ints[0, g], ints[1, g], ints[2, g], ints[3, g], ints[4, g], ints[5, g] = m, hits, best, matched, length, exact
        floats[0, g], floats[1, g] = rounded, v
        g += 1
    ints = ints[:, :g]
    floats = floats[:, :g]
    if not ok or g < 2:
        return ints, floats, ok
    # bottom-up merge sort of the groups (stable; the keys are unique anyway)
    rank = np.arange(g)
    tmp = np.empty(g, dtype=np.int64)
    sc = floats[0]
    width = 1
    while width < g:
        lo = 0
        while lo < g:
            mid = min(lo + width, g)
            hi = min(lo + 2 * width, g)
            i, j, k = lo, mid, lo
            while i < mid and j < hi:
                if _before(rank[j], rank[i], sc, ints, has_length):
                    tmp[k] = rank[j]
                    j += 1
                else:
                    tmp[k] = rank[i]
                    i += 1
                k += 1
            while i < mid:
                tmp[k] = rank[i]
                i += 1
                k += 1
            while j < hi:
                tmp[k] = rank[j]
                j += 1
                k += 1
            lo = hi
        rank, tmp = tmp, rank
        width *= 2
    ranked_ints = np.empty((6 + atoms, g), dtype=np.int64)
    ranked_floats = np.empty((2, g))
    for t in range(g):
        r = rank[t]
        for c in range(6 + atoms):
            ranked_ints[c, t] = ints[c, r]
        ranked_floats[0, t] = floats[0, r]
        ranked_floats[1, t] = floats[1, r]
    return ranked_ints, ranked_floats, ok


def rank_best(bests: Sequence["MotionBest | None"], *, keyframes: np.ndarray | None = None,
              alpha: float = LENGTH_ALPHA) -> dict[str, np.ndarray]:
    """The fusion's ranking (:func:`fuse_results`) of every motion any atom matched, from
    each atom's per-motion best matches (``MotionBest``, one per atom; None = no results), as
    arrays in rank order: ``motion`` (ids), ``score`` (fused, rounded to 6 places), ``hits``
    (atoms matched), ``length`` (keyframes; -1 unknown), ``covered`` (keyframes the atoms'
    matches span) and ``best_atom`` (the first atom with the motion's best match, counting
    only the atoms with results). One compiled pass (:func:`_rank_rows`: merge, sums,
    rounding and the sort): the same scores and order as the per-motion dictionaries."""
    return _rank_best(bests, keyframes, alpha)[0]


def _rank_best(bests: Sequence["MotionBest | None"], keyframes: np.ndarray | None,
               alpha: float) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """:func:`rank_best`'s ranking and, per atom with results (in atom order) and ranked
    motion, the motion's row among that atom's rows (int64 ``[atoms with results, motions]``,
    -1 where it did not match: the page's gathers, without a search per atom)."""
    present = [b for b in bests if b is not None and len(b.motion)]
    n_atoms = max(len(bests), 1)
    if present:
        # fresh, writable, contiguous arrays of one type whatever the engine hands over (the
        # compiled loop's one signature), even for one atom
        motion = np.concatenate([b.motion for b in present]).astype(np.int64, copy=False)
        score = np.concatenate([b.score for b in present]).astype(np.float64, copy=False)
        covered = np.concatenate([b.covered for b in present]).astype(np.int64, copy=False)
        ends = [0]
        for b in present:
            ends.append(ends[-1] + len(b.motion))
        starts = np.array(ends, dtype=np.int64)
    else:
        motion, score, covered = np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0, dtype=np.int64)
        starts = np.zeros(1, dtype=np.int64)
    kf = np.zeros(0, dtype=np.int64) if keyframes is None else np.asarray(keyframes, dtype=np.int64)
    # (median -1: the compiled ranking works out max(median of the keyframes, 1) itself)
    median = -1.0 if len(kf) and len(motion) else 1.0
    ints, floats, ok = _rank_rows(motion, score, covered, starts, n_atoms, kf, median, float(alpha))
    ids, hits, best_atom, matched, length, exact = ints[:6]
    rows = ints[6:]
    rounded = floats[0]
    if not ok:  # a score out of the compiled rounding's range: Python's own round, and lexsort ranks
        for g in np.flatnonzero(exact == 0).tolist():
            rounded[g] = round(float(floats[1, g]), 6)
        if (length >= 0).any():
            unknown = np.where(length >= 0, length, _UNKNOWN_LENGTH)
            rank = np.lexsort((ids, -matched, unknown, -hits, -rounded))
        else:  # lengths unknown: matched keyframes alone would favour long motions
            rank = np.lexsort((ids, -hits, -rounded))
        ids, hits, best_atom, matched, length, rounded = (x[rank] for x in (ids, hits, best_atom, matched, length,
                                                                            rounded))
        rows = rows[:, rank]
    return {"motion": ids, "score": rounded, "hits": hits, "length": length, "covered": matched,
            "best_atom": best_atom}, rows


def warm() -> None:
    """Load (or, on a machine's first run, compile: ~1 s) the fusion's compiled ranking, as a
    server worker does before it reports ready, so that the first ``fuse`` does not pay for it.
    An empty ranking passes the same argument types as every real one. (The prepared atoms'
    scan, ``index.query.prepared``, is the index's: ``Index.warm`` loads it.)"""
    rank_best([None])
    _round6_rows(np.zeros(1))  # (a chain atom's per-motion scores, rounded: fuse.round_scores)


def fuse_best(bests: Sequence["MotionBest | None"], *, limit: int = 100, keyframes: np.ndarray | None = None,
              alpha: float = LENGTH_ALPHA, rank_keys: list | None = None,
              ranking: dict | None = None) -> list[Result]:
    """:func:`fuse_results` from each atom's per-motion best matches
    (``index.query.evaluate.MotionBest``, one per atom; None = no results) instead of its
    result list: the same ranking, scores and fused results as ``fuse_results`` over the
    atoms' whole ranked lists; ``Result``s are built only for the motions returned.
    ``ranking``, when a dict, receives :func:`rank_best`'s arrays: the whole ranking, of
    which the results are the first ``limit``."""
    build = _fuse_best_lazy(bests, limit, keyframes, alpha, rank_keys, ranking)
    return build()


def _fuse_best_lazy(bests: Sequence["MotionBest | None"], limit: int, keyframes: np.ndarray | None, alpha: float,
                    rank_keys: list | None, ranking: dict | None) -> Callable[[], list[Result]]:
    """:func:`fuse_best` with the page's ``Result``s left to be made: the ranking (and
    ``rank_keys``, ``ranking``) now, ``build()`` the results later (``SearchPage.lazy``: a
    caller that reads only the ranking, as a benchmark scoring it does, never pays for them;
    gathering the atoms' Results and moving their element paths was half the fusion)."""
    ranked, rows = _rank_best(bests, keyframes, alpha)
    if ranking is not None:
        ranking.update(ranked)
    top = max(int(limit), 0)
    if rank_keys is not None and top:
        lengths = [None if k < 0 else k for k in ranked["length"][:top].tolist()]
        rank_keys.extend(zip(ranked["score"][:top].tolist(), ranked["hits"][:top].tolist(), lengths,
                             ranked["covered"][:top].tolist()))
    if not top or not len(ranked["motion"]):
        return list
    # copies of the page's rows: the caller may do what it likes with the whole ranking
    scores, best_atoms = ranked["score"][:top].copy(), ranked["best_atom"][:top].copy()
    page_rows = rows[:, :top].copy()
    return lambda: _best_results(bests, page_rows, scores, best_atoms)


def _best_results(bests: Sequence["MotionBest | None"], rows: np.ndarray, scores: np.ndarray,
                  best_atoms: np.ndarray) -> list[Result]:
    """The fused ``Result``s of the page's motions (in page order; their fused ``scores``
    and ``best_atoms``, and per atom with results each motion's row among that atom's or -1,
    ``rows``, :func:`_rank_best`'s): one gather per atom, in page order. Each atom's rows come
    as fields (``MotionBest.fields``) with their element paths already under the atom
    (:func:`_atom_path`), so every ``ElementMatch`` is made once and one ``Result`` per motion
    (copying the atoms' Results to move their paths was 40% of reading the page)."""
    present = [(i, b) for i, b in enumerate(bests) if b is not None and len(b.motion)]
    got: list[list] = [[] for _ in range(rows.shape[1])]
    for (atom, b), at in zip(present, rows.tolist()):
        hit = [i for i, r in enumerate(at) if r >= 0]
        if hit:
            for i, f in zip(hit, b.fields(np.array([at[i] for i in hit], dtype=np.int64), partial(_atom_path, atom))):
                got[i].append((atom, f))
    best_atom = [present[a][0] for a in best_atoms.tolist()]
    out = []
    mk = make_result
    for pairs, score, best_at in zip(got, scores.tolist(), best_atom):
        if len(pairs) == 1:  # most page motions: one atom matched
            best = pairs[0][1]
            matches = best[7]
        else:
            matches = ()
            for atom, f in pairs:
                matches += f[7]
                if atom == best_at:
                    best = f
        out.append(mk(best[0], best[1], best[2], best[3], best[4], best[5], score, matches))
    return out


def fuse_pages(pages: Sequence["SearchPage | None"], *, limit: int = 100, keyframes: np.ndarray | None = None,
               alpha: float = LENGTH_ALPHA) -> SearchPage:
    """Fuse the atoms' pages (one per atom, in atom order; None = no results) per motion
    (:func:`fuse_results`).

    The fused ``SearchPage`` holds the best ``limit`` motions; its ``total`` counts every
    motion any atom matched, its ``elapsed_ms`` is the searcher's own time summed over atoms,
    and ``stats`` has ``atoms`` (how many), per atom ``atom_totals`` (its results' total, 0
    for a None page) and ``atom_ms`` (its searcher's own time), and per fused result
    ``rank_keys`` (what ranked it, :func:`fuse_results`; equal keys = a tie left to motion id).
    """
    lists = [() if p is None else p.results for p in pages]
    totals = [0 if p is None else int(p.total) for p in pages]
    times = [0.0 if p is None else float(getattr(p, "elapsed_ms", 0.0)) for p in pages]
    keys: list = []
    fused = fuse_results(lists, limit, keyframes, alpha, rank_keys=keys)
    motions = len({r.motion_id for results in lists for r in results})
    return SearchPage(tuple(fused), motions, 0, sum(times),
                      {"atoms": len(pages), "atom_totals": totals, "atom_ms": times, "rank_keys": keys})


def search_atoms(search: SearchFn, atoms: Sequence[Any], *, limit: int = 100, atom_limit: int = MAX_ATOM_LIMIT,
                 keyframes: np.ndarray | None = None, alpha: float = LENGTH_ALPHA) -> SearchPage:
    """Search each atom on its own (``search(atom, atom_limit) -> SearchPage``; a None page
    counts as no results), one after the other, and fuse the pages (:func:`fuse_pages`)."""
    return fuse_pages([search(atom, atom_limit) for atom in atoms], limit=limit, keyframes=keyframes, alpha=alpha)


def motion_keyframes(searcher: Searcher) -> np.ndarray | None:
    """Keyframes per motion id (int64 ``[motions]``) from ``searcher.info()["key_stats"]``
    (``index.engine.Index`` counts them), or None when the searcher reports none."""
    stats = searcher.info().get("key_stats") or {}
    kf = stats.get("keyframes")
    return None if kf is None else np.asarray(kf, dtype=np.int64)


def motion_best_fn(searcher) -> "Callable[[Any, float | None], MotionBest] | None":
    """The searcher's per-motion best matches as ``fn(query, time_budget_s)``
    (``index.query.evaluate.MotionBest``): its own ``motion_best`` method (``index.engine.Index``,
    ``index.oracle.Oracle``), else None (the searcher only answers pages: a remote client, a fake)."""
    own = getattr(searcher, "motion_best", None)
    if callable(own):
        return lambda q, budget: own(q, time_budget_s=budget)
    return None


def fuse_search(searcher: Searcher, atoms: Sequence[Any], *, limit: int = 100,
                atom_limit: int = DEFAULT_ATOM_LIMIT, keyframes: np.ndarray | None = None,
                alpha: float = LENGTH_ALPHA, time_budget_s: float | None = None,
                per_motion: bool = True, ranking: bool = False) -> SearchPage:
    """The fused search of ``atoms`` (query texts or JSON trees) on ``searcher``, in process.

    This is what the server's ``fuse`` op runs. A searcher that holds the data
    (``index.engine.Index``, ``index.oracle.Oracle``: :func:`motion_best_fn`)
    answers each atom with its per-motion best matches as arrays (:func:`fuse_best`), every
    motion it matches, ``atom_limit`` unused, ``Result``s only for the fused page; equal to
    :func:`search_atoms` over ``searcher.search`` (same results, same order, same stats) when
    no atom has more than ``atom_limit`` matches, and ``stats["per_motion"]`` is True. Any
    other searcher (or ``per_motion=False``) is searched page by page, ``atom_limit`` results
    per atom: exactly :func:`search_atoms`. ``keyframes`` (see :func:`motion_keyframes`; None = no
    length discount) and ``alpha`` as for :func:`fuse_results`. ``time_budget_s`` is shared by
    all atoms: each gets what the ones before it left. ``elapsed_ms`` is the wall time of the
    whole call, fusion included; on the per-motion path the page's ``Result``s are built when
    first read (``SearchPage.lazy``), not in it. An atom's error is raised as :class:`AtomError` naming it
    (its ``cause`` is the engine's error); a budget spent before an atom starts raises the
    searcher's timeout through the atom's own search with a tiny budget. ``ranking`` (per-motion
    path only): ``stats["ranking"]`` holds :func:`rank_best`'s arrays, the whole ranking of
    every motion matched, of which ``results`` are the first ``limit`` (what a benchmark
    scores beyond the page without building a ``Result`` per motion).
    """
    t0 = time.perf_counter()
    deadline = None if time_budget_s is None else time.monotonic() + float(time_budget_s)
    best_fn = motion_best_fn(searcher) if per_motion else None
    pages, bests, times = [], [], []
    for i, atom in enumerate(atoms):
        # the budget is shared: each atom gets what the ones before it left (a spent budget
        # still reaches the searcher, which then raises its own timeout)
        budget = None if deadline is None else max(deadline - time.monotonic(), 1e-6)
        try:
            if best_fn is None:
                pages.append(searcher.search(atom, limit=atom_limit, time_budget_s=budget))
            else:
                ta = time.perf_counter()
                bests.append(best_fn(atom, budget))
                times.append((time.perf_counter() - ta) * 1000.0)
        except MotionkeysError as exc:
            raise AtomError(i, len(atoms), atom, exc) from exc
    if best_fn is None:
        page = fuse_pages(pages, limit=limit, keyframes=keyframes, alpha=alpha)
    else:
        keys: list = []
        ranked: dict = {}
        build = _fuse_best_lazy(bests, limit, keyframes, alpha, keys, ranked)
        stats = {"atoms": len(atoms), "atom_totals": [b.total for b in bests], "atom_ms": times,
                 "rank_keys": keys, "per_motion": True}
        if ranking:
            stats["ranking"] = ranked
        # made once, with its time (dataclasses.replace afterwards cost a tenth of the fusion);
        # the page's Results when first read (SearchPage.lazy: a reply or a printout reads
        # them, a benchmark scoring the ranking does not)
        return SearchPage.lazy(build, len(ranked["motion"]), 0, (time.perf_counter() - t0) * 1000.0, stats)
    return replace(page, elapsed_ms=(time.perf_counter() - t0) * 1000.0)
