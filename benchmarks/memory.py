"""Per-worker memory and warm-up time of a loaded index.

    python benchmarks/memory.py IDX [IDX ...] [--baseline ROOT] [--repeat 3] [--keys K1,K2] [--queries F]

Every server worker opens the index (``open_index``: memory maps of the arrays, the manifest
parsed) and warms it (``Index.warm``). Memory-mapped pages are shared by all workers through
the page cache; what each worker builds on the heap is its own. For each index this prints:

- per key: the bytes ``IndexSource.run_arrays`` holds that are not views of the memory maps
  (the chain matcher's run arrays), the encoded key text (``key_text``) and the time to
  build each, also per 35 h of motion and as a ratio to the key's bytes on disk;
- the whole process after ``open_index`` and after ``warm``: RSS, USS (private pages),
  anonymous memory and PSS from /proc/self/smaps_rollup, and ``warm``'s seconds;
- two processes opened side by side (both alive at once): their PSS, which counts a page
  shared by both at half, so PSS well under RSS shows what the page cache shares;
- with ``--queries F`` (e.g. out/bench/queries.json), the same after each process ran every
  query once: what a worker holds in its steady state (query temporaries kept by malloc).

Each measurement runs in a fresh process (``--repeat`` times, medians; the machine is
shared). ``--baseline ROOT`` runs the same measurements with the code under ROOT (e.g. a
``git archive`` snapshot of an older commit) interleaved with the current code, and prints
both side by side with the ratio new / old.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: the child: measures one process (stdout: one JSON line); argv: index, keys or "", barrier
#: file or "" (then waits until it exists before reading smaps, so that two children overlap)
CHILD = r"""
import json, mmap, os, sys, time
sys.path.insert(0, os.environ["MK_ROOT"])
import numpy as np

def rollup():
    d = {}
    with open("/proc/self/smaps_rollup") as f:
        for line in f:
            p = line.split()
            if len(p) >= 3 and p[2] == "kB":
                d[p[0].rstrip(":")] = int(p[1]) * 1024
    return {"rss": d["Rss"], "pss": d["Pss"], "uss": d["Private_Clean"] + d["Private_Dirty"],
            "anon": d["Anonymous"]}

def mapped(a):
    while a is not None:
        if isinstance(a, mmap.mmap):
            return True
        a = getattr(a, "base", None)
    return False

def private_bytes(obj):
    arrays = [v for v in vars(obj).values() if isinstance(v, np.ndarray)]
    return sum(int(a.nbytes) for a in arrays if not mapped(a))

path, keys, barrier = sys.argv[1], sys.argv[2], sys.argv[3]
queries = [q for _, q in json.load(open(sys.argv[4]))] if len(sys.argv) > 4 and sys.argv[4] else []
t0 = time.perf_counter()
from index.engine import open_index
ix = open_index(path)
out = {"open_s": time.perf_counter() - t0, "after_open": rollup(), "keys": {}}
names = keys.split(",") if keys else list(ix.files.keys)

def add_info():  # after warm: info() runs code that warm would otherwise be the first to run
    info = ix.info()
    out["hours"], out["disk_shared"] = info["hours"], info["shared_bytes"]
    return {k["name"]: k["bytes"] for k in info["keys"]}
if not barrier:  # per key, built one at a time (the kernels compiled first, not counted)
    from index.query import sets, walk
    from index import suffix
    walk.warm_up(); sets.warm_up(); suffix.warm_up()
    for k in names:
        t = time.perf_counter(); ra = ix.source.run_arrays(k); t1 = time.perf_counter()
        text = ix.source.key_text(k)[0]; t2 = time.perf_counter()
        out["keys"][k] = {"runs_bytes": private_bytes(ra), "runs_s": t1 - t, "text_bytes": sys.getsizeof(text),
                          "text_s": t2 - t1}
    for k, b in add_info().items():
        if k in out["keys"]:
            out["keys"][k]["disk"] = b
    ix.close()
    print(json.dumps(out)); sys.exit()
t = time.perf_counter()
ix.warm(names)
out["warm_s"] = time.perf_counter() - t
add_info()
open(barrier + "." + str(os.getpid()), "w").close()
while len([p for p in os.listdir(os.path.dirname(barrier)) if p.startswith(os.path.basename(barrier) + ".")]) < 2:
    time.sleep(0.05)
time.sleep(0.2)  # both warm: the other's pages are mapped too
out["after_warm"] = rollup()
if queries:  # the steady state: every query of the mix once, then the memory again
    t = time.perf_counter()
    for q in queries:
        try:
            ix.search(q, limit=100, time_budget_s=30)
        except Exception:  # a query refused by a limit still ran
            pass
    out["queries_s"] = time.perf_counter() - t
    out["after_queries"] = rollup()
print(json.dumps(out))
open(barrier + ".done." + str(os.getpid()), "w").close()
while len([p for p in os.listdir(os.path.dirname(barrier)) if ".done." in p]) < 2:
    time.sleep(0.05)
"""


def _run(root: Path, args: list[str]) -> subprocess.Popen:
    env = dict(os.environ, MK_ROOT=str(root))
    return subprocess.Popen([sys.executable, "-c", CHILD, *args], env=env, stdout=subprocess.PIPE, text=True)


def measure(root: Path, index: str, keys: str, queries: str = "") -> dict:
    """One per-key run and one pair of whole-process runs side by side (each then running
    the queries of ``queries``, a JSON list of [class, query], when given)."""
    per_key = json.loads(_run(root, [index, keys, ""]).communicate()[0])
    with tempfile.TemporaryDirectory() as d:
        barrier = os.path.join(d, "b")
        procs = [_run(root, [index, keys, barrier, queries]) for _ in range(2)]
        pair = [json.loads(p.communicate()[0]) for p in procs]
    return {"per_key": per_key, "pair": pair}


def _median(xs):
    xs = sorted(xs)
    return xs[len(xs) // 2] if len(xs) % 2 else 0.5 * (xs[len(xs) // 2 - 1] + xs[len(xs) // 2])


def summarise(runs: list[dict]) -> dict:
    """Medians over repeats: per key and whole process."""
    first = runs[0]["per_key"]
    hours = first["hours"]
    keys = {}
    for k in first["keys"]:
        row = {f: _median([r["per_key"]["keys"][k][f] for r in runs]) for f in first["keys"][k]}
        keys[k] = row
    proc = {}
    for stage in ("after_open", "after_warm", "after_queries"):
        for f in ("rss", "uss", "anon", "pss"):
            vals = [p[stage][f] for r in runs for p in r["pair"] if stage in p]
            if vals:
                proc[f"{stage}.{f}"] = _median(vals)
    proc["warm_s"] = _median([p["warm_s"] for r in runs for p in r["pair"]])
    if all("queries_s" in p for r in runs for p in r["pair"]):
        proc["queries_s"] = _median([p["queries_s"] for r in runs for p in r["pair"]])
    proc["open_s"] = _median([p["open_s"] for r in runs for p in r["pair"]])
    return {"hours": hours, "keys": keys, "proc": proc, "disk_shared": first["disk_shared"]}


def report(index: str, new: dict, old: dict | None) -> None:
    mb = 1e6
    per35 = 35.0 / new["hours"]
    print(f"\n{index}: {new['hours']:.1f} h; bytes per key per 35 h; 'x disk': of the key's bytes on disk")
    head = f"{'key':<20} {'runs MB':>8} {'/35h':>6} {'x disk':>7} {'runs s':>7} {'text MB':>8} {'text s':>7}"
    if old:
        head += f" | {'old runs MB':>11} {'old runs s':>10} {'ratio MB':>8} {'ratio s':>7}"
    print(head)
    tot = {"runs_bytes": 0.0, "text_bytes": 0.0, "runs_s": 0.0, "text_s": 0.0, "disk": 0.0}
    otot = {"runs_bytes": 0.0, "runs_s": 0.0}
    for k, r in new["keys"].items():
        for f in tot:
            tot[f] += r[f]
        line = (f"{k:<20} {r['runs_bytes'] / mb:8.2f} {r['runs_bytes'] * per35 / mb:6.2f} "
                f"{r['runs_bytes'] / r['disk']:7.2f} {r['runs_s']:7.3f} {r['text_bytes'] / mb:8.2f} {r['text_s']:7.3f}")
        if old and k in old["keys"]:
            o = old["keys"][k]
            otot["runs_bytes"] += o["runs_bytes"]
            otot["runs_s"] += o["runs_s"]
            line += (f" | {o['runs_bytes'] / mb:11.2f} {o['runs_s']:10.3f} "
                     f"{r['runs_bytes'] / max(o['runs_bytes'], 1):8.2f} {r['runs_s'] / max(o['runs_s'], 1e-9):7.2f}")
        print(line)
    n = len(new["keys"])
    print(f"{'mean per key':<20} {tot['runs_bytes'] / n / mb:8.2f} {tot['runs_bytes'] / n * per35 / mb:6.2f} "
          f"{tot['runs_bytes'] / tot['disk']:7.2f} {tot['runs_s'] / n:7.3f} {tot['text_bytes'] / n / mb:8.2f} "
          f"{tot['text_s'] / n:7.3f}" + (f" | {otot['runs_bytes'] / n / mb:11.2f} {otot['runs_s'] / n:10.3f}" if old else ""))
    print(f"on disk: {tot['disk'] / n / mb:.2f} MB per key ({tot['disk'] / n * per35 / mb:.2f} per 35 h), "
          f"{new['disk_shared'] / mb:.1f} MB shared by all keys")
    print("whole process (median; MB), two processes alive side by side:")
    fields = [("after_open", "rss"), ("after_open", "uss"), ("after_open", "anon"), ("after_warm", "rss"),
              ("after_warm", "uss"), ("after_warm", "anon"), ("after_warm", "pss"),
              ("after_queries", "rss"), ("after_queries", "anon"), ("after_queries", "pss")]
    for stage, f in fields:
        if f"{stage}.{f}" not in new["proc"]:
            continue
        v = new["proc"][f"{stage}.{f}"]
        line = f"  {stage:<13} {f:<4} {v / mb:9.1f}"
        if old:
            o = old["proc"][f"{stage}.{f}"]
            line += f"   old {o / mb:9.1f}   ratio {v / max(o, 1):.2f}"
        print(line)
    for f in ("open_s", "warm_s", "queries_s"):
        if f not in new["proc"] or (old and f not in old["proc"]):
            continue
        v = new["proc"][f]
        print(f"  {f:<15} {v:9.3f}" + (f"   old {old['proc'][f]:9.3f}   ratio {v / old['proc'][f]:.2f}" if old else ""))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("index", nargs="+")
    ap.add_argument("--baseline", type=Path, help="source tree of the code to compare with (e.g. a git archive)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--keys", default="", help="comma-separated keys (default: every key of the index)")
    ap.add_argument("--queries", default="", help="JSON list of [class, query] each process runs once after "
                    "warming (then its memory is measured again: 'after_queries')")
    ap.add_argument("--json", type=Path, help="write the raw measurements here")
    args = ap.parse_args(argv)
    raw = {}
    for index in args.index:
        new_runs, old_runs = [], []
        for _ in range(args.repeat):  # interleaved: both see the same load
            new_runs.append(measure(ROOT, index, args.keys, args.queries))
            if args.baseline:
                old_runs.append(measure(args.baseline, index, args.keys, args.queries))
        new = summarise(new_runs)
        old = summarise(old_runs) if old_runs else None
        raw[index] = {"new": new_runs, "old": old_runs}
        report(index, new, old)
    if args.json:
        args.json.write_text(json.dumps(raw))
    return 0


if __name__ == "__main__":
    t0 = time.perf_counter()
    rc = main()
    print(f"({time.perf_counter() - t0:.0f} s)")
    sys.exit(rc)
