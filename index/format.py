"""The on-disk index: a directory with ``manifest.json`` and ``.npy`` arrays (docs/index-format.md).

Writing goes into a temporary sibling directory that is renamed into place, so a reader sees
either the old index or the new one, never half of one. Reading checks the magic, the format
version and the shape and dtype of every array against the manifest, then memory-maps the
arrays (checksums are checked by ``verify``, which reads every byte).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from keys.alphabet import Alphabet
from keys.errors import MotionkeysError

from .suffix import KeySuffixIndex

MAGIC = "motionkeys-index"
#: the format this code writes and reads; bump it (and the changelog in docs/index-format.md)
#: on any change a reader could notice.
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
#: the arrays of one key, in KeySuffixIndex field order plus the keyframe symbols
KEY_ARRAYS = ("symbols", "text", "sa", "lcp", "sa_motion", "run_offsets", "counts", "run_len")
#: arrays shared by every key: motion boundaries and keyframe times/frames
SHARED_ARRAYS = ("offsets", "times", "frames")


class IndexFormatError(MotionkeysError):
    """An index directory that this code cannot read."""

    code = "bad_index"


@dataclass(frozen=True, eq=False)
class KeyArrays:
    """One key on disk: its alphabet, meaning, keyframe symbols and suffix index."""

    name: str
    meaning: str
    alphabet: Alphabet
    symbols: np.ndarray
    suffix: KeySuffixIndex


@dataclass(frozen=True, eq=False)
class IndexFiles:
    """A loaded index: the manifest and memory-mapped arrays.

    offsets int64 ``[M + 1]`` keyframe boundaries of the motions; times float64 ``[n]``
    keyframe times (s, from each motion's start); frames int32 ``[n]`` keyframe indices at
    the analysis rate; keys: name -> KeyArrays (``symbols`` ``[n]``, uint8 or uint16).
    """

    path: Path
    manifest: dict[str, Any]
    offsets: np.ndarray
    times: np.ndarray
    frames: np.ndarray
    keys: dict[str, KeyArrays]


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def _save(dirpath: Path, rel: str, array: np.ndarray, table: dict) -> None:
    array = np.ascontiguousarray(array)
    np.save(dirpath / rel, array, allow_pickle=False)
    table[rel] = {
        "dtype": array.dtype.str,
        "shape": list(array.shape),
        "bytes": (dirpath / rel).stat().st_size,
        "sha256": _sha256(dirpath / rel),
    }


def write_index(
    out: str | Path,
    *,
    motions: list[dict[str, Any]],
    offsets: np.ndarray,
    times: np.ndarray,
    frames: np.ndarray,
    keys: list[KeyArrays],
    build_info: dict[str, Any] | None = None,
    key_noise: dict[str, float] | None = None,
) -> Path:
    """Write an index directory at ``out`` atomically (replacing an older index there).

    motions: one dict per motion ``{name, source, duration, fps}``; the arrays as in
    ``IndexFiles``. key_noise: optional per-key sensor-noise sensitivity in [0, 1], written
    as the manifest's ``key_noise`` (omitted when None). Refuses to replace a directory that
    is not an index.
    """
    out = Path(out)
    if out.exists() and not (out / MANIFEST).is_file() and (not out.is_dir() or any(out.iterdir())):
        raise MotionkeysError(f"{out}: exists and is not a motionkeys index; refusing to replace it")
    if len(offsets) != len(motions) + 1:
        raise ValueError(f"{len(offsets)} offsets for {len(motions)} motions")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        table: dict[str, dict] = {}
        _save(tmp, "offsets.npy", np.asarray(offsets, dtype=np.int64), table)
        _save(tmp, "times.npy", np.asarray(times, dtype=np.float64), table)
        _save(tmp, "frames.npy", np.asarray(frames, dtype=np.int32), table)
        key_entries = []
        for i, k in enumerate(keys):
            prefix = f"key{i:03d}"
            arrays = {"symbols": k.symbols, "text": k.suffix.text, "sa": k.suffix.sa, "lcp": k.suffix.lcp,
                      "sa_motion": k.suffix.sa_motion, "run_offsets": k.suffix.run_offsets,
                      "counts": k.suffix.counts, "run_len": k.suffix.run_len}
            for name in KEY_ARRAYS:
                _save(tmp, f"{prefix}.{name}.npy", arrays[name], table)
            key_entries.append({
                "name": k.name,
                "meaning": k.meaning,
                "alphabet": k.alphabet.to_json(),
                "prefix": prefix,
                "runs": int(len(k.suffix.sa)),
                "bytes": sum(table[f"{prefix}.{a}.npy"]["bytes"] for a in KEY_ARRAYS),
            })
        manifest = {
            "magic": MAGIC,
            "format_version": FORMAT_VERSION,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "build": build_info or {},
            "keyframes": int(len(times)),
            "keys": key_entries,
            "motions": motions,
            "arrays": table,
        }
        if key_noise is not None:  # optional and additive: v1 readers ignore it
            manifest["key_noise"] = {k: round(float(v), 4) for k, v in key_noise.items()}
        with open(tmp / MANIFEST, "w") as f:
            json.dump(manifest, f, indent=1)
            f.write("\n")
        _swap_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _swap_into_place(tmp: Path, out: Path) -> None:
    """Rename ``tmp`` to ``out``; an old index at ``out`` is moved aside first, then removed
    (readers that memory-mapped it keep their open files)."""
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        os.replace(out, old)
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def read_manifest(path: str | Path) -> dict[str, Any]:
    """The manifest of the index at ``path``, after checking its magic and version."""
    path = Path(path)
    mf = path / MANIFEST
    if not mf.is_file():
        what = "does not exist" if not path.exists() else f"has no {MANIFEST}"
        raise IndexFormatError(f"{path}: not a motionkeys index ({what})")
    try:
        manifest = json.loads(mf.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise IndexFormatError(f"{mf}: unreadable manifest: {exc}") from None
    if not isinstance(manifest, dict) or manifest.get("magic") != MAGIC:
        found = manifest.get("magic") if isinstance(manifest, dict) else type(manifest).__name__
        raise IndexFormatError(f"{mf}: magic is {found!r}, want {MAGIC!r}")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise IndexFormatError(f"{path}: index is format v{version!r}, this motionkeys reads v{FORMAT_VERSION}")
    for field in ("keys", "motions", "arrays", "keyframes"):
        if field not in manifest:
            raise IndexFormatError(f"{mf}: manifest has no {field!r}")
    if not isinstance(manifest["keys"], list) or not isinstance(manifest["arrays"], dict):
        raise IndexFormatError(f"{mf}: 'keys' must be a list and 'arrays' an object")
    for i, entry in enumerate(manifest["keys"]):
        missing = [f for f in ("name", "prefix", "alphabet") if not isinstance(entry, dict) or f not in entry]
        if missing:
            raise IndexFormatError(f"{mf}: key entry {i} has no {', '.join(map(repr, missing))}")
        try:
            Alphabet.from_json(entry["alphabet"])
        except (KeyError, TypeError, ValueError) as exc:
            raise IndexFormatError(f"{mf}: key {entry['name']!r} has a bad alphabet: {exc}") from None
    noise = manifest.get("key_noise")  # optional (docs/index-format.md): per key, a number in [0, 1]
    if noise is not None and (not isinstance(noise, dict) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and 0.0 <= v <= 1.0 for v in noise.values())):
        raise IndexFormatError(f"{mf}: 'key_noise' must map key names to numbers in [0, 1]")
    return manifest


def _load(path: Path, rel: str, table: dict, mmap: bool) -> np.ndarray:
    entry = table.get(rel)
    if entry is None:
        raise IndexFormatError(f"{path}: manifest lists no array {rel} (a damaged index, or one made by "
                               "another build of motionkeys: rebuild it with `motionkeys index build`)")
    f = path / rel
    try:
        arr = np.load(f, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise IndexFormatError(f"{f}: unreadable array: {exc}") from None
    if arr.dtype.str != entry["dtype"] or list(arr.shape) != entry["shape"]:
        raise IndexFormatError(
            f"{f}: array is {arr.dtype.str}{list(arr.shape)}, manifest says {entry['dtype']}{entry['shape']}")
    return arr


def read_index(path: str | Path, *, mmap: bool = True) -> IndexFiles:
    """Open the index at ``path``: manifest checked, arrays memory-mapped (``mmap_mode='r'``)."""
    path = Path(path)
    manifest = read_manifest(path)
    table = manifest["arrays"]
    offsets, times, frames = (_load(path, f"{a}.npy", table, mmap) for a in SHARED_ARRAYS)
    if len(offsets) != len(manifest["motions"]) + 1 or len(times) != manifest["keyframes"]:
        raise IndexFormatError(f"{path}: {len(offsets) - 1} motion offsets and {len(times)} keyframes, "
                               f"manifest lists {len(manifest['motions'])} motions and {manifest['keyframes']}")
    keys = {}
    for entry in manifest["keys"]:
        arrays = {a: _load(path, f"{entry['prefix']}.{a}.npy", table, mmap) for a in KEY_ARRAYS}
        suffix = KeySuffixIndex(arrays["text"], arrays["sa"], arrays["lcp"], arrays["sa_motion"],
                                arrays["run_offsets"], arrays["counts"], arrays["run_len"])
        keys[entry["name"]] = KeyArrays(entry["name"], entry.get("meaning", ""), Alphabet.from_json(entry["alphabet"]),
                                        arrays["symbols"], suffix)
    return IndexFiles(path, manifest, offsets, times, frames, keys)


def verify_index(path: str | Path) -> list[str]:
    """Every problem found in the index at ``path`` (empty when it is sound): checksums of
    every array, then structure (boundaries, alphabets, suffix arrays). Raises
    IndexFormatError when ``path`` cannot be opened as an index at all."""
    path = Path(path)
    files = read_index(path)
    problems = []
    for rel, entry in files.manifest["arrays"].items():
        got = _sha256(path / rel)
        if got != entry["sha256"]:
            problems.append(f"{rel}: sha256 is {got[:16]}…, manifest says {entry['sha256'][:16]}…")
    n, m = len(files.times), len(files.offsets) - 1
    off = np.asarray(files.offsets)
    if m < 0 or off[0] != 0 or off[-1] != n or np.any(np.diff(off) < 0):
        problems.append(f"offsets.npy: not a non-decreasing 0..{n} boundary list")
    for name, k in files.keys.items():
        problems.extend(f"key {name}: {p}" for p in _check_key(k, n, m))
    return problems


def check_key_bounds(k: KeyArrays, m: int) -> str | None:
    """The cheap part of :func:`verify_index` for one key (a few passes of min/max over its
    arrays, ~10 ms per key at 350 h): every array the compiled query loops index with points
    inside what it indexes (suffix array into the text, suffix motions into the motions, run
    offsets, LCP and counts within bounds). The loops do not check bounds themselves, so a
    damaged array that passes this cannot make them read outside memory; one that fails it is
    refused before any query reads it. None when sound, else what is wrong."""
    s = k.suffix
    text_n, sa_n = len(s.text), len(s.sa)
    ro = np.asarray(s.run_offsets)
    if len(ro) != m + 1 or (m + 1 and (ro[0] != 0 or ro[-1] != text_n or np.any(np.diff(ro) < 0))):
        return f"run offsets are not a non-decreasing 0..{text_n} boundary list of {m} motions"
    if text_n != sa_n + m or len(s.sa_motion) != sa_n or len(s.lcp) != sa_n or len(s.run_len) != text_n:
        return f"{sa_n} suffixes, {len(s.sa_motion)} suffix motions, {len(s.lcp)} LCP entries, " \
               f"{len(s.run_len)} run lengths for a text of {text_n} and {m} motions"
    if sa_n:
        sa, sm, lcp = np.asarray(s.sa), np.asarray(s.sa_motion), np.asarray(s.lcp)
        if sa.min() < 0 or sa.max() >= text_n:
            return "suffix array points outside the key's text"
        if sm.min() < 0 or sm.max() >= m:
            return "suffix motions point outside the motion list"
        if lcp.min() < 0 or lcp.max() > text_n:
            return "LCP entries outside 0..text length"
    c = np.asarray(s.counts)
    if len(c) and (c[0] != 0 or c[-1] > sa_n or np.any(np.diff(c.astype(np.int64)) < 0)):
        return f"counts are not non-decreasing within 0..{sa_n}"
    return None


def _check_key(k: KeyArrays, n: int, m: int) -> list[str]:
    out = []
    s = k.suffix
    if len(k.symbols) != n:
        out.append(f"{len(k.symbols)} symbols for {n} keyframes")
    elif n and int(np.max(k.symbols)) >= k.alphabet.size:
        out.append(f"symbol {int(np.max(k.symbols))} outside the alphabet of {k.alphabet.size}")
    text = np.asarray(s.text)
    if len(s.run_offsets) != m + 1 or len(text) != len(s.sa) + m:
        out.append(f"{len(s.run_offsets) - 1} run motions and {len(text)} text for {m} motions, {len(s.sa)} runs")
        return out
    seps = np.flatnonzero(text == s.sep)
    if not np.array_equal(seps, np.asarray(s.run_offsets[1:]) - 1):
        out.append("separators are not at the motion ends")
    sa = np.asarray(s.sa)
    if len(sa):
        if sa.min() < 0 or sa.max() >= len(text) or np.any(text[sa] == s.sep) \
                or len(np.unique(sa)) != len(sa):
            out.append("suffix array is not a permutation of the run positions")
        else:
            first = text[sa]
            if np.any(np.diff(first.astype(np.int64)) < 0):
                out.append("suffix array is not sorted by first symbol")
            want = np.zeros(len(s.counts), dtype=np.int64)
            np.cumsum(np.bincount(first, minlength=len(s.counts) - 1)[: len(s.counts) - 1], out=want[1:])
            if not np.array_equal(want, s.counts):
                out.append("counts do not match the suffix array")
    if len(s.lcp) != len(sa):
        out.append(f"{len(s.lcp)} LCP entries for {len(sa)} suffixes")
    if len(s.run_len) != len(text) or (len(text) and np.any((np.asarray(s.run_len) == 0) != (text == s.sep))):
        out.append("run lengths are not one per run (0 exactly at the separators)")
    elif n and len(s.run_len) == len(text):
        rl = np.asarray(s.run_len)[text != s.sep].astype(np.int64)
        if rl.sum() > n or (rl.max() < 255 and rl.sum() != n):
            out.append(f"run lengths add up to {rl.sum()} keyframes, the index has {n}")
    if len(s.sa_motion) != len(sa):
        out.append(f"{len(s.sa_motion)} suffix motions for {len(sa)} suffixes")
    elif len(sa) and len(s.run_offsets) == m + 1 and not np.array_equal(
            np.asarray(s.sa_motion), np.searchsorted(np.asarray(s.run_offsets), sa, side="right") - 1):
        out.append("suffix motions do not match the suffix array")
    return out
