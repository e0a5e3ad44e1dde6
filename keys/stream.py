"""The streaming extractor: 30 Hz frames in one at a time, finalised keyframes out.

It runs the offline operators on a sliding window: per-frame states are recomputed for a
short chunk with ``LOOKBACK`` frames of context and kept once final (``LOOKAHEAD`` later
frames known); keyframes come from the same ``next_keyframe`` step; key values from the same
registry functions. Hence ``finish()`` + ``sequences()`` equal ``extract()`` of the same
frames exactly (tests/test_stream.py holds the two together on random motions and chunkings).

Delay (frames at 30 Hz), documented in docs/keys.md:
* start: nothing comes out before ``BODY_FRAMES`` (30) frames, which measure the body;
* a frame's state is final ``LOOKAHEAD`` (10) frames later;
* the keyframe after keyframe ``k`` is decided as soon as the segment from ``k`` breaks the
  error bound, the support changes, or ``MAX_GAP`` (30) frames have passed; so a keyframe is
  emitted at most ``MAX_GAP + LOOKAHEAD`` = 40 frames (1.33 s) after its own time, usually
  about 11.

Missing joints (NaN, or confidence below ``MIN_CONFIDENCE``) are held at their last valid
position; frames before a joint is first seen wait until it is, then take that position.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from keys.alphabet import Alphabet
from keys.errors import MotionkeysError
from keys.extract import symbolise
from keys.joints import NUM_JOINTS
from keys.keyframes import MAX_GAP, next_keyframe
from keys.registry import WINDOW_LIMIT, KeyContext, Registry, default_registry
from keys.resample import ANALYSIS_FPS, fill_missing, missing_mask
from keys.sequence import KeySequence
from keys.state import BODY_FRAMES, LOOKAHEAD, LOOKBACK, Body, MotionState, compute_states, measure_body

#: states kept behind the last keyframe: the longest key window plus slack.
_KEEP = WINDOW_LIMIT + MAX_GAP + 8


@dataclass(frozen=True)
class StreamKeyframe:
    """One finalised keyframe: its frame (30 Hz), time (s), symbols and raw values per key."""

    frame: int
    time: float
    symbols: dict[str, int]
    values: dict[str, float]


class StreamingExtractor:
    """Incremental key extraction with bounded delay; equal to ``keys.extract.extract``."""

    def __init__(self, registry: Registry | None = None,
                 alphabets: dict[str, Alphabet] | None = None, fps: float = ANALYSIS_FPS):
        if abs(float(fps) - ANALYSIS_FPS) > 1e-6:
            raise MotionkeysError(f"the streaming extractor runs at {ANALYSIS_FPS:g} Hz, got fps={fps}; "
                                  "resample the input first")
        self.registry = registry or default_registry()
        self.alphabets = {**self.registry.alphabets(), **(alphabets or {})}
        self._raw: list[np.ndarray] = []  # filled frames, absolute index = _raw_offset + i
        self._raw_offset = 0
        self._pending: list[tuple[np.ndarray, np.ndarray | None]] = []  # before every joint was seen
        self._seen = np.zeros(NUM_JOINTS, dtype=bool)
        self._body: Body | None = None
        self._body_frames: list[np.ndarray] = []
        self._states: MotionState | None = None
        self._states_offset = 0
        self._n_final = 0  # frames whose state is final
        self._frames: list[int] = []  # keyframes decided
        self._evaluated = 0  # keyframes whose values are computed
        self._values: dict[str, list[np.ndarray]] = {d.name: [] for d in self.registry}
        self._count = 0  # frames received
        self._finished = False
        self._last_time: float | None = None

    # ------------------------------------------------------------------ input

    @property
    def frames_received(self) -> int:
        return self._count

    def push(self, positions: np.ndarray, t: float | None = None,
             confidence: np.ndarray | None = None) -> list[StreamKeyframe]:
        """Add one frame (float32 ``[15, 3]`` metres, y up; ``t`` seconds, used only to check
        order; ``confidence`` ``[15]``). Returns the keyframes finalised by it."""
        if self._finished:
            raise MotionkeysError("push() after finish()")
        p = np.asarray(positions, dtype=np.float32)
        if p.shape != (NUM_JOINTS, 3):
            raise MotionkeysError(f"pose must be [{NUM_JOINTS}, 3], got {p.shape}")
        if t is not None:
            if self._last_time is not None and t < self._last_time:
                raise MotionkeysError(f"frame time {t} s goes back (previous {self._last_time} s)")
            self._last_time = float(t)
        c = None if confidence is None else np.asarray(confidence, dtype=np.float32).reshape(1, NUM_JOINTS)
        self._count += 1
        self._accept(p.astype(np.float64)[None], c)
        return self._advance(final=False)

    def push_many(self, positions: np.ndarray, confidence: np.ndarray | None = None, *,
                  advance: bool = True) -> list[StreamKeyframe]:
        """Push frames ``[n, 15, 3]`` (``confidence`` ``[n, 15]``) one after the other.

        ``advance=True``: exactly ``push`` per frame; returns every keyframe they finalise.
        ``advance=False``: the frames are taken in but states, keyframes and keys are worked
        out only at the next ``push``/``finish`` — in one pass, which is far cheaper when a
        block of frames arrives at the end of a performance (a denoiser's delayed tail) than
        one pass per frame; the sequences are the same either way. Returns ``[]`` then."""
        if self._finished:
            raise MotionkeysError("push_many() after finish()")
        p = np.asarray(positions, dtype=np.float32)
        if p.ndim != 3 or p.shape[1:] != (NUM_JOINTS, 3):
            raise MotionkeysError(f"poses must be [n, {NUM_JOINTS}, 3], got {p.shape}")
        c = None if confidence is None else np.asarray(confidence, dtype=np.float32)
        if c is not None and c.shape != (len(p), NUM_JOINTS):
            raise MotionkeysError(f"confidence must be [{len(p)}, {NUM_JOINTS}], got {c.shape}")
        out: list[StreamKeyframe] = []
        for i in range(len(p)):
            if advance:
                out += self.push(p[i], None, None if c is None else c[i])
            else:  # what push hands on, without the per-frame advance
                self._count += 1
                self._accept(p[i].astype(np.float64)[None], None if c is None else c[i].reshape(1, NUM_JOINTS))
        return out

    def finish(self) -> list[StreamKeyframe]:
        """No more frames: finalise the rest (the last frame is a keyframe)."""
        if self._finished:
            return []
        if self._pending:
            # raises, naming the joints never seen, exactly as offline extraction does
            fill_missing(np.concatenate([p for p, _ in self._pending]), self._pending_confidence())
        self._finished = True
        if self._count == 0:
            return []
        return self._advance(final=True)

    # ------------------------------------------------------------------ output

    def keyframe_frames(self) -> np.ndarray:
        """int64 keyframes emitted so far."""
        return np.asarray(self._frames[: self._evaluated], dtype=np.int64)

    def values(self) -> dict[str, np.ndarray]:
        """Raw float64 key values at the emitted keyframes."""
        return {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in self._values.items()}

    def sequences(self) -> dict[str, KeySequence]:
        """KeySequences of everything emitted so far (after ``finish()``: the whole motion)."""
        frames = self.keyframe_frames()
        return symbolise(frames, frames / ANALYSIS_FPS, self.values(), self.alphabets)

    # ------------------------------------------------------------------ internals

    def _pending_confidence(self) -> np.ndarray | None:
        if all(c is None for _, c in self._pending):
            return None
        return np.concatenate([np.ones((1, NUM_JOINTS), np.float32) if c is None else c
                               for _, c in self._pending])

    def _accept(self, p: np.ndarray, c: np.ndarray | None) -> None:
        bad = missing_mask(p, c)[0]
        if self._pending or not self._seen.all():
            self._seen |= ~bad
            self._pending.append((p, c))
            if not self._seen.all():
                return
            block = fill_missing(np.concatenate([q for q, _ in self._pending]), self._pending_confidence())
            self._pending = []
            for frame in block:
                self._append_raw(frame)
            return
        frame = p[0].copy()
        if bad.any():
            frame[bad] = self._raw[-1][bad]  # hold the last (filled) position
        self._append_raw(frame)

    def _append_raw(self, frame: np.ndarray) -> None:
        self._raw.append(frame)
        if self._body is None and len(self._body_frames) < BODY_FRAMES:
            self._body_frames.append(frame)

    def _advance(self, final: bool) -> list[StreamKeyframe]:
        n = self._raw_offset + len(self._raw)
        if n == 0:
            return []
        if self._body is None:
            if len(self._body_frames) < BODY_FRAMES and not final:
                return []
            self._body = measure_body(np.stack(self._body_frames))
            self._body_frames = []
        target = n if final else n - LOOKAHEAD
        if target > self._n_final:
            self._extend_states(n, target)
        self._decide(final)
        out = self._evaluate()
        self._trim()
        return out

    def _extend_states(self, n: int, target: int) -> None:
        lo = max(self._raw_offset, self._n_final - LOOKBACK)
        if self._n_final - LOOKBACK > 0 and lo != self._n_final - LOOKBACK:
            raise AssertionError("streaming raw buffer trimmed too far")
        hi = n if target == n else min(n, target + LOOKAHEAD)
        chunk = np.stack(self._raw[lo - self._raw_offset : hi - self._raw_offset])
        new = compute_states(chunk, self._body).slice(self._n_final - lo, target - lo)
        self._states = new if self._states is None else MotionState.concat([self._states, new])
        self._n_final = target

    def _decide(self, final: bool) -> None:
        if self._n_final == 0:
            return
        if not self._frames:
            self._frames.append(0)
        s = self._states
        while True:
            j = next_keyframe(self._frames[-1], s.world, s.candidates, s.support,
                              self._n_final, final, offset=self._states_offset)
            if j is None:
                return
            self._frames.append(j)

    def _evaluate(self) -> list[StreamKeyframe]:
        todo = self._frames[self._evaluated :]
        if not todo:
            return []
        frames = np.asarray(todo, dtype=np.int64)
        prev_all = self._frames[max(self._evaluated - 1, 0) : len(self._frames) - 1]
        previous = np.asarray(([self._frames[0]] if self._evaluated == 0 else []) + prev_all, dtype=np.int64)
        ctx = KeyContext(self._states, frames, previous, self._body, offset=self._states_offset)
        values = self.registry.evaluate(ctx)
        for k, v in values.items():
            self._values[k].append(v)
        self._evaluated = len(self._frames)
        out = []
        for i, f in enumerate(todo):
            vals = {k: float(v[i]) for k, v in values.items()}
            syms = {k: int(self.alphabets[k].symbols(np.array([vals[k]]))[0]) for k in vals}
            out.append(StreamKeyframe(int(f), f / ANALYSIS_FPS, syms, vals))
        return out

    def _trim(self) -> None:
        # states: keep what the next keyframe's windows and segment can reach
        if self._frames and self._states is not None:
            keep_from = max(0, self._frames[-1] - _KEEP)
            cut = keep_from - self._states_offset
            if cut > 256:  # trim in blocks: concatenation cost stays amortised
                self._states = self._states.slice(cut, len(self._states))
                self._states_offset = keep_from
        keep_raw = self._n_final - LOOKBACK
        cut = keep_raw - self._raw_offset
        if cut > 256:
            del self._raw[:cut]
            self._raw_offset = keep_raw
