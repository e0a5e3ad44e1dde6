"""Build an index: key sequences in, an index directory out (see docs/index-format.md)."""
from __future__ import annotations

import logging
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from keys.alphabet import Alphabet
from keys.errors import MotionkeysError
from keys.sequence import MotionKeys

from .format import KeyArrays, write_index
from .suffix import build_key_index

log = logging.getLogger(__name__)


def build_index(
    motion_keys: Iterable[MotionKeys],
    alphabets: dict[str, Alphabet],
    out: str | Path,
    *,
    keys: Sequence[str] | None = None,
    meanings: dict[str, str] | None = None,
    build_info: dict[str, Any] | None = None,
    key_noise: dict[str, float] | None = None,
) -> Path:
    """Index ``keys`` (default: every key of ``alphabets``) of ``motion_keys`` into ``out``.

    Every motion must carry every indexed key, and all keys of a motion must share its
    keyframes (MotionKeys' contract); symbols must lie in the key's alphabet. Motion ids are
    the positions in ``motion_keys``. ``key_noise``: per key, its sensor-noise sensitivity in
    [0, 1] (``capture.noisestats``), stored in the manifest. Returns the index path.
    """
    motions = list(motion_keys)
    names = list(keys) if keys is not None else list(alphabets)
    unknown = [k for k in names if k not in alphabets]
    if unknown:
        raise MotionkeysError(f"no alphabet for key(s) {', '.join(unknown)}")
    if not names:
        raise MotionkeysError("no keys to index")
    t0 = time.monotonic()
    lengths = np.zeros(len(motions), dtype=np.int64)
    for i, mk in enumerate(motions):
        missing = [k for k in names if k not in mk.sequences]
        if missing:
            raise MotionkeysError(f"motion {i} ({mk.name}): no sequence for key(s) {', '.join(missing)}")
        ref = mk.sequences[names[0]]
        for k in names[1:]:
            if not np.array_equal(mk.sequences[k].frames, ref.frames):
                raise MotionkeysError(f"motion {i} ({mk.name}): key {k} has other keyframes than {names[0]}")
        lengths[i] = len(ref)
    offsets = np.r_[0, np.cumsum(lengths)].astype(np.int64)
    first = names[0]
    times = _concat([mk.sequences[first].times for mk in motions], np.float64)
    frames = _concat([mk.sequences[first].frames for mk in motions], np.int64)
    symbols = {k: _concat([mk.sequences[k].symbols for mk in motions], np.int16) for k in names}
    motion_table = [
        {"name": mk.name, "source": mk.source, "duration": float(mk.duration), "fps": float(mk.fps)}
        for mk in motions
    ]
    del motions
    return build_index_arrays(motion_table, offsets, times, frames, symbols, alphabets, out,
                              meanings=meanings, build_info=build_info, t0=t0, key_noise=key_noise)


def build_index_arrays(
    motions: list[dict[str, Any]],
    offsets: np.ndarray,
    times: np.ndarray,
    frames: np.ndarray,
    symbols: dict[str, np.ndarray],
    alphabets: dict[str, Alphabet],
    out: str | Path,
    *,
    meanings: dict[str, str] | None = None,
    build_info: dict[str, Any] | None = None,
    t0: float | None = None,
    key_noise: dict[str, float] | None = None,
) -> Path:
    """Index key sequences given as concatenated arrays (what ``build_index`` gathers).

    motions: ``{name, source, duration, fps}`` per motion; offsets int64 ``[M + 1]``;
    times float64 ``[n]``; frames int ``[n]``; symbols: key -> int ``[n]`` in its alphabet;
    key_noise: optional per-key noise sensitivity (only indexed keys are kept).
    """
    t0 = time.monotonic() if t0 is None else t0
    offsets = np.asarray(offsets, dtype=np.int64)
    if len(offsets) != len(motions) + 1 or offsets[0] != 0 or offsets[-1] != len(times) \
            or np.any(np.diff(offsets) < 0) or len(frames) != len(times):
        raise MotionkeysError(f"inconsistent arrays: {len(offsets)} offsets for {len(motions)} motions, "
                              f"{len(times)} times, {len(frames)} frames")
    frames = np.asarray(frames)
    if len(frames) and frames.max() > np.iinfo(np.int32).max:
        raise MotionkeysError(f"keyframe index {frames.max()} does not fit the index's int32 frames")
    key_arrays = []
    for k, syms in symbols.items():
        alphabet = alphabets[k]
        syms = np.asarray(syms)
        if len(syms) != len(times):
            raise MotionkeysError(f"key {k}: {len(syms)} symbols for {len(times)} keyframes")
        if len(syms) and (syms.min() < 0 or syms.max() >= alphabet.size):
            bad = int(np.flatnonzero((syms < 0) | (syms >= alphabet.size))[0])
            m = int(np.searchsorted(offsets, bad, side="right") - 1)
            raise MotionkeysError(f"motion {m} ({motions[m]['name']}), key {k}: symbol {int(syms[bad])} "
                                  f"outside the alphabet of {alphabet.size}")
        tk = time.monotonic()
        suffix = build_key_index(syms, offsets, alphabet.size)
        stored = syms.astype(suffix.text.dtype)
        key_arrays.append(KeyArrays(k, (meanings or {}).get(k, ""), alphabet, stored, suffix))
        log.debug("key %s: %d keyframes, %d runs, %.2f s", k, len(syms), len(suffix.sa), time.monotonic() - tk)
    info = {"seconds": round(time.monotonic() - t0, 3), **(build_info or {})}
    noise = None if key_noise is None else {k: v for k, v in key_noise.items() if k in symbols}
    path = write_index(out, motions=motions, offsets=offsets, times=times, frames=frames,
                       keys=key_arrays, build_info=info, key_noise=noise)
    log.info("index %s: %d motions, %d keys, %d keyframes in %.1f s", path, len(motions), len(key_arrays),
             len(times), time.monotonic() - t0)
    return path


def _concat(parts: list[np.ndarray], dtype) -> np.ndarray:
    return np.concatenate(parts).astype(dtype, copy=False) if parts else np.zeros(0, dtype=dtype)


# -- from motion files ------------------------------------------------------------------


def _values_of(path: str, mapping: str | None = None) -> tuple[str, Any, str | None]:
    """Worker: load one file and extract its continuous key values, once: they serve the
    vocabulary pass and, symbolised with its alphabets, the index.
    Returns (path, (frames loaded, name, extract_values(...)), None) or (path, None, why)."""
    from keys.extract import extract_values
    from keys.io import load_motion

    try:
        motion = load_motion(path, mapping)
        return path, (motion.num_frames, motion.name, extract_values(motion)), None
    except MotionkeysError as exc:
        return path, None, str(exc)


class _Progress:
    """Logs files done, frames seen and time left, at most every couple of seconds."""

    def __init__(self, what: str, total: int):
        self.what, self.total, self.done, self.frames = what, total, 0, 0
        self.t0 = self.last = time.monotonic()

    def step(self, frames: int = 0) -> None:
        self.done += 1
        self.frames += frames
        now = time.monotonic()
        if now - self.last >= 2.0 or self.done == self.total:
            self.last = now
            rate = self.done / max(now - self.t0, 1e-9)
            left = (self.total - self.done) / rate if rate else float("inf")
            log.info("%s: %d/%d files, %d frames, %.0f s elapsed, ~%.0f s left",
                        self.what, self.done, self.total, self.frames, now - self.t0, left)


def _run(fn, items: list, jobs: int, *extra):
    """Map ``fn(item, *extra)`` over items, in a process pool when jobs > 1, in order of completion."""
    if jobs <= 1 or len(items) <= 1:
        for it in items:
            yield fn(it, *extra)
        return
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(fn, it, *extra) for it in items]
        for f in futures:
            yield f.result()


def distinct_names(names: Sequence[str], paths: Sequence[str]) -> list[str]:
    """Motion names that tell files apart: a name that two or more files share (their stems:
    ``subject01/walk.bvh`` and ``subject02/walk.bvh``) gets as many of its file's parent folders
    as it takes for every file of that name to differ (``subject01/walk``, ``subject02/walk``);
    every other name stays as it is. Results show motion names, so without this two such
    files would look alike in every result list."""
    out = list(names)
    groups: dict[str, list[int]] = {}
    for i, n in enumerate(names):
        groups.setdefault(n, []).append(i)
    for name, idx in groups.items():
        if len(idx) < 2:
            continue
        parents = [Path(os.path.abspath(paths[i])).parent.parts for i in idx]
        for depth in range(1, max(map(len, parents)) + 1):
            cand = ["/".join(p[len(p) - min(depth, len(p)):] + (name,)) for p in parents]
            if len(set(cand)) == len(cand):
                break
        else:  # the same file named twice: number them in order
            cand = [f"{name}#{k}" for k in range(len(idx))]
        for i, c in zip(idx, cand):
            out[i] = c
    return out


def build_from_files(
    paths: Sequence[str | Path],
    out: str | Path,
    *,
    keys: Sequence[str] | str = "all",
    jobs: int | None = None,
    mapping: str | Path | None = None,
    noise: bool = True,
) -> tuple[Path, list[tuple[str, str]]]:
    """Load every motion file under ``paths``, build the database's alphabets (vocabulary
    pass), extract key sequences and index ``keys`` ("all" or names) into ``out``.

    Unreadable files are skipped with a warning; returns (index path, skipped [(file, why)]).
    ``mapping``: a rig mapping file (docs/rigs.md) applied to every file, for rigs the name
    heuristics do not know. ``noise``: also measure each key's sensor-noise sensitivity on a
    bounded, seeded sample of the files (``capture.noisestats``; at most 10 minutes of motion)
    and store it in the manifest (``key_noise``), so ``perform`` need not estimate it.
    """
    from keys.extract import motion_keys
    from keys.io import find_motion_files
    from keys.registry import default_registry
    from keys.vocabulary import build_alphabets

    files = [str(p) for p in find_motion_files(list(paths))]
    if not files:
        raise MotionkeysError(f"no motion files found in {', '.join(map(str, paths))}")
    registry = default_registry()
    if keys != "all":
        unknown = [k for k in keys if k not in registry]
        if unknown:
            raise MotionkeysError(f"unknown key(s) {', '.join(unknown)} (see `motionkeys keys list`)")
    jobs = max(1, jobs if jobs is not None else (os.cpu_count() or 1))
    skipped: list[tuple[str, str]] = []

    progress = _Progress("extracting keys", len(files))
    extracted: dict[str, tuple] = {}
    if mapping is not None:
        from keys.rig import load_mapping

        load_mapping(mapping)  # a bad mapping file fails here, once, not once per motion file
        mapping = str(mapping)
    for path, got, err in _run(_values_of, files, jobs, mapping):
        if err is not None:
            log.warning("skipping %s", err)
            skipped.append((path, err))
            progress.step()
            continue
        n_frames, name, values = got
        extracted[path] = (name, values)
        progress.step(n_frames)
    good = [f for f in files if f in extracted]
    if not good:
        raise MotionkeysError(f"none of the {len(files)} motion files could be read")
    alphabets = build_alphabets([extracted[f][1] for f in good], registry)
    motions = []
    names_of = dict(zip(good, distinct_names([extracted[f][0] for f in good], good)))
    for f in good:  # symbolising is cheap next to extraction: no second pass over the files
        _, (frames, times, values) = extracted.pop(f)
        motions.append(motion_keys(names_of[f], f, frames, times, values, alphabets))
    names = list(alphabets) if keys == "all" else list(keys)
    unknown = [k for k in names if k not in alphabets]
    if unknown:
        raise MotionkeysError(f"unknown key(s) {', '.join(unknown)}; known: {', '.join(alphabets)}")
    meanings = {k: _meaning(registry, k) for k in names}
    if skipped:
        log.warning("skipped %d of %d files", len(skipped), len(files))
    build_info: dict[str, Any] = {"files": len(files), "skipped": len(skipped)}
    key_noise = None
    if noise:
        from capture.noisestats import NoisePlan, database_noise

        tn, plan = time.monotonic(), NoisePlan()
        key_noise = database_noise(good, [mk.duration for mk in motions], {k: alphabets[k] for k in names},
                                   plan=plan, mapping=mapping,
                                   run=lambda fn, items, *extra: _run(fn, items, jobs, *extra)) or None
        build_info["noise"] = {"every": plan.every, "max_seconds": plan.max_seconds, "seed": plan.seed,
                               "seconds": round(time.monotonic() - tn, 3)}
        log.info("noise sensitivity of %d keys measured in %.1f s", len(key_noise or {}), time.monotonic() - tn)
    path = build_index(motions, alphabets, out, keys=names, meanings=meanings,
                       build_info=build_info, key_noise=key_noise)
    return path, skipped


def _meaning(registry: Any, key: str) -> str:
    """A key's one-line meaning from the registry ("" for a key it does not know)."""
    return registry[key].meaning if key in registry else ""
