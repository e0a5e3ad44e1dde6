"""capture.perform: cleaning, start/end detection, the whole replay -> ZeroMQ -> extractor -> server path."""
from __future__ import annotations

import os
import selectors
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from capture.perform import (
    BREAK, CleanFrame, FrameCleaner, PerformParams, Performer, Segmenter, check_keys, subscribed_frames,
)
from capture.publish import PosePublisher, PoseSubscriber
from capture.replay import open_source
from capture.simulate import simulate, write_track
from capture.wire import EndOfStream, PoseFrame
from keys.errors import MotionkeysError

ROOT = Path(__file__).resolve().parents[1]


def _pf(seq: int, pos: np.ndarray, conf: np.ndarray | None = None) -> PoseFrame:
    return PoseFrame(seq=seq, t=seq / 30, user=1, positions=np.asarray(pos, np.float32),
                     confidence=np.ones(15, np.float32) if conf is None else np.asarray(conf, np.float32))


def test_cleaner_fills_gaps_and_breaks_long_ones():
    c = FrameCleaner(PerformParams(max_gap_frames=5))
    a, b = np.zeros((15, 3)), np.full((15, 3), 0.3)
    assert len(c.push(_pf(0, a))) == 1
    out = c.push(_pf(3, b))  # two frames missing
    assert len(out) == 3 and c.stats.gaps == 1 and c.stats.filled == 2
    assert np.allclose(out[0].positions, 0.1) and np.allclose(out[1].positions, 0.2)
    out = c.push(_pf(20, b))  # too long: the stream breaks
    assert out[0] is BREAK and isinstance(out[1], CleanFrame) and c.stats.breaks == 1
    assert c.push(_pf(20, b)) == [] and c.push(_pf(7, b)) == [] and c.stats.out_of_order == 2


def test_cleaner_nan_low_confidence_and_spikes():
    c = FrameCleaner()
    p = np.zeros((15, 3))
    c.push(_pf(0, p))
    q = p.copy()
    q[3] = np.nan
    conf = np.ones(15)
    conf[4] = 0.0
    out = c.push(_pf(1, q, conf))[0]
    assert out.confidence[3] == 0 and c.stats.nan_joints == 1 and c.stats.low_confidence_joints == 1
    spike = p.copy()
    spike[5] += [0.8, 0, 0]
    assert c.push(_pf(2, spike))[0].confidence[5] == 0 and c.stats.jitter_joints == 1
    assert c.push(_pf(3, p))[0].confidence[5] == 1  # back: it was a one-frame spike
    # a joint that really moved far stays flagged for one frame only
    far = p.copy()
    far[6] += [1.0, 0, 0]
    c.push(_pf(4, far))
    assert c.push(_pf(5, far))[0].confidence[6] == 1


def test_spike_bar_rises_with_the_sensors_own_jitter():
    """Far from the sensor the depth noise alone misses the constant-velocity prediction by
    more than 0.3 m: the bar follows the typical miss (PerformParams.spike_factor), so such
    noise is not flagged, while a jump well above it still is."""
    rng = np.random.default_rng(5)
    noisy = FrameCleaner()
    fixed = FrameCleaner(PerformParams(spike_factor=0.0))
    for i in range(200):
        p = rng.normal(0, 0.06, (15, 3))  # ~0.25 m typical miss of the prediction
        if i == 150:
            p[4] += [2.5, 0, 0]
        out = noisy.push(_pf(i, p))[0]
        fixed.push(_pf(i, p))
        if i == 150:
            assert out.confidence[4] == 0  # the jump is a spike
    assert fixed.stats.jitter_joints > 100  # the fixed 0.3 m bar flags the noise itself
    assert noisy.stats.jitter_joints <= 10  # the adaptive one hardly any of it


def _still_move_still(seconds_still=1.5, seconds_move=2.0):
    frames = []
    n_still, n_move = int(seconds_still * 30), int(seconds_move * 30)
    base = np.random.default_rng(0).normal(0, 0.3, (15, 3)) + [0, 1, 0]
    for i in range(n_still + n_move + n_still):
        p = base.copy()
        if n_still <= i < n_still + n_move:
            p[5] += [0.4 * np.sin(i / 3), 0.2 * np.cos(i / 3), 0]  # a waving hand, ~1.5 m/s
        frames.append(CleanFrame(p.astype(np.float32), np.ones(15, np.float32)))
    return frames, n_still, n_move


def test_segmenter_motion_after_stillness_and_back():
    frames, n_still, n_move = _still_move_still()
    seg = Segmenter(PerformParams(start_speed=0.05, stop_speed=0.02, hold_s=0.5, preroll_s=0.5))
    events = []
    for i, f in enumerate(frames):
        events += [(i, k) for k, _ in seg.push(f)]
    starts = [i for i, k in events if k == "start"]
    ends = [i for i, k in events if k == "end"]
    assert len(starts) == 1 and len(ends) == 1
    assert n_still <= starts[0] <= n_still + 10
    assert n_still + n_move <= ends[0] <= n_still + n_move + 25


def test_segmenter_window():
    frames, n_still, _ = _still_move_still(seconds_move=4)
    seg = Segmenter(PerformParams(start_speed=0.05, window_s=1.0, preroll_s=0.5))
    lengths, current = [], 0
    for f in frames:
        for kind, payload in seg.push(f):
            if kind == "start":
                current = len(payload)
            elif kind == "frame":
                current += 1
            elif kind == "end":
                lengths.append(current)
    assert lengths and lengths[0] == 45  # preroll 15 + window 30


@pytest.fixture(scope="module")
def alphabets():
    from keys.registry import default_registry
    return default_registry().alphabets()


def _performance(tmp_path, kind="wave_right", seed=3) -> Path:
    """A synthetic performance framed by stillness, recorded through the simulated sensor."""
    from keys.synth import generate
    from keys.motion import Motion
    m = generate(kind, seed=seed)
    still = np.repeat(m.positions[:1], 45, axis=0)
    tail = np.repeat(m.positions[-1:], 45, axis=0)
    padded = Motion(positions=np.concatenate([still, m.positions, tail]), fps=m.fps, name=m.name)
    path = tmp_path / f"{kind}.npz"
    write_track(simulate(padded, seed=seed), path)
    return path


def test_performer_queries_each_performance(tmp_path, alphabets):
    path = _performance(tmp_path)
    asked = []

    class Page:
        total, results, elapsed_ms = 0, (), 0.5

    perf = Performer(alphabets, lambda q, n: asked.append((q, n)) or Page(), atom_limit=321)
    results = list(perf.run(open_source(path)()))
    assert len(results) == 1, [r.error for r in results]
    r = results[0]
    # one query per selected key that varies, each asked for atom_limit results
    assert r.queries and asked == [(q, 321) for q in r.queries] and r.keys and not r.error
    assert all(q.split(":", 1)[0] in r.keys for q in r.queries)
    assert r.page.total == 0 and r.page.stats["atoms"] == len(r.queries)
    assert r.frames >= 60 and r.keyframes > 3
    assert set(r.timings) >= {"finish_ms", "build_ms", "query_ms", "total_ms"}
    with pytest.raises(MotionkeysError, match="did you mean"):
        check_keys(["suport"], alphabets)


def test_replayed_recording_gives_offline_key_sequences(tmp_path, alphabets):
    """replay -> ZeroMQ -> StreamingExtractor == keys.extract.extract of the same recording."""
    from keys.extract import extract
    from keys.recording import read_recording
    from tests.test_replay import replay_through_zeromq

    path = _performance(tmp_path, "jump", 1)
    received, ext = replay_through_zeromq(path, "inproc://perform-equal")
    assert len(received) == read_recording(path).num_frames
    online = ext.sequences()
    offline = extract(read_recording(path)).sequences
    assert set(online) == set(offline)
    for k in offline:
        assert np.array_equal(online[k].symbols, offline[k].symbols), k
        assert np.array_equal(online[k].frames, offline[k].frames), k


def test_subscriber_that_lags_skips_ahead():
    endpoint = "inproc://perform-lag"
    sub = PoseSubscriber(endpoint)
    pub = PosePublisher(endpoint, settle_s=0.1, hwm=0)
    try:
        for i in range(90):
            pub.send(_pf(i, np.zeros((15, 3))))
        pub.send_end()
        time.sleep(0.1)
        now = [0.0]

        def clock():
            now[0] += 0.5  # each frame takes us 0.5 s: far slower than 30 Hz
            return now[0]

        got = list(subscribed_frames(sub, max_lag_s=1.0, clock=clock))
        seqs = [m.seq for m in got if isinstance(m, PoseFrame)]
        assert isinstance(got[-1], EndOfStream)
        assert len(seqs) < 20 and seqs[-1] == 89 and sub.stats.skipped > 50
    finally:
        sub.close()
        pub.close()


# --------------------------------------------------------------------------- end to end

def _read_line(proc, timeout):
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    return proc.stdout.readline() if sel.select(timeout) else "<no output>"


@pytest.fixture(scope="module")
def synth_index(tmp_path_factory):
    """A real index of synthetic motions (two of each kind), on disk."""
    from index.build import build_index
    from keys.extract import extract, extract_values
    from keys.registry import default_registry
    from keys.synth import generate
    from keys.vocabulary import build_alphabets

    reg = default_registry()
    motions = [generate(k, seed=s) for k in ("wave_right", "jump", "walk", "squat") for s in (0, 1)]
    values = [extract_values(m, reg)[2] for m in motions]
    alph = build_alphabets(values, reg)
    return build_index([extract(m, reg, alph) for m in motions], alph, tmp_path_factory.mktemp("idx") / "idx")


def test_info_carries_key_statistics(synth_index):
    from capture.keyselect import KeyStats
    from index.engine import open_index

    with open_index(synth_index) as idx:
        info = idx.info()
        stats = KeyStats.from_info(info)
        assert stats is not None and stats.motions == info["motions"] == 8
        assert int(stats.keyframes.sum()) == info["keyframes"] and (stats.keyframes > 0).all()
        for k in info["keys"]:
            c = stats.counts[k["name"]]
            assert len(c) == k["alphabet_size"] and int(c.sum()) == info["keyframes"], k["name"]
        # the counts are the symbols as indexed
        mk = idx.motion_keys(3)
        assert stats.keyframes[3] == len(mk.sequences["support"])
        assert KeyStats.from_info({"index": info, "server": {}}).counts.keys() == stats.counts.keys()


def test_fused_ranking_puts_the_performed_kind_first(synth_index, tmp_path):
    """A jump performed through the simulated sensor, keys chosen with the index's statistics
    (and noise sensitivity), one query per key fused per motion, as `perform` runs it: the
    index's jumps rank above its walks (and the rest)."""
    from capture.perform import stats_from_info
    from index.engine import open_index

    with open_index(synth_index) as idx:
        stats = stats_from_info(idx.info(), idx.alphabets)
        # effort keys of the head vary by sensor jitter; the support pattern does not
        assert stats.noise["flow.head"] > 0.3 > stats.noise["support"]
        perf = Performer(idx.alphabets, lambda q, n: idx.search(q, limit=n), stats=stats)
        results = [r for r in perf.run(open_source(_performance(tmp_path, "jump", 7))()) if r.page is not None]
    assert results, "no performance was queried"
    r = max(results, key=lambda x: x.frames)
    assert len(r.queries) >= 2, r.queries
    names = [x.motion_name for x in r.page.results]
    assert names and "jump" in names[0], names
    walks = [i for i, n in enumerate(names) if "walk" in n]
    jumps = [i for i, n in enumerate(names) if "jump" in n]
    assert not walks or min(walks) > max(jumps), names


@pytest.fixture(scope="module")
def served_index(synth_index):
    """The synthetic index served by `motionkeys serve` on loopback."""
    out = synth_index
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--index", str(out), "--bind",
                             "tcp://127.0.0.1:*", "--workers", "1"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    line = _read_line(proc, 30)
    assert "serving" in line, line
    yield line.split(" on ")[1].split()[0]
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()


def _cli(*args, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "server.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=ROOT)


def test_perform_cli_on_a_recording(served_index, tmp_path):
    path = _performance(tmp_path, "wave_right", 5)
    proc = _cli("perform", "--source", str(path), "--server", served_index, "--json")
    assert proc.returncode == 0, proc.stderr
    import json
    lines = proc.stdout.strip().splitlines()
    doc = json.loads(lines[0])
    assert doc["queries"] and doc["results"], doc
    assert len(doc["results"]) <= 10 and doc["timings_ms"]["server_ms"] > 0 and doc["fused_by"] == "server"
    scores = [r["score"] for r in doc["results"]]
    assert scores == sorted(scores, reverse=True)
    assert "performance(s)" in lines[-1] and "seq gaps" in lines[-1]



@pytest.mark.parametrize("flag", [False, True])
def test_perform_cli_no_denoise_turns_the_stage_off(served_index, tmp_path, monkeypatch, capsys, flag):
    """--no-denoise hands the Performer denoise=None; without it the default denoising runs."""
    import capture.perform as cp
    from server.cli import main

    made = []

    class Spy(cp.Performer):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            made.append(self.denoise)

    monkeypatch.setattr(cp, "Performer", Spy)
    path = _performance(tmp_path, "wave_right", 5)
    args = ["perform", "--source", str(path), "--server", served_index, "--json"] + (["--no-denoise"] if flag else [])
    assert main(args) == 0
    if flag:
        assert made == [None]
    else:
        assert len(made) == 1 and made[0] is not None and made[0] == cp.DEFAULT_DENOISE
    import json
    assert json.loads(capsys.readouterr().out.strip().splitlines()[0])["results"]

def _free_port() -> int:
    """A loopback TCP port nobody listens on now (the replay binds it a moment later)."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_perform_cli_over_zeromq_with_keys(served_index, tmp_path):
    path = _performance(tmp_path, "jump", 2)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    source = f"tcp://127.0.0.1:{_free_port()}"
    perf = subprocess.Popen([sys.executable, "-m", "server.cli", "perform", "--source", source,
                             "--server", served_index, "--keys", "support,com_disp,disp.right_hand"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        sel = selectors.DefaultSelector()
        sel.register(perf.stderr, selectors.EVENT_READ)
        assert sel.select(60), "perform did not start"
        assert "listening for pose frames" in perf.stderr.readline()
        time.sleep(0.3)  # the SUB socket connects while the publisher binds and settles
        rep = _cli("replay", str(path), "--publish", source, "--speed", "max")
        assert rep.returncode == 0, rep.stderr
        out, err = perf.communicate(timeout=60)
    finally:
        if perf.poll() is None:
            perf.kill()
    assert perf.returncode == 0, err
    assert "query: support:" in out and "results (fused over" in out and "by the server)" in out, out
    # the jump (with explicit keys) finds the index's jumps first
    first = [ln for ln in out.splitlines() if ln.strip().startswith("1. ")]
    assert first and "jump" in first[0], out


def test_server_fusion_gives_the_client_side_results(served_index, tmp_path):
    """One fuse request (a server with the op) and one query per atom fused here (an older
    server) give the same ranked results, spans and all, for the same performance."""
    from capture.perform import alphabets_from_info, atom_limit_from_info, server_fuses, stats_from_info
    from server.client import Client

    frames = list(open_source(_performance(tmp_path, "jump", 7))())
    with Client(served_index, timeout_s=10, retries=0) as c:
        info = c.info()
        assert server_fuses(info) and not server_fuses({"index": {}, "server": {"protocol": 1}})
        assert atom_limit_from_info(info, True) == atom_limit_from_info(info, False) == 1000
        assert atom_limit_from_info({"server": {"limits": {"max_limit": 50, "max_atom_limit": 10000}}}, False) == 50
        alphabets = alphabets_from_info(info)
        stats = stats_from_info(info, alphabets)
        runs = {}
        for by in ("server", "client"):
            perf = Performer(alphabets, lambda q, n: c.query(q, limit=n), stats=stats, limit=10,
                             fuse_fn=c.fuse if by == "server" else None)
            runs[by] = [r for r in perf.run(frames) if r.page is not None]
    server, client = runs["server"], runs["client"]
    assert server and [r.fused_by for r in server] == ["server"] * len(server)
    assert [r.fused_by for r in client] == ["client"] * len(client)
    assert [r.queries for r in server] == [r.queries for r in client]
    for a, b in zip(server, client):
        assert a.page.results == b.page.results and a.page.results and a.page.total == b.page.total
        assert a.page.stats["atom_totals"] == b.page.stats["atom_totals"]
        assert {m.path.split(".")[0] for r in a.page.results for m in r.matches} <= {str(i) for i in range(len(a.queries))}
    with pytest.raises(ValueError):
        Performer(alphabets, None)


def test_perform_server_down_is_a_clear_error(tmp_path):
    t0 = time.monotonic()
    proc = _cli("perform", "--source", str(tmp_path / "x.npz"), "--server", "tcp://127.0.0.1:5999",
                "--timeout", "0.3", "--retries", "2")
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("motionkeys: error: no reply from tcp://127.0.0.1:5999")
    assert "3 attempt(s)" in proc.stderr and time.monotonic() - t0 < 30


def test_keys_list():
    proc = _cli("perform", "--keys", "list")
    assert proc.returncode == 0 and "support" in proc.stdout and len(proc.stdout.splitlines()) >= 43
