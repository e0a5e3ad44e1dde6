"""Evaluate a compiled query over a ``MatchSource``: AND / OR / NOT of atoms, the Eq. 19
join, ranking.

The source proposes candidate motions per atom (an index: from the atom's ``factors``; the
oracle: every motion); the plain matcher (``CompiledAtomic.find``) confirms them. So the
results depend only on the motions' key sequences, never on how candidates were found.

Eq. 19 (paper): two matches are the same sub-clip when they are in the same motion, their
start times differ by at most ``within`` seconds, so do their end times, and the cross-key
constraints (``@$label``) hold. An atom that starts (ends) with an unbounded gap is *open*
on that side: its start may lie anywhere after the other's start minus ``within`` (its end
anywhere before the other's end plus ``within``), so ``disp.right_hand: _* 7 _* AND
support: BF+`` finds a 7 somewhere during a BF run.
"""
from __future__ import annotations

import bisect
import time
from dataclasses import dataclass, field
from itertools import starmap
from typing import Callable, Protocol

import numpy as np
from numba import njit

from index.api import Result, _maker, make_element_match, make_result
from index.fuse import round_scores
from index.query import ast
from index.query.chain import match_chain
from index.query.compile import CompiledAtomic
from index.query.errors import QueryLimitError, QueryTimeout
from index.query.walk import best_per_motion, rank_rows

DEFAULT_WITHIN_S = 0.5
MAX_RESULTS = 200_000
_MAX_PAIRS = 20_000_000  # candidate pairs of matches one AND may compare in one motion
_BLOCK_PAIRS = 500_000  # candidate pairs tested at once (bounds a join's memory)
_MAX_JOINED = 500_000  # pairs one AND may join in one motion
_SMALL_PAIRS = 256  # up to this many pairs of hits, a join tests them in plain Python
#: an AND of two chain atoms open at both ends is joined as arrays (``CompiledQuery._open_pair``;
#: tests turn it off to hold it to the general join)
OPEN_PAIR_JOIN = True
#: candidate motions from which a chain atom is matched as arrays (index/query/chain.py);
#: below, a regular expression per motion costs less than the array passes' fixed cost
CHAIN_MIN_MOTIONS = 48
#: the same for a query that is one chain atom: its regular expression would be compiled
#: for this query alone, and its page is ranked as arrays either way; only for a handful of
#: motions is the regex's compile (about 50 us) and scan cheaper than the array passes
#: (35 h, 2.5 candidates: the same cold, 0.11 instead of 0.22 ms warm)
CHAIN_MIN_MOTIONS_ALONE = 8


class MatchSource(Protocol):
    """What ``CompiledQuery.evaluate`` needs from a database (an index or the oracle)."""

    def motion_ids(self) -> np.ndarray:
        """int64 ``[m]``: every motion id."""
        ...

    def candidates(self, atom: CompiledAtomic) -> np.ndarray | None:
        """int64 ids of the motions where ``atom`` may match (a superset of the true ones);
        None only for a query that is one chain atom, from a source with ``run_arrays``
        whose anchors list where its first piece occurs: matched in every motion
        (``chain.match_chain`` with ``motions=None``)."""
        ...

    def sequence(self, key: str, motion_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(symbols int16 ``[n]``, times float64 ``[n]`` seconds) of one motion and key."""
        ...

    def motion_name(self, motion_id: int) -> str:
        ...


@dataclass(slots=True)
class _Hit:
    """A (partial) result inside one motion; keyframes inclusive, times in seconds. Never
    changed once made (not frozen: a frozen dataclass takes 6x as long to make, and a query
    makes one per match)."""

    start: int
    end: int
    t0: float
    t1: float
    open_left: bool
    open_right: bool
    score_sum: float
    parts: int
    elements: tuple  # ElementMatch fields (key, path, start, end, t0, t1)
    labels: tuple  # (label, start, end)
    refs: tuple  # (label, start, end): unresolved @$label constraints

    @property
    def score(self) -> float:
        return self.score_sum / self.parts

    def refs_unbound(self, labels: tuple) -> bool:
        """True if some @$label of this hit names a label not in ``labels``."""
        bound = {lab for lab, _, _ in labels}
        return any(lab not in bound for lab, _, _ in self.refs)


def _overlap(a0: int, a1: int, b0: int, b1: int) -> bool:
    return a0 <= b1 and b0 <= a1


def _resolve(refs: tuple, labels: tuple) -> tuple | None:
    """Refs still unresolved after binding ``labels`` (the last binding of a label counts),
    or None if one is violated. (A join calls this per pair of matches, with a label or two:
    a scan, not a dictionary per call.)"""
    if not refs:
        return ()
    left = []
    for lab, s, e in refs:
        for other, ls, le in reversed(labels):
            if other == lab:
                if not _overlap(s, e, ls, le):
                    return None
                break
        else:
            left.append((lab, s, e))
    return tuple(left)


def _rank_keys(found: list) -> list[tuple]:
    """Rank keys of ``[(motion id, _Hit)]``: score (as reported, rounded), then longer,
    then motion id and start; sorted stably, so ties keep the order they were found in."""
    return [(-round(h.score_sum / h.parts, 6), h.start - h.end, mid, h.start) for mid, h in found]


def _page_hits(found: list, offset: int, limit: int | None) -> list[tuple]:
    """``(motion id, hit, score)`` of page ``[offset, offset + limit)`` (``limit`` None: to the
    end) of the ranked ``found`` (``(motion id, hit)`` pairs; ``_rank_keys``' order)."""
    keys = _rank_keys(found)
    order = sorted(range(len(found)), key=keys.__getitem__)
    stop = len(order) if limit is None else offset + limit
    return [(*found[i], -keys[i][0]) for i in order[offset:stop]]


def _hit_result(source, mid: int, h: _Hit, score: float) -> Result:
    """The reported ``Result`` of hit ``h`` in motion ``mid`` (``score`` rounded)."""
    return _named_result(source.motion_name, mid, h, score)


class _Paths(dict):
    """``path(p)`` per element path ``p``, each worked out once (a page's hits repeat the
    same few paths): ``moved[p]``."""

    __slots__ = ("path",)

    def __init__(self, path: Callable[[str], str]):
        super().__init__()
        self.path = path

    def __missing__(self, p: str) -> str:
        q = self[p] = self.path(p)
        return q


def _hit_fields(motion_name, mid: int, h: _Hit, score: float, moved: "_Paths | None") -> tuple:
    """``_named_result``'s fields (``MotionBest.fields``), its element paths ``p`` made
    ``moved[p]`` (None: as they are)."""
    els = (e for x in h.elements for e in (x.expand() if isinstance(x, _Lazy) else (x,)))
    mk = make_element_match
    if moved is None:
        matches = tuple([mk(*e) for e in els])
    else:
        matches = tuple([mk(e[0], moved[e[1]], e[2], e[3], e[4], e[5]) for e in els])
    return mid, motion_name(mid), h.start, h.end, h.t0, h.t1, score, matches


def _named_result(motion_name, mid: int, h: _Hit, score: float) -> Result:
    """``_hit_result`` with the source's ``motion_name`` alone (what a lazy page keeps)."""
    els = (e for x in h.elements for e in (x.expand() if isinstance(x, _Lazy) else (x,)))
    return make_result(mid, motion_name(mid), h.start, h.end, h.t0, h.t1, score,
                       tuple(make_element_match(*e) for e in els))


@dataclass(frozen=True)
class MotionBest:
    """Each matched motion's best match of one query, one row per motion (ascending id).

    motion: int64 ``[m]`` ids; score: float64 ``[m]`` the best match's score as its
    ``Result`` reports it (rounded to 6 places); start, end: int64 ``[m]`` its keyframes (end
    inclusive); covered: int64 ``[m]`` keyframes spanned by all the motion's matches (summed
    over matches, ``end - start + 1`` each); total: matches in all (``SearchPage.total``).
    ``results(rows)`` builds the best matches' ``Result``s of rows ``rows`` (int array);
    ``fields(rows, path)`` their fields, element paths moved by ``path`` (what a fused page is
    made of). ``build(rows)`` makes the Results; ``build_fields(rows, path)``, when given, the
    fields (else they are taken from ``build``'s Results)."""

    motion: np.ndarray
    score: np.ndarray
    start: np.ndarray
    end: np.ndarray
    covered: np.ndarray
    total: int
    build: Callable[[np.ndarray], list[Result]] = field(repr=False, compare=False, default=lambda rows: [])
    build_fields: Callable[[np.ndarray, Callable[[str], str] | None], list[tuple]] | None = field(
        repr=False, compare=False, default=None)

    def results(self, rows) -> list[Result]:
        """The ``Result`` (element matches included) of each row of ``rows``, in that order."""
        rows = np.asarray(rows, dtype=np.int64)
        return self.build(rows) if len(rows) else []

    def fields(self, rows, path: Callable[[str], str] | None = None) -> list[tuple]:
        """Per row of ``rows`` (in that order) its ``Result``'s fields in ``Result``'s order,
        ``(motion_id, motion_name, start_keyframe, end_keyframe, start_time, end_time, score,
        matches)``, every element match's ``path`` ``p`` made ``path(p)`` (None: unchanged), so
        that ``Result(*f)`` is ``results(rows)``'s Result with those paths. What a fused page is
        made of (``index.fuse``: each atom's matches under its own path, and one ``Result``
        per motion): each ``ElementMatch`` made once, with its final path."""
        rows = np.asarray(rows, dtype=np.int64)
        if not len(rows):
            return []
        if self.build_fields is not None:
            return self.build_fields(rows, path)
        moved = None if path is None else _Paths(path)
        out = []
        for r in self.build(rows):  # a MotionBest made without build_fields: its Results moved
            ms = r.matches
            if moved is not None and any(moved[m.path] != m.path for m in ms):
                ms = tuple([make_element_match(m.key, moved[m.path], m.start_keyframe, m.end_keyframe,
                                               m.start_time, m.end_time) for m in ms])
            out.append((r.motion_id, r.motion_name, r.start_keyframe, r.end_keyframe, r.start_time, r.end_time,
                        r.score, ms))
        return out


#: ``MotionBest(*fields)`` with every field given, its ``__dict__`` filled directly (a frozen
#: ``__setattr__`` per field was 1 us of each atom's ``motion_best``)
_make_motion_best = _maker(MotionBest)


def _firsts(m: np.ndarray) -> np.ndarray:
    """Where each run of equal values of ``m`` begins: ``np.flatnonzero(np.r_[True, m[1:] !=
    m[:-1]])`` without ``np.r_`` (a Python class: 4 us of each call, more run cold)."""
    new = np.empty(max(len(m), 1), dtype=bool)
    new[0] = True
    np.not_equal(m[1:], m[:-1], out=new[1:len(m)])
    return new.nonzero()[0]


def _motion_best(motion: np.ndarray, score: np.ndarray, start: np.ndarray, end: np.ndarray, total: int,
                 build, build_fields=None) -> MotionBest:
    """``MotionBest`` from every match sorted by motion, best first within each motion
    (``build(i)``: the Results of those sorted positions; ``build_fields(i, path)``, if
    given, their fields as ``MotionBest.fields`` gives them)."""
    if not len(motion):
        e = np.zeros(0, dtype=np.int64)
        return _make_motion_best(e, np.zeros(0), e, e, e, total, build, build_fields)
    first = _firsts(motion)
    covered = np.add.reduceat((end - start + 1).astype(np.int64), first)
    fields = None if build_fields is None else (lambda rows, path: build_fields(first[rows], path))
    return _make_motion_best(motion[first].astype(np.int64), score[first].astype(np.float64),
                             start[first].astype(np.int64), end[first].astype(np.int64), covered, int(total),
                             lambda rows: build(first[rows]), fields)


def chain_motion_best(found: "Callable[[], _ChainHits]", total: int, motion_name, best: np.ndarray,
                      motion: np.ndarray, score: np.ndarray, start: np.ndarray, end: np.ndarray,
                      covered: np.ndarray) -> MotionBest:
    """``MotionBest`` of a chain atom's ``total`` matches (``found()``: them as a
    ``_ChainHits``, asked for when a page is read) from the row of each motion's best match
    (``best``, int64 ``[m]``: ``walk.best_per_motion``'s), that row's motion, score (rounded
    as Results say), start and end, and the keyframes the motion's matches cover: its
    Results and page fields made from those rows when read. (``CompiledQuery.motion_best``
    and the prepared atoms' path, ``index.query.prepared``, share it.)"""
    return _make_motion_best(motion, score, start, end, covered, total,
                             lambda rows: found().results(best[rows], motion_name),
                             lambda rows, path: found().page(best[rows]).fields(motion_name, path,
                                                                                score[rows].tolist()))


class CompiledQuery:
    """A validated, compiled query. ``atoms``: its ``CompiledAtomic`` in query order."""

    def __init__(self, tree: ast.Query, atoms: list[CompiledAtomic]):
        self.tree = tree
        self.atoms = atoms
        self.within = DEFAULT_WITHIN_S if tree.within is None else float(tree.within)
        e = tree.expr
        self._by_node = {id(node): ca for node, ca in zip([e] if type(e) is ast.Atom else ast.atoms(tree), atoms)}

    def explain(self) -> dict:
        """The simplified tree (JSON form), the Eq. 19 threshold and every atom's
        compilation (``CompiledAtomic.explain``): for ``query --explain`` and debugging."""
        from index.query.jsonform import to_json

        return {"query": to_json(self.tree), "within": self.within, "atoms": [a.explain() for a in self.atoms]}

    def evaluate(self, source: MatchSource, *, deadline: float | None = None,
                 max_results: int = MAX_RESULTS) -> list[Result]:
        """Every result, best first (score, then longer, then motion id and start).

        deadline: a ``time.monotonic()`` value; ``QueryTimeout`` once it passes (checked
        between motions and inside every scan). ``QueryLimitError`` past ``max_results``.
        """
        return self.evaluate_page(source, deadline=deadline, max_results=max_results)[0]

    def evaluate_page(self, source: MatchSource, *, offset: int = 0, limit: int | None = None,
                      deadline: float | None = None, max_results: int = MAX_RESULTS) -> tuple[list[Result], int]:
        """``(results[offset : offset + limit], total)`` of ``evaluate`` (``limit`` None: to
        the end). Every match is found and ranked, but ``Result`` objects are built only
        for the page asked for."""
        build, total = self.evaluate_page_lazy(source, offset=offset, limit=limit, deadline=deadline,
                                               max_results=max_results)
        return build(), total

    def evaluate_page_lazy(self, source: MatchSource, *, offset: int = 0, limit: int | None = None,
                           deadline: float | None = None,
                           max_results: int = MAX_RESULTS) -> tuple[Callable[[], list[Result]], int]:
        """``evaluate_page`` with the page's ``Result``s left to be made: ``(build, total)``,
        ``build()`` the page ``evaluate_page`` returns. Every match is found and ranked now
        (the limits and errors are ``evaluate_page``'s, raised here); only the objects wait,
        for ``SearchPage.lazy``. What ``build`` holds is the page's rows alone: a chain
        atom's gathered columns (``_ChainPage``), else the page's hits."""
        found = self._collect(source, deadline, max_results)
        name = source.motion_name
        if isinstance(found, _PairHits):
            found = found.found()
        if isinstance(found, _ChainHits):  # the query is one chain atom: ranked as arrays
            rows, total = self._chain_rows(found, offset, limit, max_results)
            page = found.page(rows)
            return (lambda: page.results(name)), total
        hits = _page_hits(found, offset, limit)
        return (lambda: [_named_result(name, mid, h, score) for mid, h, score in hits]), len(found)

    def motion_best(self, source: MatchSource, *, deadline: float | None = None,
                    max_results: int = MAX_RESULTS) -> "MotionBest":
        """Each motion's best match, as arrays (:class:`MotionBest`): per motion the first
        result of ``evaluate``'s ranked list in that motion, and the keyframes all its
        results there span; ``Result`` objects only for the rows asked for later
        (``MotionBest.results``). What ``index.fuse`` needs of an atom, without a
        ``Result`` per match. The same limits and errors as ``evaluate``."""
        found = self._collect(source, deadline, max_results)
        if isinstance(found, _ChainHits):
            cm = found.cm
            if len(cm.motion) > max_results:
                raise QueryLimitError(f"query matches more than {max_results} sub-clips; make it more specific")
            # within a motion, _chain_rows' ranking: score (rounded), longer, start, full ties
            # in row order (the rows are sorted by motion and start): one compiled pass
            best, covered = best_per_motion(cm.motion, cm.start, cm.end, -cm.score.round(6))  # (np.round's own)
            score = round_scores(cm.score[best])  # as Results say (Python's round, compiled)
            return chain_motion_best(lambda: found, len(cm.motion), source.motion_name, best, cm.motion[best], score,
                                     cm.start[best], cm.end[best], covered)
        if isinstance(found, _PairHits):  # an AND joined as arrays: ranked as arrays, _Hits for the rows read
            ph = found
            neg = -round_scores(ph.score_sum / 2)  # _rank_keys' rounded score
            order = np.lexsort((ph.start, ph.start - ph.end, neg, ph.motion))

            def pair_fields(rows, path):
                moved, name = None if path is None else _Paths(path), source.motion_name
                return [_hit_fields(name, int(ph.motion[k]), ph.hit(k), -float(neg[k]), moved)
                        for k in order[rows].tolist()]

            return _motion_best(ph.motion[order], -neg[order], ph.start[order], ph.end[order], len(ph.motion),
                                lambda rows: [_hit_result(source, int(ph.motion[k]), ph.hit(k), -float(neg[k]))
                                              for k in order[rows].tolist()], pair_fields)
        n = len(found)
        keys = _rank_keys(found)
        mids = np.fromiter((m for m, _ in found), dtype=np.int64, count=n)
        starts = np.fromiter((h.start for _, h in found), dtype=np.int64, count=n)
        ends = np.fromiter((h.end for _, h in found), dtype=np.int64, count=n)
        neg = np.fromiter((k[0] for k in keys), dtype=np.float64, count=n)
        # evaluate_page's stable sort on (score, longer, motion, start), within each motion
        order = np.lexsort((starts, starts - ends, neg, mids))

        def fields(rows, path):
            moved, name = None if path is None else _Paths(path), source.motion_name
            return [_hit_fields(name, *found[i], -keys[i][0], moved) for i in order[rows].tolist()]

        return _motion_best(mids[order], -neg[order], starts[order], ends[order], n,
                            lambda rows: [_hit_result(source, *found[i], -keys[i][0]) for i in order[rows].tolist()],
                            fields)

    def _collect(self, source: MatchSource, deadline: float | None, max_results: int):
        """Every match of the query: a ``_ChainHits`` when the query is one chain atom
        matched as arrays, a ``_PairHits`` for an AND joined as arrays (``_open_pair``), else
        ``[(motion id, _Hit)]`` in motion order."""
        key_text = getattr(source, "key_text", None)  # optional: whole keys pre-encoded
        run_arrays = getattr(source, "run_arrays", None)  # optional: keys as runs (chain atoms)
        if run_arrays is not None and OPEN_PAIR_JOIN:
            found = self._open_pair(source, run_arrays, deadline, max_results)
            if found is not None:
                return found
        cand = {}
        chains: dict[int, _ChainHits] = {}
        least = CHAIN_MIN_MOTIONS_ALONE if isinstance(self.tree.expr, ast.Atom) else CHAIN_MIN_MOTIONS
        for a in self.atoms:
            ids = source.candidates(a)
            if ids is None:  # a chain atom to start from the index itself (every motion)
                ra = run_arrays(a.key)
                return _ChainHits(a, match_chain(a.chain, ra, None, a.key, a._local_labels, deadline=deadline,
                                                 max_matches=max_results), ra)
            ids = np.asarray(ids)
            if run_arrays is not None and len(ids) >= least and a.is_chain:
                # every match at once, as arrays (index/query/chain.py): an exact filter too
                ra = run_arrays(a.key)
                cm = match_chain(a.chain, ra, ids, a.key, a._local_labels, deadline=deadline,
                                 max_matches=max_results)
                chains[id(a)] = _ChainHits(a, cm, ra)
                if isinstance(self.tree.expr, ast.Atom):  # the query is this atom: ranked as arrays
                    return chains[id(a)]
                m = cm.motion  # sorted
                cand[id(a)] = set(m[_firsts(m)].tolist()) if len(m) else set()
                continue
            ids = ids.tolist()
            if key_text is not None and ids:
                ids = a.motions_with_start(*key_text(a.key), ids, deadline=deadline)
            cand[id(a)] = set(ids)
        root = self._candidates(self.tree.expr, cand)
        ids = sorted(root) if root is not None else np.asarray(source.motion_ids()).tolist()
        found: list[tuple[int, _Hit]] = []
        for mid in ids:
            if deadline is not None and time.monotonic() > deadline:
                raise QueryTimeout(f"query ran past its time budget after {len(found)} results")
            ctx = _Motion(source, mid, cand, deadline, key_text, chains)
            found.extend((mid, h) for h in self._eval(self.tree.expr, ctx) if not h.refs)
            # (a hit with refs left names a label that was never bound: an untaken OR branch)
            if len(found) > max_results:
                raise QueryLimitError(f"query matches more than {max_results} sub-clips; make it more specific")
        return found

    def _open_pair(self, source: MatchSource, run_arrays, deadline: float | None,
                   max_results: int) -> "_PairHits | list | None":
        """``_collect``'s matches of a query that is an AND of two chain atoms both open at both
        ends (``_* ... _*``: perform's one-sided atoms, ``capture.querybuild``), worked out as
        arrays; None for any other query (or one whose join the general path must refuse).

        Such a join pairs every hit of one atom with every hit of the other in the same motion
        (the Eq. 19 time test holds for every such pair, ``_pairs``): per pair the hull of the
        two spans, the summed score, the ``@$label`` constraints between the atoms checked
        (every label is defined once in a query, so which label a reference binds to is known
        before any match), and per span ``(start, end)`` the first pair in ``_join``'s order
        (hits of the first atom, then of the second, by start) with the best score. Only the
        hits kept are returned, as arrays (``_PairHits``: ``motion_best`` ranks them as arrays
        and makes ``_Hit``s only for the rows it reports; a page ``found()``); the general path
        made a ``_Hit`` per row of both atoms in every motion and tested each pair in Python
        (~3-12 ms on bandai1's label-joined atoms). ``[]``: no pair holds. Both atoms are
        matched as chains whatever their candidates (the chain matcher is held equal to the
        plain one), so no regular expression is compiled for them. The pairs are made motion
        after motion in blocks of about ``_BLOCK_PAIRS`` (``_pair_block``)."""
        e = self.tree.expr
        if type(e) is not ast.And or len(e.args) != 2 or any(type(a) is not ast.Atom for a in e.args):
            return None
        A, B = self.atoms
        if not (A.is_chain and B.is_chain and A.open_left and A.open_right and B.open_left and B.open_right):
            return None
        ids_a, ids_b = source.candidates(A), source.candidates(B)
        if ids_a is None or ids_b is None:
            return None
        # which label each reference to another atom binds to (a query defines a label once)
        bound = {}
        for side, ca in enumerate((A, B)):
            for lab in ca._local_labels:
                bound[lab] = side
        ra_a, ra_b = run_arrays(A.key), run_arrays(B.key)
        chs = []
        for ca, ra, ids in ((A, ra_a, ids_a), (B, ra_b, ids_b)):
            ids = np.asarray(ids, dtype=np.int64)
            chs.append(_ChainHits(ca, match_chain(ca.chain, ra, ids, ca.key, ca._local_labels, deadline=deadline,
                                                  max_matches=max_results), ra))
        ch_a, ch_b = chs
        cm_a, cm_b = ch_a.cm, ch_b.cm
        for cm in (cm_a, cm_b):
            if any(lab not in bound for lab, _, _ in cm.refs):
                return None  # (validate refuses such a query: a label never defined)
        # each atom's rows per motion (rows sorted by motion, then start)
        firsts = []
        for cm in (cm_a, cm_b):
            m = cm.motion
            first = _firsts(m) if len(m) else np.zeros(0, dtype=np.int64)
            counts = np.empty(len(first), dtype=np.int64)
            counts[:-1] = first[1:] - first[:-1]
            counts[-1:] = len(m) - first[-1:]
            firsts.append((m[first], first, counts))
        (ua, fa, na), (ub, fb, nb) = firsts
        mids, ia, ib = np.intersect1d(ua, ub, assume_unique=True, return_indices=True)
        na, nb, fa, fb = na[ia], nb[ib], fa[ia], fb[ib]
        per = na * nb
        if len(per) and int(per.max()) > _MAX_JOINED:
            return None  # the general path's limit, and its error
        # motion after motion in blocks of about _BLOCK_PAIRS pairs (bounded memory, as the
        # general join's blocks; a span's pairs are all in one motion, so in one block)
        ends = np.cumsum(per)
        parts = []
        lo = 0
        while lo < len(mids):
            if deadline is not None and time.monotonic() > deadline:
                raise QueryTimeout("query ran past its time budget while joining matches")
            base = int(ends[lo - 1]) if lo else 0
            hi = max(lo + 1, int(np.searchsorted(ends, base + _BLOCK_PAIRS, "right")))
            got = _pair_block(cm_a, cm_b, bound, mids[lo:hi], fa[lo:hi], fb[lo:hi], nb[lo:hi], per[lo:hi])
            if got is not None:
                parts.append(got)
                if sum(len(x[0]) for x in parts) > max_results:
                    raise QueryLimitError(f"query matches more than {max_results} sub-clips; make it more specific")
            lo = hi
        if not parts:
            return []
        mid, i, j, start, end, ssum = (np.concatenate(x) for x in zip(*parts)) if len(parts) > 1 else parts[0]
        base_a, base_b = ra_a.offsets[mid], ra_b.offsets[mid]
        # the hull's times: the earlier start's, the later end's (as ``_join`` takes them)
        t0 = np.minimum(ra_a.times[base_a + cm_a.start[i]], ra_b.times[base_b + cm_b.start[j]])
        t1 = np.maximum(ra_a.times[base_a + cm_a.end[i]], ra_b.times[base_b + cm_b.end[j]])
        return _PairHits(ch_a, ch_b, mid, i, j, start, end, t0, t1, ssum, base_a, base_b)

    def evaluate_page_json(self, source: MatchSource, *, offset: int = 0, limit: int | None = None,
                           deadline: float | None = None, max_results: int = MAX_RESULTS) -> tuple[list[dict], int]:
        """``evaluate_page`` with each result as its JSON document (``Result.to_json()``: the
        same keys, order and values), for a server's reply. A query that is one chain atom
        has its page's documents made straight from the match arrays, without a ``Result`` or
        ``ElementMatch`` object per row; any other query's from its page's ``Result``s."""
        found = self._collect(source, deadline, max_results)
        if isinstance(found, _PairHits):
            found = found.found()
        if isinstance(found, _ChainHits):
            rows, total = self._chain_rows(found, offset, limit, max_results)
            return found.documents(rows, source.motion_name), total
        return [_hit_result(source, *x).to_json() for x in _page_hits(found, offset, limit)], len(found)

    @staticmethod
    def _chain_rows(ch: "_ChainHits", offset: int, limit: int | None, max_results: int) -> tuple[np.ndarray, int]:
        """(the match rows of page ``[offset, offset + limit)`` in rank order, total) of a
        query that is one chain atom, ranked as arrays."""
        cm = ch.cm
        total = len(cm.motion)
        if total > max_results:
            raise QueryLimitError(f"query matches more than {max_results} sub-clips; make it more specific")
        stop = total if limit is None else offset + limit
        neg = -cm.score.round(6)  # (np.round's own)
        # the first ``stop`` rows by (neg, longer, motion, start): np.lexsort's order, from a
        # compiled heap of the ``stop`` best (``walk.rank_rows``) instead of sorting every row
        i64 = np.int64
        order = rank_rows(neg, np.ascontiguousarray(cm.start, dtype=i64), np.ascontiguousarray(cm.end, dtype=i64),
                          np.ascontiguousarray(cm.motion, dtype=i64), min(stop, total))
        return order[offset:stop], total

    # -- candidates: a set of motion ids, or None for "every motion"
    def _candidates(self, e, cand) -> set | None:
        if isinstance(e, ast.Atom):
            return cand[id(self._by_node[id(e)])]
        if isinstance(e, ast.Not):
            return None
        sets = [self._candidates(a, cand) for a in e.args]
        if isinstance(e, ast.And):
            pos = [s for a, s in zip(e.args, sets) if not isinstance(a, ast.Not)]
            if not pos:
                return None
            return set.intersection(*pos)
        if any(s is None for s in sets):
            return None
        return set().union(*sets)

    # -- per-motion evaluation
    def _eval(self, e, ctx: "_Motion") -> list[_Hit]:
        if isinstance(e, ast.Atom):
            return ctx.atom_hits(self._by_node[id(e)])
        if isinstance(e, ast.Not):
            return [ctx.whole(e)] if not self._eval(e.arg, ctx) else []
        if isinstance(e, ast.Or):
            hits = [h for a in e.args for h in self._eval(a, ctx)]
            return self._dedupe(hits)
        pos = [a for a in e.args if not isinstance(a, ast.Not)]
        neg = [a.arg for a in e.args if isinstance(a, ast.Not)]
        if pos:
            cur = self._eval(pos[0], ctx)
            for a in pos[1:]:
                if not cur:
                    return []
                cur = self._join(cur, self._eval(a, ctx), ctx.deadline)
        else:
            cur = [ctx.whole(e)]
        for a in neg:
            if not cur:
                break
            other = self._eval(a, ctx)
            if other:
                cur = self._exclude(cur, other)
        return cur

    def _pair_blocks(self, A: list[_Hit], B: list[_Hit]):
        """Yield blocks ``(i, j)`` (int arrays) of the index pairs of A x B passing the
        Eq. 19 time test.

        B is sorted by start time; for each A hit, a binary search bounds the B hits whose
        start can pass (and, when B's end times are sorted too, as for the
        non-overlapping matches of one atom, whose end can), then the exact test runs on
        those candidates only: about O((|A| + pairs) log |B|) instead of |A| x |B|.
        """
        w = self.within + 1e-9  # times are sums of float steps; compare with a hair of slack
        ta = np.array([(h.t0, h.t1, h.open_left, h.open_right) for h in A], dtype=np.float64)
        tb = np.array([(h.t0, h.t1, h.open_left, h.open_right) for h in B], dtype=np.float64)
        a0, a1, al, ar = ta[:, 0], ta[:, 1], ta[:, 2] > 0, ta[:, 3] > 0
        for bl_flag in (False, True):
            for br_flag in (False, True):
                sel = np.flatnonzero(((tb[:, 2] > 0) == bl_flag) & ((tb[:, 3] > 0) == br_flag))
                if not len(sel):
                    continue
                sel = sel[np.argsort(tb[sel, 0], kind="stable")]
                b0, b1 = tb[sel, 0], tb[sel, 1]
                # start: |a0-b0| <= w, or a open-left and b0 <= a0+w, or b open-left and b0 >= a0-w
                lo_t = np.full(len(A), -np.inf) if bl_flag else np.where(al, -np.inf, a0 - w)
                hi_t = np.full(len(A), np.inf) if bl_flag else a0 + w
                lo = np.searchsorted(b0, lo_t, "left")
                hi = np.searchsorted(b0, hi_t, "right")
                if len(b1) > 1 and np.all(np.diff(b1) >= 0):
                    # end: b1 >= a1-w unless (b open-right); b1 <= a1+w unless (a open-right)
                    lo_e = np.where(ar, -np.inf, a1 - w) if br_flag else a1 - w
                    hi_e = np.where(ar, np.inf, a1 + w)
                    lo = np.maximum(lo, np.searchsorted(b1, lo_e, "left"))
                    hi = np.minimum(hi, np.searchsorted(b1, hi_e, "right"))
                counts = np.maximum(hi - lo, 0)
                total = int(counts.sum())
                if total > _MAX_PAIRS:
                    raise QueryLimitError(
                        f"an AND compares {total} pairs of matches in one motion (limit {_MAX_PAIRS}); "
                        "make its atoms more specific"
                    )
                if not total:
                    continue
                # rows of A in blocks of about _BLOCK_PAIRS candidates: bounded memory
                ends = np.cumsum(counts)
                r0 = 0
                while r0 < len(A):
                    base = ends[r0 - 1] if r0 else 0
                    r1 = max(r0 + 1, int(np.searchsorted(ends, base + _BLOCK_PAIRS, "right")))
                    c = counts[r0:r1]
                    ii = np.repeat(np.arange(r0, r1), c)
                    jj = np.arange(len(ii)) - np.repeat(np.cumsum(c) - c, c) + np.repeat(lo[r0:r1], c)
                    x0, x1, xl, xr = a0[ii], a1[ii], al[ii], ar[ii]
                    y0, y1 = b0[jj], b1[jj]
                    ok = ((np.abs(x0 - y0) <= w) | (xl & (x0 >= y0 - w)) | (bl_flag & (y0 >= x0 - w))) & (
                        (np.abs(x1 - y1) <= w) | (xr & (x1 <= y1 + w)) | (br_flag & (y1 <= x1 + w)))
                    yield ii[ok], sel[jj[ok]]
                    r0 = r1

    def _pairs(self, A: list[_Hit], B: list[_Hit]) -> list[tuple[int, int]]:
        """All (i, j) pairs passing the Eq. 19 time test, sorted; at most ``_MAX_JOINED``."""
        if len(A) * len(B) <= _SMALL_PAIRS:
            if all(h.open_left and h.open_right for h in A) and all(h.open_left and h.open_right for h in B):
                # both sides open at both ends (``_* ... _*``, perform's label-joined atoms):
                # the time test holds for every pair, which ``_pairs_small`` would find one by one
                return [(i, j) for i in range(len(A)) for j in range(len(B))]
            return self._pairs_small(A, B)
        blocks = list(self._pair_blocks(A, B))
        if not blocks:
            return []
        i_all = np.concatenate([b[0] for b in blocks])
        j_all = np.concatenate([b[1] for b in blocks])
        if len(i_all) > _MAX_JOINED:
            raise QueryLimitError(
                f"an AND pairs {len(i_all)} matches in one motion (limit {_MAX_JOINED}); make its atoms more "
                "specific (two atoms both open at both ends pair everything with everything)"
            )
        order = np.lexsort((j_all, i_all))
        return list(zip(i_all[order].tolist(), j_all[order].tolist()))

    def _pairs_small(self, A: list[_Hit], B: list[_Hit]) -> list[tuple[int, int]]:
        """``_pairs`` for few hits in plain Python, where numpy's cost per call would
        dominate: the same groups of B, the same bounds and the same exact test as
        ``_pair_blocks``, so the same pairs."""
        w = self.within + 1e-9
        inf = float("inf")
        out: list[tuple[int, int]] = []
        for bl in (False, True):
            for br in (False, True):
                sel = sorted((j for j, h in enumerate(B) if bool(h.open_left) == bl and bool(h.open_right) == br),
                             key=lambda j: B[j].t0)
                if not sel:
                    continue
                ends = [B[j].t1 for j in sel]
                sorted_ends = len(ends) > 1 and all(x <= y for x, y in zip(ends, ends[1:]))
                for i, a in enumerate(A):
                    x0, x1, xl, xr = a.t0, a.t1, bool(a.open_left), bool(a.open_right)
                    lo_t, hi_t = (-inf, inf) if bl else (-inf if xl else x0 - w, x0 + w)
                    lo_e, hi_e = -inf, inf
                    if sorted_ends:
                        lo_e = (-inf if xr else x1 - w) if br else x1 - w
                        hi_e = inf if xr else x1 + w
                    for j in sel:
                        y0, y1 = B[j].t0, B[j].t1
                        if not (lo_t <= y0 <= hi_t and lo_e <= y1 <= hi_e):
                            continue
                        if ((abs(x0 - y0) <= w or (xl and x0 >= y0 - w) or (bl and y0 >= x0 - w))
                                and (abs(x1 - y1) <= w or (xr and x1 <= y1 + w) or (br and y1 <= x1 + w))):
                            out.append((i, j))
        out.sort()
        return out

    def _join(self, A: list[_Hit], B: list[_Hit], deadline: float | None = None) -> list[_Hit]:
        if not A or not B:
            return []
        best: dict[tuple[int, int], _Hit] = {}
        for n, (i, j) in enumerate(self._pairs(A, B)):
            if deadline is not None and n % 8192 == 8191 and time.monotonic() > deadline:
                raise QueryTimeout("query ran past its time budget while joining matches")
            a, b = A[i], B[j]
            labels = a.labels + b.labels
            refs = _resolve(a.refs + b.refs, labels)
            if refs is None:
                continue
            # the span is the hull of the parts, except that a part open on one side (its
            # pattern starts/ends with an unbounded gap) lies *inside* the other there
            L = b if a.open_left and not b.open_left else a if b.open_left and not a.open_left else None
            R = b if a.open_right and not b.open_right else a if b.open_right and not a.open_right else None
            s, t0 = (L.start, L.t0) if L else (min(a.start, b.start), min(a.t0, b.t0))
            e, t1 = (R.end, R.t1) if R else (max(a.end, b.end), max(a.t1, b.t1))
            if e < s:
                continue
            h = _Hit(s, e, t0, t1, a.open_left and b.open_left,
                     a.open_right and b.open_right, a.score_sum + b.score_sum, a.parts + b.parts,
                     a.elements + b.elements, labels, refs)
            old = best.get((s, e))
            if old is None or h.score > old.score:
                best[(s, e)] = h  # Eq. 19: one result per sub-clip; keep the closest fit
        return sorted(best.values(), key=lambda h: (h.start, h.end))

    def _dedupe(self, hits: list[_Hit]) -> list[_Hit]:
        """OR: hits that are the same sub-clip (start and end times within ``within``) count
        once: the best-scoring one is kept."""
        w = self.within + 1e-9
        kept_t0: list[float] = []
        kept: list[_Hit] = []
        for h in sorted(hits, key=lambda h: (-h.score, h.start - h.end, h.start)):
            lo = bisect.bisect_left(kept_t0, h.t0 - w)
            hi = bisect.bisect_right(kept_t0, h.t0 + w)
            if any(abs(kept[k].t1 - h.t1) <= w for k in range(lo, hi)):
                continue
            k = bisect.bisect_right(kept_t0, h.t0)
            kept_t0.insert(k, h.t0)
            kept.insert(k, h)
        return sorted(kept, key=lambda h: (h.start, h.end))

    def _exclude(self, A: list[_Hit], B: list[_Hit]) -> list[_Hit]:
        """AND NOT: the hits of A that no hit of B is the same as (Eq. 19)."""
        drop: set[int] = set()
        with_refs = any(h.refs for h in B)
        for ii, jj in self._pair_blocks(A, B):
            if not with_refs:
                drop.update(ii.tolist())
                continue
            for i, j in zip(ii.tolist(), jj.tolist()):
                if i not in drop and _resolve(B[j].refs, A[i].labels) is not None and not B[j].refs_unbound(A[i].labels):
                    drop.add(i)
        return [h for i, h in enumerate(A) if i not in drop]


def _pair_block(cm_a, cm_b, bound: dict, mids: np.ndarray, fa: np.ndarray, fb: np.ndarray, nb: np.ndarray,
                per: np.ndarray) -> tuple | None:
    """``CompiledQuery._open_pair``'s join over motions ``mids`` (both atoms' first rows there
    ``fa``, ``fb``, the second atom's row count ``nb``, pairs ``per``): every pair in ``_join``'s
    order (row i of the first atom, then row j of the second), the ``@$label`` references
    between them checked (``bound``: the atom, 0 or 1, each label is defined in), the hull of
    the two spans, and per span the first pair with the best score. Returns ``(motion, i, j,
    start, end, score_sum)`` sorted by motion, start and end, or None when no pair holds."""
    total = int(per.sum())
    pm = np.repeat(np.arange(len(mids)), per)
    q = np.arange(total) - np.repeat(np.cumsum(per) - per, per)
    nbp = nb[pm]
    i = fa[pm] + q // nbp
    j = fb[pm] + q % nbp
    ok = np.ones(total, dtype=bool)
    rows = (i, j)
    labels = ({lab: (s_, e_) for lab, s_, e_ in cm_a.labels}, {lab: (s_, e_) for lab, s_, e_ in cm_b.labels})
    for side, cm in enumerate((cm_a, cm_b)):
        for lab, rs, re_ in cm.refs:  # _resolve: the ref's span overlaps its label's
            other = bound[lab]
            ls, le = labels[other][lab]
            x, y = rows[side], rows[other]
            ok &= (rs[x] <= le[y]) & (ls[y] <= re_[x])
    keep = np.flatnonzero(ok)
    if not len(keep):
        return None
    i, j, pm = i[keep], j[keep], pm[keep]
    start = np.minimum(cm_a.start[i], cm_b.start[j])
    end = np.maximum(cm_a.end[i], cm_b.end[j])
    sa, sb = cm_a.score[i], cm_b.score[j]
    score = (sa + sb) / 2
    # per motion and span, the first pair with the best score, in (start, end) order
    order = np.lexsort((keep, -score, end, start, pm))
    pm, start, end = pm[order], start[order], end[order]
    new = np.empty(len(pm), dtype=bool)  # where a (motion, start, end) begins
    new[0] = True
    new[1:] = (pm[1:] != pm[:-1]) | (start[1:] != start[:-1]) | (end[1:] != end[:-1])
    first = new.nonzero()[0]
    sel = order[first]
    return mids[pm[first]], i[sel], j[sel], start[first], end[first], sa[sel] + sb[sel]


class _Lazy:
    """Elements of a ``_Hit`` worked out only if its result is reported: ``expand()`` gives
    the ElementMatch field tuples they stand for (``_named_result``)."""

    __slots__ = ()

    def expand(self) -> tuple:
        raise NotImplementedError


class _Elements(_Lazy):
    """The elements of one match of a ``fast`` atom, worked out only if its result is
    reported (``expand``: the ElementMatch field tuples ``atom_hits`` would have made)."""

    __slots__ = ("ca", "text", "times", "starts")

    def __init__(self, ca: CompiledAtomic, text: str, times: list, starts):
        self.ca, self.text, self.times, self.starts = ca, text, times, starts

    def expand(self) -> tuple:
        m, t = self.ca.match_at(self.text, self.starts), self.times
        key, top = self.ca.key, str(self.ca.index)
        els = ((key, top, m.start, m.end, t[m.start], t[m.end]),)
        return els + tuple((key, f"{top}.{p}", s, e, t[s], t[e]) for p, s, e in m.elements)


class _ChainHits:
    """The matches of one chain atom (``index.query.chain.ChainMatches``) as the evaluator
    uses them: a motion's ``_Hit``s for the composite join, a row's ``Result`` for a page."""

    def __init__(self, ca: CompiledAtomic, cm, ra):
        self.ca, self.cm, self.ra = ca, cm, ra

    def elements(self, i: int, base: int) -> tuple:
        """The ElementMatch fields of row ``i`` (motion at keyframe ``base``): the whole match,
        then its reported elements by start."""
        cm, key, top, t = self.cm, self.ca.key, str(self.ca.index), self.ra.times
        s, e = int(cm.start[i]), int(cm.end[i])
        els = sorted((int(a[i]), int(b[i]), p) for p, a, b in cm.elements if a[i] >= 0)
        return ((key, top, s, e, float(t[base + s]), float(t[base + e])),) + tuple(
            (key, f"{top}.{p}", a, b, float(t[base + a]), float(t[base + b])) for a, b, p in els)

    def hits(self, mid: int) -> list[_Hit]:
        """The ``_Hit``s of motion ``mid`` (their elements made only if reported: a join
        pairs many hits and keeps few)."""
        cm = self.cm
        a, b = np.searchsorted(cm.motion, [mid, mid + 1]).tolist()
        base, t = int(self.ra.offsets[mid]), self.ra.times
        ca = self.ca
        starts, ends = cm.start[a:b].tolist(), cm.end[a:b].tolist()
        scores = cm.score[a:b].tolist()
        labels = [[(lab, x, y) for x, y in zip(s[a:b].tolist(), e[a:b].tolist())] for lab, s, e in cm.labels]
        refs = [[(lab, x, y) for x, y in zip(s[a:b].tolist(), e[a:b].tolist())] for lab, s, e in cm.refs]
        out = []
        for k, (s, e) in enumerate(zip(starts, ends)):
            out.append(_Hit(s, e, float(t[base + s]), float(t[base + e]), ca.open_left, ca.open_right, scores[k], 1,
                            (_RowElements(self, a + k, base),), tuple(x[k] for x in labels),
                            tuple(x[k] for x in refs)))
        return out

    def page(self, rows: np.ndarray) -> "_ChainPage":
        """The columns of rows ``rows`` (a page), gathered now as arrays (``_ChainPage``):
        they hold no reference to this atom's matches, so a lazy page keeps only its rows."""
        return _ChainPage(self, rows)

    def results(self, rows: np.ndarray, motion_name) -> list[Result]:
        """The ``Result``s of rows ``rows`` (a page)."""
        return self.page(rows).results(motion_name)

    def documents(self, rows: np.ndarray, motion_name) -> list[dict]:
        """``[r.to_json() for r in self.results(rows, motion_name)]`` (see ``_ChainPage``)."""
        return self.page(rows).documents(motion_name)


class _PairHits:
    """The matches of an AND of two chain atoms open at both ends (``CompiledQuery._open_pair``)
    as arrays, one row per joined hit, sorted by motion, start and end: motion, start, end,
    t0, t1, score_sum (the two atoms' scores summed; 2 parts), the two atoms' rows ``i``, ``j``
    and their motions' keyframe offsets. ``hit(k)`` is row ``k``'s ``_Hit`` as ``_join`` makes
    it, ``found()`` every row's (what the general path returns)."""

    __slots__ = ("ch_a", "ch_b", "motion", "i", "j", "start", "end", "t0", "t1", "score_sum", "base_a", "base_b")

    def __init__(self, ch_a, ch_b, motion, i, j, start, end, t0, t1, score_sum, base_a, base_b):
        self.ch_a, self.ch_b, self.motion, self.i, self.j = ch_a, ch_b, motion, i, j
        self.start, self.end, self.t0, self.t1, self.score_sum = start, end, t0, t1, score_sum
        self.base_a, self.base_b = base_a, base_b

    def _labels(self, k: int) -> tuple:
        """Row ``k``'s labels: the first atom's, then the second's, as ``(label, start, end)``."""
        i, j = int(self.i[k]), int(self.j[k])
        return tuple((lab, int(a[i]), int(b[i])) for lab, a, b in self.ch_a.cm.labels) + tuple(
            (lab, int(a[j]), int(b[j])) for lab, a, b in self.ch_b.cm.labels)

    def hit(self, k: int) -> _Hit:
        return _Hit(int(self.start[k]), int(self.end[k]), float(self.t0[k]), float(self.t1[k]), True, True,
                    float(self.score_sum[k]), 2, (_RowElements(self.ch_a, int(self.i[k]), int(self.base_a[k])),
                                                  _RowElements(self.ch_b, int(self.j[k]), int(self.base_b[k]))),
                    self._labels(k), ())

    def found(self) -> list:
        """``[(motion id, _Hit)]`` of every row, in order."""
        ch_a, ch_b, cm_a, cm_b = self.ch_a, self.ch_b, self.ch_a.cm, self.ch_b.cm
        i, j = self.i, self.j
        labs = [list(zip([lab] * len(i), a[i].tolist(), b[i].tolist())) for lab, a, b in cm_a.labels]
        labs += [list(zip([lab] * len(j), a[j].tolist(), b[j].tolist())) for lab, a, b in cm_b.labels]
        labs = list(zip(*labs)) if labs else [()] * len(i)
        return [(m, _Hit(s, e, u, v, True, True, ssum, 2, (_RowElements(ch_a, x, ba), _RowElements(ch_b, y, bb)),
                         lb, ()))
                for m, x, y, s, e, u, v, ba, bb, ssum, lb in zip(
                    self.motion.tolist(), i.tolist(), j.tolist(), self.start.tolist(), self.end.tolist(),
                    self.t0.tolist(), self.t1.tolist(), self.base_a.tolist(), self.base_b.tolist(),
                    self.score_sum.tolist(), labs)]

    def __len__(self) -> int:
        return len(self.motion)


class _RowElements(_Lazy):
    """The elements of row ``i`` of a chain atom's matches (``_ChainHits.elements``), made
    when its result is reported."""

    __slots__ = ("ch", "i", "base")

    def __init__(self, ch: _ChainHits, i: int, base: int):
        self.ch, self.i, self.base = ch, i, base

    def expand(self) -> tuple:
        return self.ch.elements(self.i, self.base)


class _ChainPage:
    """What a page's rows of one chain atom report, gathered as arrays: motion ids ``[n]``,
    keyframes ``kf`` ``[2 + 2E, n]`` and their times, scores; ``results`` and ``documents``
    turn them into ``Result``s or their JSON documents.

    ``kf[2j]``, ``kf[2j + 1]``: the start and end keyframes of element ``j`` per row (``j`` 0:
    the whole match, then the chain's elements), times alike; -1 where an element is absent
    (an empty gap: left out). A chain's elements are in chain order, which is their order by
    start, so no sort is needed."""

    __slots__ = ("key", "paths", "mids", "kf", "times", "scores")

    def __init__(self, ch: _ChainHits, rows: np.ndarray):
        cm, top = ch.cm, str(ch.ca.index)
        self.key = ch.ca.key
        self.paths = [top] + [f"{top}.{p}" for p, _, _ in cm.elements]
        if cm.grid is not None or not cm.elements:  # every column in one compiled pass
            grid = cm.grid if cm.elements else (_NO_GRID, _NO_GRID)
            self.mids, self.kf, self.times = _page_columns(np.asarray(rows, dtype=np.int64), cm.motion, cm.start,
                                                           cm.end, grid[0], grid[1], ch.ra.offsets, ch.ra.times)
            self.scores = cm.score[rows]
            return
        mids = self.mids = cm.motion[rows]
        kf = self.kf = np.empty((2 + 2 * len(cm.elements), len(rows)), dtype=np.int64)
        kf[0], kf[1] = cm.start[rows], cm.end[rows]
        if cm.grid is not None and len(cm.elements):  # every element's row in one step
            kf[2::2], kf[3::2] = cm.grid[0][:, rows], cm.grid[1][:, rows]
        else:
            for j, (_, a, b) in enumerate(cm.elements, 1):
                kf[2 * j], kf[2 * j + 1] = a[rows], b[rows]
        self.times = ch.ra.times[ch.ra.offsets[mids] + np.maximum(kf, 0)]
        self.scores = cm.score[rows]

    def __len__(self) -> int:
        return len(self.mids)

    def _columns(self, rounded: bool = True) -> tuple:
        """(motion ids, keyframes, times, element present ``[E][n]`` or None where every
        element is present in every row (the common case, told from the keyframe lists),
        scores rounded) as lists (``rounded`` False: None for the scores, which the caller has)."""
        K = self.kf.tolist()
        starts = K[2::2]  # each element's start per row, -1 where it is absent
        there = None if not starts or min(map(min, starts)) >= 0 else [[x >= 0 for x in r] for r in starts]
        return (self.mids.tolist(), K, self.times.tolist(), there,
                [round(x, 6) for x in self.scores.tolist()] if rounded else None)

    def results(self, motion_name) -> list[Result]:
        """The rows' ``Result``s, in row order."""
        return list(starmap(make_result, self.fields(motion_name)))

    def fields(self, motion_name, path: Callable[[str], str] | None = None, scores: list | None = None) -> list[tuple]:
        """The rows' ``Result`` fields (``MotionBest.fields``), in row order, every element
        path ``p`` made ``path(p)`` (None: unchanged). Made an element (a column over the
        rows) at a time, as ``documents``: no indexing per row and element. ``scores``: the
        rows' scores already rounded as Results report them (``MotionBest.score``'s: 10
        Python ``round``s were a tenth of a page's fields), else rounded here."""
        if not len(self):
            return []
        key = self.key
        paths = self.paths if path is None else [path(p) for p in self.paths]
        mids, K, T, there, rounded = self._columns(scores is None)
        scores = rounded if scores is None else scores
        mk = make_element_match
        cols = [[mk(key, p, x, y, u, v) for x, y, u, v in zip(K[2 * j], K[2 * j + 1], T[2 * j], T[2 * j + 1])]
                for j, p in enumerate(paths)]
        if there is None:
            matches = list(zip(*cols))
        else:  # an element absent (an empty gap) in some row: left out there
            for col, ok in zip(cols[1:], there):
                col[:] = [c if o else None for c, o in zip(col, ok)]
            matches = [tuple([m for m in row if m is not None]) for row in zip(*cols)]
        return list(zip(mids, map(motion_name, mids), K[0], K[1], T[0], T[1], scores, matches))

    def documents(self, motion_name) -> list[dict]:
        """``[r.to_json() for r in self.results(motion_name)]``, made straight from the same
        columns (no ``Result`` or ``ElementMatch`` per row): a server's page, built an element
        (a column over the page's rows) at a time."""
        if not len(self):
            return []
        key, paths = self.key, self.paths
        mids, K, times, there, scores = self._columns()
        cols = [[{"key": key, "path": path, "start_keyframe": x, "end_keyframe": y, "start_time": u, "end_time": v}
                 for x, y, u, v in zip(K[2 * j], K[2 * j + 1], times[2 * j], times[2 * j + 1])]
                for j, path in enumerate(paths)]
        if there is not None:
            for col, ok in zip(cols[1:], there):
                col[:] = [c if o else None for c, o in zip(col, ok)]
            matches = [[m for m in row if m is not None] for row in zip(*cols)]
        else:
            matches = [list(row) for row in zip(*cols)]
        return [{"motion_id": mid, "motion": motion_name(mid), "start": {"keyframe": s0, "time": t0},
                 "end": {"keyframe": e0, "time": t1}, "score": sc, "matches": ms}
                for mid, s0, e0, t0, t1, sc, ms in zip(mids, K[0], K[1], times[0], times[1], scores, matches)]


#: a chain without elements: no element rows to gather
_NO_GRID = np.zeros((0, 0), dtype=np.int64)


@njit(cache=True, nogil=True)
def _page_columns(rows, motion, start, end, grid_s, grid_e, offsets, times):  # pragma: no cover (compiled)
    """``_ChainPage``'s columns of match rows ``rows`` in one pass: (motion ids ``[n]``, keyframes
    ``[2 + 2E, n]``: the match's start and end, then each element's (``grid_s``/``grid_e``
    ``[E, matches]``, -1 where absent), and their times ``[2 + 2E, n]``: ``times[offsets[motion]
    + max(keyframe, 0)]``), what the numpy gathers gave (ten of them, a few microseconds each,
    for a page of ten rows)."""
    n = len(rows)
    els = grid_s.shape[0]
    mids = np.empty(n, dtype=np.int64)
    kf = np.empty((2 + 2 * els, n), dtype=np.int64)
    tm = np.empty((2 + 2 * els, n))
    for k in range(n):
        r = rows[k]
        m = motion[r]
        mids[k] = m
        base = offsets[m]
        kf[0, k] = start[r]
        kf[1, k] = end[r]
        for j in range(els):
            kf[2 + 2 * j, k] = grid_s[j, r]
            kf[3 + 2 * j, k] = grid_e[j, r]
        for c in range(2 + 2 * els):
            tm[c, k] = times[base + max(kf[c, k], 0)]
    return mids, kf, tm


class _Motion:
    """Per-motion caches: key sequences and atom matches."""

    def __init__(self, source: MatchSource, mid: int, cand: dict, deadline: float | None, key_text=None,
                 chains: dict | None = None):
        self.source, self.mid, self.cand, self.deadline, self.key_text = source, mid, cand, deadline, key_text
        self.chains = chains or {}
        self._seq: dict[str, tuple] = {}
        self._hits: dict[int, list] = {}

    def sequence(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        if key not in self._seq:
            self._seq[key] = self.source.sequence(key, self.mid)
        return self._seq[key]

    def atom_hits(self, ca: CompiledAtomic) -> list[_Hit]:
        if id(ca) in self._hits:
            return self._hits[id(ca)]
        hits: list[_Hit] = []
        ch = self.chains.get(id(ca))
        if ch is not None:
            hits = self._hits[id(ca)] = ch.hits(self.mid) if self.mid in self.cand[id(ca)] else []
            return hits
        if self.mid in self.cand[id(ca)]:
            symbols, times = self.sequence(ca.key)
            text = None
            if self.key_text is not None:
                full, off = self.key_text(ca.key)
                text = full[off[self.mid]:off[self.mid + 1]]
                if ca.fast:  # (the oracle keeps the plain path: tests hold the two equal)
                    spans = ca.find_fast(text, deadline=self.deadline)
                    t = times.tolist() if spans else []
                    for s, e, score, starts in spans:
                        hits.append(_Hit(s, e, t[s], t[e], ca.open_left, ca.open_right, score, 1,
                                         (_Elements(ca, text, t, starts),), (), ()))
                    self._hits[id(ca)] = hits
                    return hits
            matches = ca.find(symbols, times, deadline=self.deadline, text=text)
            t = times.tolist() if matches else []  # Python floats, indexed many times below
            key, top = ca.key, str(ca.index)
            for m in matches:
                # ElementMatch fields as a plain tuple: the Result is built for its page only
                els = ((key, top, m.start, m.end, t[m.start], t[m.end]),)
                els += tuple((key, f"{top}.{p}", s, e, t[s], t[e]) for p, s, e in m.elements)
                hits.append(_Hit(m.start, m.end, t[m.start], t[m.end], ca.open_left,
                                 ca.open_right, m.score, 1, els, m.labels, m.refs))
        self._hits[id(ca)] = hits
        return hits

    def whole(self, e) -> _Hit:
        """The whole motion, for a NOT that holds in it."""
        key = ast.atoms(e)[0].key
        _, times = self.sequence(key)
        n = len(times)
        t1 = float(times[-1]) if n else 0.0
        return _Hit(0, max(n - 1, 0), float(times[0]) if n else 0.0, t1, False, False, 1.0, 1, (), (), ())
