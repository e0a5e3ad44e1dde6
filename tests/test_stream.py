"""The streaming extractor equals offline extraction, with bounded delay."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from keys.errors import MotionkeysError
from keys.extract import extract, extract_values
from keys.joints import JOINT_INDEX as J
from keys.keyframes import MAX_GAP
from keys.motion import Motion
from keys.state import BODY_FRAMES, LOOKAHEAD
from keys.stream import StreamingExtractor
from test_keys import make_motion


def _stream(motion: Motion, chunks: list[int] | None = None) -> tuple[StreamingExtractor, list]:
    s = StreamingExtractor()
    got = []
    p, c = motion.positions, motion.confidence
    i = 0
    for size in chunks or [1] * motion.num_frames:
        if i >= motion.num_frames:
            break
        got += s.push_many(p[i : i + size], None if c is None else c[i : i + size])
        i += size
    for j in range(i, motion.num_frames):
        got += s.push(p[j], j / 30.0, None if c is None else c[j])
    got += s.finish()
    return s, got


def _assert_same(motion: Motion, s: StreamingExtractor, got: list) -> None:
    frames, times, values = extract_values(motion)
    assert np.array_equal(s.keyframe_frames(), frames)
    assert [k.frame for k in got] == list(frames)
    sv = s.values()
    for k, v in values.items():
        assert np.array_equal(sv[k], v), k
    offline = extract(motion).sequences
    online = s.sequences()
    assert online.keys() == offline.keys()
    for k in offline:
        assert online[k] == offline[k], k


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(["walk", "run", "wave", "stand"]), seed=st.integers(0, 10_000),
       seconds=st.floats(0.1, 4.0), chunk_seed=st.integers(0, 2**31 - 1),
       holes=st.integers(0, 6), lift=st.sampled_from([0.0, 0.0, 0.3]))
def test_stream_equals_offline_on_random_motions_and_chunkings(kind, seed, seconds, chunk_seed, holes, lift):
    m = make_motion(kind, seconds=seconds, seed=seed)
    rng = np.random.default_rng(chunk_seed)
    p = m.positions.copy()
    p[..., 1] += lift  # a raised floor: only footprints carry
    conf = np.ones(p.shape[:2], np.float32)
    for _ in range(holes):  # NaN runs and zero-confidence joints, leading gaps included
        j, a = rng.integers(0, 15), rng.integers(0, len(p))
        b = min(len(p), a + rng.integers(1, 12))
        if rng.random() < 0.5:
            p[a:b, j] = np.nan
        else:
            conf[a:b, j] = 0.0
    if (~(np.isfinite(p).all(-1) & (conf >= 0.25))).all(axis=0).any():
        return  # a joint never seen: both paths refuse (tested below)
    m = Motion(p, 30.0, confidence=conf)
    chunks = list(rng.integers(1, 40, size=len(p)))
    s, got = _stream(m, chunks)
    _assert_same(m, s, got)


def test_stream_equals_offline_frame_by_frame_on_a_long_walk():
    m = make_motion("walk", seconds=20, seed=11)  # long enough to trim the buffers
    s, got = _stream(m)
    _assert_same(m, s, got)


def test_keyframes_come_out_with_bounded_delay():
    m = make_motion("walk", seconds=8, seed=2)
    s = StreamingExtractor()
    delays = []
    for i in range(m.num_frames):
        for k in s.push(m.positions[i], i / 30.0):
            delays.append(i - k.frame)
    s.finish()
    assert delays, "nothing emitted before finish()"
    after_start = [d for d, k in zip(delays, s.keyframe_frames()) if k >= BODY_FRAMES]
    assert max(after_start) <= MAX_GAP + LOOKAHEAD
    assert np.median(after_start) <= LOOKAHEAD + 6


def test_stream_rejects_bad_input():
    s = StreamingExtractor()
    with pytest.raises(MotionkeysError, match="pose must be"):
        s.push(np.zeros((14, 3)))
    s.push(np.zeros((15, 3)), 1.0)
    with pytest.raises(MotionkeysError, match="goes back"):
        s.push(np.zeros((15, 3)), 0.5)
    with pytest.raises(MotionkeysError, match="30 Hz"):
        StreamingExtractor(fps=60.0)
    m = make_motion("walk", seconds=1)
    p = m.positions.copy()
    p[:, J["left_knee"]] = np.nan
    s = StreamingExtractor()
    s.push_many(p)
    with pytest.raises(MotionkeysError, match="left_knee"):
        s.finish()


def test_stream_keeps_up_with_30_hz_cheaply():
    import time

    m = make_motion("walk", seconds=10, seed=1)
    s = StreamingExtractor()
    t0 = time.process_time()
    s.push_many(m.positions)
    s.finish()
    cpu = time.process_time() - t0
    assert cpu / m.duration < 0.1, f"{cpu / m.duration:.1%} of a core"


@pytest.mark.parametrize("kind", ["cartwheel", "jump", "jumping_jacks", "punch", "wave_both", "climb", "hop"])
def test_stream_equals_offline_on_synthesised_motions(kind):
    from keys import synth

    m = synth.generate(kind, seed=3)
    assert m.fps == 30.0
    rng = np.random.default_rng(7)
    s, got = _stream(m, list(rng.integers(1, 25, size=m.num_frames)))
    _assert_same(m, s, got)


@pytest.mark.parametrize("tail", [1, 25, 90])
def test_frames_taken_in_without_advance_give_the_offline_keys(tail):
    """push_many(advance=False) before finish (a denoiser's delayed tail) == offline extraction,
    and nothing is finalised by it until finish."""
    m = make_motion("walk", seconds=4, seed=5)
    rng = np.random.default_rng(5)
    conf = rng.uniform(0.6, 1.0, (m.num_frames, m.positions.shape[1])).astype(np.float32)
    m = Motion(positions=m.positions, fps=m.fps, name=m.name, confidence=conf)
    cut = m.num_frames - tail
    s = StreamingExtractor()
    got = s.push_many(m.positions[:cut], conf[:cut])
    assert s.push_many(m.positions[cut:], conf[cut:], advance=False) == []
    assert s.frames_received == m.num_frames
    got += s.finish()
    _assert_same(m, s, got)


def test_push_many_refuses_wrong_shapes():
    s = StreamingExtractor()
    with pytest.raises(MotionkeysError, match=r"poses must be \[n, 15, 3\]"):
        s.push_many(np.zeros((4, 14, 3)), advance=False)
    with pytest.raises(MotionkeysError, match="confidence must be"):
        s.push_many(np.zeros((4, 15, 3)), np.ones((3, 15)), advance=False)
