"""Automatic key selection: which keys characterise a performance (the paper leaves it open).

A key is worth querying when, over the active part of the performance, its sequence *varies*
(several segments; a constant key matches nearly everything, unless the value it holds is
rare in the database: ``QueryParams.single_bits``), the variation is *lasting*
(segments of a single keyframe are sensor jitter and are not counted) and what it shows is
*rare in the database*. We score a key by the information its atom would carry under the
database's symbol frequencies (:class:`KeyStats`): the surprisal, in bits, of the *rarest*
segment of the window ``capture.querybuild`` would put into the atom -- a sequence of
segments is at most as frequent in the database as its rarest segment, and summing the
segments' surprisals (treating them as independent) over-rates cyclic keys such as the
gait's ``support: LF BF RF``, whose segments always follow one another. Keys are then picked
greedily, skipping keys that change at the same keyframes as one already picked (redundant
views of one movement), and a key joins after the first two only when it carries at least
``min_share`` of the best key's information: the fused search gives every atom the same
weight, so a weak atom dilutes a strong one (a walk to the right is its ``travel``; two gait
atoms that every walk matches drown it). Without statistics every segment counts one bit,
i.e. the keys that vary most win. ``motionkeys perform`` calls :func:`select_keys` when
``--keys`` is not given. The measured effect is in docs/quality.md.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from capture.keykernels import pick_packed, plan_packed, score_packed
from capture.querybuild import (
    _LIMB,
    STILL,
    QueryParams,
    active_span,
    pack_symbols,
    choose_window,
    drop_jitter,
    run_segments,
    single_is_rare,
)
from keys.alphabet import Alphabet
from keys.sequence import KeySequence, MotionKeys

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class KeyStats:
    """Symbol statistics of a database.

    counts: per key, int64 ``[alphabet size]`` keyframes holding each symbol over all motions.
    motions: number of motions counted.
    noise: per key, in [0, 1], how much sensor noise moves the key's value distribution
        (:func:`noise_sensitivity`); selection discounts a key by :func:`robustness`. Empty = unknown.
    keyframes: int64 ``[motions]`` keyframes per motion id (fused ranking discounts long
        motions, which contain every short pattern); None = unknown.
    """

    counts: dict[str, np.ndarray]
    motions: int
    noise: dict[str, float] = field(default_factory=dict)
    keyframes: np.ndarray | None = None

    @classmethod
    def from_motion_keys(cls, motion_keys: list[MotionKeys], alphabets: dict[str, Alphabet]) -> "KeyStats":
        """Count symbols of every key in ``alphabets`` over ``motion_keys``."""
        counts = {}
        for key, alphabet in alphabets.items():
            c = np.zeros(alphabet.size, dtype=np.int64)
            for mk in motion_keys:
                seq = mk.sequences.get(key)
                if seq is not None and len(seq):
                    c += np.bincount(np.clip(seq.symbols, 0, alphabet.size - 1), minlength=alphabet.size)
            counts[key] = c
        lengths = np.array([len(next(iter(mk.sequences.values()))) if mk.sequences else 0 for mk in motion_keys],
                           dtype=np.int64)
        return cls(counts, len(motion_keys), {}, lengths)

    def band_surprisal(self, key: str, low: int, high: int) -> float:
        """``-log2`` of the share of keyframes whose symbol lies in ``[low, high]`` (Laplace
        smoothed so an unseen band is rare, not infinitely so). Unknown key: 1 bit."""
        c = self.counts.get(key)
        if c is None or c.sum() == 0:
            return 1.0
        band = c[max(low, 0):high + 1]
        hit = band.sum() + len(band)  # one pseudo-count per symbol
        return float(-np.log2(max(hit, 1) / (c.sum() + len(c))))

    def band_surprisals(self, key: str, lows: np.ndarray, highs: np.ndarray) -> np.ndarray:
        """:meth:`band_surprisal` of many bands of one key at once (float64 ``[len(lows)]``; highs >= 0)."""
        lows = np.asarray(lows, dtype=np.int64)
        c = self.counts.get(key)
        if c is None or c.sum() == 0:
            return np.ones(len(lows))
        size = len(c)
        cum = np.concatenate(([0], np.cumsum(c)))
        lo = np.clip(lows, 0, size)
        hi = np.maximum(np.clip(np.asarray(highs, dtype=np.int64) + 1, 0, size), lo)  # slice ends
        hit = cum[hi] - cum[lo] + (hi - lo)  # one pseudo-count per symbol, as band_surprisal
        return -np.log2(np.maximum(hit, 1) / (cum[-1] + size))

    @cached_property
    def _memo(self) -> dict:
        """Tables derived from these statistics on first use (:meth:`centre_surprisals`, key
        selection's per-key constants): one fused search reads them for every key."""
        return {}

    def centre_surprisals(self, key: str, tolerance: int, size: int, *, clamp: bool = False,
                          one_by_one: bool = False) -> np.ndarray:
        """float64 ``[size]``, read-only: for each symbol ``c``, the surprisal of the band
        ``[max(c - tolerance, 0), c + tolerance]`` (with ``clamp``, its top at most ``size - 1``):
        that of a segment centred on ``c``. Computed as :meth:`band_surprisals` of all
        centres at once, or with ``one_by_one`` as :meth:`band_surprisal` of each (the two may
        differ in the last bit; each caller reads the table its plain version computed).
        Built once per key and kind."""
        memo_key = ("centre", key, int(tolerance), int(size), bool(clamp), bool(one_by_one))
        table = self._memo.get(memo_key)
        if table is None:
            c = np.arange(int(size), dtype=np.int64)
            lows = np.maximum(c - tolerance, 0)
            highs = np.minimum(c + tolerance, size - 1) if clamp else c + tolerance
            if one_by_one:
                table = np.array([self.band_surprisal(key, int(a), int(b)) for a, b in zip(lows, highs)],
                                 dtype=np.float64)
            else:
                table = self.band_surprisals(key, lows, highs)
            table.flags.writeable = False
            self._memo[memo_key] = table
        return table

    def to_json(self) -> dict:
        return {"motions": self.motions, "counts": {k: v.tolist() for k, v in self.counts.items()},
                "noise": dict(self.noise),
                "keyframes": None if self.keyframes is None else self.keyframes.tolist()}

    @classmethod
    def from_json(cls, d: dict) -> "KeyStats":
        kf = d.get("keyframes")
        return cls({k: np.asarray(v, dtype=np.int64) for k, v in d["counts"].items()}, int(d["motions"]),
                   {k: float(v) for k, v in d.get("noise", {}).items()},
                   None if kf is None else np.asarray(kf, dtype=np.int64))

    @classmethod
    def from_info(cls, info: dict) -> "KeyStats | None":
        """The statistics an index reports in ``info()["key_stats"]`` (``index.engine``), from
        ``Index.info()`` or the server's ``info`` reply (which nests it under ``"index"``).
        None when the index does not report them (an older server, the oracle)."""
        idx = info["index"] if isinstance(info.get("index"), dict) else info
        d = idx.get("key_stats")
        return None if not d else cls.from_json(d)

    def with_noise(self, noise: dict[str, float]) -> "KeyStats":
        return KeyStats(self.counts, self.motions, dict(noise), self.keyframes)


def noise_sensitivity(clean: list[dict[str, KeySequence]], noisy: list[dict[str, KeySequence]],
                      alphabets: dict[str, Alphabet]) -> dict[str, float]:
    """Per key, the mean total-variation distance (in [0, 1]) between the symbol distributions
    of the same motions extracted clean and through a (simulated) sensor. Label-free: it needs
    only the motions, e.g. a sample of the database replayed through ``capture.simulate``."""
    out = {}
    for key, alphabet in alphabets.items():
        d = []
        for a, b in zip(clean, noisy):
            if key in a and key in b and len(a[key]) and len(b[key]):
                ha = np.bincount(np.clip(a[key].symbols, 0, alphabet.size - 1), minlength=alphabet.size) / len(a[key])
                hb = np.bincount(np.clip(b[key].symbols, 0, alphabet.size - 1), minlength=alphabet.size) / len(b[key])
                d.append(0.5 * float(np.abs(ha - hb).sum()))
        if d:
            out[key] = float(np.mean(d))
    return out


def synthetic_noise(alphabets: dict[str, Alphabet], *, seed: int = 0) -> dict[str, float]:
    """:func:`noise_sensitivity` measured on the project's own synthetic motions (one per
    ``keys.synth.KINDS``), extracted clean and through the simulated sensor
    (``capture.simulate``, then ``capture.denoise`` as perform runs it), symbolised with
    ``alphabets`` (the index's). Label-free and deterministic; for an index that reports no noise sensitivity of its own (on Bandai it
    correlates 0.91 with the figure measured on the database's clips). About 2 s."""
    from capture.denoise import denoise
    from capture.simulate import simulate
    from keys.extract import extract
    from keys.registry import default_registry
    from keys.stream import StreamingExtractor
    from keys.synth import KINDS, generate

    registry = default_registry()
    clean, noisy = [], []
    for i, kind in enumerate(KINDS):
        motion = generate(kind, seed=seed)
        clean.append(extract(motion, registry, alphabets).sequences)
        track = simulate(motion, seed=seed * 1000 + i)
        # denoised as perform denoises the live skeleton (capture.denoise)
        world, conf = denoise(track.world_positions(), track.confidence)
        ex = StreamingExtractor(registry, alphabets, fps=30.0)
        for j in range(len(world)):
            ex.push(world[j], j / 30.0, conf[j])
        ex.finish()
        noisy.append(ex.sequences())
    return noise_sensitivity(clean, noisy, alphabets)


#: a key whose value distribution sensor noise moves by ``noise`` counts ``1 - NOISE_WEIGHT*noise``
#: (floored at 0). With the noise measured after perform's denoising (``capture.denoise``; smaller
#: figures than raw sensor frames) 3 measured best on Bandai: live fused 0.426 / 0.420 at 2, 0.447 /
#: 0.438 at 3, 0.440 / 0.433 at 4 (two noise seeds), offline 0.479 / 0.488 / 0.489 (docs/quality.md)
NOISE_WEIGHT = 3.0


def robustness(stats: "KeyStats | None", key: str) -> float:
    """Weight in [0, 1] of a key under sensor noise (1 = unaffected or unknown)."""
    if stats is None:
        return 1.0
    return max(0.0, 1.0 - NOISE_WEIGHT * stats.noise.get(key, 0.0))


@dataclass(frozen=True)
class KeyScore:
    """Why a key was (not) chosen: its information (bits) and segment count."""

    key: str
    bits: float
    segments: int


def divergence(counts: np.ndarray, symbols: np.ndarray) -> float:
    """Kullback-Leibler divergence (bits) of the performance's symbol distribution from the
    database's (both Laplace smoothed): how unusual the values this key takes are."""
    size = len(counts)
    perf = np.bincount(np.clip(symbols, 0, size - 1), minlength=size) + 0.5
    perf = perf / perf.sum()
    db = (counts + 0.5) / (counts.sum() + 0.5 * size)
    return float(np.sum(perf * np.log2(perf / db)))


#: keys are judged on segments lasting at least this many keyframes (one-keyframe segments are
#: jitter: a diagonal walk flickering between ``right`` and ``forward`` is a walk to the right)
SELECT_MIN_RUN = 2


def score_keys(sequences: dict[str, KeySequence], alphabets: dict[str, Alphabet], *,
               stats: KeyStats | None = None, params: QueryParams | None = None,
               method: str = "rarest", select_min_run: int = SELECT_MIN_RUN,
               span: tuple[int, int] | None = None) -> list[KeyScore]:
    """Score every key of the performance that has an alphabet, best first.

    method "rarest": surprisal of the rarest segment of the window the atom would hold (an
    upper bound on how often the atom's sequence occurs; the default); "bits": the summed
    surprisal of the window's segments (variation x rarity, segments taken as independent);
    "kl": divergence of the key's value distribution from the database's, times the segment
    count (capped at ``max_segments``). Without ``stats`` every method reduces to the
    segment count. Segments shorter than ``select_min_run`` keyframes are not counted; a key
    left with fewer than ``params.min_segments`` segments scores 0, except one left with a
    single segment whose value band is rare (at least ``params.single_bits`` bits, with
    ``stats``): it scores that surprisal, whatever the method. Each score is discounted
    by the key's :func:`robustness` under sensor noise. ``span``: the active span when the
    caller has it (:func:`capture.querybuild.active_span`). Compiled for "rarest" and "bits"
    (``capture.keykernels.score_packed``; equal to the plain loop, :func:`_score_keys_python`, by property test)."""
    p = params or QueryParams()
    if method not in ("rarest", "bits", "kl"):
        raise ValueError(f"unknown key scoring method {method!r} (rarest, bits, kl)")
    packed = pack_symbols(sequences)
    if span is None:
        span = active_span(sequences, p.stillness, packed=packed)
    got = _scores(sequences, alphabets, stats, p, method, select_min_run, span, packed)
    if got is None:
        return _score_keys_python(sequences, alphabets, stats=stats, params=p, method=method,
                                  select_min_run=select_min_run, span=span)
    names, order, bits, segments = got
    return [KeyScore(names[i], float(bits[i]), int(segments[i])) for i in order.tolist()]


def _score_keys_python(sequences: dict[str, KeySequence], alphabets: dict[str, Alphabet], *,
                       stats: KeyStats | None = None, params: QueryParams | None = None,
                       method: str = "rarest", select_min_run: int = SELECT_MIN_RUN,
                       span: tuple[int, int] | None = None) -> list[KeyScore]:
    """:func:`score_keys` as a plain loop over the keys: the "kl" method, symbols outside
    their alphabet, and the oracle the compiled scoring is tested against."""
    p = params or QueryParams()
    if method not in ("rarest", "bits", "kl"):
        raise ValueError(f"unknown key scoring method {method!r} (rarest, bits, kl)")
    first, last = span if span is not None else active_span(sequences, p.stillness)
    single = stats is not None and p.min_segments > 1 and np.isfinite(p.single_bits)  # one-segment keys can count
    out = []
    for key, seq in sequences.items():
        alphabet = alphabets.get(key)
        if alphabet is None:
            continue
        symbols = seq.symbols[first:last + 1]
        runs = 1 + int(np.count_nonzero(symbols[1:] != symbols[:-1])) if len(symbols) else 0
        if runs == 0 or (runs < p.min_segments and not single):  # never more segments than runs
            out.append(KeyScore(key, 0.0, runs))
            continue
        robust = robustness(stats, key)
        if robust <= 0.0:  # sensor noise moves it too much: it scores 0 whatever it shows (a third of the keys)
            out.append(KeyScore(key, 0.0, runs))
            continue
        tol = 0 if alphabet.names is not None else int(p.tolerance)
        # a key is judged on the segments that last (sensor jitter makes one-keyframe
        # segments, and a key that varies only by jitter characterises nothing)
        segs = drop_jitter(run_segments(symbols, tol), max(p.min_run, select_min_run), tol)
        if len(segs) < p.min_segments:
            # one lasting value band: worth its surprisal when rare (QueryParams.single_bits)
            bits = 0.0
            g = segs[0] if len(segs) == 1 else None
            if single and g is not None and g.length >= max(p.min_run, select_min_run):  # not jitter kept as a last resort
                bits = stats.band_surprisal(key, max(g.centre - tol, 0), g.centre + tol)
                bits = bits * robust if single_is_rare(bits, p, stats) else 0.0
            out.append(KeyScore(key, bits, len(segs)))
            continue
        if method == "kl" and stats is not None and key in stats.counts:
            kl = divergence(stats.counts[key], seq.symbols[first:last + 1])
            out.append(KeyScore(key, kl * min(len(segs), p.max_segments) * robust, len(segs)))
            continue
        if stats is None:
            bits = [1.0] * len(segs)
        else:
            centres = np.array([g.centre for g in segs], dtype=np.int64)
            bits = stats.band_surprisals(key, np.maximum(centres - tol, 0), centres + tol).tolist()
        a, b = choose_window(bits, p.max_segments)
        if stats is not None and method == "rarest":
            info = max(bits[a:b])
        else:
            info = float(sum(bits[a:b]))
        out.append(KeyScore(key, float(info) * robust, b - a))
    out.sort(key=lambda s: (-s.bits, s.key))
    return out


@dataclass(frozen=True)
class _SelectTable:
    """Key selection's per-key constants for one alphabet dict, statistics and tolerance,
    in the arrays the compiled scoring reads (built once per ``KeyStats``; a plain loop
    rebuilt them for every key of every performance).

    row: key -> row. tolerance: int64 ``[keys]`` (0 for categorical keys). robust: float64
    ``[keys]`` (:func:`robustness`). rank: int64 ``[keys]``, the key's place in name order
    (ties in score go to the name). bits, single_bits: float64, per key its
    ``KeyStats.centre_surprisals`` for a window's segments (all at once, as the plain loop
    computes them) and for a single band (one by one, likewise); ones without statistics;
    key ``r`` at ``[offsets[r]:offsets[r + 1]]``. For the compiled plan
    (``capture.keykernels.plan_packed``): plan_ints, int64 ``[keys, 5]``, per key its
    tolerance, rank, one-sided mirror (:func:`_mirror_rows`: mirror row, own row, still
    symbol); plan_tables, float64 ``[3, total]``: bits, single_bits and the atoms' segment
    rarities (``capture.querybuild._segment_rarities``' table)."""

    alphabets: dict
    row: dict[str, int]
    tolerance: np.ndarray
    robust: np.ndarray
    rank: np.ndarray
    offsets: np.ndarray
    bits: np.ndarray
    single_bits: np.ndarray
    plan_ints: np.ndarray
    plan_tables: np.ndarray
    rows_of: dict = field(default_factory=dict, compare=False, repr=False)

    def rows(self, names: tuple[str, ...]) -> np.ndarray:
        """int64 ``[len(names)]``: each name's row, -1 for a key without an alphabet; kept per
        sequence of names (a performer's extractor gives the same keys in the same order)."""
        got = self.rows_of.get(names)
        if got is None:
            got = self.rows_of[names] = np.array([self.row.get(k, -1) for k in names], dtype=np.int64)
            got.flags.writeable = False
            if len(self.rows_of) > 64:  # a few key orders at most; never grows without bound
                # (the table is shared by threads planning at once: another may have dropped
                # the same oldest entry, or be adding one)
                try:
                    self.rows_of.pop(next(iter(self.rows_of)), None)
                except (StopIteration, RuntimeError):
                    pass
        return got


def _select_table(alphabets: dict[str, Alphabet], stats: KeyStats | None, tolerance: int) -> _SelectTable:
    memo_key = ("select", id(alphabets), int(tolerance))
    if stats is not None:
        hit = stats._memo.get(memo_key)
        # the very dict it was built for, unchanged in size (an index's alphabets never change)
        if hit is not None and hit.alphabets is alphabets and len(hit.row) == len(alphabets):
            return hit
    keys = list(alphabets)
    tols = [0 if alphabets[k].names is not None else int(tolerance) for k in keys]
    sizes = [alphabets[k].size for k in keys]
    if stats is None:
        tables = singles = [np.ones(n) for n in sizes]
    else:
        tables = [stats.centre_surprisals(k, t, n) for k, t, n in zip(keys, tols, sizes)]
        singles = [stats.centre_surprisals(k, t, n, one_by_one=True) for k, t, n in zip(keys, tols, sizes)]
    offsets = np.zeros(len(keys) + 1, dtype=np.int64)
    np.cumsum(sizes, out=offsets[1:])
    rank = np.empty(len(keys), dtype=np.int64)
    rank[sorted(range(len(keys)), key=keys.__getitem__)] = np.arange(len(keys))
    if stats is None:
        atoms = tables
    else:
        atoms = [stats.centre_surprisals(k, t, n, clamp=True, one_by_one=True) for k, t, n in zip(keys, tols, sizes)]
    row = {k: i for i, k in enumerate(keys)}
    bits = np.concatenate(tables) if tables else np.zeros(0)
    single_bits = np.concatenate(singles) if singles else np.zeros(0)
    plan_ints = np.zeros((len(keys), 5), dtype=np.int64)
    plan_ints[:, 0] = tols
    plan_ints[:, 1] = rank
    plan_ints[:, 2:] = [_mirror_rows(k, alphabets, row) for k in keys] if keys else np.zeros((0, 3))
    plan_tables = np.stack([bits, single_bits, np.concatenate(atoms) if atoms else np.zeros(0)])
    table = _SelectTable(alphabets, row, np.asarray(tols, dtype=np.int64),
                         np.array([robustness(stats, k) for k in keys], dtype=np.float64), rank, offsets,
                         bits, single_bits, plan_ints, plan_tables)
    if stats is not None:
        stats._memo[memo_key] = table
    return table


def _mirror_rows(key: str, alphabets: dict[str, Alphabet], row: dict[str, int]) -> tuple[int, int, int]:
    """``(mirror row, own row, still symbol)`` of ``capture.querybuild.one_sided_mirror``'s test
    for ``key``, from its name and the alphabets alone: mirror row -1 where it can never hold
    (not a limb's key, no such mirror key, no still symbol), -2 where the plain test must
    decide (the own action key has no alphabet, yet a performance may hold it)."""
    _, _, rest = key.partition(".")
    side, _, part = rest.partition("_")
    limb = _LIMB.get(part.split(".")[0]) if side in ("left", "right") else None
    if limb is None:
        return -1, -1, -1
    other = "right" if side == "left" else "left"
    mirror, own = f"action.{other}_{limb}", f"action.{side}_{limb}"
    names = alphabets[mirror].names if mirror in alphabets else None
    if names is None or STILL not in names:
        return -1, -1, -1
    if own not in row:
        return -2, -1, -1
    return row[mirror], row[own], names.index(STILL)


def plan_keys(sequences: dict[str, KeySequence], alphabets: dict[str, Alphabet], *,
              stats: KeyStats | None = None, params: QueryParams | None = None, n_keys: int = 3,
              packed: tuple[np.ndarray, np.ndarray] | None = None):
    """``capture.querybuild.plan_performance``'s compiled half with automatic keys (one call of
    ``capture.keykernels.plan_packed``): :func:`select_keys` with its defaults over the active
    span, then per chosen key its atom's segments, window and one-sided mirror.

    Returns ``(names, planned, span)``: ``names`` the sequences' keys (dict order),
    ``planned`` the kernel's int64 rows (``plan_packed``), ``span`` the active span; None where
    only the step-by-step path applies (fewer than one key asked, no window, a symbol outside
    its table while scoring, or debug logging on: the plain path logs its choice)."""
    p = params or QueryParams()
    if n_keys < 1 or p.max_segments < 1 or log.isEnabledFor(logging.DEBUG):
        return None
    if packed is None:
        packed = pack_symbols(sequences)
    table = _select_table(alphabets, stats, p.tolerance)
    names = tuple(sequences)
    single = stats is not None and p.min_segments > 1 and math.isfinite(p.single_bits)
    symbols, offsets = packed
    planned, first, last, ok = plan_packed(
        symbols, offsets, table.rows(names), float(p.stillness), table.plan_ints, table.robust, table.plan_tables,
        table.offsets, int(p.min_segments), single, float(p.single_bits), SELECT_MIN_RUN, int(p.min_run),
        int(p.max_segments), stats is not None, True, int(n_keys), MAX_OVERLAP, MIN_SHARE, p.window == "typical",
        bool(p.one_sided))
    if not ok:
        return None
    return names, planned, (int(first), int(last))


def _scores(sequences: dict[str, KeySequence], alphabets: dict[str, Alphabet], stats: KeyStats | None,
            p: QueryParams, method: str, select_min_run: int, span: tuple[int, int],
            packed: tuple[np.ndarray, np.ndarray]):
    """:func:`score_keys` as arrays: ``(names, order, bits, segments)`` with ``names`` the
    sequences' keys (dict order), ``bits``/``segments`` per name (0 for a key without an
    alphabet), ``order`` the scored names' positions best first; None where only the plain
    loop applies ("kl", no window, a symbol outside its alphabet)."""
    if method not in ("rarest", "bits") or p.max_segments < 1:
        return None
    table = _select_table(alphabets, stats, p.tolerance)
    names = tuple(sequences)
    rows = table.rows(names)
    single = stats is not None and p.min_segments > 1 and bool(np.isfinite(p.single_bits))
    symbols, offsets = packed
    bits, segments, ok = score_packed(
        symbols, offsets, rows, span[0], span[1], table.tolerance, table.robust, table.offsets, table.bits,
        table.single_bits, int(p.min_segments), single, float(p.single_bits) if single else 0.0,
        max(int(p.min_run), int(select_min_run)), int(p.max_segments), stats is not None,
        method == "rarest")
    if not ok:
        return None
    scored = np.flatnonzero(rows >= 0)
    order = scored[np.lexsort((table.rank[rows[scored]], -bits[scored]))]
    return names, order, bits, segments


def _changes(seq: KeySequence, span: tuple[int, int]) -> np.ndarray:
    s = seq.symbols[span[0]:span[1] + 1]
    return (s[1:] != s[:-1]) if len(s) > 1 else np.zeros(0, dtype=bool)


#: keys after the first two join only with at least this share of the best key's information
MIN_SHARE = 0.7

#: a candidate whose symbol changes coincide with a chosen key's for more than this share is redundant
MAX_OVERLAP = 0.8


def select_keys(sequences: dict[str, KeySequence], alphabets: dict[str, Alphabet], *,
                stats: KeyStats | None = None, params: QueryParams | None = None,
                n_keys: int = 3, max_overlap: float = MAX_OVERLAP, method: str = "rarest",
                select_min_run: int = SELECT_MIN_RUN, min_share: float = MIN_SHARE,
                span: tuple[int, int] | None = None,
                packed: tuple[np.ndarray, np.ndarray] | None = None) -> list[str]:
    """Up to ``n_keys`` keys that characterise this performance, best first.

    Greedy on :func:`score_keys`; a candidate whose symbol changes coincide with those of a
    key already chosen for more than ``max_overlap`` of its changes (Jaccard) is skipped.
    Falls back to the best-scoring keys when fewer remain. The first two keys are always
    kept; a further key only when its score is at least ``min_share`` of the best one's (an
    atom the fused search averages in with the same weight must not dilute the others).
    When no key varies over lasting segments (a very short performance), every segment
    counts. Never returns a zero-score key unless every key scores zero (a still
    performance: then ``build_query`` reports it). ``span`` and ``packed``: the active span
    and :func:`capture.querybuild.pack_symbols` of ``sequences`` when the caller has them.
    Scoring and the redundancy test are compiled (``capture.keykernels.score_packed``, ``pick_packed``:
    a fused search's largest fixed cost was this, in Python); the plain version,
    :func:`_select_keys_python`, is what the property tests hold them to.
    """
    p = params or QueryParams()
    if packed is None:
        packed = pack_symbols(sequences)
    if span is None:
        span = active_span(sequences, p.stillness, packed=packed)
    got = _scores(sequences, alphabets, stats, p, method, select_min_run, span, packed) if n_keys >= 1 else None
    if got is not None and select_min_run > 1 and not (got[2] > 0).any():
        got = _scores(sequences, alphabets, stats, p, method, 1, span, packed)
    if got is None:
        return _select_keys_python(sequences, alphabets, stats=stats, params=p, n_keys=n_keys, max_overlap=max_overlap,
                                   method=method, select_min_run=select_min_run, min_share=min_share, span=span)
    names, order, bits, _ = got
    useful = order[bits[order] > 0]
    if not len(useful):
        useful = order[:n_keys]
    symbols, offsets = packed
    chosen = pick_packed(symbols, offsets, useful, span[0], span[1], n_keys, float(max_overlap)).tolist()
    for cand in useful.tolist():  # fill up when redundancy removed too many
        if len(chosen) == n_keys:
            break
        if cand not in chosen:
            chosen.append(cand)
    if chosen:
        best = bits[chosen[0]]
        chosen = chosen[:2] + [c for c in chosen[2:] if bits[c] >= min_share * best]
    if log.isEnabledFor(logging.DEBUG):
        log.debug("selected keys %s from %s", [names[c] for c in chosen],
                  [(names[i], round(float(bits[i]), 1)) for i in order[:8]])
    return [names[c] for c in chosen]


def _select_keys_python(sequences: dict[str, KeySequence], alphabets: dict[str, Alphabet], *,
                        stats: KeyStats | None = None, params: QueryParams | None = None,
                        n_keys: int = 3, max_overlap: float = MAX_OVERLAP, method: str = "rarest",
                        select_min_run: int = SELECT_MIN_RUN, min_share: float = MIN_SHARE,
                        span: tuple[int, int] | None = None) -> list[str]:
    """:func:`select_keys` as plain loops over :func:`_score_keys_python` (the "kl" method, odd
    input, and the oracle of the compiled path)."""
    p = params or QueryParams()
    if span is None:
        span = active_span(sequences, p.stillness)
    scores = _score_keys_python(sequences, alphabets, stats=stats, params=p, method=method, select_min_run=select_min_run,
                        span=span)
    if select_min_run > 1 and not any(s.bits > 0 for s in scores):
        scores = _score_keys_python(sequences, alphabets, stats=stats, params=p, method=method, select_min_run=1, span=span)
    useful = [s for s in scores if s.bits > 0] or scores[:n_keys]
    chosen: list[KeyScore] = []
    for cand in useful:
        if len(chosen) == n_keys:
            break
        c = _changes(sequences[cand.key], span)
        redundant = False
        for k in chosen:
            d = _changes(sequences[k.key], span)
            union = np.count_nonzero(c | d)
            if union and np.count_nonzero(c & d) / union > max_overlap:
                redundant = True
                break
        if not redundant:
            chosen.append(cand)
    for cand in useful:  # fill up when redundancy removed too many
        if len(chosen) == n_keys:
            break
        if cand not in chosen:
            chosen.append(cand)
    if chosen:
        best = chosen[0].bits
        chosen = chosen[:2] + [c for c in chosen[2:] if c.bits >= min_share * best]
    log.debug("selected keys %s from %s", [c.key for c in chosen], [(s.key, round(s.bits, 1)) for s in scores[:8]])
    return [c.key for c in chosen]
