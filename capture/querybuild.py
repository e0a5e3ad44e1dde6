"""Turn a performance (its key sequences) into a query in the ``index.query`` language.

This is the ONE place where a performance becomes a query: ``motionkeys perform`` runs the
fused search (:func:`plan_performance` then :func:`search_atoms`, i.e. :func:`search_performance`)
and ``benchmarks/quality.py`` measures the same functions, so the figures in docs/quality.md
are what a user gets live. How and why is written down in docs/querybuild.md.

The steps, per selected key:

1. trim stillness at both ends (:func:`active_span`, over all keys of the performance),
2. cut the symbols into *segments*: maximal runs of keyframes whose values stay within a
   band of width ``2 * tolerance`` (:func:`segment_symbols`; categorical keys: plain runs),
3. drop segments shorter than ``min_run`` keyframes (sensor jitter) and merge what becomes
   adjacent,
4. keep at most ``max_segments`` segments: the window of consecutive segments whose values
   are rarest in the database (``stats``) or, without statistics, that varies most,
5. write each segment as a run ``(v~e)+`` (``NAME+`` for categorical keys) and the atom as
   ``key: seg seg ... ~k`` with ``k = floor(edits * segments)`` edits.

:func:`build_query` joins the atoms of the different keys into one text with ``OR``
(``combine="or"``), ``AND`` or the soft AND; the fused search sends each atom on its own and
fuses the results per motion (:func:`fuse_results`, from ``index.fuse``, where the server's
``fuse`` op runs it too), which measured best.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from capture.keykernels import offsets_of as _offsets_of
from capture.keykernels import packed_span as _packed_span
from capture.keykernels import segment_arrays
from capture.keykernels import typical_start as _typical_window
from index import fuse as _fuse
from index.fuse import LENGTH_ALPHA, fuse_results  # noqa: F401  (re-exported: the fusion lives in index.fuse)
from keys.alphabet import Alphabet
from keys.errors import MotionkeysError
from keys.sequence import KeySequence

if TYPE_CHECKING:  # pragma: no cover
    from capture.keyselect import KeyStats

log = logging.getLogger(__name__)

#: the query language's limit on ``~k`` (docs/query-language.md, "Limits")
MAX_EDITS = 5

#: the pattern every motion matches once, at its first keyframe, scoring 0.5 (two gap keyframes)
FALLBACK = "_* _@#0 _ _*"


@dataclass(frozen=True)
class Segment:
    """Consecutive keyframes ``start..end`` (inclusive) of one key whose symbols all lie in
    ``[low, high]``; ``rarity`` is filled in by :func:`build_atom` (bits, 0 = unknown)."""

    low: int
    high: int
    start: int
    end: int

    @property
    def length(self) -> int:
        return self.end - self.start + 1

    @property
    def centre(self) -> int:
        return (self.low + self.high) // 2


@dataclass(frozen=True)
class QueryParams:
    """How robust a built query is (see docs/querybuild.md).

    tolerance: symbols either side of a segment's centre that still match (numeric keys).
    edits: edit budget per segment (``~k``, ``k = floor(edits * n_segments)``); 0 = exact.
    min_run: segments shorter than this many keyframes are treated as jitter and dropped.
    max_segments: at most this many consecutive segments per key (the most characteristic).
    min_segments: a key with fewer segments after trimming says nothing; it is skipped,
        except for a single segment whose value is rare (``single_bits``).
    single_bits: a key that holds one value band over the whole active span still makes an
        atom (one run, ``key: v+``) when that band's surprisal in the database is at least
        this many bits (``KeyStats.band_surprisal``; needs statistics; ``inf`` = never): a
        rare value held throughout says as much as a rare segment in a sequence.
    stillness: a keyframe is still when fewer than this share of keys change symbol.
    one_sided: an atom on a limb's key (``closest.right_hand``, ``shape.left_leg``, ...) of a
        performance where that limb moves and the mirror limb is still throughout (its
        ``action.<limb>`` key) also asks the mirror limb to be still at a keyframe of the
        atom's middle segment:
        ``key: _* A+ B+ $one0 C+ _* AND action.left_arm: _* still+ @$one0 _*``
        (:func:`one_sided_mirror`): a wave of one hand is then not found in two-handed waves.
    combine: "or" (rank by atoms satisfied) or "and" (every atom must match).
    open_ends: wrap each atom in ``_* ... _*`` so that an AND only asks the atoms to match
        somewhere in the same motion, not over the same span (Eq. 19 with open ends).
    """

    tolerance: int = 1
    edits: float = 0.0
    min_run: int = 1
    max_segments: int = 6
    min_segments: int = 2
    single_bits: float = 4.0
    stillness: float = 0.05
    one_sided: bool = True
    combine: str = "or"
    window: str = "typical"
    open_ends: bool = False


def segment_symbols(symbols: np.ndarray, tolerance: int = 0) -> list[Segment]:
    """Greedy left-to-right segmentation of int ``symbols[n]`` into maximal bands of width
    ``2 * tolerance`` (tolerance 0: plain runs of equal symbols)."""
    s = np.asarray(symbols, dtype=np.int64)
    out: list[Segment] = []
    i, n = 0, len(s)
    width = 2 * max(int(tolerance), 0)
    while i < n:
        lo = hi = int(s[i])
        j = i + 1
        while j < n and max(hi, s[j]) - min(lo, s[j]) <= width:
            lo, hi = min(lo, int(s[j])), max(hi, int(s[j]))
            j += 1
        out.append(Segment(lo, hi, i, j - 1))
        i = j
    return out


def run_segments(symbols: np.ndarray, tolerance: int = 0) -> list[Segment]:
    """:func:`segment_symbols` computed over runs of equal symbols instead of
    keyframes (a repeated symbol never widens a band, so the greedy bands are the same): most
    keys hold each value for many keyframes, and key selection segments every key of every
    performance (this was a fifth of a fused search's time)."""
    s = np.asarray(symbols, dtype=np.int64)
    n = len(s)
    if n == 0:
        return []
    change = np.flatnonzero(s[1:] != s[:-1]) + 1
    if len(change) == 0:
        return [Segment(int(s[0]), int(s[0]), 0, n - 1)]
    starts = np.concatenate(([0], change))
    ends = np.concatenate((change - 1, [n - 1]))
    if tolerance <= 0:  # the runs are the segments
        return [Segment(v, v, a, b) for v, a, b in zip(s[starts].tolist(), starts.tolist(), ends.tolist())]
    return [Segment(g.low, g.high, int(starts[g.start]), int(ends[g.end])) for g in segment_symbols(s[starts], tolerance)]


def drop_jitter(segments: list[Segment], min_run: int, tolerance: int) -> list[Segment]:
    """Remove segments shorter than ``min_run`` keyframes (unless that would leave nothing)
    and merge neighbours that then fit one band of width ``2 * tolerance``."""
    if min_run <= 1 or not segments:
        return list(segments)
    kept = [g for g in segments if g.length >= min_run] or [max(segments, key=lambda g: g.length)]
    merged = [kept[0]]
    for g in kept[1:]:
        p = merged[-1]
        lo, hi = min(p.low, g.low), max(p.high, g.high)
        if hi - lo <= 2 * tolerance:
            merged[-1] = Segment(lo, hi, p.start, g.end)
        else:
            merged.append(g)
    return merged


def pack_symbols(sequences: dict[str, KeySequence]) -> tuple[np.ndarray, np.ndarray]:
    """Every key's symbols end to end, in the dict's order: ``(symbols, offsets)``, int16 (the
    sequences' own type) ``[total keyframes]`` and int64 ``[keys + 1]`` (key ``i`` is ``symbols[offsets[i]:offsets[i + 1]]``),
    the layout the compiled span and key selection loops read."""
    seqs = [q.symbols for q in sequences.values()]
    if not seqs:
        return np.zeros(0, dtype=np.int16), np.zeros(1, dtype=np.int64)
    return np.concatenate(seqs), _offsets_of(np.fromiter(map(len, seqs), np.int64, len(seqs)))


def active_span(sequences: dict[str, KeySequence], stillness: float = 0.05, *,
                packed: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[int, int]:
    """Keyframe span ``(first, last)`` (inclusive) of the performance once stillness at both
    ends is trimmed.

    A keyframe is *moving* when at least ``stillness`` of all keys (those with keyframes)
    change symbol at it, over the keyframes every key has; the span runs from the first
    moving keyframe minus one (the pose the motion starts from) to the last moving one.
    Works for any key registry because it only looks at symbol changes. ``packed``: the
    sequences' :func:`pack_symbols` when the caller has it. Compiled (a fused search's
    fixed cost); equal to the plain numpy version (property test)."""
    symbols, offsets = packed if packed is not None else pack_symbols(sequences)
    first, last = _packed_span(symbols, offsets, float(stillness))
    return int(first), int(last)


def _segment_rarity(key: str, seg: Segment, alphabet: Alphabet, tolerance: int,
                    stats: "KeyStats | None") -> float:
    """Surprisal (bits) of seeing this segment's band in the database; without statistics
    every segment counts one bit."""
    if stats is None:
        return 1.0
    lo = max(seg.centre - tolerance, 0)
    hi = min(seg.centre + tolerance, alphabet.size - 1)
    return stats.band_surprisal(key, lo, hi)


def _segment_rarities(key: str, low: np.ndarray, high: np.ndarray, alphabet: Alphabet, tolerance: int,
                      stats: "KeyStats | None") -> np.ndarray:
    """:func:`_segment_rarity` of each segment (bands ``low..high``), float64 ``[segments]``,
    read from the statistics' table per centre symbol (``KeyStats.centre_surprisals``, built
    once) instead of one count per segment."""
    if stats is None:
        return np.ones(len(low))
    table = stats.centre_surprisals(key, tolerance, alphabet.size, clamp=True, one_by_one=True)
    centres = (low + high) // 2
    if len(centres) and (centres.min() < 0 or centres.max() >= len(table)):  # symbols outside the alphabet
        return np.array([_segment_rarity(key, Segment(int(a), int(b), 0, 0), alphabet, tolerance, stats)
                         for a, b in zip(low, high)], dtype=np.float64)
    return table[centres]


def choose_window(scores: list[float], max_segments: int) -> tuple[int, int]:
    """Start and stop (exclusive) of the ``max_segments`` consecutive scores with the largest
    sum (the most characteristic part of a long performance); ties go to the earliest."""
    n = len(scores)
    if n <= max_segments:
        return 0, n
    c = np.concatenate([[0.0], np.cumsum(scores)])
    sums = c[max_segments:] - c[:-max_segments]
    start = int(np.argmax(sums))
    return start, start + max_segments


def typical_window(segments: list[Segment], scores: list[float], max_segments: int) -> tuple[int, int]:
    """Start and stop of the window of ``max_segments`` consecutive segments whose sequence of
    centres recurs most often in the performance (a gait cycle, a repeated wave): what the
    performance keeps doing, rather than a one-off moment. Ties go to the rarer window."""
    n = len(segments)
    if n <= max_segments:
        return 0, n
    centres = [g.centre for g in segments]
    grams = [tuple(centres[i:i + max_segments]) for i in range(n - max_segments + 1)]
    count: dict[tuple, int] = {}
    for g in grams:
        count[g] = count.get(g, 0) + 1
    c = np.concatenate([[0.0], np.cumsum(scores)])
    best = max(range(len(grams)), key=lambda i: (count[grams[i]], c[i + max_segments] - c[i], -i))
    return best, best + max_segments


def typical_window_arrays(centres: np.ndarray, scores: np.ndarray, max_segments: int) -> tuple[int, int]:
    """:func:`typical_window` over the segments' centres (int64 ``[n]``) and scores (float64
    ``[n]``), compiled."""
    n = len(centres)
    if n <= max_segments:
        return 0, n
    best = int(_typical_window(np.asarray(centres, dtype=np.int64), np.asarray(scores, dtype=np.float64),
                               int(max_segments)))
    return best, best + max_segments


def single_is_rare(bits: float, params: QueryParams, stats: "KeyStats | None") -> bool:
    """Whether a key holding one value band (of surprisal ``bits``) makes an atom on its own
    (``QueryParams.single_bits``; only with database statistics, which say what is rare)."""
    return stats is not None and params.min_segments > 1 and bits >= params.single_bits


def _format_band(low: int, high: int, alphabet: Alphabet, tolerance: int) -> str:
    """One segment's run: ``v+``, ``(lo..hi)+``, ``(c~t)+`` or categorical names."""
    names = alphabet.names
    if names is not None:
        # categorical: a band of several names is an alternation of those names (each
        # symbol's ``Alphabet.label``: its name, sliced out where the band lies in the names)
        inside = 0 <= low <= high < len(names)
        band = names[low:high + 1] if inside else [alphabet.label(v) for v in range(low, high + 1)]
        return (band[0] if len(band) == 1 else "(" + "|".join(band) + ")") + "+"
    if tolerance <= 0 or alphabet.size <= 1:
        return f"{low}+" if low == high else f"({low}..{high})+"
    return f"({(low + high) // 2}~{tolerance})+"


#: the limb a joint or segment name in a key belongs to (for :func:`one_sided_mirror`)
_LIMB = {"hand": "arm", "elbow": "arm", "shoulder": "arm", "arm": "arm",
         "foot": "leg", "knee": "leg", "hip": "leg", "leg": "leg"}

#: the symbol of an ``action.*`` key for a segment that does not move
STILL = "still"


def one_sided_mirror(key: str, sequences: dict[str, KeySequence], alphabets: dict[str, Alphabet],
                     span: tuple[int, int]) -> str | None:
    """The mirror limb's action key (``action.left_arm`` for ``closest.right_hand``) when,
    over ``span``, the key's own limb moves (its ``action.<side>_<limb>`` is not still
    throughout) and the mirror limb is still throughout; else None (not a limb's key, no
    such action keys, both or neither limb moving)."""
    _, _, rest = key.partition(".")
    side, _, part = rest.partition("_")
    limb = _LIMB.get(part.split(".")[0]) if side in ("left", "right") else None
    if limb is None:
        return None
    other = "right" if side == "left" else "left"
    mirror, own = f"action.{other}_{limb}", f"action.{side}_{limb}"
    if mirror not in sequences or own not in sequences or mirror not in alphabets:
        return None
    names = alphabets[mirror].names
    if names is None or STILL not in names:
        return None
    still = names.index(STILL)
    first, last = span
    m, o = sequences[mirror].symbols[first:last + 1], sequences[own].symbols[first:last + 1]
    if len(m) == 0 or not (m == still).all() or not (o != still).any():
        return None
    return mirror


def build_atom(key: str, sequence: KeySequence, alphabet: Alphabet, span: tuple[int, int],
               params: QueryParams, stats: "KeyStats | None" = None, *, still_mirror: str | None = None,
               label: str = "one0") -> str | None:
    """The atomic query text for one key, or None when the key says nothing here (too few
    segments). ``span`` is the active keyframe span from :func:`active_span`. With
    ``still_mirror`` (an ``action.*`` key, :func:`one_sided_mirror`), the atom also asks that
    key to be still at a keyframe of its middle segment (labelled ``$label``): both parts
    open-ended, joined by AND."""
    first, last = span
    symbols = sequence.symbols[first:last + 1]
    if len(symbols) == 0:
        return None
    tol = 0 if alphabet.names is not None else int(params.tolerance)

    low, high, _, _ = segment_arrays(symbols, tol, params.min_run)
    scores = _segment_rarities(key, low, high, alphabet, tol, stats)
    if len(low) < params.min_segments and not (len(low) == 1 and single_is_rare(scores[0], params, stats)):
        return None
    if params.window == "typical":
        start, stop = typical_window_arrays((low + high) // 2, scores, params.max_segments)
    else:
        start, stop = choose_window(scores, params.max_segments)
    return _atom_text(key, low[start:stop].tolist(), high[start:stop].tolist(), alphabet, tol, params,
                      still_mirror, label)


def _atom_text(key: str, lows: list[int], highs: list[int], alphabet: Alphabet, tol: int, params: QueryParams,
               still_mirror: str | None, label: str) -> str:
    """:func:`build_atom`'s text from its window's segments (their value bands
    ``lows[i]..highs[i]``; ``tol`` 0 for a categorical key)."""
    names = alphabet.names
    if names is not None:  # (a single name inside the names, most categorical segments: its name)
        n = len(names)
        runs = [names[lo] + "+" if lo == hi and 0 <= lo < n else _format_band(lo, hi, alphabet, tol)
                for lo, hi in zip(lows, highs)]
    elif tol > 0 and alphabet.size > 1:  # (a numeric key's band around its centre)
        runs = [f"({(lo + hi) // 2}~{tol})+" for lo, hi in zip(lows, highs)]
    else:
        runs = [_format_band(lo, hi, alphabet, tol) for lo, hi in zip(lows, highs)]
    if still_mirror is not None:
        runs[len(runs) // 2] += f" ${label}"
    body = " ".join(runs)
    # the language allows at most MAX_EDITS, and fewer than the pattern's minimum length
    k = min(int(math.floor(params.edits * len(runs))), MAX_EDITS, len(runs) - 1) if params.edits else 0
    if params.open_ends or params.combine == "soft" or still_mirror is not None:
        body = f"_* {body} _*"
    atom = f"{key}: {body}" + (f" ~{k}" if k > 0 else "")
    if still_mirror is not None:
        # open ends on both parts: the AND then asks only that they occur in the same motion
        # with the constraint between them, not over the same span (Eq. 19)
        atom += f" AND {still_mirror}: _* {STILL}+ @${label} _*"
    return atom


def build_query(
    sequences: dict[str, KeySequence],
    keys: list[str] | None,
    alphabets: dict[str, Alphabet],
    *,
    tolerance: int = 1,
    edits: float = 0.0,
    params: QueryParams | None = None,
    stats: "KeyStats | None" = None,
) -> str:
    """Query text (``index.query`` language) that finds motions performed like this one.

    sequences: the performance's key sequences (``MotionKeys.sequences`` or
        ``StreamingExtractor.sequences()``), all on the same keyframes.
    keys: the keys to query on; None = :func:`capture.keyselect.select_keys` chooses.
    alphabets: the index's alphabets (symbols must be in them).
    tolerance, edits: shortcuts for ``QueryParams.tolerance`` / ``.edits``; ``params`` wins
        when given. stats: database symbol statistics (``capture.keyselect.KeyStats``), used
        to pick the most characteristic window of a long performance (and by key selection).
    Raises MotionkeysError when no selected key yields a usable atom (e.g. a still performance).
    """
    p = params if params is not None else QueryParams(tolerance=tolerance, edits=edits)
    _, atoms = plan_performance(sequences, keys, alphabets, params=p, stats=stats)
    if p.combine == "soft":
        # each atom OR a fallback that every motion matches (at its first keyframe, all gap,
        # so it scores 0.5): the AND then never fails, and its score -- the mean over atoms --
        # counts how many atoms a motion really matches and how closely
        return " AND ".join(f"(({a}) OR ({a.split(':', 1)[0]}: {FALLBACK}))" for a in atoms)
    joiner = " AND " if p.combine == "and" else " OR "
    if len(atoms) == 1:
        return atoms[0]
    return joiner.join(f"({a})" for a in atoms)


def build_atoms(sequences: dict[str, KeySequence], keys: list[str], alphabets: dict[str, Alphabet], *,
                params: QueryParams | None = None, stats: "KeyStats | None" = None,
                span: tuple[int, int] | None = None) -> list[str]:
    """The atomic queries :func:`build_query` would combine, one per key that varies
    (``span``: the :func:`active_span` when the caller has it)."""
    p = params or QueryParams()
    if span is None:
        span = active_span(sequences, p.stillness)
    atoms = []
    for i, k in enumerate(keys):
        if k in sequences and k in alphabets:
            mirror = one_sided_mirror(k, sequences, alphabets, span) if p.one_sided else None
            atoms.append(build_atom(k, sequences[k], alphabets[k], span, p, stats, still_mirror=mirror,
                                    label=f"one{i}"))
    return [a for a in atoms if a is not None]


#: the fused search's default segment window (short pieces recur in more clips of the same
#: content; docs/quality.md)
FUSED_MAX_SEGMENTS = 3


def plan_performance(sequences: dict[str, KeySequence], keys: list[str] | None, alphabets: dict[str, Alphabet], *,
                     params: QueryParams | None = None, stats: "KeyStats | None" = None,
                     n_keys: int = 3) -> tuple[list[str], list[str]]:
    """``(keys, atoms)`` of the fused search: the keys (``keys``, or up to ``n_keys`` chosen by
    ``capture.keyselect.select_keys`` when None) and one atomic query per key that varies.
    Raises MotionkeysError when no key yields an atom (a still performance) or a key is missing.
    The active span is found once for key selection and every atom. With ``keys`` None the
    span, the selection and every chosen key's segments and window are one compiled call
    (``capture.keyselect.plan_keys``; Python only writes the texts), equal to the step-by-step
    :func:`_plan_performance` (property tests), which runs wherever the compiled plan does not
    apply."""
    p = params or QueryParams(max_segments=FUSED_MAX_SEGMENTS)
    packed = pack_symbols(sequences)
    if keys is None:
        from capture.keyselect import plan_keys  # local: keyselect imports this module

        planned = plan_keys(sequences, alphabets, stats=stats, params=p, n_keys=n_keys, packed=packed)
        if planned is not None:
            return _planned_atoms(sequences, alphabets, p, stats, *planned)
    return _plan_performance(sequences, keys, alphabets, p, stats, n_keys, packed)


def _plan_performance(sequences: dict[str, KeySequence], keys: list[str] | None, alphabets: dict[str, Alphabet],
                      p: QueryParams, stats: "KeyStats | None", n_keys: int,
                      packed: tuple[np.ndarray, np.ndarray]) -> tuple[list[str], list[str]]:
    """:func:`plan_performance` step by step (``select_keys``, then :func:`build_atoms`): given
    keys, and what the compiled plan cannot do; the oracle the compiled plan is tested against."""
    span = active_span(sequences, p.stillness, packed=packed)
    if keys is None:
        from capture.keyselect import select_keys  # local: keyselect imports this module

        keys = select_keys(sequences, alphabets, stats=stats, params=p, n_keys=n_keys, span=span, packed=packed)
    missing = [k for k in keys if k not in sequences or k not in alphabets]
    if missing:
        raise MotionkeysError(f"performance has no key(s) {', '.join(missing)} (known: {len(sequences)} keys)")
    atoms = build_atoms(sequences, keys, alphabets, params=p, stats=stats, span=span)
    if not atoms:
        _nothing_to_query(keys, span)
    return list(keys), atoms


def _nothing_to_query(keys: list[str], span: tuple[int, int]):
    raise MotionkeysError(f"the performance does not vary in any of the keys {', '.join(keys)}: nothing to "
                          f"query (keyframes {span[0]}..{span[1]})")


def _planned_atoms(sequences: dict[str, KeySequence], alphabets: dict[str, Alphabet], p: QueryParams,
                   stats: "KeyStats | None", names: tuple[str, ...], planned: np.ndarray,
                   span: tuple[int, int]) -> tuple[list[str], list[str]]:
    """``(keys, atoms)`` from the compiled plan (``capture.keyselect.plan_keys``: per chosen key
    its position in ``names``, whether it makes an atom, its window's value bands and its
    one-sided mirror), written as :func:`build_atom` writes them; a key the compiled plan
    left to the plain way (status 2) is built by :func:`build_atom` itself."""
    ms = p.max_segments
    keys, atoms = [], []
    for i, (pos, status, count, mirror, *bands) in enumerate(planned.tolist()):
        key = names[pos]
        keys.append(key)
        if status == 1:
            alphabet = alphabets[key]
            atoms.append(_atom_text(key, bands[:count], bands[ms:ms + count], alphabet,
                                    0 if alphabet.names is not None else int(p.tolerance), p,
                                    None if mirror < 0 else names[mirror], f"one{i}"))
        elif status == 2:
            still = one_sided_mirror(key, sequences, alphabets, span) if p.one_sided else None
            atom = build_atom(key, sequences[key], alphabets[key], span, p, stats, still_mirror=still, label=f"one{i}")
            if atom is not None:
                atoms.append(atom)
    if not atoms:
        _nothing_to_query(keys, span)
    return keys, atoms


def search_atoms(search, atoms: list[str], *, stats: "KeyStats | None" = None, limit: int = 100,
                 atom_limit: int = 10000):
    """Search each atom on its own (``search(text, limit) -> SearchPage``; a None page counts
    as no results) and fuse the lists per motion: ``index.fuse.search_atoms`` with the
    length discount of ``stats.keyframes`` (none without statistics). The fused
    ``SearchPage`` holds the best ``limit`` motions; its ``total`` counts every motion any atom
    matched and its ``elapsed_ms`` is the searcher's own time summed over atoms. The server's
    ``fuse`` op runs the same fusion where the data is (``index.fuse.fuse_search``)."""
    return _fuse.search_atoms(search, atoms, limit=limit, atom_limit=atom_limit,
                              keyframes=None if stats is None else stats.keyframes)


def search_performance(search, sequences: dict[str, KeySequence], keys: list[str] | None,
                       alphabets: dict[str, Alphabet], *, params: QueryParams | None = None,
                       stats: "KeyStats | None" = None, limit: int = 100, atom_limit: int = 10000):
    """Query by performance with per-motion fusion (see docs/querybuild.md, "Fused search");
    what ``motionkeys perform`` runs (``capture.perform.Performer``, in its two halves
    :func:`plan_performance` and :func:`search_atoms`, timed apart).

    search: ``search(text, limit) -> index.api.SearchPage`` (an Index, the oracle, or a
    server client's query). Each key's atom is searched on its own and the results fused by
    :func:`fuse_results`. Returns ``(query texts, SearchPage)``. The fused ranking measured
    better than any single query text the engine evaluates (docs/quality.md)."""
    _, atoms = plan_performance(sequences, keys, alphabets, params=params, stats=stats)
    return atoms, search_atoms(search, atoms, stats=stats, limit=limit, atom_limit=atom_limit)
