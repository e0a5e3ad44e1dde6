"""Procedural motion synthesiser: seeded, reproducible motions on the 15 NiTE2 joints.

The sample database of the demo, the source of the committed recordings, and a generator for
tests and benchmarks. ``generate(kind, seed=...)`` returns a ``keys.motion.Motion`` (float32
``[F, 15, 3]`` metres, y up, floor at y = 0); the same arguments always give identical arrays.

Every kind is planned in the body's own frame (facing +z, left +x) by one of the planners
(``keys.synth_gait`` for stepping, ``keys.synth_moves`` for in-place and airborne motions,
``keys.synth_cartwheel``), assembled with exact bone lengths by two-bone IK
(``keys.synth_body``), then turned to face ``facing`` and optionally given sensor-like noise.
Physical plausibility the keys rely on: feet that carry weight stay planted on the floor
(no sliding, by construction), flight phases are ballistic, the pelvis stays over the support,
speeds are human (walk ~1.3 m/s, run ~3 m/s), tracks are C1 (noise aside). See docs/synth.md.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np

from keys.errors import MotionkeysError
from keys.joints import JOINT_INDEX
from keys.motion import Motion
from keys.synth_body import Body, assemble, minjerk, rot_y
from keys.synth_cartwheel import cartwheel
from keys.synth_gait import stepping
from keys.synth_moves import hop, jump, jumping_jacks, kick, punch, squat, stand, wave

log = logging.getLogger(__name__)

VERSION = 1  # bump when the same arguments start giving different motions

#: kind -> default duration (s). Order is the order of ``KINDS``.
_DURATIONS: dict[str, float] = {
    "stand": 3.0,
    "walk": 6.0,
    "walk_backward": 5.0,
    "sidestep_left": 5.0,
    "sidestep_right": 5.0,
    "run": 5.0,
    "jump": 3.0,
    "hop": 4.0,
    "jumping_jacks": 5.0,
    "squat": 5.5,
    "wave_left": 4.0,
    "wave_right": 4.0,
    "wave_both": 4.0,
    "punch": 4.0,
    "kick": 4.0,
    "climb": 6.5,
    "cartwheel": 4.6,
}
#: the shortest duration each kind can be performed in (s)
_MIN_DURATIONS: dict[str, float] = {"cartwheel": 4.6, "jump": 2.6, "hop": 3.0, "jumping_jacks": 3.4,
                                    "squat": 3.0, "kick": 2.2}

KINDS: tuple[str, ...] = tuple(_DURATIONS)

#: named styles -> amplitude factor (how big and energetic the movement is)
STYLES: dict[str, float] = {"normal": 1.0, "energetic": 1.3, "tired": 0.7}

#: the ground-truth contact columns of ``Synthesis.contacts``
CONTACT_LIMBS: tuple[str, ...] = ("left_foot", "right_foot", "left_hand", "right_hand")
#: a planned foot contact holds where the assembled foot joint is within this height (m) of
#: the plan's foot target (the planner's own bound for a flat foot)
FOOT_CONTACT_M = 0.001


@dataclass(frozen=True, eq=False)
class Synthesis:
    """A generated motion and its ground truth: contacts bool ``[F, 4]`` (CONTACT_LIMBS order),
    true where that limb carries weight (touches the floor or a stair tread)."""

    motion: Motion
    contacts: np.ndarray


def _amplitude(style: str | float) -> float:
    if isinstance(style, str):
        if style not in STYLES:
            raise MotionkeysError(f"unknown style {style!r}; expected one of {', '.join(STYLES)} or a number")
        return STYLES[style]
    amp = float(style)
    if not 0.3 <= amp <= 2.0:
        raise MotionkeysError(f"style amplitude must be in [0.3, 2.0], got {amp}")
    return amp


def _plan(kind: str, body: Body, t: np.ndarray, fps: float, speed: float, amp: float, side: str, distance: float):
    if kind == "stand":
        return stand(body, t, fps, speed, amp)
    if kind in ("walk", "walk_backward", "sidestep_left", "sidestep_right", "run", "climb"):
        return stepping(kind, body, t, fps, speed, amp)
    if kind == "jump":
        return jump(body, t, fps, speed, amp, distance=distance)
    if kind == "hop":
        return hop(body, t, fps, speed, amp, side=side)
    if kind == "jumping_jacks":
        return jumping_jacks(body, t, fps, speed, amp)
    if kind == "squat":
        return squat(body, t, fps, speed, amp)
    if kind.startswith("wave_"):
        which = {"wave_left": (True, False), "wave_right": (False, True), "wave_both": (True, True)}[kind]
        return wave(body, t, fps, speed, amp, hands=which)
    if kind == "punch":
        return punch(body, t, fps, speed, amp)
    if kind == "kick":
        return kick(body, t, fps, speed, amp, side=side)
    if kind == "cartwheel":
        return cartwheel(body, t, fps, speed, amp)
    raise AssertionError(kind)


def _sensor_noise(rng: np.random.Generator, shape: tuple[int, ...], std: float, fps: float) -> np.ndarray:
    """Depth-sensor-like jitter: white noise plus a slowly wandering offset per joint (the
    tracker's fit drifts over a few frames), total standard deviation ~``std`` metres."""
    white = rng.normal(0.0, std * 0.8, shape)
    drift = rng.normal(0.0, std * 0.6, shape)
    alpha = np.exp(-1.0 / (0.25 * fps))  # ~0.25 s correlation
    scale = np.sqrt(1 - alpha * alpha)
    for i in range(1, shape[0]):
        drift[i] = alpha * drift[i - 1] + scale * drift[i]
    return white + drift


def synthesize(
    kind: str,
    seed: int = 0,
    *,
    duration: float | None = None,
    fps: float = 30.0,
    height: float = 1.75,
    speed: float = 1.0,
    style: str | float = "normal",
    noise: float = 0.0,
    facing: float = 0.0,
    origin: Sequence[float] = (0.0, 0.0),
    side: str | None = None,
    distance: float | None = None,
    proportions: dict[str, float] | None = None,
    name: str | None = None,
) -> Synthesis:
    """Generate one motion of ``kind`` with its ground-truth contacts (see ``generate``)."""
    if kind not in _DURATIONS:
        raise MotionkeysError(f"unknown motion kind {kind!r}; expected one of: {', '.join(KINDS)}")
    if not 1.0 <= height <= 2.3:
        raise MotionkeysError(f"height must be in [1.0, 2.3] m, got {height}")
    if not 0.3 <= speed <= 2.0:
        raise MotionkeysError(f"speed must be in [0.3, 2.0] (relative), got {speed}")
    if not fps > 0:
        raise MotionkeysError(f"fps must be positive, got {fps}")
    if noise < 0:
        raise MotionkeysError(f"noise must be >= 0 m, got {noise}")
    if side not in (None, "left", "right"):
        raise MotionkeysError(f"side must be 'left' or 'right', got {side!r}")
    amp = _amplitude(style)
    # the seed adds a person's natural variety: proportions and a few percent of amplitude/speed
    rng = np.random.default_rng([int(seed), KINDS.index(kind), VERSION])
    if proportions is None:
        proportions = {
            "leg": float(rng.uniform(0.97, 1.03)),
            "arm": float(rng.uniform(0.97, 1.03)),
            "shoulders": float(rng.uniform(0.94, 1.06)),
            "hips": float(rng.uniform(0.94, 1.06)),
            "trunk": float(rng.uniform(0.98, 1.02)),
        }
    amp_j = amp * float(rng.uniform(0.94, 1.06))
    speed_j = speed * float(rng.uniform(0.96, 1.04))
    side = side or ("right" if rng.random() < 0.5 else "left")
    distance = float(rng.uniform(0.0, 0.5)) if distance is None else float(distance)
    dur = _DURATIONS[kind] / speed ** 0.5 if duration is None else float(duration)
    dur = max(dur, _MIN_DURATIONS.get(kind, 1.0) / speed ** 0.5)
    n = max(int(round(dur * fps)), 2)
    t = np.arange(n) / fps
    body = Body(height=height, proportions=proportions)
    plan = _plan(kind, body, t, fps, speed_j, amp_j, side, distance)
    pos = assemble(body, plan)
    contacts = plan.contacts.copy()
    # a planned foot contact holds only where the assembled foot is on the floor: at the edge
    # of a hop by a tall body the leg's IK cannot quite reach the planned plant, and the foot
    # hangs a millimetre or so above it for a frame or two (hop, seed 12, height 2.0 m)
    for side, limb in enumerate(("left_foot", "right_foot")):
        gap = np.abs(pos[:, JOINT_INDEX[limb], 1] - plan.feet[:, side, 1])
        contacts[:, CONTACT_LIMBS.index(limb)] &= gap < FOOT_CONTACT_M
    # turn to face ``facing`` (0 = +z, pi/2 = +x) and move to ``origin`` (x, z)
    rot = rot_y(np.array([facing]))[0]
    pos = pos @ rot.T
    pos[..., 0] += origin[0]
    pos[..., 2] += origin[1]
    if noise > 0:
        nrng = np.random.default_rng([int(seed), KINDS.index(kind), VERSION, 1])
        pos = pos + _sensor_noise(nrng, pos.shape, noise, fps)
    source: dict[str, Any] = {
        "generator": "keys.synth",
        "version": VERSION,
        "kind": kind,
        "seed": int(seed),
        "height": float(height),
        "speed": float(speed),
        "style": style if isinstance(style, str) else float(style),
        "noise": float(noise),
        "facing": float(facing),
        "side": side,
        "distance": distance,
    }
    motion = Motion(positions=pos.astype(np.float32), fps=float(fps), name=name or f"{kind}-s{seed}", source=source)
    return Synthesis(motion=motion, contacts=contacts)


def generate(kind: str, seed: int = 0, **variation: Any) -> Motion:
    """One synthetic motion of ``kind`` (one of ``KINDS``), reproducible from its arguments.

    variation (all optional):
      duration (s, default per kind), fps (30), height (body height, m, default 1.75),
      speed (relative tempo, 1 = normal: walk 1.3 m/s, run 3 m/s), style ("normal",
      "energetic", "tired", or an amplitude factor 0.3-2), noise (sensor jitter std, m),
      facing (radians about +y; 0 faces +z, pi/2 faces +x), origin ((x, z) start, m),
      side ("left"/"right": the hopping foot or the kicking leg; default from the seed),
      distance (m, forward distance of a jump; default from the seed), proportions
      (segment scale factors {"leg", "arm", "shoulders", "hips", "trunk"}; default from the seed),
      name (default "KIND-sSEED").
    The motion starts and ends standing (except run/walk kinds ramp their speed in and out).
    Raises ``MotionkeysError`` for an unknown kind or a parameter out of range.
    """
    return synthesize(kind, seed, **variation).motion


def sample_corpus(seed: int = 0, n_per_kind: int = 3, *, kinds: Iterable[str] = KINDS, fps: float = 30.0) -> list[Motion]:
    """The embedded sample database: ``n_per_kind`` motions of every kind with varied body
    height (1.2-2.0 m), tempo, style, facing, side and sensor noise, named "KIND-sN"."""
    out = []
    for kind in kinds:
        for j in range(n_per_kind):
            s = seed * 1000 + j
            rng = np.random.default_rng([int(seed), j, KINDS.index(kind), 7])
            style = ("normal", "energetic", "tired")[j % 3] if j < 3 else float(rng.uniform(0.7, 1.3))
            out.append(
                generate(
                    kind,
                    s,
                    fps=fps,
                    height=float(rng.uniform(1.2, 2.0)),
                    speed=float(rng.uniform(0.85, 1.2)),
                    style=style,
                    noise=float(rng.choice([0.0, rng.uniform(0.002, 0.01)])),
                    facing=float(rng.uniform(-np.pi, np.pi)),
                )
            )
    return out


def chain_synthesis(
    kinds: Sequence[str | tuple[str, dict[str, Any]]],
    seed: int = 0,
    *,
    fps: float = 30.0,
    height: float = 1.75,
    facing: float = 0.0,
    blend: float = 0.3,
    name: str | None = None,
) -> Synthesis:
    """``chain`` with the ground-truth contacts of every segment (see ``Synthesis``)."""
    if not kinds:
        raise MotionkeysError("chain needs at least one kind")
    rng = np.random.default_rng([int(seed), 99])
    proportions = {k: float(rng.uniform(lo, hi)) for k, lo, hi in
                   (("leg", 0.97, 1.03), ("arm", 0.97, 1.03), ("shoulders", 0.94, 1.06), ("hips", 0.94, 1.06))}
    pieces: list[np.ndarray] = []
    contact_pieces: list[np.ndarray] = []
    segments = []
    t0 = 0.0
    pelvis_idx = [JOINT_INDEX["left_hip"], JOINT_INDEX["right_hip"]]
    for i, item in enumerate(kinds):
        kind, var = (item, {}) if isinstance(item, str) else item
        var = {"proportions": proportions, "height": height, "facing": facing, **var, "fps": fps}
        syn = synthesize(kind, seed * 100 + i, **var)
        pos = syn.motion.positions.astype(np.float64)
        contacts = syn.contacts
        if pieces:
            prev = pieces[-1][-1]
            shift = prev[pelvis_idx].mean(0) - pos[0, pelvis_idx].mean(0)
            shift[1] = 0.0
            pos = pos + shift
            nb = max(1, int(round(blend * fps)))
            fade = 1.0 - minjerk(np.arange(len(pos)) / nb)
            pos = pos + (prev - pos[0])[None] * fade[:, None, None]
            pos = pos[1:]  # the seam frame is the previous segment's last frame
            contacts = contacts[1:]
        pieces.append(pos)
        contact_pieces.append(contacts)
        dur = len(pos) / fps
        segments.append([kind, round(t0, 6), round(t0 + dur, 6)])
        t0 += dur
    positions = np.concatenate(pieces).astype(np.float32)
    label = name or "chain-" + "-".join(s[0] for s in segments) + f"-s{seed}"
    motion = Motion(positions=positions, fps=float(fps), name=label,
                    source={"generator": "keys.synth", "version": VERSION, "seed": int(seed), "segments": segments})
    return Synthesis(motion=motion, contacts=np.concatenate(contact_pieces))


def chain(
    kinds: Sequence[str | tuple[str, dict[str, Any]]],
    seed: int = 0,
    *,
    fps: float = 30.0,
    height: float = 1.75,
    facing: float = 0.0,
    blend: float = 0.3,
    name: str | None = None,
) -> Motion:
    """One longer motion performing ``kinds`` in order (e.g. ``["stand", "walk", "jump",
    "stand"]``; an item may be ``(kind, variation)``), for sub-clip tests.

    Each segment starts where the previous one ended (the body keeps travelling) and the
    pose difference at the seam fades out over ``blend`` seconds. ``source["segments"]``
    lists ``[kind, start_s, end_s]`` per segment.
    """
    return chain_synthesis(kinds, seed, fps=fps, height=height, facing=facing, blend=blend, name=name).motion
