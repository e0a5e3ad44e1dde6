"""Query by performance: pose frames in, ranked clips out (docs/perform.md).

Three stages, each a small class over plain arrays so they test without sockets:

1. ``FrameCleaner``: the wire's frames onto a clean 30 Hz grid. Sequence gaps up to
   ``max_gap_frames`` are filled by linear interpolation (a longer gap breaks the
   performance: tracking was lost); repeated or out-of-order frames are dropped; NaN joints
   and one-frame spikes (a joint jumping more than ``jitter_m``, or ``spike_factor`` times the
   recent typical jump when the sensor is that noisy) get confidence 0, so the
   streaming extractor holds them at their last valid position. Everything is counted.
2. ``Segmenter``: where a performance starts and ends. Activity = mean joint speed (m/s) of
   the trusted joints, averaged over ``activity_frames``. A performance starts when activity
   stays above ``start_speed`` for ``start_hold_s`` (motion after stillness) and ends when it
   stays below ``stop_speed`` for ``hold_s`` (stillness after motion), or ``window_s`` after it
   started. ``preroll_s`` of frames before the start go with it (the body is measured on them).
   ``KeySegmenter`` is the same interface driven by explicit start/end events instead (a key
   press, ``--trigger key``): the frame after an event starts or ends the performance.
3. ``Performer``: denoises each performance's skeleton (``capture.denoise``: lost joints
   interpolated across short gaps, zero-phase smoothing; a capture-side stage with a fixed
   delay, flushed at the end) and runs ``keys.stream.StreamingExtractor`` (the offline
   extractor, run incrementally) on it as it happens, then searches one atomic query per
   selected key and fuses the results per motion (``index.fuse``): in the server, with one
   ``fuse`` request, when it has the op, else by one query per atom fused here
   (``capture.querybuild.search_atoms``; the same ranking).
"""
from __future__ import annotations

import logging
import queue
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable, Iterator

import numpy as np

from capture.denoise import DenoiseParams, PoseDenoiser
from capture.wire import EndOfStream, PoseFrame
from keys.alphabet import Alphabet
from keys.resample import ANALYSIS_FPS, MIN_CONFIDENCE

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PerformParams:
    """Thresholds of cleaning and segmentation (see the module docstring and docs/perform.md)."""

    start_speed: float = 0.30
    stop_speed: float = 0.12
    start_hold_s: float = 0.15
    hold_s: float = 0.6
    preroll_s: float = 1.0
    window_s: float | None = None
    min_duration_s: float = 0.5
    max_gap_frames: int = 15
    #: metres per frame off the constant-velocity prediction that make a one-frame spike, at
    #: least; the bar rises with the sensor's own jitter (``spike_factor``)
    jitter_m: float = 0.3
    #: the spike bar is at least this many times the recent typical miss of the prediction
    #: (median over trusted joints, median over ``spike_frames`` frames): depth noise grows
    #: with the square of the distance, and a fixed 0.3 m flagged a simulated walker 6.8 m
    #: away 56 times in 242 frames (Bandai live perform mAP 0.460 with the fixed bar, 0.481
    #: with no spike test at all; docs/perform.md)
    spike_factor: float = 4.0
    spike_frames: int = 15
    activity_frames: int = 5


@dataclass
class FrameStats:
    """What the cleaner saw. ``filled``: frames interpolated into seq gaps."""

    frames: int = 0
    gaps: int = 0
    filled: int = 0
    breaks: int = 0
    out_of_order: int = 0
    nan_joints: int = 0
    low_confidence_joints: int = 0
    jitter_joints: int = 0

    def summary(self) -> str:
        return (f"{self.frames} frames, {self.gaps} seq gaps ({self.filled} frames filled, {self.breaks} breaks), "
                f"{self.out_of_order} out of order, {self.nan_joints} NaN joints, "
                f"{self.low_confidence_joints} low-confidence joints, {self.jitter_joints} jitter spikes")


@dataclass(frozen=True, eq=False)
class CleanFrame:
    """One frame on the 30 Hz grid: positions float32 ``[15, 3]`` m, confidence ``[15]``."""

    positions: np.ndarray
    confidence: np.ndarray


BREAK = None  # yielded by FrameCleaner when the stream breaks (a gap too long to fill)


class FrameCleaner:
    """PoseFrames -> CleanFrames on a 30 Hz grid (or BREAK); see the module docstring."""

    def __init__(self, params: PerformParams | None = None):
        self.p = params or PerformParams()
        self.stats = FrameStats()
        self._last_seq: int | None = None
        self._last: np.ndarray | None = None  # last trusted position per joint
        self._vel = np.zeros((0, 3), np.float32)  # its last per-frame displacement
        self._streak = np.zeros(15, np.int64)     # consecutive frames flagged as a spike
        self._misses: deque[float] = deque(maxlen=max(1, self.p.spike_frames))  # typical miss per frame

    def reset(self) -> None:
        self._last_seq = None
        self._last = None
        self._misses.clear()

    def push(self, frame: PoseFrame) -> list[CleanFrame | None]:
        out: list[CleanFrame | None] = []
        if self._last_seq is not None and frame.seq <= self._last_seq:
            self.stats.out_of_order += 1
            return out
        self.stats.frames += 1
        pos = np.array(frame.positions, dtype=np.float32)
        conf = np.array(frame.confidence, dtype=np.float32)
        nan = ~np.isfinite(pos).all(axis=1)
        self.stats.nan_joints += int(nan.sum())
        self.stats.low_confidence_joints += int(((conf < MIN_CONFIDENCE) & ~nan).sum())
        conf[nan] = 0.0
        gap = 0 if self._last_seq is None else frame.seq - self._last_seq - 1
        if gap > 0:
            self.stats.gaps += 1
        if gap > self.p.max_gap_frames:
            self.stats.breaks += 1
            out.append(BREAK)
            self._last = None
            gap = 0
        if self._last is not None:
            # a spike: far from where constant velocity predicts, for a single frame; a joint
            # flagged twice in a row is moving that fast for real and is accepted
            pred = self._last + self._vel * (gap + 1)
            trusted = conf >= MIN_CONFIDENCE
            miss = np.linalg.norm(pos - pred, axis=1)
            bar = self.p.jitter_m
            if self._misses:  # the sensor's own jitter, from the frames before this one
                bar = max(bar, self.p.spike_factor * float(np.median(self._misses)))
            jump = miss > bar * (gap + 1)
            seen = trusted & np.isfinite(miss)
            if seen.any():
                self._misses.append(float(np.median(miss[seen])) / (gap + 1))
            spikes = trusted & jump & (self._streak < 1)
            self._streak = np.where(trusted & jump, self._streak + 1, 0)
            self.stats.jitter_joints += int(spikes.sum())
            conf[spikes] = 0.0
        if gap > 0 and self._last is not None:
            # fill the gap on the grid: linear between the last trusted and the new position
            new = np.where((conf >= MIN_CONFIDENCE)[:, None], pos, self._last)
            for k in range(1, gap + 1):
                w = k / (gap + 1)
                out.append(CleanFrame(((1 - w) * self._last + w * new).astype(np.float32),
                                      np.minimum(conf, 1.0).astype(np.float32)))
            self.stats.filled += gap
        good = conf >= MIN_CONFIDENCE
        if self._last is None:
            self._last = np.where(good[:, None], pos, np.nan).astype(np.float32)
            self._vel = np.zeros((len(pos), 3), np.float32)
        else:
            new_last = np.where(good[:, None], pos, self._last).astype(np.float32)
            step = (new_last - self._last) / (gap + 1)
            self._vel = np.where(good[:, None] & np.isfinite(step), step, 0.0).astype(np.float32)
            self._last = new_last
        pos = np.where(nan[:, None], np.float32(np.nan), pos)
        out.append(CleanFrame(pos, conf))
        self._last_seq = frame.seq
        return out


class Segmenter:
    """Start/end of performances over CleanFrames: yields ("start", frames), ("frame", f), ("end", None)."""

    def __init__(self, params: PerformParams | None = None, fps: float = ANALYSIS_FPS):
        self.p = params or PerformParams()
        self.fps = fps
        self.active = False
        self._preroll: deque[CleanFrame] = deque(maxlen=max(1, int(round(self.p.preroll_s * fps))))
        self._speeds: deque[float] = deque(maxlen=self.p.activity_frames)
        self._prev: np.ndarray | None = None
        self._above = 0
        self._below = 0
        self._length = 0
        self.activity = 0.0

    @property
    def detect_wait_s(self) -> float:
        """How long end detection waits after the motion stops (0 with a window)."""
        return self.p.hold_s if self.p.window_s is None else 0.0

    def _speed(self, f: CleanFrame) -> float:
        p = np.where((f.confidence >= MIN_CONFIDENCE)[:, None], f.positions, np.nan)
        if self._prev is None:
            self._prev = p
            return 0.0
        d = np.linalg.norm(p - self._prev, axis=1)
        self._prev = np.where(np.isfinite(p), p, self._prev)
        d = d[np.isfinite(d)]
        return float(d.mean() * self.fps) if d.size else 0.0

    def reset(self) -> list[tuple[str, object]]:
        """The stream broke: end an active performance and forget the history."""
        events: list[tuple[str, object]] = [("end", None)] if self.active else []
        self.active = False
        self._preroll.clear()
        self._speeds.clear()
        self._prev = None
        self._above = self._below = self._length = 0
        return events

    def push(self, f: CleanFrame) -> list[tuple[str, object]]:
        self._speeds.append(self._speed(f))
        self.activity = float(np.mean(self._speeds))
        events: list[tuple[str, object]] = []
        if not self.active:
            self._preroll.append(f)
            self._above = self._above + 1 if self.activity > self.p.start_speed else 0
            if self._above >= max(1, int(round(self.p.start_hold_s * self.fps))):
                self.active = True
                self._below = 0
                self._length = len(self._preroll)
                events.append(("start", list(self._preroll)))
                self._preroll.clear()
            return events
        self._length += 1
        events.append(("frame", f))
        self._below = self._below + 1 if self.activity < self.p.stop_speed else 0
        ended = self._below >= int(round(self.p.hold_s * self.fps))
        if self.p.window_s is not None:
            ended = self._length >= int(round((self.p.window_s + self.p.preroll_s) * self.fps))
        if ended:
            events.append(("end", None))
            self.active = False
            self._above = 0
        return events


class KeySegmenter:
    """Start/end of performances from explicit events (Enter presses, ``--trigger key``).

    The same ``push()``/``reset()`` interface and events as :class:`Segmenter`, so the
    Performer's flow is unchanged. Events may come from another thread (a stdin reader): they
    are queued and take effect at the next pushed frame — a start makes that frame the last of
    the performance's preroll (``preroll_s`` of frames before it go with it, as in motion mode:
    the extractor measures the body on its first frames); an end ends the performance before
    that frame. ``window_s`` still ends a performance that many seconds after its start.
    ``on_event(kind)`` is called with "start" / "end" as they happen (the CLI prints a line).
    """

    def __init__(self, params: PerformParams | None = None, fps: float = ANALYSIS_FPS,
                 on_event: Callable[[str], None] | None = None):
        self.p = params or PerformParams()
        self.fps = fps
        self.on_event = on_event
        self.active = False
        self.closed = False  # no more starts (the event source ended)
        self.activity = 0.0  # no activity measure in key mode; kept for the common interface
        self._preroll: deque[CleanFrame] = deque(maxlen=max(1, int(round(self.p.preroll_s * fps))))
        self._events: queue.SimpleQueue[str] = queue.SimpleQueue()  # thread-safe: "press", "start", "end", "close"
        self._want = False  # the state the events so far ask for
        self._after = 0     # frames since the start frame

    @property
    def detect_wait_s(self) -> float:
        """End detection waits for nothing: the press is the end."""
        return 0.0

    def press(self) -> None:
        """Enter was pressed: start a performance, or end the running one."""
        self._events.put("press")

    def mark_start(self) -> None:
        """Start a performance at the next frame (nothing when one is running)."""
        self._events.put("start")

    def mark_end(self) -> None:
        """End the running performance at the next frame (nothing when none is)."""
        self._events.put("end")

    def close(self) -> None:
        """The event source ended (EOF on stdin): end a running performance, start no more."""
        self._events.put("close")

    def _wanted(self) -> bool:
        """Drain the queued events into the state they ask for (applied in order)."""
        while True:
            try:
                ev = self._events.get_nowait()
            except queue.Empty:
                return self._want and not self.closed
            if ev == "close":
                self.closed = True
                self._want = False
            elif not self.closed:
                self._want = (not self._want) if ev == "press" else ev == "start"

    def _notify(self, kind: str) -> None:
        if self.on_event is not None:
            self.on_event(kind)

    def reset(self) -> list[tuple[str, object]]:
        """The stream broke (or ended): end an active performance and forget the preroll."""
        events: list[tuple[str, object]] = []
        if self.active:
            events.append(("end", None))
            self._notify("end")
        self.active = self._want = False
        self._preroll.clear()
        self._after = 0
        return events

    def push(self, f: CleanFrame) -> list[tuple[str, object]]:
        want = self._wanted()
        events: list[tuple[str, object]] = []
        if self.active and not want:
            events.append(("end", None))
            self.active = False
            self._notify("end")
        if not self.active:
            self._preroll.append(f)
            if want:
                self.active = True
                self._after = 0
                events.append(("start", list(self._preroll)))
                self._preroll.clear()
                self._notify("start")
            return events
        self._after += 1
        events.append(("frame", f))
        if self.p.window_s is not None and self._after >= int(round(self.p.window_s * self.fps)):
            events.append(("end", None))
            self.active = self._want = False
            self._notify("end")
        return events


@dataclass
class PerformanceResult:
    """One performance and what the server answered; times in milliseconds.

    queries: the atomic query texts sent, one per selected key that varies; ``page``: their
    results fused per motion (``index.fuse``), best first; ``fused_by``: ``"server"`` (one
    ``fuse`` request) or ``"client"`` (one query per atom, fused here)."""

    index: int
    frames: int
    keyframes: int
    duration_s: float
    keys: list[str]
    queries: list[str] = field(default_factory=list)
    page: object | None = None
    error: str = ""
    timings: dict[str, float] = field(default_factory=dict)
    fused_by: str = ""


QueryFn = Callable[[str, int], object]  # (query text, limit) -> index.api.SearchPage (None = no results)
#: (atoms, limit=, atom_limit=, length_alpha=) -> the fused index.api.SearchPage: server.client.Client.fuse
FuseFn = Callable[..., object]

#: results asked per atom before fusing: the server's default ``max_limit`` (docs/protocol.md);
#: fusion needs each atom's matches beyond the few printed
ATOM_LIMIT = 1000

#: perform denoises the live skeleton with these (docs/perform.md, "Denoising")
DEFAULT_DENOISE = DenoiseParams()


class Performer:
    """Run the streaming extractor over each performance and query the index with it: one
    atom per selected key, results fused per motion (``index.fuse``; the code docs/quality.md
    measures)."""

    def __init__(self, alphabets: dict[str, Alphabet], query_fn: QueryFn | None, *, keys: list[str] | None = None,
                 params: PerformParams | None = None, tolerance: int = 1, edits: float = 0.0,
                 stats=None, limit: int = 100, atom_limit: int = ATOM_LIMIT,
                 segmenter: Segmenter | KeySegmenter | None = None, fuse_fn: FuseFn | None = None,
                 denoise: "DenoiseParams | None" = DEFAULT_DENOISE):
        """query_fn: one atomic query (fused here, ``capture.querybuild.search_atoms``);
        fuse_fn: the whole fused search in one call (``server.client.Client.fuse``), used
        instead when given: same ranking, one round trip of ``limit`` results instead of a page
        of ``atom_limit`` per atom. stats: the database's ``capture.keyselect.KeyStats``
        (``KeyStats.from_info`` of the server's info) for key selection, window choice and the
        length discount; None = none. limit: fused results kept; atom_limit: results asked per
        atomic query. segmenter: where performances start and end (default:
        ``Segmenter(params)``, motion after stillness; ``KeySegmenter`` for explicit events).
        denoise: the capture-side denoising before the extractor (``capture.denoise``;
        None = the cleaned frames go to the extractor as they are)."""
        if query_fn is None and fuse_fn is None:
            raise ValueError("Performer needs a query_fn or a fuse_fn")
        from keys.registry import default_registry

        self.registry = default_registry()
        self.alphabets = alphabets
        self.query_fn = query_fn
        self.fuse_fn = fuse_fn
        self.keys = keys
        self.params = params or PerformParams()
        self.tolerance = tolerance
        self.edits = edits
        self.stats = stats
        self.limit = limit
        self.atom_limit = atom_limit
        self.cleaner = FrameCleaner(self.params)
        self.segmenter = segmenter if segmenter is not None else Segmenter(self.params)
        self.denoise = denoise
        self._extractor = None
        self._denoiser = None
        self._frames = 0  # frames of the performance
        self._fed = 0  # frames given to the extractor (the denoiser's delay behind _frames)
        self._count = 0
        self.push_seconds = 0.0  # CPU time spent in the streaming extractor (for the 30 Hz budget)

    def warm(self, keyframes: int = 24, seed: int = 0) -> float:
        """Plan one made-up performance (random symbols of every key, ``keyframes`` long) the
        way :meth:`_end` plans a real one, and throw the plan away: the planner's compiled
        loops (numba, cached on disk) load (~0.45 s), or compile on a machine's first run (~11 s), here
        instead of after the user's first performance (a fresh process's first plan took
        ~150 ms, later ones ~0.2). Returns the seconds it took."""
        from keys.errors import MotionkeysError
        from keys.sequence import KeySequence

        t0 = time.perf_counter()
        rng = np.random.default_rng(seed)
        frames = np.arange(keyframes, dtype=np.int64) * 3
        seqs = {k: KeySequence(k, frames, frames / ANALYSIS_FPS, rng.integers(0, a.size, keyframes).astype(np.int16))
                for k, a in self.alphabets.items()}
        try:
            self._plan(seqs)
        except MotionkeysError as exc:  # a made-up performance may say nothing: the loops still ran
            log.debug("warm-up plan: %s", exc)
        return time.perf_counter() - t0

    def _plan(self, seqs: dict) -> tuple[list[str], list[str]]:
        """The keys and atoms of a performance's key sequences (``plan_performance`` with this
        performer's keys, tolerance, edits and statistics)."""
        from capture.querybuild import FUSED_MAX_SEGMENTS, QueryParams, plan_performance

        qp = QueryParams(tolerance=self.tolerance, edits=self.edits, max_segments=FUSED_MAX_SEGMENTS)
        return plan_performance(seqs, self.keys, self.alphabets, params=qp, stats=self.stats)

    def _start(self, frames: list[CleanFrame]) -> None:
        from keys.stream import StreamingExtractor

        self._extractor = StreamingExtractor(self.registry, self.alphabets)
        self._denoiser = None if self.denoise is None else PoseDenoiser(self.denoise)
        self._frames = self._fed = 0
        for f in frames:
            self._push(f)

    def _push(self, f: CleanFrame) -> None:
        t0 = time.process_time()
        if self._denoiser is None:
            self._feed(f.positions, f.confidence)
        else:
            for pos, conf in self._denoiser.push(f.positions, f.confidence):
                self._feed(pos, conf)
        self.push_seconds += time.process_time() - t0
        self._frames += 1

    def _feed(self, positions: np.ndarray, confidence: np.ndarray) -> None:
        self._extractor.push(positions, self._fed / ANALYSIS_FPS, confidence)
        self._fed += 1

    def _end(self) -> PerformanceResult | None:
        from keys.errors import MotionkeysError

        t_end = time.perf_counter()
        if self._extractor is not None and self._denoiser is not None:
            # the frames its delay still holds, all at once: the extractor then runs its
            # finish() over them in one pass (same keys) instead of one pass per frame
            tail = self._denoiser.finish()
            accept_frames(self._extractor, tail)
            self._fed += len(tail)
        self._denoiser = None
        ext, self._extractor = self._extractor, None
        if ext is None:
            return None
        if self._frames < self.params.min_duration_s * ANALYSIS_FPS:
            log.info("ignored a %d-frame performance (shorter than %.1f s)", self._frames, self.params.min_duration_s)
            return None
        self._count += 1
        timings: dict[str, float] = {}
        try:
            ext.finish()
        except MotionkeysError as exc:  # e.g. a joint never seen in the whole performance
            return PerformanceResult(self._count, self._frames, 0, self._frames / ANALYSIS_FPS, [], error=str(exc))
        seqs = ext.sequences()
        t1 = time.perf_counter()
        timings["finish_ms"] = (t1 - t_end) * 1000
        n_kf = len(ext.keyframe_frames())
        res = PerformanceResult(self._count, self._frames, n_kf, self._frames / ANALYSIS_FPS, [])
        try:
            res.keys, res.queries = self._plan(seqs)
        except MotionkeysError as exc:
            res.error = str(exc)
            res.timings = timings
            return res
        t2 = time.perf_counter()
        timings["build_ms"] = (t2 - t1) * 1000
        res.page, res.fused_by = self._search(res.queries), "server" if self.fuse_fn is not None else "client"
        t3 = time.perf_counter()
        timings["query_ms"] = (t3 - t2) * 1000
        timings["server_ms"] = float(getattr(res.page, "elapsed_ms", 0.0))
        timings["total_ms"] = (t3 - t_end) * 1000
        timings["detect_wait_ms"] = self.segmenter.detect_wait_s * 1000
        res.timings = timings
        return res

    def _search(self, atoms: list[str]):
        """The fused page of ``atoms``: one ``fuse_fn`` call, or one ``query_fn`` per atom fused
        here; both rank with ``index.fuse`` and the same length discount (the index's keyframes
        per motion, when the statistics have them)."""
        from capture.querybuild import search_atoms
        from index.fuse import LENGTH_ALPHA

        if self.fuse_fn is None:
            return search_atoms(self.query_fn, atoms, stats=self.stats, limit=self.limit, atom_limit=self.atom_limit)
        kf = None if self.stats is None else self.stats.keyframes
        alpha = LENGTH_ALPHA if kf is not None and len(kf) else None
        return self.fuse_fn(atoms, limit=self.limit, atom_limit=self.atom_limit, length_alpha=alpha)

    def feed(self, frame: PoseFrame) -> list[PerformanceResult]:
        """Push one wire frame; the performances it completes."""
        done: list[PerformanceResult] = []
        for cf in self.cleaner.push(frame):
            events = self.segmenter.reset() if cf is BREAK else self.segmenter.push(cf)
            for kind, payload in events:
                if kind == "start":
                    self._start(payload)
                elif kind == "frame":
                    self._push(payload)
                elif kind == "end":
                    r = self._end()
                    if r is not None:
                        done.append(r)
        return done

    def flush(self) -> list[PerformanceResult]:
        """The stream ended: a performance still going ends here."""
        self.cleaner.reset()
        done = []
        for kind, _ in self.segmenter.reset():
            if kind == "end":
                r = self._end()
                if r is not None:
                    done.append(r)
        return done

    def run(self, frames: Iterable[PoseFrame | EndOfStream]) -> Iterator[PerformanceResult]:
        """All performances of a frame stream; an EndOfStream ends the current one."""
        for f in frames:
            if isinstance(f, EndOfStream):
                yield from self.flush()
                continue
            yield from self.feed(f)
        yield from self.flush()


def accept_frames(extractor, frames: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """Give a ``keys.stream.StreamingExtractor`` the last ``frames`` (positions ``[15, 3]``,
    confidence ``[15]``) of a performance before its ``finish()``, without the per-frame
    advance ``push`` makes (``push_many(..., advance=False)``): ``finish()`` then computes their
    states, keyframes and keys in one pass. The same sequences as ``push``-ing them one by one
    (tests/test_perform_trigger.py holds the two together): flushing the denoiser's 25 frames
    cost 44 ms per performance pushed one by one, 9 ms so."""
    if not frames:
        return
    positions = np.stack([p for p, _ in frames])
    confidence = np.stack([np.ones(len(p), np.float32) if c is None else c for p, c in frames])  # None = all 1
    extractor.push_many(positions, confidence, advance=False)


def stats_from_info(info: dict, alphabets: dict[str, Alphabet]):
    """The ``capture.keyselect.KeyStats`` perform chooses keys and ranks with: the index's
    symbol statistics (``info["index"]["key_stats"]``) plus, when the index reports no noise
    sensitivity, :func:`capture.keyselect.synthetic_noise` (live key selection without it
    picks keys that vary by sensor jitter: mAP 0.14 against 0.31 with it on Bandai,
    docs/quality.md). None when the index reports no statistics."""
    from capture.keyselect import KeyStats, synthetic_noise

    stats = KeyStats.from_info(info)
    if stats is None or stats.noise:
        return stats
    t0 = time.perf_counter()
    stats = stats.with_noise(synthetic_noise(alphabets))
    log.info("noise sensitivity of %d keys measured on synthetic motions in %.1f s", len(stats.noise),
             time.perf_counter() - t0)
    return stats


def server_fuses(info: dict) -> bool:
    """Whether the server whose ``info`` reply this is answers the ``fuse`` op (it lists its ops
    under ``server.ops``; a server older than the op lists none and gets one query per atom)."""
    return "fuse" in (info.get("server") or {}).get("ops", ())


def atom_limit_from_info(info: dict, fused_by_server: bool) -> int:
    """Results per atom to fuse: ``ATOM_LIMIT`` within the server's bound -- ``max_atom_limit``
    when the server fuses (the pages stay there), else ``max_limit`` (each page comes back)."""
    limits = (info.get("server") or {}).get("limits", {})
    return min(ATOM_LIMIT, int(limits.get("max_atom_limit" if fused_by_server else "max_limit", ATOM_LIMIT)))


def alphabets_from_info(info: dict) -> dict[str, Alphabet]:
    """The index's alphabets from the server's ``info`` reply (docs/protocol.md)."""
    idx = info.get("index", info)
    return {k["name"]: Alphabet.from_json(k["alphabet"]) for k in idx.get("keys", [])}


def format_result(res: PerformanceResult, limit: int = 10) -> str:
    """Human-readable block for one performance (the CLI prints it)."""
    lines = [f"performance {res.index}: {res.duration_s:.2f} s, {res.frames} frames, {res.keyframes} keyframes"]
    if res.error:
        lines.append(f"  no query: {res.error}")
        return "\n".join(lines)
    for q in res.queries:
        lines.append(f"  query: {q}")
    page = res.page
    t = res.timings
    by = f" by the {res.fused_by}" if res.fused_by else ""
    lines.append(f"  {page.total} results (fused over {len(res.queries)} queries{by}); "
                 f"{t.get('total_ms', 0):.1f} ms after the end was detected "
                 f"(extract {t.get('finish_ms', 0):.1f}, build {t.get('build_ms', 0):.1f}, "
                 f"query {t.get('query_ms', 0):.1f}, server {t.get('server_ms', 0):.1f}); "
                 f"end detection waited {t.get('detect_wait_ms', 0) / 1000:.2f} s of stillness")
    for rank, r in enumerate(page.results[:limit], 1):
        lines.append(f"  {rank:3d}. {r.score:.3f}  {r.motion_name}  {r.start_time:.2f}-{r.end_time:.2f} s "
                     f"(keyframes {r.start_keyframe}-{r.end_keyframe})")
    return "\n".join(lines)


def check_keys(names: list[str], alphabets: dict[str, Alphabet]) -> list[str]:
    """Validate ``--keys`` against the index; unknown names get the nearest known ones."""
    import difflib

    from keys.errors import MotionkeysError

    bad = [k for k in names if k not in alphabets]
    if bad:
        hints = {k: difflib.get_close_matches(k, list(alphabets), n=3) for k in bad}
        text = "; ".join(f"{k} (did you mean {', '.join(h)}?)" if h else k for k, h in hints.items())
        raise MotionkeysError(f"unknown key(s) for this index: {text}; `--keys list` shows them")
    return names



def subscribed_frames(sub, *, max_lag_s: float = 1.0, keep_listening: bool = False,
                      clock=time.monotonic) -> Iterator[PoseFrame | EndOfStream]:
    """Frames from a ``capture.publish.PoseSubscriber``, keeping up with the sensor.

    A subscriber that falls more than ``max_lag_s`` behind the frames' own clock (it cannot
    process 30 Hz, or was paused) drains the socket to the newest frame (counted in
    ``sub.stats.skipped``); the jump in seq then breaks the current performance instead of
    letting it lag further. Stops at the publisher's end-of-stream unless keep_listening.
    """
    base: tuple[float, float] | None = None  # (wall clock, frame time) of the reference frame
    while True:
        m = sub.recv(1.0)
        if m is None:
            continue
        if isinstance(m, EndOfStream):
            base = None
            yield m
            if not keep_listening:
                return
            continue
        now = clock()
        if base is None or m.t < base[1]:
            base = (now, m.t)
        elif (now - base[0]) - (m.t - base[1]) > max_lag_s:
            newest = sub.recv_latest(0)
            log.warning("fell %.1f s behind the sensor: skipped to the newest frame", (now - base[0]) - (m.t - base[1]))
            base = None
            if isinstance(newest, PoseFrame):
                m = newest
            elif isinstance(newest, EndOfStream):
                yield newest
                if not keep_listening:
                    return
                continue
        yield m
