"""capture.noisestats: build-time sensor-noise sensitivity, stored in the index manifest."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from capture.keyselect import KeyStats
from capture.noisestats import NoisePlan, choose_sample, crop, motions_noise
from index.build import build_index
from index.engine import open_index
from index.format import IndexFormatError, read_manifest
from keys.alphabet import Alphabet
from keys.motion import Motion
from keys.sequence import KeySequence, MotionKeys

NUMERIC = Alphabet(0.0, 9.0, 1.0)


@given(st.lists(st.floats(0.1, 120.0), min_size=0, max_size=60), st.integers(1, 8),
       st.floats(5.0, 600.0), st.integers(0, 3))
def test_sample_is_bounded_seeded_and_sorted(durations, every, max_seconds, seed):
    plan = NoisePlan(every=every, max_seconds=max_seconds, clip_seconds=30.0, seed=seed)
    chosen = choose_sample(durations, plan)
    assert chosen == sorted(set(chosen)) and all(0 <= i < len(durations) for i in chosen)
    assert len(chosen) <= math.ceil(len(durations) / every)
    assert sum(min(durations[i], 30.0) for i in chosen) <= max_seconds + 1e-9
    assert chosen == choose_sample(durations, plan)  # deterministic per seed


def test_sample_spreads_over_the_database_and_respects_the_cap():
    durations = [10.0] * 400
    chosen = choose_sample(durations, NoisePlan(every=4, max_seconds=200.0, seed=0))
    assert len(chosen) == 20  # the cap (20 x 10 s), not the first files
    assert chosen[0] < 100 and chosen[-1] > 300
    assert len(choose_sample(durations, NoisePlan(every=4, max_seconds=1e9))) == 100
    assert choose_sample(durations, NoisePlan(seed=1)) != choose_sample(durations, NoisePlan(seed=0))
    assert choose_sample([], NoisePlan()) == []


def test_crop_keeps_the_first_seconds(rng):
    m = Motion(rng.normal(size=(300, 15, 3)).astype(np.float32), 60.0, "m", np.ones((300, 15), np.float32))
    c = crop(m, 2.0)
    assert c.num_frames == 120 and np.array_equal(c.positions, m.positions[:120]) and c.confidence.shape == (120, 15)
    assert crop(m, 10.0) is m


def test_noise_on_synthetic_motions_is_deterministic_and_ranks_fragile_keys():
    from keys.registry import default_registry
    from keys.synth import generate

    alphabets = default_registry().alphabets()
    motions = [generate(kind, seed=3) for kind in ("walk", "wave_right", "squat")]
    plan = NoisePlan(every=1)
    noise = motions_noise(motions, alphabets, plan=plan)
    assert set(noise) == set(alphabets) and all(0.0 <= v <= 1.0 for v in noise.values())
    assert noise == motions_noise(motions, alphabets, plan=plan)
    # effort keys of the head follow the sensor's jitter; which feet carry the body does not
    assert noise["flow.head"] > 0.5 > 0.1 > noise["support"]
    assert motions_noise([], alphabets) == {}


def _db():
    f = np.arange(6)
    seqs = {"k": KeySequence("k", f, f / 30.0, np.array([0, 0, 1, 1, 2, 2])),
            "j": KeySequence("j", f, f / 30.0, np.array([3, 3, 3, 4, 4, 4]))}
    return [MotionKeys("a", 0.2, 30.0, seqs)], {"k": NUMERIC, "j": NUMERIC}


def test_key_noise_round_trips_through_the_manifest(tmp_path):
    db, al = _db()
    path = build_index(db, al, tmp_path / "idx", key_noise={"k": 0.25, "j": 0.0, "not_indexed": 0.5})
    manifest = json.loads((path / "manifest.json").read_text())
    assert manifest["key_noise"] == {"k": 0.25, "j": 0.0}  # only indexed keys
    with open_index(path) as idx:
        stats = KeyStats.from_info(idx.info())
    assert stats.noise == {"k": 0.25, "j": 0.0}


def test_an_index_without_key_noise_still_reads_and_perform_estimates_it(tmp_path, monkeypatch):
    import capture.keyselect
    from capture.perform import stats_from_info

    db, al = _db()
    path = build_index(db, al, tmp_path / "old")
    assert "key_noise" not in read_manifest(path)
    calls = []
    monkeypatch.setattr(capture.keyselect, "synthetic_noise", lambda alphabets, **kw: calls.append(1) or {"k": 0.5})
    with open_index(path) as idx:
        assert stats_from_info(idx.info(), al).noise == {"k": 0.5} and calls == [1]
    with open_index(build_index(db, al, tmp_path / "new", key_noise={"k": 0.1, "j": 0.2})) as idx:
        assert stats_from_info(idx.info(), al).noise == {"k": 0.1, "j": 0.2} and calls == [1]  # no estimate


@pytest.mark.parametrize("bad", [{"k": 1.5}, {"k": "x"}, {"k": True}, [0.1]])
def test_a_bad_key_noise_field_is_refused_on_open(tmp_path, bad):
    db, al = _db()
    path = build_index(db, al, tmp_path / "idx")
    mf = path / "manifest.json"
    m = json.loads(mf.read_text())
    m["key_noise"] = bad
    mf.write_text(json.dumps(m))
    with pytest.raises(IndexFormatError, match="key_noise"):
        read_manifest(path)


def test_build_from_files_measures_noise_on_the_database(shared_data, tmp_path):
    import shutil

    from index.build import build_from_files
    from keys.io import load_motion

    src = tmp_path / "src"
    src.mkdir()
    for f in sorted((shared_data / "bandai1").rglob("*.bvh"))[::20]:  # 9 clips of several contents
        shutil.copy(f, src / f.name)
    keys = ["support", "travel", "flow.head", "action.torso"]
    path, _ = build_from_files([src], tmp_path / "idx", keys=keys, jobs=2)
    manifest = read_manifest(path)
    noise = manifest["key_noise"]
    assert set(noise) == set(keys) and noise["flow.head"] > 0.3 > noise["support"]
    assert manifest["build"]["noise"]["seed"] == 0
    # the same figures as measured on the motions in memory (same sample, crops, seeds)
    with open_index(path) as idx:
        alphabets = {k: idx.alphabets[k] for k in keys}
    motions = [load_motion(f) for f in sorted(src.iterdir())]
    again = motions_noise(motions, alphabets)
    assert all(abs(again[k] - noise[k]) < 1e-3 for k in keys)
    plain, _ = build_from_files([src], tmp_path / "plain", keys=keys, jobs=1, noise=False)
    assert "key_noise" not in read_manifest(plain)
