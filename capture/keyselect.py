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
from dataclasses import dataclass, field

import numpy as np

from capture.querybuild import (
    QueryParams,
    Segment,
    active_span,
    choose_window,
    drop_jitter,
    segment_symbols,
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


def run_segments(symbols: np.ndarray, tolerance: int = 0) -> list[Segment]:
    """``capture.querybuild.segment_symbols`` computed over runs of equal symbols instead of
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
    caller has it (:func:`capture.querybuild.active_span`)."""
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


def _changes(seq: KeySequence, span: tuple[int, int]) -> np.ndarray:
    s = seq.symbols[span[0]:span[1] + 1]
    return (s[1:] != s[:-1]) if len(s) > 1 else np.zeros(0, dtype=bool)


#: keys after the first two join only with at least this share of the best key's information
MIN_SHARE = 0.7


def select_keys(sequences: dict[str, KeySequence], alphabets: dict[str, Alphabet], *,
                stats: KeyStats | None = None, params: QueryParams | None = None,
                n_keys: int = 3, max_overlap: float = 0.8, method: str = "rarest",
                select_min_run: int = SELECT_MIN_RUN, min_share: float = MIN_SHARE) -> list[str]:
    """Up to ``n_keys`` keys that characterise this performance, best first.

    Greedy on :func:`score_keys`; a candidate whose symbol changes coincide with those of a
    key already chosen for more than ``max_overlap`` of its changes (Jaccard) is skipped.
    Falls back to the best-scoring keys when fewer remain. The first two keys are always
    kept; a further key only when its score is at least ``min_share`` of the best one's (an
    atom the fused search averages in with the same weight must not dilute the others).
    When no key varies over lasting segments (a very short performance), every segment
    counts. Never returns a zero-score key unless every key scores zero (a still
    performance: then ``build_query`` reports it).
    """
    p = params or QueryParams()
    span = active_span(sequences, p.stillness)
    scores = score_keys(sequences, alphabets, stats=stats, params=p, method=method, select_min_run=select_min_run,
                        span=span)
    if select_min_run > 1 and not any(s.bits > 0 for s in scores):
        scores = score_keys(sequences, alphabets, stats=stats, params=p, method=method, select_min_run=1, span=span)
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
