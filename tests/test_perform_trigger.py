"""`perform --trigger key`: capture.perform.KeySegmenter (start/end at explicit events) and the CLI."""
from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from capture.perform import CleanFrame, KeySegmenter, PerformParams, Performer
from capture.replay import open_source
from tests.test_perform import ROOT, _cli, _performance, served_index, synth_index  # noqa: F401 (fixtures)


def _frames(n: int, seed: int = 0, move: bool = True) -> list[CleanFrame]:
    """n frames of a body whose right hand waves (or holds still), a seeded random pose."""
    base = np.random.default_rng(seed).normal(0, 0.3, (15, 3)) + [0, 1, 0]
    out = []
    for i in range(n):
        p = base.copy()
        if move:
            p[5] += [0.4 * np.sin(i / 3), 0.2 * np.cos(i / 3), 0]
        out.append(CleanFrame(p.astype(np.float32), np.ones(15, np.float32)))
    return out


def _run(seg: KeySegmenter, frames, presses: dict[int, str]):
    """Push frames, calling the named event before frame i; (i, kind, n_payload) per event."""
    events = []
    for i, f in enumerate(frames):
        if i in presses:
            getattr(seg, presses[i])()
        for kind, payload in seg.push(f):
            events.append((i, kind, len(payload) if kind == "start" else 0))
    return events


def test_start_and_end_exactly_at_the_presses_with_the_preroll():
    seg = KeySegmenter(PerformParams(preroll_s=0.5))
    frames = _frames(120)
    events = _run(seg, frames, {40: "press", 90: "press"})
    starts = [e for e in events if e[1] == "start"]
    ends = [e for e in events if e[1] == "end"]
    # the frame after the press starts: it is the last of 15 preroll frames (0.5 s at 30 Hz)
    assert starts == [(40, "start", 15)]
    assert ends == [(90, "end", 0)]  # ends before the frame after the second press
    assert [i for i, k, _ in events if k == "frame"] == list(range(41, 90))
    assert not seg.active and seg.detect_wait_s == 0.0


def test_early_press_keeps_what_preroll_there_is_and_mark_start_end():
    seg = KeySegmenter(PerformParams(preroll_s=1.0))
    events = _run(seg, _frames(60), {3: "mark_start", 10: "mark_start", 20: "mark_end", 25: "mark_end",
                                     30: "mark_start"})
    assert [(i, k, n) for i, k, n in events if k != "frame"] == [
        (3, "start", 4), (20, "end", 0), (30, "start", 11)]  # repeated marks change nothing


def test_window_ends_a_key_started_performance():
    seg = KeySegmenter(PerformParams(preroll_s=0.5, window_s=1.0))
    events = _run(seg, _frames(150), {20: "press"})
    ends = [i for i, k, _ in events if k == "end"]
    assert ends == [50]  # 30 frames (1 s) after the start frame
    # the window ended it: the next press starts a new one (it does not "end" the old one)
    seg.press()
    assert seg.push(_frames(1)[0])[0][0] == "start"


def test_close_ends_the_running_performance_and_stops_triggering():
    seg = KeySegmenter(PerformParams(preroll_s=0.2))
    events = _run(seg, _frames(60), {5: "press", 20: "close", 30: "press", 40: "mark_start"})
    assert [(i, k) for i, k, _ in events if k != "frame"] == [(5, "start"), (20, "end")]
    assert seg.closed and not seg.active


def test_events_from_another_thread_and_on_event():
    said = []
    seg = KeySegmenter(PerformParams(preroll_s=0.2), on_event=said.append)
    frames = _frames(10)
    seg.push(frames[0])
    t = threading.Thread(target=seg.press)
    t.start()
    t.join()
    assert seg.push(frames[1])[0][0] == "start" and said == ["start"]
    assert seg.reset() == [("end", None)] and said == ["start", "end"]  # a break ends it
    assert seg.reset() == []


@pytest.fixture(scope="module")
def alphabets():
    from keys.registry import default_registry
    return default_registry().alphabets()


class _Page:
    total, results, elapsed_ms = 0, (), 0.5


def test_performer_with_key_presses_queries_the_frames_between_them(tmp_path, alphabets):
    """A recording (1.5 s still, the jump, 1.5 s still): presses at chosen frames, the
    performance holds exactly the frames between them plus the preroll, and is queried."""
    path = _performance(tmp_path, "jump", 1)
    seg = KeySegmenter(PerformParams())
    asked = []
    perf = Performer(alphabets, lambda q, n: asked.append(q) or _Page(), segmenter=seg)
    results = []
    for i, f in enumerate(open_source(path)()):
        if i in (40, 130):
            seg.press()
        results += perf.feed(f)
    results += perf.flush()
    assert len(results) == 1, [r.error for r in results]
    r = results[0]
    assert r.frames == 30 + (130 - 41) and not r.error and r.queries and asked == r.queries
    assert r.timings["detect_wait_ms"] == 0.0


def test_still_performance_between_presses_is_a_clear_no_query(alphabets):
    seg = KeySegmenter(PerformParams(preroll_s=0.5))
    perf = Performer(alphabets, lambda q, n: pytest.fail("a still performance must not query"), segmenter=seg)
    from tests.test_perform import _pf
    still = np.random.default_rng(1).normal(0, 0.3, (15, 3)) + [0, 1, 2.5]
    results = []
    for i in range(120):
        if i in (20, 100):
            seg.press()
        results += perf.feed(_pf(i, still))
    assert len(results) == 1
    assert results[0].error and not results[0].queries and results[0].page is None


def test_perform_cli_trigger_key_on_a_recording(served_index):  # noqa: F811
    """The CLI on the committed jump recording, Enter presses given by the test hook."""
    proc = _cli("perform", "--source", str(ROOT / "recordings" / "jump.npz"), "--server", served_index,
                "--trigger", "key", "--trigger-presses-at", "40,130", "--json")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    docs = [json.loads(x) for x in lines if x.startswith("{")]
    assert len(docs) == 1 and docs[0]["frames"] == 30 + (130 - 41), lines
    assert docs[0]["queries"] and docs[0]["results"] and docs[0]["timings_ms"]["detect_wait_ms"] == 0
    assert "performing... press Enter to stop" in proc.stderr and "performance ended" in proc.stderr
    assert "1 performance(s)" in lines[-1]


def test_perform_cli_trigger_key_window_and_bad_hook(served_index):  # noqa: F811
    proc = _cli("perform", "--source", str(ROOT / "recordings" / "jump.npz"), "--server", served_index,
                "--trigger", "key", "--trigger-presses-at", "40", "--window", "2", "--json")
    assert proc.returncode == 0, proc.stderr
    docs = [json.loads(x) for x in proc.stdout.splitlines() if x.startswith("{")]
    assert len(docs) == 1 and docs[0]["frames"] == 30 + 60
    bad = _cli("perform", "--source", "x.npz", "--server", served_index, "--trigger-presses-at", "4")
    assert bad.returncode == 2 and "is for --trigger key" in bad.stderr


def test_performer_extracts_the_denoised_frames(alphabets, monkeypatch):
    """The extractor sees exactly capture.denoise of the performance's frames (the delay
    flushed at the end); ``denoise=None`` gives it the cleaned frames as they are."""
    import capture.querybuild as qb
    from capture.denoise import DenoiseParams, denoise
    from keys.extract import extract
    from keys.motion import Motion

    frames = _frames(90, seed=4)
    frames[30] = CleanFrame(frames[30].positions, np.where(np.arange(15) == 5, 0.0, 1.0).astype(np.float32))
    seen = []
    real = qb.plan_performance
    monkeypatch.setattr(qb, "plan_performance", lambda seqs, *a, **k: seen.append(seqs) or real(seqs, *a, **k))
    pos = np.stack([f.positions for f in frames])
    conf = np.stack([f.confidence for f in frames])
    for params in (DenoiseParams(), None):
        seg = KeySegmenter(PerformParams(preroll_s=1 / 30))
        perf = Performer(alphabets, lambda q, n: _Page(), segmenter=seg, denoise=params)
        seg.mark_start()
        for f in frames:  # the performer's own stages after the cleaner (which would keep these frames)
            for kind, payload in seg.push(f):
                if kind == "start":
                    perf._start(payload)
                elif kind == "frame":
                    perf._push(payload)
        seg.close()
        assert perf._end() is not None
        p, c = (pos, conf) if params is None else denoise(pos, conf, params)
        want = extract(Motion(p, 30.0, "x", c), perf.registry, alphabets).sequences
        got = seen[-1]
        assert set(got) == set(want)
        for k in want:
            assert np.array_equal(got[k].symbols, want[k].symbols), (params, k)
            assert np.array_equal(got[k].frames, want[k].frames), (params, k)
    assert any(not np.array_equal(seen[0][k].symbols, seen[1][k].symbols) for k in seen[0])


def test_frames_accepted_before_finish_give_the_pushed_sequences(alphabets):
    """capture.perform.accept_frames (the denoiser's tail, one pass in finish) == push one by one."""
    from capture.perform import accept_frames
    from keys.stream import StreamingExtractor

    frames = _frames(100, seed=9)
    conf = np.ones(15, np.float32)
    conf[6] = 0.0  # a lost joint in the tail: held alike
    frames[90] = CleanFrame(frames[90].positions, conf)
    for cut in (20, 60, 75):  # before the body is measured, mid-way, near the end
        a, b = StreamingExtractor(alphabets=alphabets), StreamingExtractor(alphabets=alphabets)
        for i, f in enumerate(frames[:cut]):
            a.push(f.positions, i / 30, f.confidence)
            b.push(f.positions, i / 30, f.confidence)
        for i, f in enumerate(frames[cut:], cut):
            a.push(f.positions, i / 30, f.confidence)
        accept_frames(b, [(f.positions, f.confidence) for f in frames[cut:]])
        a.finish()
        b.finish()
        sa, sb = a.sequences(), b.sequences()
        assert b.frames_received == a.frames_received == len(frames)
        for k in sa:
            assert np.array_equal(sa[k].symbols, sb[k].symbols) and np.array_equal(sa[k].frames, sb[k].frames), (cut, k)


def test_warm_plans_a_made_up_performance_over_every_key_and_leaves_no_trace(alphabets, monkeypatch):
    import capture.querybuild as qb

    seen = []
    real = qb.plan_performance

    def spy(seqs, keys, alphs, **kw):
        seen.append((sorted(seqs), {len(s) for s in seqs.values()}, keys))
        return real(seqs, keys, alphs, **kw)

    monkeypatch.setattr(qb, "plan_performance", spy)
    asked = []
    perf = Performer(alphabets, lambda q, n: asked.append(q) or _Page(), keys=None)
    assert perf.warm(keyframes=30) >= 0.0
    assert seen == [(sorted(alphabets), {30}, None)]  # the real planner, every key, as _end calls it
    assert asked == [] and perf._count == 0 and perf._extractor is None  # nothing queried or counted
    assert perf.flush() == []  # no performance left pending by the warm-up
