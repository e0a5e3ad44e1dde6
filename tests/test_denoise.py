"""capture.denoise: gap interpolation and zero-phase smoothing of the live skeleton."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import signal

from capture.denoise import CORE_JOINTS, FILLED_CONFIDENCE, DenoiseParams, PoseDenoiser, denoise
from keys.joints import JOINT_INDEX
from keys.errors import MotionkeysError


def _walk(rng, n=120):
    """Smooth joint trajectories (metres) with a little sensor-like jitter on top."""
    t = np.arange(n)[:, None, None] / 30.0
    phase = rng.uniform(0, 2 * np.pi, (1, 15, 3))
    clean = 0.3 * np.sin(2 * np.pi * 0.5 * t + phase) + rng.uniform(-1, 1, (1, 15, 3))
    return clean, clean + rng.normal(0, 0.01, clean.shape)


def test_smoothing_removes_jitter_and_keeps_slow_motion():
    rng = np.random.default_rng(7)
    clean, noisy = _walk(rng)
    out, conf = denoise(noisy, np.ones(noisy.shape[:2]))
    inner = slice(15, -15)  # away from the edges, where the ends are repeated
    err_in = np.sqrt(np.mean((noisy - clean)[inner] ** 2))
    err_out = np.sqrt(np.mean((out - clean)[inner] ** 2))
    assert err_out < 0.5 * err_in
    assert out.dtype == np.float32 and out.shape == noisy.shape and (conf == 1).all()


def test_same_as_interpolation_then_savgol_with_repeated_ends():
    """The reference: np.interp across each lost run, then scipy's savgol_filter(mode='nearest')."""
    rng = np.random.default_rng(3)
    _, pos = _walk(rng, 90)
    conf = np.ones(pos.shape[:2], np.float32)
    hand, foot, head = JOINT_INDEX["right_hand"], JOINT_INDEX["right_foot"], JOINT_INDEX["head"]
    conf[20:28, hand] = 0.0  # a hand lost for 8 frames
    conf[50:53, foot] = 0.0  # a foot for 3
    conf[60:64, head] = 0.0  # the head (a core joint) for 4
    pos[conf == 0] += 5.0  # where NiTE's stale guess went: must not leak in
    p = DenoiseParams()
    out, oc = denoise(pos, conf, p)
    ref = pos.astype(np.float64).copy()
    t = np.arange(len(pos))
    for j in (hand, foot, head):
        good = conf[:, j] > 0
        for a in range(3):
            ref[~good, j, a] = np.interp(t[~good], t[good], pos[good, j, a])
    core = [JOINT_INDEX[j] for j in CORE_JOINTS]
    limbs = [j for j in range(15) if j not in core]
    assert p.core_order != p.order and hand in limbs and foot in limbs and head in core
    want = np.empty_like(ref)
    want[:, limbs] = signal.savgol_filter(ref[:, limbs], p.window, p.order, axis=0, mode="nearest")
    want[:, core] = signal.savgol_filter(ref[:, core], p.window, p.core_order, axis=0, mode="nearest")
    assert np.allclose(out, want, atol=1e-5)
    assert (oc[20:28, hand] == FILLED_CONFIDENCE).all() and (oc[50:53, foot] == FILLED_CONFIDENCE).all()
    assert (oc[60:64, head] == FILLED_CONFIDENCE).all()


def test_interpolation_is_exact_on_a_line_and_a_long_gap_is_held():
    n = 80
    pos = np.zeros((n, 15, 3))
    pos[:, :, 0] = np.arange(n)[:, None] * 0.01  # every joint moves along x at constant speed
    conf = np.ones((n, 15), np.float32)
    conf[10:20, 3] = 0.0  # 10 frames: interpolated
    conf[40:70, 4] = 0.0  # 30 frames, longer than max_gap_frames: held
    out, oc = denoise(pos, conf, DenoiseParams(max_gap_frames=15, window=1))
    assert np.allclose(out[:, 3], pos[:, 3], atol=1e-6)  # a line is its own interpolation
    held = out[40:55, 4, 0]  # frames whose next valid one is beyond the lookahead
    assert np.allclose(held, pos[39, 4, 0]) and (oc[40:55, 4] == 0).all()
    assert np.allclose(out[55:70, 4, 0], np.interp(np.arange(55, 70), [39, 70], pos[[39, 70], 4, 0]), atol=1e-6)


def test_joint_not_seen_yet_takes_its_first_position_and_one_never_seen_stays_lost():
    pos = np.ones((40, 15, 3))
    conf = np.ones((40, 15), np.float32)
    conf[:5, 2] = 0.0
    pos[5:, 2] = 2.0
    conf[:, 9] = 0.0
    pos[:, 9] = np.nan
    out, oc = denoise(pos, conf, DenoiseParams(window=1))
    assert np.allclose(out[:5, 2], 2.0) and (oc[:5, 2] == FILLED_CONFIDENCE).all()
    assert np.isnan(out[:, 9]).all() and (oc[:, 9] == 0).all()


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 70), chunk=st.integers(1, 9), seed=st.integers(0, 2 ** 16),
       gap=st.integers(0, 20), window=st.sampled_from([1, 5, 21]))
def test_streaming_equals_batch_and_output_is_final_after_the_delay(n, chunk, seed, gap, window):
    rng = np.random.default_rng(seed)
    pos = rng.normal(0, 1, (n, 15, 3))
    conf = np.where(rng.random((n, 15)) < 0.2, 0.0, 1.0).astype(np.float32)
    p = DenoiseParams(max_gap_frames=gap, window=window, order=min(4, window - 1) if window > 1 else 0,
                      core_order=min(3, window - 1) if window > 1 else 0)
    whole, whole_c = denoise(pos, conf, p)
    d = PoseDenoiser(p)
    got = []
    for i in range(n):
        got += d.push(pos[i], conf[i])
        # a frame is returned exactly when the one `delay` frames later has arrived
        assert len(got) == max(0, i + 1 - p.delay)
    got += d.finish()
    assert len(got) == n
    assert np.array_equal(np.stack([g for g, _ in got]), whole, equal_nan=True)
    assert np.array_equal(np.stack([c for _, c in got]), whole_c)
    # what comes after frame i + delay does not change frame i
    if n > p.delay + 1:
        cut = n - p.delay - 1
        later = pos.copy()
        later[cut + p.delay + 1:] += 10.0
        again, _ = denoise(later, conf, p)
        assert np.array_equal(again[:cut + 1], whole[:cut + 1], equal_nan=True)


def test_bad_input_is_one_clear_error():
    with pytest.raises(MotionkeysError, match="odd"):
        DenoiseParams(window=4)
    with pytest.raises(MotionkeysError, match="order"):
        DenoiseParams(window=5, order=5)
    with pytest.raises(MotionkeysError, match="core_order"):
        DenoiseParams(window=5, core_order=-1)
    with pytest.raises(MotionkeysError, match=r"\[frames, 15, 3\]"):
        denoise(np.zeros((4, 14, 3)))
    d = PoseDenoiser()
    d.finish()
    with pytest.raises(MotionkeysError, match="after finish"):
        d.push(np.zeros((15, 3)))
    assert denoise(np.zeros((0, 15, 3)))[0].shape == (0, 15, 3)
