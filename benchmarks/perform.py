"""Query-by-performance latency: end of performance -> printed results, and extractor load.

    python benchmarks/perform.py [--index IDX] [--performances 20] [--per-kind 3] [--path both|server|client]
    python benchmarks/perform.py --index IDX --atoms-in-process [--performances 16]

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

``--atoms-in-process`` instead opens the index in this process (no server) and runs each
performance's ``fuse`` as the server's worker does (``index.fuse.fuse_search``), then prints
what every atom costs the engine (ms at the fused search's 1,000 results and at 10, its
total matches, candidate motions and sequences the matcher read) and the fuse's time besides
the atoms (fusion): where the server's own time goes.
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


def _atoms_in_process(index: Path, n: int, repeats: int = 3) -> None:
    """Per-atom engine cost of each performance's fused search, in process (see the docstring).
    Every figure is the median of ``repeats`` warm runs (the machine is shared)."""
    import time

    from capture.perform import Performer, stats_from_info
    from index.engine import open_index
    from index.fuse import fuse_pages, fuse_search, motion_keyframes

    idx = open_index(index)
    info = idx.info()
    stats = stats_from_info({"index": info}, idx.alphabets)
    keyframes = motion_keyframes(idx)
    planned: list[list[str]] = []

    def fuse_fn(atoms, *, limit, atom_limit, length_alpha):
        planned.append(list(atoms))
        return fuse_search(idx, atoms, limit=limit, atom_limit=atom_limit,
                           keyframes=keyframes if length_alpha is not None else None)  # warms the caches

    def median_ms(fn) -> float:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1000)
        return float(np.median(times))

    print(f"index: {info['motions']} motions, {info['hours']:.3f} h, {len(idx.alphabets)} keys; in process, "
          f"warm, median of {repeats}; cands: the atom's candidate motions (0 for a piece of single values, "
          f"which starts from the suffix index's occurrences of its runs instead)")
    print(f"{'performance':<20} {'ms@1000':>8} {'ms@10':>7} {'matches':>8} {'cands':>6}  atom")
    rows, fuses = [], []
    for name, frames in _performances(n):
        before = len(planned)
        list(Performer(idx.alphabets, None, stats=stats, limit=10, fuse_fn=fuse_fn).run(frames))
        for atoms in planned[before:]:
            for q in atoms:
                page = idx.search(q, limit=1000)
                ms = median_ms(lambda: idx.search(q, limit=1000))
                ms10 = median_ms(lambda: idx.search(q, limit=10))
                rows.append((q, ms, ms10))
                print(f"{name:<20} {ms:8.1f} {ms10:7.1f} {page.total:8d} {page.stats.get('candidates', 0):6d}  {q}")
            whole = median_ms(lambda: fuse_search(idx, atoms, limit=10, keyframes=keyframes))
            fusion = median_ms(lambda: fuse_pages([idx.search(q, limit=1000) for q in atoms], limit=10,
                                                  keyframes=keyframes)) - sum(r[1] for r in rows[-len(atoms):])
            fuses.append((whole, fusion))
            print(f"{'':<20} fuse {whole:.1f} ms (fusion about {max(fusion, 0.0):.1f})")
    print(f"{len(fuses)} fuses: p50 {np.percentile([f[0] for f in fuses], 50):.1f} ms, "
          f"p99 {np.percentile([f[0] for f in fuses], 99):.1f} ms; atoms at limit 1000 p50 "
          f"{np.percentile([r[1] for r in rows], 50):.1f} ms, at limit 10 p50 {np.percentile([r[2] for r in rows], 50):.1f} ms")
    by_key: dict[str, list[float]] = {}
    for q, ms, _ in rows:
        by_key.setdefault(q.split(":", 1)[0], []).append(ms)
    total = sum(r[1] for r in rows)
    for key, ms in sorted(by_key.items(), key=lambda kv: -sum(kv[1])):
        print(f"  {key:<20} {len(ms):3d} atoms, median {np.median(ms):6.1f} ms, {sum(ms) / total:5.1%} of all atom time")
    idx.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--index")
    ap.add_argument("--performances", type=int, default=20)
    ap.add_argument("--per-kind", type=int, default=3)
    ap.add_argument("--path", choices=("both", "server", "client"), default="both",
                    help="where the atoms are fused: both side by side (default), server (fuse op), client")
    ap.add_argument("--atoms-in-process", action="store_true",
                    help="no server: what each performance's atoms cost the engine, in process (needs --index)")
    args = ap.parse_args()
    if args.atoms_in_process:
        if not args.index:
            raise SystemExit("--atoms-in-process needs --index")
        _atoms_in_process(Path(args.index), args.performances)
        return

    from capture.perform import ATOM_LIMIT, Performer, alphabets_from_info, stats_from_info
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
            # as `motionkeys perform` does before it listens: the planner's compiled loops load here
            Performer(alphabets, lambda q, n: client.query(q, limit=n), stats=stats).warm()
            rows: dict[str, list[dict]] = {p: [] for p in paths}
            same = compared = beyond = 0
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
                    atoms = [q for r in results for q in r.queries]
                if len(pages) == 2:
                    compared += 1
                    if pages["server"] == pages["client"]:
                        same += 1
                    elif any(client.query(q, limit=1).total > perf.atom_limit for q in atoms):
                        beyond += 1  # the client fused only each atom's first atom_limit results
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
        print(f"  identical fused results both ways: {same} of {compared} performances; {beyond} of the "
              f"{compared - same} others have an atom with more matches than the client path fetches per atom "
              f"(its first {ATOM_LIMIT}: the server's fuse ranks all of them)")
    every = [r for p in paths for r in rows[p]]
    print(f"  end detection waits {every[0]['detect_wait_ms'] / 1000:.2f} s of stillness (PerformParams.hold_s)")
    per_frame = push_total / max(frames_total, 1)
    print(f"  streaming extractor: {per_frame * 1000:.2f} ms CPU per frame = {per_frame * 30 * 100:.1f}% of one core at 30 Hz")


if __name__ == "__main__":
    main()
