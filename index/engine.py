"""A loaded index that answers queries (``index.api.Searcher``).

The query package compiles a query into atoms (one key each) and evaluates it against a
``MatchSource``. Here the source proposes candidate motions from the per-key suffix indexes
(the motions that contain every factor of an atom) and hands the exact matcher the
memory-mapped key sequences of just those motions.
"""
from __future__ import annotations

import itertools
import json
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from keys.alphabet import Alphabet
from keys.errors import MotionkeysError

from .api import SearchPage
from .format import IndexFiles, IndexFormatError, check_key_bounds, read_index
from .query import QueryLimitError, ast, compile_query, prepared
from .query.chain import starts_from_index
from .query.sets import as_bitmap, intersect_hits
from .suffix import LEN_CAP, MAX_STATES, joined_rows, keep_members, occurrence_rows, runs_fitting, unique_ids
from .suffix import warm_up as suffix_warm_up

#: limits every query runs under (the server may pass a smaller time budget)
MAX_QUERY_CHARS = 4096
MAX_LIMIT = 10_000
DEFAULT_TIME_BUDGET_S = 2.0
#: compiled queries kept per index (a live client repeats its query as it refines it)
COMPILE_CACHE = 256
#: bytes of factor lookups kept per index (hits of frequent factors are large)
CANDIDATE_CACHE_BYTES = 64 << 20
#: a query of one chain atom on a key of at most this many run positions walks every
#: motion's runs instead of looking up candidates (which then cost more than they save: the
#: same bound as ``chain.ANCHOR_MIN_RUNS``, below which walking runs beats trie walks)
SCAN_ALL_RUNS = 4096
#: a cache's "no entry" (None is an entry: a factor found nearly everywhere)
_MISSING = object()


def _recent(cache: OrderedDict, key) -> None:
    """Mark ``key`` the most recently used entry of ``cache`` (least recently used first out),
    unless another thread has emptied the cache since it was read (``clear_caches``)."""
    try:
        cache.move_to_end(key)
    except KeyError:
        pass


def _evict(cache: OrderedDict) -> object | None:
    """Drop the least recently used entry of ``cache`` and return its value, or None when
    another thread has emptied the cache meanwhile (``clear_caches``)."""
    try:
        return cache.popitem(last=False)[1]
    except KeyError:
        return None


def _implied(factor, runs: list) -> bool:
    """True when a keyframe factor of one or two elements follows from a run factor: some
    run factor holds, at consecutive elements, subsets of its sets, and for two elements
    disjoint ones, so that they lie in two runs one after the other (``ranges`` lets one run
    take consecutive elements that share its value). The factor then constrains no run's
    length (no middle run, no run holding two of its keyframes): the last keyframe of the
    first run and the first of the next hold it wherever the run factor holds."""
    k = len(factor)
    if k > 2:
        return False
    return any(all(r[i + j] <= factor[j] for j in range(k)) and (k == 1 or not r[i] & r[i + 1])
               for r in runs for i in range(len(r) - k + 1))


#: what a query on a closed index (``Index.close``) is told
_CLOSED = "the index is closed (Index.close): open it again to query it"


class IndexSource:
    """``MatchSource`` over a loaded index (see index.query)."""

    def __init__(self, files: IndexFiles, max_states: int = MAX_STATES):
        self.files = files
        self.max_states = max_states
        self._names = [m["name"] for m in files.manifest["motions"]]
        self._all = np.arange(len(self._names), dtype=np.int64)
        self._cache: OrderedDict[tuple, np.ndarray | None] = OrderedDict()
        self._cache_bytes = 0
        self.stats = {"factor_lookups": 0, "sequences": 0}
        # plain ndarray views of the maps: slicing a np.memmap builds a memmap per slice
        self._offsets = np.asarray(files.offsets).tolist()
        self._offsets_array: np.ndarray | None = None  # (``run_arrays``' copy)
        self._times = np.asarray(files.times).view(np.ndarray)
        self._symbols = {k: np.asarray(ka.symbols).view(np.ndarray) for k, ka in files.keys.items()}
        self._texts: dict[str, tuple[str, list[int]]] = {}
        self._runs: dict[str, Any] = {}
        self._ranges: dict[str, OrderedDict] = {}  # per key: a factor's trie ranges, memoised
        self._sound: set[str] = set()  # keys whose arrays passed check_key_bounds

    def ensure_sound(self, key: str) -> None:
        """Check ``key``'s arrays once per process (``index.format.check_key_bounds``) before
        any compiled loop reads them: a damaged array is one clear IndexFormatError, never a
        read outside memory. ~10 ms per key at 350 h, paid on the key's first query (or warm)."""
        if key in self._sound:
            return
        ka = self.files.keys.get(key)
        if ka is not None:
            why = check_key_bounds(ka, len(self._offsets) - 1)
            if why is not None:
                raise IndexFormatError(f"{self.files.path}: key {key}: {why} (a damaged index: "
                                       f"`motionkeys index verify {self.files.path}` lists what is wrong)")
        self._sound.add(key)

    def clear_caches(self) -> None:
        """Forget every factor lookup and memoised trie range (``Index.clear_caches``)."""
        self._cache.clear()
        self._cache_bytes = 0
        # (snapshots: another thread's first query on a key may add to these meanwhile)
        for found in list(self._ranges.values()):
            found.clear()
        for ra in list(self._runs.values()):
            if ra.deep is not None:
                ra.deep.clear()  # (the deep anchors memoised per piece)

    def motion_ids(self) -> np.ndarray:
        return self._all

    def motion_name(self, motion_id: int) -> str:
        return self._names[int(motion_id)]

    def factor_hits(self, key: str, factor, runs: bool = False) -> np.ndarray | None:
        """Motion ids (unsorted, repeated) of every place where ``key`` can hold
        ``factor``, or the same as a bool bitmap over motions when they are many
        (``index.query.sets.as_bitmap``); None for "nearly everywhere" (see
        KeySuffixIndex.motion_hits).
        ``runs``: each element of the factor is a run (a run factor), not one keyframe."""
        ck = (key, tuple(factor), runs)
        hit = self._cache.get(ck, _MISSING)
        if hit is not _MISSING:
            _recent(self._cache, ck)
            return hit
        self.stats["factor_lookups"] += 1
        suffix = self.files.keys[key].suffix
        if runs:
            hits = suffix.motion_hits(suffix.ranges(factor, self.max_states))
        else:
            hits = suffix.keyframe_hits(factor, self.max_states)
        n = len(self._all)
        if hits is not None and len(hits) * 4 > n:
            # wide factors (tolerance and set elements) hit most motions many times over:
            # kept as a bitmap, a fraction of the size, that the next query intersects with
            # one AND instead of a pass over every hit
            hits = as_bitmap(hits, n)
        self._cache[ck] = hits
        self._cache_bytes += 0 if hits is None else hits.nbytes
        while self._cache_bytes > CANDIDATE_CACHE_BYTES and len(self._cache) > 1:
            old = _evict(self._cache)
            self._cache_bytes -= 0 if old is None else old.nbytes
        return hits

    def candidates(self, atom) -> np.ndarray:
        """A superset of the motions in which ``atom`` can match (sorted int64)."""
        return self.materialize(self.atom_hits(atom))

    def atom_hits(self, atom) -> list[np.ndarray]:
        """The motions where ``atom`` can match, as arrays of motion ids to intersect
        (unsorted, repeated); ``[]`` means every motion.

        An exact atom needs every factor (its run factors and the query's keyframe factors);
        an approximate one (``~k``) all factors of at least one of its ``factor_choices``,
        which becomes one array (the union over choices).
        """
        key = atom.key
        if key not in self.files.keys:
            raise MotionkeysError(f"key {key!r} is not in this index")
        choices = getattr(atom, "factor_choices", None) if getattr(atom, "edits", 0) else None
        if choices is not None:
            if not choices or any(not any(len(f) for f in c) for c in choices):
                return []
            per_choice = [self.materialize(self._hits(key, [f for f in c if len(f)])) for c in choices]
            if any(len(c) == len(self._all) for c in per_choice):
                return []
            return [unique_ids(np.concatenate(per_choice), len(self._all))]
        # (the compiled atom works both out in one walk; this module's functions of the same
        # names are the reference it is held to, tests/test_compile_fast.py)
        runs = list(atom.run_factors)
        # (runs of single values, as most atoms: the run factors imply every keyframe factor,
        # which then need not even be derived)
        keyframe_factors = [] if atom.runs_imply_factors else [
            tuple(f) for f in atom.factors if len(f) and not _implied(f, runs)]
        # a keyframe factor's hits are a subset of the same factor's run-level hits (the same
        # walk, then a check of run lengths): the run factor adds nothing
        kf = set(keyframe_factors)
        runs = [r for r in runs if tuple(r) not in kf]
        return self._hits(key, runs, runs=True) + self._hits(key, keyframe_factors)

    def _hits(self, key: str, factors: list, runs: bool = False) -> list[np.ndarray]:
        return [h for h in (self.factor_hits(key, f, runs) for f in dict.fromkeys(factors)) if h is not None]

    def materialize(self, hits: list[np.ndarray]) -> np.ndarray:
        """Sorted unique motion ids in every array of ``hits`` (``[]``: every motion):
        one counter per motion raised by each array in turn (``index.query.sets``)."""
        if not hits:
            return self._all
        return intersect_hits(hits, len(self._all))

    def key_text(self, key: str) -> tuple[str, list[int]]:
        """(every motion's keyframes of ``key`` encoded back to back as ``index.query``
        matches them, keyframe offsets ``[M + 1]``): motion ``m`` is
        ``text[offsets[m]:offsets[m + 1]]``. Built on first use (about 10 ms per 350 h key)
        and kept: a slice of it replaces encoding a motion's symbols per search."""
        hit = self._texts.get(key)
        if hit is None:
            from .query.regexgen import encode

            sym, size = self._symbols[key], self.files.keys[key].alphabet.size
            if sym.dtype == np.uint8 and size <= 256 and sym.flags.c_contiguous:
                # the same characters as ``encode``, decoded straight from the memory map
                # (one copy, the string itself, instead of three)
                text = str(memoryview(sym), "latin-1")
            else:
                text = encode(sym, size)
            hit = self._texts[key] = (text, self._offsets)
        return hit

    def run_arrays(self, key: str):
        """``index.query.chain.RunArrays`` of one key (built on first use and kept), with the
        key's suffix index as its anchors: the run positions where a factor of run sets
        starts. Its run values and run offsets are the suffix index's memory-mapped text and
        run offsets; only the run starts (int32, 4 bytes per run position: 12 MB for a 350 h
        key) are built, the running sum of the stored run lengths (one compiled pass, a few
        ms)."""
        ra = self._runs.get(key)
        if ra is not None:
            return ra
        from .query.chain import RunArrays, huge_empty
        from .query.deep import DeepAnchors

        if self._offsets_array is None:
            # the motions' keyframe offsets, which the chain kernels read at random places
            # (a row's motion start and end), copied once into 2 MB pages where granted
            # (``chain.huge_empty``; 1.6 MB at 350 h: one page instead of 400), as read-only
            # as the map (one compiled signature)
            src = np.asarray(self.files.offsets)
            copy = huge_empty(len(src), np.int64)
            copy[:] = src
            copy.flags.writeable = bool(src.flags.writeable)
            self._offsets_array = copy

        suffix = self.files.keys[key].suffix
        # the closures below hold no reference to ``self``: no cycle keeps a closed index
        # alive (``Index.warm`` freezes the heap, and the cyclic collector never sees it)
        stats, max_states = self.stats, self.max_states
        sa = np.asarray(suffix.sa).view(np.ndarray)
        sa_motion = np.asarray(suffix.sa_motion).view(np.ndarray)
        run_len = np.asarray(suffix.run_len).view(np.ndarray)
        found: OrderedDict[tuple, list] = self._ranges.setdefault(key, OrderedDict())

        def ranges(factor) -> list:
            f = tuple(factor)
            hit = found.get(f)
            if hit is not None:
                _recent(found, f)  # (least recently used first out)
            else:
                stats["factor_lookups"] += 1
                hit = found[f] = suffix.ranges(f, max_states)
                if len(found) > COMPILE_CACHE:
                    _evict(found)
            return hit

        def anchors(factor, mask: np.ndarray) -> np.ndarray:
            # int32 suffix positions as stored, kept where the suffix's motion is in ``mask``
            # (read in suffix order, next to the positions; the chain matcher's compiled walk
            # then touches only the kept ones)
            parts = [sa[a:b][mask[sa_motion[a:b]]] for a, b in ranges(factor)]
            if not parts:
                return np.zeros(0, dtype=np.int32)
            return parts[0] if len(parts) == 1 else np.concatenate(parts)

        def occurrences(factor, mask: np.ndarray | None = None, bounds=None) -> tuple[np.ndarray, np.ndarray]:
            # every suffix position of the factor and its motion, both as stored (suffix
            # order), kept where the motion is in ``mask`` when one is given; ``bounds``
            # (least, most keyframes per run): only those whose stored run lengths fit them
            # (one compiled pass over the ranges, reading one byte per run)
            rs = ranges(factor)
            if bounds is not None:
                parts = [runs_fitting(sa, run_len, sa_motion, a, b, bounds[0], bounds[1], LEN_CAP) for a, b in rs]
                pos = np.concatenate([x[0] for x in parts]) if parts else np.zeros(0, dtype=np.int64)
                mo = np.concatenate([x[1] for x in parts]) if parts else np.zeros(0, dtype=np.int64)
            elif len(rs) == 1:
                (a, b), = rs
                pos, mo = sa[a:b], sa_motion[a:b]
            else:
                pos = np.concatenate([sa[a:b] for a, b in rs] or [sa[:0]])
                mo = np.concatenate([sa_motion[a:b] for a, b in rs] or [sa_motion[:0]])
            if mask is not None:
                keep = mask[mo]
                pos, mo = pos[keep], mo[keep]
            return pos, mo

        no_ints, no_flags = np.zeros(0, dtype=np.int64), np.zeros(0, dtype=bool)

        def rows(factor, mask: np.ndarray | None, bounds, mark: np.ndarray | None, packed: bool) -> np.ndarray:
            # ``occurrences`` as ``suffix.occurrence_rows`` gives them: in one compiled pass
            rs = ranges(factor)
            lo = np.array([a for a, _ in rs], dtype=np.int64)
            hi = np.array([b for _, b in rs], dtype=np.int64)
            least, most = (no_ints, no_ints) if bounds is None else bounds
            return occurrence_rows(sa, run_len, sa_motion, lo, hi, least, most, LEN_CAP,
                                   no_flags if mask is None else mask, no_flags if mark is None else mark, packed)

        n_motions = len(self._offsets) - 1

        def joined(factors, bounds, order=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
            # several factors' occurrences in the motions holding all of them, in one
            # compiled call (``suffix.joined_rows``): each factor's ranges and run bounds,
            # listed rarest first unless ``order`` says otherwise (one array, sliced)
            lo, hi, rp, least, most, bp, sizes = [], [], [0], [], [], [0], []
            for f, b in zip(factors, bounds):
                rs = ranges(f)
                size = 0
                for a, z in rs:
                    lo.append(a)
                    hi.append(z)
                    size += z - a
                sizes.append(size)
                rp.append(len(lo))
                if b is not None:
                    least.extend(b[0].tolist())
                    most.extend(b[1].tolist())
                bp.append(len(least))
            if order is None:
                order = sorted(range(len(sizes)), key=sizes.__getitem__)
            parts = (lo, hi, rp, least, most, bp, order)
            flat = np.array([x for part in parts for x in part], dtype=np.int64)
            cut = list(itertools.accumulate(map(len, parts), initial=0))
            lo_a, hi_a, rp_a, least_a, most_a, bp_a, order_a = (flat[cut[i]:cut[i + 1]] for i in range(7))
            return joined_rows(sa, run_len, sa_motion, lo_a, hi_a, rp_a, least_a, most_a, bp_a, order_a, n_motions,
                               LEN_CAP)

        try:
            # the run text and run offsets are the suffix index's own (memory-mapped, shared
            # by every process); only the run starts are built here
            ra = RunArrays.from_symbols(
                self._symbols[key], self._offsets_array, self._times, self.files.keys[key].alphabet.size,
                text=np.asarray(suffix.text).view(np.ndarray),
                run_offsets=np.asarray(suffix.run_offsets).view(np.ndarray),
                run_len=np.asarray(suffix.run_len).view(np.ndarray),
                anchors=anchors, anchor_count=lambda factor: sum(b - a for a, b in ranges(factor)),
                occurrences=occurrences, occurrence_rows=rows,
                joined_rows=joined if sa.dtype == np.int32 else None,  # (an int64 one: the passes it had)
                deep=DeepAnchors(suffix))
        except ValueError as exc:
            raise MotionkeysError(f"key {key!r}: the index's run text does not match its symbols ({exc}); "
                                  "rebuild it") from None
        self._runs[key] = ra
        return ra

    def sequence(self, key: str, motion_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(symbols int16 ``[n]``, times float64 ``[n]``) of one motion and key."""
        self.stats["sequences"] += 1
        a, b = self._offsets[motion_id], self._offsets[motion_id + 1]
        return self._symbols[key][a:b].astype(np.int16), self._times[a:b]


class _Narrowed:
    """One query's view of an ``IndexSource``: each atom's candidates already cut down to
    the motions the whole query can match in (see ``query_candidates``)."""

    def __init__(self, source: IndexSource, cands: dict[int, np.ndarray]):
        self._source, self._cands = source, cands
        self.motion_ids, self.sequence, self.motion_name = source.motion_ids, source.sequence, source.motion_name
        self.key_text = source.key_text
        self.run_arrays = source.run_arrays

    def candidates(self, atom) -> np.ndarray | None:
        """The atom's candidates, or None: a chain atom to start from the suffix index's
        occurrences of its first piece (``chain.starts_from_index``) in every motion."""
        return self._cands[id(atom)]


def query_candidates(compiled, source: IndexSource) -> dict[int, np.ndarray | None]:
    """Candidates of every atom of ``compiled``, cut down to the motions the whole query can
    match in (AND: the intersection of its positive parts, OR: the union, NOT: anything).

    The evaluator only visits motions of that root set, and inside it an atom's membership
    is unchanged, so the results are the same. The root of an AND is computed once over all
    its atoms' factor hits (smallest first), and the atoms that defined it get it as is.
    """

    n = len(source.motion_ids())
    for a in compiled.atoms:
        source.ensure_sound(a.key)
    if isinstance(compiled.tree.expr, ast.Atom) and compiled.atoms[0].is_chain and \
            compiled.atoms[0].key in source.files.keys:
        a = compiled.atoms[0]
        ra = source.run_arrays(a.key)
        if len(ra.sym) <= SCAN_ALL_RUNS:
            # a small key (bandai1's 174 clips: 430-2,685 run positions per key): one compiled
            # pass over every motion's runs costs less than looking the atom's factors up (a
            # tolerance atom's wide sets: ~0.1 ms of trie walks there)
            return {id(a): source.motion_ids()}
        if starts_from_index(a.chain, ra):
            # one piece of single values: its matches start at the suffix index's
            # occurrences of that piece's runs, which are fewer and more precise than any
            # candidate motions (None: ``match_chain`` over every motion)
            return {id(a): None}
    lists = [source.atom_hits(a) for a in compiled.atoms]
    it = iter(range(len(lists)))
    defining: set[int] = set()  # atoms whose hits went straight into the root

    def walk(e, top: bool):  # -> list of hit arrays to intersect, or None for every motion
        if isinstance(e, ast.Atom):
            i = next(it)
            if top and lists[i]:
                defining.add(i)
            return lists[i] or None
        if isinstance(e, ast.Not):
            walk(e.arg, False)
            return None
        if isinstance(e, ast.And):
            out: list = []
            for a in e.args:
                s = walk(a, top and not isinstance(a, ast.Not))
                if s is not None and not isinstance(a, ast.Not):
                    out.extend(s)
            return out or None
        sets = [walk(a, False) for a in e.args]
        if any(s is None for s in sets):
            return None
        return [unique_ids(np.concatenate([source.materialize(s) for s in sets]), n)] if sets else None

    root_hits = walk(compiled.tree.expr, True)
    if root_hits is None:
        return {id(a): source.materialize(h) for a, h in zip(compiled.atoms, lists)}
    root = source.materialize(root_hits)
    out = {}
    for i, (a, hits) in enumerate(zip(compiled.atoms, lists)):
        c = root
        if i not in defining:
            for h in hits:
                c = keep_members(c, h, n)
        out[id(a)] = c
    return out


class Index:
    """A memory-mapped index on disk that answers queries. Immutable; reopen to see a rebuild."""

    def __init__(self, files: IndexFiles):
        self.files = files
        self.path = files.path
        self.alphabets: dict[str, Alphabet] = {k: ka.alphabet for k, ka in files.keys.items()}
        self.source = IndexSource(files)
        self._compiled: OrderedDict[str, Any] = OrderedDict()
        self._key_stats: dict[str, Any] | None = None

    # -- Searcher ---------------------------------------------------------------------
    def search(self, query: str | dict, *, limit: int = 100, offset: int = 0,
               time_budget_s: float | None = None) -> SearchPage:
        """Answer ``query`` (text or JSON tree): ranked results ``[offset, offset + limit)``.

        Raises QueryLimitError for a query too large or a page outside the limits, and
        QueryTimeout when the time budget (default 2 s) runs out.
        """
        t0 = time.perf_counter()
        compiled, deadline = self._start(query, limit, offset, time_budget_s)
        before = dict(self.source.stats)
        cands = query_candidates(compiled, self.source)
        # every match found and ranked now; the page's Result objects made when first read
        # (``SearchPage.lazy``: 0.3-0.5 ms for 100 results, which a caller reading only the
        # total, or a JSON reply (``search_json``), does not need)
        build, total = compiled.evaluate_page_lazy(_Narrowed(self.source, cands), offset=offset, limit=limit,
                                                   deadline=deadline)
        stats = {k: self.source.stats[k] - before[k] for k in before}
        # (a chain started from the index's occurrences has no candidate motions: counted 0)
        stats["candidates"] = int(sum(len(c) for c in cands.values() if c is not None))
        return SearchPage.lazy(build, total, offset, (time.perf_counter() - t0) * 1e3, stats)

    def search_json(self, query: str | dict, *, limit: int = 100, offset: int = 0,
                    time_budget_s: float | None = None) -> dict[str, Any]:
        """``search(...).to_json()`` (the same keys, order and values; ``elapsed_ms`` its own)
        without a ``Result`` per row where the page comes from match arrays (a query that is
        one chain atom): what a server replies with. The same limits and errors as ``search``."""
        t0 = time.perf_counter()
        compiled, deadline = self._start(query, limit, offset, time_budget_s)
        cands = query_candidates(compiled, self.source)
        results, total = compiled.evaluate_page_json(_Narrowed(self.source, cands), offset=offset, limit=limit,
                                                     deadline=deadline)
        return {"total": total, "offset": offset, "elapsed_ms": (time.perf_counter() - t0) * 1e3, "results": results}

    def _start(self, query: str | dict, limit: int, offset: int, time_budget_s: float | None):
        """A query's start (``search``, ``search_json``, ``motion_best``): the page checked
        against the limits, its deadline (a ``time.monotonic()`` value) set, the query compiled
        (through the cache, with its size limit); ``(compiled, deadline)``."""
        if self.source is None:
            raise MotionkeysError(_CLOSED)
        if not (0 <= limit <= MAX_LIMIT) or offset < 0:
            raise QueryLimitError(f"limit must be in 0..{MAX_LIMIT} and offset >= 0, got limit {limit}, offset {offset}")
        budget = DEFAULT_TIME_BUDGET_S if time_budget_s is None else float(time_budget_s)
        deadline = time.monotonic() + budget
        return self._compile(query), deadline

    def motion_best(self, query: str | dict, *, time_budget_s: float | None = None):
        """Each motion's best match of ``query`` as arrays (``index.query.evaluate.MotionBest``:
        what ``search`` would rank first per motion, without a Result per match): what the
        fused search (``index.fuse``) needs of an atom. The same limits and errors as ``search``.
        An atom of the shape perform writes, on a small key, takes the prepared path
        (:meth:`prepared_best`); anything else, and every error, the general one
        (:meth:`general_motion_best`): the same answer either way."""
        got = self.prepared_best(query, time_budget_s=time_budget_s)
        return got if got is not None else self.general_motion_best(query, time_budget_s=time_budget_s)

    def prepared_best(self, query: str | dict, *, time_budget_s: float | None = None):
        """:meth:`motion_best` of ``query`` by the prepared path (``index.query.prepared``: the
        atoms perform writes, ``key: E+ E+ E+``, on a key of at most ``SCAN_ALL_RUNS`` run
        positions, matched in one compiled call without the general compile), or None where
        the query is not such an atom (a JSON tree, a text past ``MAX_QUERY_CHARS``, any other
        shape, any value the alphabet lacks, a large key): then the general path answers,
        and raises every error."""
        if type(query) is not str or len(query) > MAX_QUERY_CHARS or self.source is None:
            return None  # (a closed index: the general path says so)
        budget = DEFAULT_TIME_BUDGET_S if time_budget_s is None else float(time_budget_s)
        return prepared.motion_best(query, self.alphabets, self.source, time.monotonic() + budget, SCAN_ALL_RUNS)

    def general_motion_best(self, query: str | dict, *, time_budget_s: float | None = None):
        """:meth:`motion_best` by the general path: the query compiled (through the cache),
        its candidates looked up and its atoms evaluated."""
        compiled, deadline = self._start(query, 0, 0, time_budget_s)
        cands = query_candidates(compiled, self.source)
        return compiled.motion_best(_Narrowed(self.source, cands), deadline=deadline)

    def _compile(self, query: str | dict):
        text = query if isinstance(query, str) else json.dumps(query, sort_keys=True)
        if len(text) > MAX_QUERY_CHARS:
            raise QueryLimitError(f"query is {len(text)} characters, the limit is {MAX_QUERY_CHARS}")
        hit = self._compiled.get(text)
        if hit is not None:
            _recent(self._compiled, text)
            return hit
        compiled = compile_query(query, self.alphabets)
        self._compiled[text] = compiled
        if len(self._compiled) > COMPILE_CACHE:
            _evict(self._compiled)
        return compiled

    def warm(self, keys=None, *, freeze: bool = True) -> float:
        """Build the per-key structures queries use on first touch (runs of every key for the
        chain matcher and its compiled loop, the encoded keys of the regular-expression path,
        the key statistics) and read one byte of every page of the memory-mapped arrays (a
        first lookup over a range of the suffix array otherwise waits on page faults, 10-20
        ms when the pages are not cached), so that the first query of a key does not pay for
        them; returns the seconds it took. A server calls this once after loading.

        What it costs (350 h, ``benchmarks/memory.py``): per key, the run starts (12 MB held
        by this process, ~5 ms; the run values are the shared memory map), the encoded text
        (1 byte per keyframe, 6.6 MB, ~4 ms), the page reads (~2 ms); once, the kernels'
        first load (~0.45 s, nearly all of it numba's own imports, scipy.linalg among them,
        the first time any compiled function runs) and the statistics. It also sets this
        process's malloc to keep the large temporaries queries free (``keep_freed_memory``).

        freeze: then move every object alive (the manifest's motion list, the motion names and
        offsets, numba's and the modules' objects) into the collector's permanent generation
        (``gc.freeze``): the cyclic collector's full passes, which a query's allocations
        trigger every few dozen queries, then no longer traverse them (at 350 h a full pass
        over a loaded index took 40 ms, a query's p99). The index is immutable, so nothing
        frozen here was going to become garbage while it is open.
        """
        import gc

        from .query import deep, sets, walk

        t0 = time.perf_counter()
        keep_freed_memory()
        # the compiled loops (loaded from numba's cache after the first time), for the array
        # types this index holds (read-only maps): each signature loaded costs a few ms
        kinds = {(ka.suffix.text.dtype.type, ka.symbols.dtype.type, bool(ka.suffix.text.flags.writeable))
                 for ka in self.files.keys.values()}
        walk.warm_up(kinds)
        sets.warm_up()
        suffix_warm_up({(dt, w) for dt, _, w in kinds})
        deep.warm_up({(dt, w) for dt, _, w in kinds})
        prepared.warm_up(kinds)
        for k in (self.files.keys if keys is None else keys):
            sx = self.files.keys[k].suffix
            for a in (sx.text, sx.sa, sx.lcp, sx.sa_motion, sx.run_len):
                _touch(a)
            self.source.ensure_sound(k)  # a damaged key refuses the index here, before any query
            sx.grams  # noqa: B018 - the two- and three-run factors' ranges (<1 ms per key; read once sound)
            self.source.run_arrays(k)
            self.source.key_text(k)
        _touch(self.files.times)
        self.key_stats()
        if freeze:
            # the young generations only: the old one holds the loaded index and the modules
            # (a full pass over a 350 h index is ~50 ms and found 30 unreachable objects)
            gc.collect(1)
            gc.freeze()
        return time.perf_counter() - t0

    def info(self) -> dict[str, Any]:
        """Motions, hours, keyframes, keys (alphabet size, runs, bytes) and total bytes."""
        m = self.files.manifest
        shared = sum(m["arrays"][f"{a}.npy"]["bytes"] for a in ("offsets", "times", "frames"))
        keys = [{"name": k["name"], "meaning": k.get("meaning", ""), "alphabet_size": Alphabet.from_json(k["alphabet"]).size,
                 "alphabet": k["alphabet"], "runs": k["runs"], "bytes": k["bytes"]} for k in m["keys"]]
        return {
            "path": str(self.path),
            "format_version": m["format_version"],
            "created": m.get("created"),
            "motions": len(m["motions"]),
            "hours": sum(x["duration"] for x in m["motions"]) / 3600.0,
            "keyframes": m["keyframes"],
            "keys": keys,
            "shared_bytes": shared,
            "bytes": shared + sum(k["bytes"] for k in keys),
            "key_stats": self.key_stats(),
        }

    def key_stats(self) -> dict[str, Any]:
        """Database symbol statistics for query building (``capture.keyselect.KeyStats``):
        per key, keyframes holding each symbol; keyframes per motion; the build's noise
        sensitivity per key when the index has one. Counted once, lazily,
        from the memory-mapped arrays (one compiled pass per key, ~10 ms at 350 h;
        none for a key whose run arrays are built: they counted them)."""
        if self._key_stats is None:
            f = self.files
            from .query.walk import symbol_counts

            runs = self.source._runs  # a key's run arrays counted its values while they were built
            counts = {k: (runs[k].counts if k in runs else
                          symbol_counts(np.asarray(ka.symbols).view(np.ndarray), ka.alphabet.size)).tolist()
                      for k, ka in f.keys.items()}
            self._key_stats = {"motions": len(f.offsets) - 1, "counts": counts,
                               "keyframes": np.diff(np.asarray(f.offsets)).tolist(),
                               # per key, sensor-noise sensitivity measured at build time
                               # (manifest "key_noise", optional; capture.keyselect.KeyStats)
                               "noise": dict(f.manifest.get("key_noise", {}))}
        return self._key_stats

    def motion_keys(self, motion_id: int):
        """The MotionKeys of one motion as indexed (for tests and ``keys dump``)."""
        from keys.sequence import KeySequence, MotionKeys

        f = self.files
        a, b = int(f.offsets[motion_id]), int(f.offsets[motion_id + 1])
        mt = f.manifest["motions"][motion_id]
        seqs = {k: KeySequence(k, np.asarray(f.frames[a:b]), np.asarray(f.times[a:b]), np.asarray(ka.symbols[a:b]))
                for k, ka in f.keys.items()}
        return MotionKeys(mt["name"], mt["duration"], mt["fps"], seqs, mt.get("source", ""))

    def clear_caches(self) -> None:
        """Forget compiled queries, factor lookups and memoised trie ranges: the next query
        runs as a fresh process's would after ``warm`` (benchmarks time cold queries so)."""
        self._compiled.clear()
        self.source.clear_caches()

    def close(self) -> None:
        """Drop the memory maps (the object must not be used afterwards)."""
        self._compiled.clear()
        if self.source is not None:  # what a query built per key, freed now by reference counts
            for d in (self.source._runs, self.source._texts, self.source._cache, self.source._ranges):
                d.clear()
        self.source = None  # type: ignore[assignment]
        self.files = None  # type: ignore[assignment]

    def __enter__(self) -> "Index":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


#: glibc's malloc: requests below this (glibc's own dynamic maximum) are served from the
#: heap, and freed memory goes back to the kernel only when more than the trim threshold of
#: it lies at the top of the heap (a large query's temporaries are ~70-100 MB at 350 h)
MALLOC_MMAP_THRESHOLD = 32 << 20
MALLOC_TRIM_THRESHOLD = 256 << 20


def keep_freed_memory() -> bool:
    """Let this process's malloc keep the large temporaries a query frees for the next one
    (``mallopt``: mmap threshold 32 MB, trim threshold 256 MB) instead of mapping fresh pages
    from the kernel for each (page faults, zeroed pages). The per-key run arrays built before
    left hundreds of MB of freed temporaries in the heap, which queries reused by accident;
    without them and this, a 350 h tolerance query with 85,000 matches took 17,700 page
    faults and 69-73 ms instead of 47-50. The worker then holds its largest query's
    temporaries after it. Returns False where there is no glibc ``mallopt``."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    return bool(mallopt(M_MMAP_THRESHOLD, MALLOC_MMAP_THRESHOLD)) and bool(mallopt(M_TRIM_THRESHOLD, MALLOC_TRIM_THRESHOLD))


def _touch(a: np.ndarray) -> None:
    """Read one byte of every 4 KiB page of ``a`` (a memory map): the pages are then in
    memory and mapped, before any query needs them."""
    b = np.asarray(a).view(np.ndarray).reshape(-1).view(np.uint8)
    int(b[::4096].sum())


def open_index(path: str | Path) -> Index:
    """Open the index directory at ``path`` (memory-mapped; see docs/index-format.md)."""
    return Index(read_index(Path(path)))
