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


def _atom_matches(atom: int, r: Result) -> list[ElementMatch]:
    """``r``'s element matches with their paths moved under atom ``atom``: the atom's own
    top element (path ``"0"``) becomes ``"<atom>"``, ``"0.2"`` becomes ``"<atom>.2"``.
    Built with ``index.api.make_element_match`` (``dataclasses.replace`` per match was most
    of the fusion's time)."""
    out = []
    mk, prefix = make_element_match, f"{atom}."
    for m in r.matches:
        p = m.path
        if p == "0":
            path = str(atom)
        elif p.startswith("0."):
            path = prefix + p[2:]
        else:
            path = prefix + p
        out.append(mk(m.key, path, m.start_keyframe, m.end_keyframe, m.start_time, m.end_time))
    return out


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


def fuse_best(bests: Sequence["MotionBest | None"], *, limit: int = 100, keyframes: np.ndarray | None = None,
              alpha: float = LENGTH_ALPHA, rank_keys: list | None = None) -> list[Result]:
    """:func:`fuse_results` from each atom's per-motion best matches
    (``index.query.evaluate.MotionBest``, one per atom; None = no results) instead of its
    result list: the same ranking, scores and fused results as ``fuse_results`` over the
    atoms' whole ranked lists; ``Result``s are built only for the motions returned."""
    per_atom: list[dict[int, float]] = []
    row: list[dict[int, int]] = []
    covered: dict[int, int] = {}
    for b in bests:
        if b is None:
            per_atom.append({})
            row.append({})
            continue
        ms, cov = b.motion.tolist(), b.covered.tolist()
        per_atom.append(dict(zip(ms, b.score.tolist())))
        row.append({m: i for i, m in enumerate(ms)})
        for m, c in zip(ms, cov):
            covered[m] = covered.get(m, 0) + c
    order, score, best = _rank(per_atom, covered, limit, keyframes, alpha, rank_keys)
    # the Results of the page's motions only: one gather per atom
    chosen: list[dict[int, Result]] = []
    for b, rows in zip(bests, row):
        want = [m for m in order if m in rows]
        got = b.results([rows[m] for m in want]) if want else []
        chosen.append(dict(zip(want, got)))
    return [_fused(chosen[best[m]][m], score[m], chosen, m) for m in order]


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
                per_motion: bool = True) -> SearchPage:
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
    searcher's timeout through the atom's own search with a tiny budget.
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
        fused = fuse_best(bests, limit=limit, keyframes=keyframes, alpha=alpha, rank_keys=keys)
        motions = len(set().union(*(b.motion.tolist() for b in bests))) if bests else 0
        page = SearchPage(tuple(fused), motions, 0, 0.0,
                          {"atoms": len(atoms), "atom_totals": [b.total for b in bests], "atom_ms": times,
                           "rank_keys": keys, "per_motion": True})
    return replace(page, elapsed_ms=(time.perf_counter() - t0) * 1000.0)
