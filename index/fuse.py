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


@njit(cache=True, nogil=True)
def _fuse_rows(motion, score, covered, atom, order, n_atoms, keyframes, median, alpha):  # pragma: no cover
    """:func:`_rank`'s arithmetic over every atom's per-motion rows (concatenated in atom
    order), visited in ``order`` (by motion, each motion's rows in atom order, so that its
    scores add up in :func:`_rank`'s order): per motion its summed score, discounted by
    ``max(1, length / median) ** alpha`` (``keyframes`` empty: no discount) and divided by
    ``n_atoms``, atoms matched, the first atom with its best score (``atom``: each row's
    atom), matched keyframes and length (-1 unknown). ``rounded`` is that score rounded to 6
    places, exactly as Python's ``round`` where ``exact``; where the value lies within 1e-6 of
    a rounding midpoint (or out of range) the caller rounds it with Python's own ``round``.
    Motions come out in ascending id order. Plain loops only: numba compiles this in about a
    second (its sorts took ten)."""
    n = len(order)
    groups = 0
    for i in range(n):
        if i == 0 or motion[order[i]] != motion[order[i - 1]]:
            groups += 1
    ids = np.empty(groups, dtype=np.int64)
    hits = np.zeros(groups, dtype=np.int64)
    best_atom = np.empty(groups, dtype=np.int64)
    matched = np.zeros(groups, dtype=np.int64)
    length = np.full(groups, -1, dtype=np.int64)
    value = np.zeros(groups)
    rounded = np.zeros(groups)
    exact = np.ones(groups, dtype=np.bool_)
    g = -1
    top = 0.0
    for i in range(n):
        row = order[i]
        m = motion[row]
        if i == 0 or m != motion[order[i - 1]]:
            g += 1
            ids[g] = m
            value[g] = 0.0
            top = score[row]
            best_atom[g] = atom[row]
        elif score[row] > top:
            top = score[row]
            best_atom[g] = atom[row]
        value[g] += score[row]
        hits[g] += 1
        matched[g] += covered[row]
    for g in range(groups):
        m = ids[g]
        if len(keyframes) and 0 <= m < len(keyframes):
            k = keyframes[m]
            value[g] /= max(1.0, k / median) ** alpha
            length[g] = k
        v = value[g] / n_atoms
        value[g] = v
        y = v * 1e6
        if not (0.0 <= y < 1e15):
            exact[g] = False
            continue
        whole = float(int(y))  # y >= 0: its floor
        frac = y - whole
        if abs(frac - 0.5) < 1e-6:
            exact[g] = False
            continue
        rounded[g] = (whole + 1.0 if frac > 0.5 else whole) / 1e6
    return ids, hits, best_atom, matched, length, value, rounded, exact


def rank_best(bests: Sequence["MotionBest | None"], *, keyframes: np.ndarray | None = None,
              alpha: float = LENGTH_ALPHA) -> dict[str, np.ndarray]:
    """The fusion's ranking (:func:`fuse_results`) of every motion any atom matched, from
    each atom's per-motion best matches (``MotionBest``, one per atom; None = no results), as
    arrays in rank order: ``motion`` (ids), ``score`` (fused, rounded to 6 places), ``hits``
    (atoms matched), ``length`` (keyframes; -1 unknown), ``covered`` (keyframes the atoms'
    matches span) and ``best_atom`` (the first atom with the motion's best match, counting
    only the atoms with results). Compiled (:func:`_fuse_rows`): the same scores and order as
    the per-motion dictionaries."""
    present = [b for b in bests if b is not None and len(b.motion)]
    n_atoms = max(len(bests), 1)
    if present:
        motion = np.concatenate([b.motion for b in present]).astype(np.int64, copy=False)
        score = np.concatenate([b.score for b in present]).astype(np.float64, copy=False)
        covered = np.concatenate([b.covered for b in present]).astype(np.int64, copy=False)
        atom = np.repeat(np.arange(len(present)), [len(b.motion) for b in present])
    else:
        motion = covered = atom = np.zeros(0, dtype=np.int64)
        score = np.zeros(0)
    # each atom's motions are ascending and unique: (motion, atom) orders the rows by motion,
    # each motion's rows in atom order
    order = np.argsort(motion * len(present) + atom) if len(present) > 1 else np.arange(len(motion))
    kf = np.zeros(0, dtype=np.int64) if keyframes is None else np.asarray(keyframes, dtype=np.int64)
    median = max(float(np.median(kf)), 1.0) if len(kf) and len(motion) else 1.0
    ids, hits, best_atom, matched, length, value, rounded, exact = _fuse_rows(
        motion, score, covered, atom, order, n_atoms, kf, median, float(alpha))
    if not exact.all():  # next to a rounding midpoint: Python's own round decides
        for g in np.flatnonzero(~exact).tolist():
            rounded[g] = round(float(value[g]), 6)
    if (length >= 0).any():
        unknown = np.where(length >= 0, length, _UNKNOWN_LENGTH)
        rank = np.lexsort((ids, -matched, unknown, -hits, -rounded))
    else:  # lengths unknown: matched keyframes alone would favour long motions
        rank = np.lexsort((ids, -hits, -rounded))
    return {"motion": ids[rank], "score": rounded[rank], "hits": hits[rank], "length": length[rank],
            "covered": matched[rank], "best_atom": best_atom[rank]}


def warm() -> None:
    """Load (or, on a machine's first run, compile: ~1 s) the fusion's compiled ranking, as a
    server worker does before it reports ready, so that the first ``fuse`` does not pay for it.
    An empty ranking passes the same argument types as every real one."""
    rank_best([None])


def fuse_best(bests: Sequence["MotionBest | None"], *, limit: int = 100, keyframes: np.ndarray | None = None,
              alpha: float = LENGTH_ALPHA, rank_keys: list | None = None,
              ranking: dict | None = None) -> list[Result]:
    """:func:`fuse_results` from each atom's per-motion best matches
    (``index.query.evaluate.MotionBest``, one per atom; None = no results) instead of its
    result list: the same ranking, scores and fused results as ``fuse_results`` over the
    atoms' whole ranked lists; ``Result``s are built only for the motions returned.
    ``ranking``, when a dict, receives :func:`rank_best`'s arrays: the whole ranking, of
    which the results are the first ``limit``."""
    ranked = rank_best(bests, keyframes=keyframes, alpha=alpha)
    if ranking is not None:
        ranking.update(ranked)
    top = max(int(limit), 0)
    motions = ranked["motion"][:top]
    if rank_keys is not None:
        lengths = [None if k < 0 else k for k in ranked["length"][:top].tolist()]
        rank_keys.extend(zip(ranked["score"][:top].tolist(), ranked["hits"][:top].tolist(), lengths,
                             ranked["covered"][:top].tolist()))
    if not len(motions):
        return []
    # the Results of the page's motions only: one gather per atom, in page order
    present = [(i, b) for i, b in enumerate(bests) if b is not None and len(b.motion)]
    got: list[list] = [[] for _ in range(len(motions))]
    for atom, b in present:
        at = np.searchsorted(b.motion, motions)
        at[at >= len(b.motion)] = 0
        hit = np.flatnonzero(b.motion[at] == motions)
        if len(hit):
            for i, r in zip(hit.tolist(), b.results(at[hit])):
                got[i].append((atom, r))
    best_atom = [present[a][0] for a in ranked["best_atom"][:top].tolist()]
    out, paths = [], {}
    mk = make_result
    for pairs, score, best_at in zip(got, ranked["score"][:top].tolist(), best_atom):
        if len(pairs) == 1:  # most page motions: one atom matched
            atom, best = pairs[0]
            matches = _atom_matches(atom, best, paths)
        else:
            matches = []
            for atom, r in pairs:
                matches += _atom_matches(atom, r, paths)
                if atom == best_at:
                    best = r
        out.append(mk(best.motion_id, best.motion_name, best.start_keyframe, best.end_keyframe,
                      best.start_time, best.end_time, score, tuple(matches)))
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
    whole call, fusion included. An atom's error is raised as :class:`AtomError` naming it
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
        fused = fuse_best(bests, limit=limit, keyframes=keyframes, alpha=alpha, rank_keys=keys, ranking=ranked)
        stats = {"atoms": len(atoms), "atom_totals": [b.total for b in bests], "atom_ms": times,
                 "rank_keys": keys, "per_motion": True}
        if ranking:
            stats["ranking"] = ranked
        # made once, with its time (dataclasses.replace afterwards cost a tenth of the fusion)
        return SearchPage(tuple(fused), len(ranked["motion"]), 0, (time.perf_counter() - t0) * 1000.0, stats)
    return replace(page, elapsed_ms=(time.perf_counter() - t0) * 1000.0)
