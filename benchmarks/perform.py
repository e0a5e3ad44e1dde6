"""Query-by-performance latency: end of performance -> printed results, and extractor load.

    python benchmarks/perform.py [--index IDX] [--performances 20] [--per-kind 3] [--path both|server|client]

Without --index it builds a small index of synthetic motions (keys.synth.sample_corpus) in a
temporary folder. It serves the index with `motionkeys serve` (1 worker) on loopback, then
feeds simulated sensor performances (synthetic motions framed by stillness, through
capture.simulate) frame by frame to capture.perform.Performer with a server.client.Client,
and prints:

- latency from the moment the end of a performance is detected to results in hand
  (p50 / p99, ms), split into extractor finish, query build and server round trip, for the
  two ways of fusing side by side: ``server`` (one ``fuse`` request, what perform does with a
  server that has the op) and ``client`` (one query per atom, pages of 1,000 results fused in
  the client: the fallback for an older server), with how many performances got identical
  results both ways (they must all); the order of the two alternates per performance, so
  neither always finds the other's compiled atoms in the server's cache;
- how long end detection waits (the stillness it needs, s);
- the streaming extractor's CPU per frame and its share of one core at 30 Hz.
"""
from __future__ import annotations

import argparse
import selectors
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _serve(index: Path):
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--index", str(index), "--bind",
                             "tcp://127.0.0.1:*", "--workers", "1"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    if not sel.select(60):
        proc.kill()
        raise SystemExit("server did not start")
    line = proc.stdout.readline()
    return proc, line.split(" on ")[1].split()[0]


def _build(tmp: Path, per_kind: int) -> Path:
    from index.build import build_index
    from keys.extract import extract, extract_values
    from keys.registry import default_registry
    from keys.synth import sample_corpus
    from keys.vocabulary import build_alphabets

    reg = default_registry()
    motions = sample_corpus(seed=0, n_per_kind=per_kind)
    alph = build_alphabets([extract_values(m, reg)[2] for m in motions], reg)
    return build_index([extract(m, reg, alph) for m in motions], alph, tmp / "idx")


def _performances(n: int):
    from capture.replay import PoseFrame
    from capture.simulate import simulate
    from keys.motion import Motion
    from keys.synth import KINDS, generate

    kinds = [k for k in KINDS if k != "stand"]
    for i in range(n):
        m = generate(kinds[i % len(kinds)], seed=100 + i)
        still = np.repeat(m.positions[:1], 45, axis=0)
        tail = np.repeat(m.positions[-1:], 45, axis=0)
        padded = Motion(positions=np.concatenate([still, m.positions, tail]), fps=m.fps, name=m.name)
        track = simulate(padded, seed=i)
        world = track.world_positions()
        frames = [PoseFrame(seq=int(track.seq[j]), t=float(j / 30), user=1, positions=world[j],
                            confidence=track.confidence[j]) for j in range(track.num_frames)]
        yield m.name, frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--index")
    ap.add_argument("--performances", type=int, default=20)
    ap.add_argument("--per-kind", type=int, default=3)
    ap.add_argument("--path", choices=("both", "server", "client"), default="both",
                    help="where the atoms are fused: both side by side (default), server (fuse op), client")
    args = ap.parse_args()

    from capture.perform import Performer, alphabets_from_info, stats_from_info
    from server.client import Client

    with tempfile.TemporaryDirectory() as tmp:
        index = Path(args.index) if args.index else _build(Path(tmp), args.per_kind)
        proc, endpoint = _serve(index)
        try:
            client = Client(endpoint, timeout_s=10, retries=1)
            info = client.info()
            alphabets = alphabets_from_info(info)
            stats = stats_from_info(info, alphabets)
            idx = info.get("index", info)
            print(f"index: {idx.get('motions')} motions, {idx.get('hours', 0):.3f} h, {len(alphabets)} keys; "
                  f"server {endpoint}")
            paths = ["server", "client"] if args.path == "both" else [args.path]
            rows: dict[str, list[dict]] = {p: [] for p in paths}
            same = compared = 0
            frames_total = 0
            push_total = 0.0
            for i, (name, frames) in enumerate(_performances(args.performances)):
                pages = {}
                for path in (paths if i % 2 == 0 else paths[::-1]):
                    perf = Performer(alphabets, lambda q, n: client.query(q, limit=n), stats=stats, limit=10,
                                     fuse_fn=client.fuse if path == "server" else None)
                    results = list(perf.run(frames))
                    frames_total += len(frames)
                    push_total += perf.push_seconds
                    pages[path] = [r.page.results if r.page is not None else None for r in results]
                    rows[path] += [r.timings for r in results if not r.error]
                if len(pages) == 2:
                    compared += 1
                    same += pages["server"] == pages["client"]
            client.close()
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(10)
    if not any(rows.values()):
        raise SystemExit("no performance produced a query")

    def pct(path, key, q):
        return float(np.percentile([r[key] for r in rows[path]], q))

    print(f"{len(rows[paths[0]])} queried performances of {args.performances}")
    print(f"  {'':<10} " + "".join(f"{p + ' p50':>13} {p + ' p99':>13}" for p in paths)
          + ("   p50 client/server" if len(paths) == 2 else ""))
    for key in ("total_ms", "finish_ms", "build_ms", "query_ms", "server_ms"):
        cells = "".join(f"{pct(p, key, 50):13.1f} {pct(p, key, 99):13.1f}" for p in paths)
        ratio = ""
        if len(paths) == 2 and pct("server", key, 50) > 0:
            ratio = f"   {pct('client', key, 50) / pct('server', key, 50):10.2f}x"
        print(f"  {key:<10} {cells}{ratio}")
    if compared:
        print(f"  identical fused results both ways: {same} of {compared} performances")
    every = [r for p in paths for r in rows[p]]
    print(f"  end detection waits {every[0]['detect_wait_ms'] / 1000:.2f} s of stillness (PerformParams.hold_s)")
    per_frame = push_total / max(frames_total, 1)
    print(f"  streaming extractor: {per_frame * 1000:.2f} ms CPU per frame = {per_frame * 30 * 100:.1f}% of one core at 30 Hz")


if __name__ == "__main__":
    main()
