"""Sensor-noise sensitivity of each key, measured on a database's own clips (at index build).

``motionkeys perform`` discounts keys that sensor noise moves (``capture.keyselect.robustness``).
How much noise moves a key depends on the database's motions and alphabets, so it is best
measured on them: a seeded sample of the database's clips is replayed through the simulated
sensor (``capture.simulate``: 30 Hz, camera frame, depth noise, spikes, occlusions), denoised
as ``perform`` denoises it (``capture.denoise``, ``NoisePlan.denoise``), and each key's symbol
distribution, clean against simulated, is compared
(``capture.keyselect.noise_sensitivity``: mean total-variation distance, in [0, 1]).
``index.build.build_from_files`` stores the result in the manifest as ``key_noise``
(docs/index-format.md); ``Index.key_stats()`` reports it as ``noise`` and ``perform`` then
skips its own start-up estimate on synthetic motions (``capture.keyselect.synthetic_noise``).

Why here and not in ``keys``: the measurement needs the simulated *capture device*, and the
``keys`` pipeline does not depend on ``capture``. ``index.build`` imports this module lazily,
only when it builds from motion files (the only place it has the motions themselves).

The cost is bounded: at most one clip in ``every`` and at most ``max_seconds`` of motion in
all (each clip cropped to ``clip_seconds``), chosen by a seeded permutation spread over the
whole database; the simulated clips are extracted in batch (``keys.extract``, with the
sensor's confidences), which gives the same keys as the streaming extractor ``perform`` runs.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from capture.denoise import DenoiseParams, denoise as denoise_pose
from keys.alphabet import Alphabet
from keys.errors import MotionkeysError
from keys.motion import Motion
from keys.sequence import KeySequence

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class NoisePlan:
    """How much of the database the measurement replays.

    every: at most one clip in ``every``.
    max_seconds: at most this much motion in all (seconds of the clips, after cropping).
    clip_seconds: each sampled clip is cropped to its first ``clip_seconds``.
    seed: the sample and every clip's simulated noise follow from it.
    denoise: the capture-side denoising ``perform`` applies before the extractor (``capture.denoise``;
        None = none): the measurement is of what reaches the extractor live.

    On Bandai (174 clips, 18 min) a quarter of the clips capped at 4 min gave live ``perform``
    mAP 0.313, 0.331 or 0.336 by seed, all clips 0.336, and this default (half, capped at
    10 min: 87 clips) 0.337 for both seeds tried; it costs about 1 s there (2 jobs), and the
    cap bounds it on any database (10 min of motion: a few seconds on one core).
    """

    every: int = 2
    max_seconds: float = 600.0
    clip_seconds: float = 30.0
    seed: int = 0
    denoise: DenoiseParams | None = DenoiseParams()


def choose_sample(durations: list[float], plan: NoisePlan = NoisePlan()) -> list[int]:
    """Indices (ascending) of the clips to replay: a seeded permutation of all clips, taken
    in order while fewer than ``ceil(n / every)`` are taken and the cropped durations stay
    within ``max_seconds`` (a clip that would overflow it is skipped, a shorter one may still
    fit). ``durations`` in seconds, one per clip."""
    n = len(durations)
    if n == 0:
        return []
    limit = max(1, math.ceil(n / max(plan.every, 1)))
    order = np.random.default_rng(plan.seed).permutation(n)
    chosen, used = [], 0.0
    for i in order:
        d = min(float(durations[i]), plan.clip_seconds)
        if d <= 0 or used + d > plan.max_seconds:
            continue
        chosen.append(int(i))
        used += d
        if len(chosen) == limit:
            break
    return sorted(chosen)


def crop(motion: Motion, seconds: float) -> Motion:
    """The motion's first ``seconds`` (the whole motion when it is shorter)."""
    n = max(1, int(round(seconds * motion.fps)))
    if motion.num_frames <= n:
        return motion
    conf = None if motion.confidence is None else motion.confidence[:n]
    return Motion(motion.positions[:n], motion.fps, motion.name, conf, dict(motion.source))


def clean_and_noisy(motion: Motion, alphabets: dict[str, Alphabet], seed: int,
                    registry=None, denoise: DenoiseParams | None = DenoiseParams()
                    ) -> tuple[dict[str, KeySequence], dict[str, KeySequence]]:
    """The motion's key sequences (``alphabets``' keys) extracted clean and as the simulated
    sensor sees it (``capture.simulate.simulate`` with ``seed``; world positions and
    confidences, denoised with ``denoise`` as perform does, extracted in batch)."""
    from capture.simulate import simulate
    from keys.extract import extract
    from keys.registry import default_registry

    registry = registry or default_registry()
    clean = extract(motion, registry, alphabets).sequences
    track = simulate(motion, seed=seed)
    world, conf = track.world_positions(), track.confidence
    if denoise is not None:
        world, conf = denoise_pose(world, conf, denoise)
    seen = Motion(world, track.fps, motion.name, conf)
    noisy = extract(seen, registry, alphabets).sequences
    return ({k: v for k, v in clean.items() if k in alphabets}, {k: v for k, v in noisy.items() if k in alphabets})


def _pair_of_file(item: tuple[int, str], mapping: str | None, alphabets: dict[str, Alphabet],
                  plan: NoisePlan) -> tuple[str, tuple | None, str | None]:
    """Worker: load one sampled file, crop it, extract it clean and simulated.
    Returns (path, (clean, noisy), None) or (path, None, why)."""
    from keys.io import load_motion

    i, path = item
    try:
        motion = crop(load_motion(path, mapping), plan.clip_seconds)
        return path, clean_and_noisy(motion, alphabets, plan.seed * 1_000_003 + i, denoise=plan.denoise), None
    except (MotionkeysError, ValueError) as exc:
        return path, None, str(exc)


def database_noise(files: list[str], durations: list[float], alphabets: dict[str, Alphabet], *,
                   plan: NoisePlan = NoisePlan(), mapping: str | None = None, run=None) -> dict[str, float]:
    """Per key of ``alphabets``, the noise sensitivity (``capture.keyselect.noise_sensitivity``)
    measured on a sample (:func:`choose_sample`) of the motion ``files`` (durations in
    seconds, one per file). ``run(fn, items, *extra)`` maps the worker (e.g. over a process
    pool; default: in this process). A sampled file that fails is left out with a warning;
    no file measured gives ``{}`` (readers then fall back to their own estimate)."""
    sample = choose_sample(durations, plan)
    items = [(i, files[i]) for i in sample]
    mapper = run or (lambda fn, its, *extra: (fn(it, *extra) for it in its))
    pairs = []
    for path, got, err in mapper(_pair_of_file, items, mapping, alphabets, plan):
        if err is not None:
            log.warning("noise sensitivity: leaving out %s: %s", path, err)
            continue
        pairs.append(got)
    return _measure(pairs, alphabets, plan)


def motions_noise(motions: list[Motion], alphabets: dict[str, Alphabet], *,
                  plan: NoisePlan = NoisePlan()) -> dict[str, float]:
    """:func:`database_noise` of motions already in memory (the same sample, crops and seeds
    for the same database in the same order, so the same figures)."""
    sample = choose_sample([m.duration for m in motions], plan)
    pairs = [clean_and_noisy(crop(motions[i], plan.clip_seconds), alphabets, plan.seed * 1_000_003 + i,
                             denoise=plan.denoise) for i in sample]
    return _measure(pairs, alphabets, plan)


def _measure(pairs: list[tuple[dict, dict]], alphabets: dict[str, Alphabet], plan: NoisePlan) -> dict[str, float]:
    from capture.keyselect import noise_sensitivity

    if not pairs:
        return {}
    log.info("noise sensitivity: %d clips replayed through the simulated sensor (seed %d)", len(pairs), plan.seed)
    return noise_sensitivity([c for c, _ in pairs], [n for _, n in pairs], alphabets)
