"""Capture-side denoising of a live skeleton, before the key extractor (docs/perform.md).

A depth sensor's skeleton differs from a mocap clip in two ways that move motion keys
(measured on Bandai clips through the simulated sensor, ``capture.simulate``; docs/quality.md):

* **occlusion**: an end effector's confidence drops to 0 for a few frames and the joint is
  lost. The extractor holds a lost joint at its last valid position, so a walking foot
  stands still for up to 0.4 s: support, travel and the limbs' keys change. This cost the
  most (Bandai live mAP 0.43 without occlusions, 0.26 with them alone).
* **jitter and spikes**: millimetre noise growing with depth and one-frame jumps, which the
  extractor's own short smoothing (``keys.resample.smooth``, 9 frames) leaves in the
  derivative-based keys (effort: weight, time, flow).

:class:`PoseDenoiser` is a stage with a fixed delay between the frame cleaner and the
streaming extractor, in two steps per joint:

1. **gap interpolation**: a joint below ``keys.resample.MIN_CONFIDENCE`` (or not finite) is
   drawn on the line between its last valid position and its next valid one, when the next
   one comes within ``max_gap_frames``; such a joint gets confidence ``FILLED_CONFIDENCE``.
   A longer gap is held at the last valid position with its own (low) confidence, which is
   what the extractor does anyway; a joint not seen yet takes its first valid position
   (as ``keys.resample.fill_missing`` does), and one never seen stays NaN with confidence 0.
2. **smoothing**: a centred Savitzky-Golay filter (``window`` frames, polynomial ``order``;
   zero-phase, so the joints keep their timing relative to each other) over the filled
   positions, the first and the last frame repeated at the ends of the performance. The
   trunk and head (``CORE_JOINTS``) move slowly and carry the body frame every key is
   measured in, so they are smoothed harder (``core_order``: a lower order passes less of
   the high frequencies); the limbs keep the detail of a fast wave or kick.

Output frame ``i`` is final once frame ``i + delay`` has arrived (``delay = max_gap_frames +
window // 2``: 25 frames, 0.83 s at 30 Hz by default); :meth:`PoseDenoiser.finish` flushes the
rest at the end of a performance, so the delay costs no latency after the end. The offline
:func:`denoise` runs this same class over an array, so a recording denoised offline and a
stream denoised frame by frame give the same frames exactly. The extractor is unchanged
(``keys.stream.StreamingExtractor`` == ``keys.extract.extract`` on the denoised frames); the
database is indexed from clean mocap, without this stage.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy import signal

from keys.errors import MotionkeysError
from keys.joints import JOINT_INDEX, NUM_JOINTS
from keys.resample import MIN_CONFIDENCE

#: confidence of a joint drawn across a gap (at or above ``MIN_CONFIDENCE``: the extractor uses it)
FILLED_CONFIDENCE = 0.5

#: joints smoothed with ``DenoiseParams.core_order``: the head and the trunk (the body frame)
CORE_JOINTS = ("head", "neck", "torso", "left_shoulder", "right_shoulder", "left_hip", "right_hip")


@dataclass(frozen=True)
class DenoiseParams:
    """How the live skeleton is denoised (module docstring).

    max_gap_frames: a lost joint is interpolated when it comes back within this many frames
        (30 Hz); its lookahead. 0 = hold lost joints (no interpolation).
    window: frames of the Savitzky-Golay smoothing (odd; 1 = no smoothing).
    order: its polynomial order for the limbs (< window).
    core_order: its polynomial order for ``CORE_JOINTS`` (< window).

    Defaults measured on Bandai through the simulated sensor (docs/quality.md; live keys,
    fused search, two noise seeds): interpolation alone 0.385 / 0.375, with (21, 4) 0.426 /
    0.427, (21, 3) 0.446 / 0.443, (15, 3) 0.436 / 0.422, (15, 4) 0.383 / 0.371. Order 3 at 21
    frames flattens a fast wave (Bandai clips keep 0.86 of their keyframes through it, a
    synthetic right-hand wave half of them, and its query then matched no wave), order 4
    keeps more (0.95 on Bandai): its -3 dB point is 2.4 Hz (order 3: 1.5 Hz, which removes a 2.5 Hz wave;
    the extractor's own 9-frame smoothing: 3.7 Hz). ``core_order`` 3 on the head and trunk
    only (limbs at 4): 0.477 / 0.454; the head alone smoothed harder 0.400 (it then moves
    against the neck), the trunk without the head 0.439.
    """

    max_gap_frames: int = 15
    window: int = 21
    order: int = 4
    core_order: int = 3

    def __post_init__(self):
        if self.max_gap_frames < 0:
            raise MotionkeysError(f"denoise: max_gap_frames must be >= 0, got {self.max_gap_frames}")
        if self.window < 1 or self.window % 2 == 0:
            raise MotionkeysError(f"denoise: window must be an odd number of frames >= 1, got {self.window}")
        for name in ("order", "core_order"):
            value = getattr(self, name)
            if self.window > 1 and not 0 <= value < self.window:
                raise MotionkeysError(f"denoise: {name} must be in [0, window), got {value} for window {self.window}")

    @property
    def half(self) -> int:
        return self.window // 2

    @property
    def delay(self) -> int:
        """Frames after which an output frame is final."""
        return self.max_gap_frames + self.half


class PoseDenoiser:
    """Frames in one at a time (``push``), denoised frames out after ``params.delay`` frames;
    ``finish`` returns the rest. One instance per performance (module docstring).

    Frames are positions ``[15, 3]`` (any unit; metres in perform) and confidences ``[15]``;
    outputs are float32 ``(positions [15, 3], confidence [15])`` pairs, in order."""

    def __init__(self, params: DenoiseParams | None = None):
        self.p = params or DenoiseParams()
        h = self.p.half
        if h > 0:  # per tap, one weight per joint ``[window, 15, 1]``
            core = np.isin(np.arange(NUM_JOINTS), [JOINT_INDEX[j] for j in CORE_JOINTS])
            taps = np.where(core[None, :], signal.savgol_coeffs(self.p.window, self.p.core_order)[:, None],
                            signal.savgol_coeffs(self.p.window, self.p.order)[:, None])
        else:
            taps = np.ones((1, NUM_JOINTS))
        self._taps = taps[:, :, None]
        self._raw: deque[tuple[np.ndarray, np.ndarray, np.ndarray]] = deque()  # (pos, conf, valid) awaiting fill
        self._next_fill = 0  # absolute index of the frame _raw[0]
        self._prev = np.full((NUM_JOINTS, 3), np.nan)  # last valid raw position per joint
        self._prev_at = np.full(NUM_JOINTS, -1, dtype=np.int64)
        self._filled: list[tuple[np.ndarray, np.ndarray]] = []  # filled frames from _filled_offset
        self._filled_offset = 0
        self._filled_count = 0
        self._emitted = 0
        self._finished = False

    def push(self, positions: np.ndarray, confidence: np.ndarray | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
        """Add one frame; returns the frames that became final (possibly none)."""
        if self._finished:
            raise MotionkeysError("denoise: push after finish")
        pos = np.asarray(positions, dtype=np.float64).reshape(NUM_JOINTS, 3)
        conf = (np.ones(NUM_JOINTS, np.float32) if confidence is None
                else np.asarray(confidence, dtype=np.float32).reshape(NUM_JOINTS))
        valid = np.isfinite(pos).all(axis=1) & (conf >= MIN_CONFIDENCE)
        self._raw.append((pos, conf, valid))
        while len(self._raw) > self.p.max_gap_frames:
            self._fill_first()
        return self._emit(final=False)

    def finish(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The performance ended: every frame not yet returned."""
        if self._finished:
            return []
        self._finished = True
        while self._raw:
            self._fill_first()
        return self._emit(final=True)

    def _fill_first(self) -> None:
        """Fill the oldest waiting frame (step 1) with the frames after it as lookahead."""
        pos, conf, valid = self._raw.popleft()
        i = self._next_fill
        self._next_fill += 1
        out, outc = pos.copy(), conf.copy()
        lost = np.flatnonzero(~valid)
        if len(lost):
            ahead = [v for _, _, v in self._raw]  # at most max_gap_frames frames
            nxt = np.full(len(lost), -1, dtype=np.int64)
            if ahead:
                seen = np.stack(ahead)[:, lost]  # [lookahead, lost]
                nxt = np.where(seen.any(axis=0), seen.argmax(axis=0), -1)
            for j, k in zip(lost.tolist(), nxt.tolist()):
                at = self._prev_at[j]
                if k >= 0:
                    later = self._raw[k][0][j]
                    if at >= 0:  # on the line from the last valid to the next valid position
                        w = (i - at) / (i + 1 + k - at)
                        out[j] = self._prev[j] + w * (later - self._prev[j])
                    else:  # not seen yet: its first valid position
                        out[j] = later
                    outc[j] = max(float(conf[j]), FILLED_CONFIDENCE)
                elif at >= 0:  # a long gap: held, still flagged as lost
                    out[j] = self._prev[j]
                else:
                    out[j] = np.nan
                    outc[j] = 0.0
        self._prev[valid] = pos[valid]
        self._prev_at[valid] = i
        self._filled.append((out, outc))
        self._filled_count += 1

    def _emit(self, final: bool) -> list[tuple[np.ndarray, np.ndarray]]:
        """Smooth (step 2) every frame whose window is complete (all of them when final)."""
        h = self.p.half
        n = self._filled_count
        out = []
        while self._emitted < n and (final or self._emitted + h < n):
            k = self._emitted
            acc = None
            for t, tap in enumerate(self._taps):  # one fixed order: the same sums however frames arrive
                src = min(max(k - h + t, 0), n - 1) - self._filled_offset
                term = tap * self._filled[src][0]
                acc = term if acc is None else acc + term
            conf = self._filled[k - self._filled_offset][1].copy()
            conf[~np.isfinite(acc).all(axis=1)] = 0.0
            out.append((acc.astype(np.float32), conf.astype(np.float32)))
            self._emitted += 1
        # keep the h frames before the next output (its window's left half)
        drop = max(0, self._emitted - h - self._filled_offset)
        if drop:
            del self._filled[:drop]
            self._filled_offset += drop
        return out


def denoise(positions: np.ndarray, confidence: np.ndarray | None = None,
            params: DenoiseParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A whole performance denoised: float32 ``(positions [n, 15, 3], confidence [n, 15])``,
    exactly what :class:`PoseDenoiser` returns frame by frame for the same frames."""
    p = np.asarray(positions)
    if p.ndim != 3 or p.shape[1:] != (NUM_JOINTS, 3):
        raise MotionkeysError(f"denoise: positions must be [frames, {NUM_JOINTS}, 3], got {list(p.shape)}")
    c = None if confidence is None else np.asarray(confidence)
    if c is not None and c.shape != p.shape[:2]:
        raise MotionkeysError(f"denoise: confidence must be [frames, {NUM_JOINTS}], got {list(c.shape)}")
    d = PoseDenoiser(params)
    frames = []
    for i in range(len(p)):
        frames += d.push(p[i], None if c is None else c[i])
    frames += d.finish()
    if not frames:
        return np.zeros((0, NUM_JOINTS, 3), np.float32), np.zeros((0, NUM_JOINTS), np.float32)
    return np.stack([f for f, _ in frames]), np.stack([f for _, f in frames])
