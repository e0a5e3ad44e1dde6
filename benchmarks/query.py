"""Query speed and index size at 3.5 h, 35 h and 350 h of motion, against a google-re2 scan.

    python benchmarks/query.py [--hours 3.5,35,350] [--queries 30] [--workdir DIR] [--json F]

Corpus: the real key sequences of ../shared/data (every clip through ``keys.extract``),
replicated until the corpus holds the wanted hours. Each replica of a clip is perturbed, all
keys alike unless said otherwise:
  - time stretch: every keyframe is dropped with p = 0.05 or doubled with p = 0.05;
  - circular shift: half of the replicas start at a random keyframe and wrap around;
  - substitutions: each key's symbol moves one step up or down (clamped) with p = 0.01,
    independently per key and keyframe.
  - relabelling: every replica but the first maps each key's symbols through its own random
    permutation, so that replicas are different motions with the statistics of real ones
    (run lengths, symbol frequencies) instead of near-copies whose matches grow with the copies.
Alphabets come from the vocabulary pass over the real clips, as ``motionkeys index build``.
Only the keys the queries use are indexed (six; index bytes are reported per key).
Every query runs under the engine's default 2 s budget; timeouts are counted at the time they took.

Query mix (one fixed, seeded set cut from the clips of the smallest corpus, which is a prefix
of every larger one, so every query has its source at every size):
  runs6   ``k: a+ b+ c+ d+ e+ f+``       six consecutive runs of one key
  values8 ``k: a b c d e f g h``         eight consecutive keyframe values (at least 4 runs)
  gap     ``k: a+ b+ c+ _* d+ e+ f+``    two run triples with up to 8 runs between
  tol     ``k: (a~1)+ ... (e~1)+``       five runs with tolerance, numeric keys of >= 7 symbols
  comp4 / comp6: 4 or 6 keys at one instant of a clip: ``k0: p+ q+ $t r+`` and for the
          others ``ki: p+ q+ @$t r+`` (q holds while k0's q holds: the same time), WITHIN 10s.
  atomic: the four single-key classes pooled as one mix (one more row, after the classes).
Index time ("p50"/"p99") is ``Index.search(q, limit=100)`` from the query text to a page of
up to 100 ranked matches (parse, compile, candidates, exact match, ranking) WITHOUT the page's
``Result`` objects, which are made when first read: "+read" is what reading them adds (p50).
"json" is the complete answer a server sends: ``Index.search_json(q, limit=100)``, the page
as JSON documents, run after the first search with every cache of the index emptied
(``Index.clear_caches``: compiled queries, factor lookups, memoised trie ranges; the CPU
caches stay warm, so it can come out below "p50"); "json ratio" is re2 against it. "cold" is a query's first run, "warm" its second (compile and
candidate caches hit); "lookup" is the index's own part alone (trie walks and candidate sets,
uncached; for a query of one piece of single values, started from the suffix index's
occurrences, only the trie walk that counts them: not comparable with runs before 14 Dec
2026), the rest is the query package's compile and exact matcher, whose cost follows the
results. Order: every query's index runs back to back (as a resident server answers queries), then
every query's re2 scan (``--interleave``: each scan right after its query's index runs, which
leaves the index's next query with cold CPU caches, ~0.1 ms more for the small classes).
Baseline: each atom's google-re2 pattern (``CompiledAtomic.re2_text``, gaps kept
inside a motion) scanned with ``finditer`` over the key's whole byte buffer (one byte per
keyframe, 0xFF between motions), match positions mapped to motions; composites scan once
per key and intersect the motion sets (a cheaper merge than the index's Eq. 19 join).
"""
from __future__ import annotations

import argparse
import gc
import json
import logging
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # the checkout's packages, installed or not
    sys.path.insert(0, str(ROOT))
DATA = ROOT.parent / "shared" / "data"
KEYS = ("support", "shape.right_arm", "time.right_hand", "disp.left_hand", "weight.right_foot", "orient.left_hand")
BUDGET_S = 2.0  # per query, as the engine's default
CLASSES = ("runs6", "values8", "gap", "tol", "comp4", "comp6")
#: the single-key classes, also reported pooled as one mix ("atomic")
ATOMIC = ("runs6", "values8", "gap", "tol")


# -- corpus -----------------------------------------------------------------------------

def base_corpus(cache: Path) -> tuple[dict, dict]:
    """Key sequences of every clip in ../shared/data with the database's own alphabets (the
    vocabulary pass, as ``motionkeys index build`` does); cached as .npz in ``cache``."""
    from keys.alphabet import Alphabet

    f = cache / "base.npz"
    if f.exists():
        z = np.load(f, allow_pickle=False)
        alph = {k: Alphabet.from_json(v) for k, v in json.loads(str(z["alphabets"])).items()}
        return {k: z[k] for k in z.files if k != "alphabets"}, alph
    from keys.extract import extract_values
    from keys.io import find_motion_files, load_motion
    from keys.registry import default_registry
    from keys.vocabulary import build_alphabets

    motions = [load_motion(p) for p in find_motion_files([DATA])]
    values = [extract_values(m) for m in motions]
    keep = [i for i, v in enumerate(values) if len(v[0]) > 0]
    alph = build_alphabets([values[i] for i in keep], default_registry())
    out = {
        "names": np.array([motions[i].name for i in keep]),
        "durations": np.array([(values[i][0][-1] + 1) / 30.0 for i in keep]),
        "offsets": np.r_[0, np.cumsum([len(values[i][0]) for i in keep])].astype(np.int64),
        "frames": np.concatenate([values[i][0] for i in keep]),
    }
    for k in KEYS:
        out["sym:" + k] = np.concatenate([alph[k].symbols(values[i][2][k]) for i in keep])
    np.savez(f, alphabets=json.dumps({k: alph[k].to_json() for k in KEYS}), **out)
    return out, {k: alph[k] for k in KEYS}


def replicate(base: dict, hours: float, sizes: dict[str, int], seed: int, relabel: bool = True) -> dict:
    """Perturbed replicas of the base clips until ``hours`` (see the module docstring).
    Replica ``i`` depends only on ``(seed, i)``, so a smaller corpus is a prefix of a larger."""
    off = base["offsets"]
    n_m = len(off) - 1
    base_h = float(base["durations"].sum()) / 3600
    reps = max(1, math.ceil(hours / base_h))
    lens0 = np.diff(off)
    motion_of = np.repeat(np.arange(n_m), lens0)
    start_of = off[:-1][motion_of]
    frames0 = base["frames"]
    delta0 = np.diff(frames0, prepend=0)
    delta0[off[:-1]] = frames0[off[:-1]] + 1  # first keyframe: its frame (+1, undone below)
    parts = {"idx": [], "lens": [], "noise": []}
    for rep in range(reps):
        rng = np.random.default_rng([seed, rep])
        # circular shift per motion (half of them)
        shift = np.where(rng.random(n_m) < 0.5, (rng.random(n_m) * lens0).astype(np.int64), 0)
        local = np.arange(len(frames0)) - start_of
        src = start_of + (local + shift[motion_of]) % lens0[motion_of]
        # time stretch: drop or double keyframes, keep at least one per motion
        r = rng.random(len(src))
        count = np.where(r < 0.05, 0, np.where(r < 0.10, 2, 1))
        count[off[:-1]] = np.maximum(count[off[:-1]], 1)
        parts["idx"].append(np.repeat(src, count))
        parts["lens"].append(np.add.reduceat(count, off[:-1]))
        n = int(count.sum())
        # relabel: replica 0 keeps the real symbols, the others a random permutation per key
        perm = {k: (np.arange(sizes[k]) if rep == 0 or not relabel else rng.permutation(sizes[k])) for k in KEYS}
        parts["noise"].append({k: (rng.random(n) < 0.01, rng.random(n) < 0.5) for k in KEYS})
        parts.setdefault("perm", []).append(perm)
        parts.setdefault("n", []).append(n)
    idx = np.concatenate(parts["idx"])
    lens = np.concatenate(parts["lens"])
    offsets = np.r_[0, np.cumsum(lens)].astype(np.int64)
    delta = np.maximum(delta0[idx], 1)
    cs = np.cumsum(delta)
    firsts = offsets[:-1]
    frames = cs - np.repeat(cs[firsts] - delta[firsts], lens) - 1
    symbols = {}
    rep = np.repeat(np.arange(reps, dtype=np.int32), parts["n"])
    for k in KEYS:
        s = base["sym:" + k][idx].astype(np.int16)
        hit = np.concatenate([p[k][0] for p in parts["noise"]])
        down = np.concatenate([p[k][1] for p in parts["noise"]])
        table = np.stack([p[k] for p in parts["perm"]])  # [reps, size]
        s = table[rep, s].astype(np.int16)
        s[hit] = np.clip(s[hit] + np.where(down[hit], -1, 1), 0, sizes[k] - 1)
        symbols[k] = s
    names = base["names"]
    motion_base = np.tile(np.arange(n_m), reps)
    motions = [{"name": f"{names[b]}#{i // n_m}", "source": "replica", "duration": float(frames[e - 1] + 1) / 30.0,
                "fps": 30.0} for i, (b, e) in enumerate(zip(motion_base, offsets[1:]))]
    return {"motions": motions, "offsets": offsets, "frames": frames, "times": frames / 30.0, "symbols": symbols}


# -- queries -----------------------------------------------------------------------------

def _runs(sym: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(run symbols, run start index) of one clip's symbols."""
    starts = np.flatnonzero(np.r_[True, sym[1:] != sym[:-1]])
    return sym[starts], starts


def make_queries(corpus: dict, alphabets: dict, n: int, rng: np.random.Generator) -> list[tuple[str, str]]:
    """``n`` queries per class, cut from random clips of ``corpus`` (offsets, sym:KEY)."""
    base = corpus
    off = base["offsets"]
    lab = lambda k, v: alphabets[k].label(int(v))  # noqa: E731
    numeric = [k for k in KEYS if alphabets[k].names is None and alphabets[k].size >= 7]
    out: list[tuple[str, str]] = []

    def clip(k):
        m = int(rng.integers(len(off) - 1))
        return base["sym:" + k][off[m]:off[m + 1]], m

    def take(cls, make):
        got, tries = 0, 0
        while got < n and tries < 200 * n:
            tries += 1
            q = make()
            if q:
                out.append((cls, q))
                got += 1

    def runs_q(L, key=None):
        k = key or KEYS[int(rng.integers(len(KEYS)))]
        rs, _ = _runs(clip(k)[0])
        if len(rs) < L:
            return None
        s = int(rng.integers(len(rs) - L + 1))
        return k, rs[s:s + L]

    def runs6():
        r = runs_q(6)
        return r and f"{r[0]}: " + " ".join(f"{lab(r[0], v)}+" for v in r[1])

    def values8():
        k = KEYS[int(rng.integers(len(KEYS)))]
        sym = clip(k)[0]
        if len(sym) < 8:
            return None
        s = int(rng.integers(len(sym) - 7))
        w = sym[s:s + 8]
        if np.count_nonzero(w[1:] != w[:-1]) < 3:
            return None  # a flat stretch is not a motion anyone searches for: want >= 4 runs
        return f"{k}: " + " ".join(lab(k, v) for v in w)

    def gap():
        k = KEYS[int(rng.integers(len(KEYS)))]
        rs, _ = _runs(clip(k)[0])
        g = int(rng.integers(0, 9))
        if len(rs) < 6 + g:
            return None
        s = int(rng.integers(len(rs) - 5 - g))
        a, b = rs[s:s + 3], rs[s + 3 + g:s + 6 + g]
        return f"{k}: " + " ".join(f"{lab(k, v)}+" for v in a) + " _* " + " ".join(f"{lab(k, v)}+" for v in b)

    def tol():
        k = numeric[int(rng.integers(len(numeric)))]
        rs, _ = _runs(clip(k)[0])
        if len(rs) < 5:
            return None
        s = int(rng.integers(len(rs) - 4))
        return f"{k}: " + " ".join(f"({int(v)}~1)+" for v in rs[s:s + 5])

    def comp(nkeys):
        m = int(rng.integers(len(off) - 1))
        length = int(off[m + 1] - off[m])
        if length < 8:
            return None
        j = int(rng.integers(2, length - 2))
        atoms = []
        for i, k in enumerate(KEYS[:nkeys]):
            rs, st = _runs(base["sym:" + k][off[m]:off[m + 1]])
            r = int(np.searchsorted(st, j, side="right") - 1)
            if r < 1 or r + 1 >= len(rs):
                return None
            p, q, s = (lab(k, v) for v in rs[r - 1:r + 2])
            tag = "$t" if i == 0 else "@$t"
            atoms.append(f"{k}: {p}+ {q}+ {tag} {s}+")
        # closed atoms: an open one (``_* ... _*``) binds its label to one occurrence per motion
        return " AND ".join(atoms) + " WITHIN 10s"

    take("runs6", runs6)
    take("values8", values8)
    take("gap", gap)
    take("tol", tol)
    take("comp4", lambda: comp(4))
    take("comp6", lambda: comp(6))
    return out


# -- baseline ----------------------------------------------------------------------------

class Re2Baseline:
    """google-re2 over one byte buffer per key (0xFF between motions)."""

    def __init__(self, corpus: dict):
        import re2

        self.re2 = re2
        self.opts = re2.Options()
        self.opts.encoding = re2.Options.Encoding.LATIN1
        off = corpus["offsets"]
        n_m = len(off) - 1
        self.starts = off[:-1] + np.arange(n_m)  # byte position of each motion's first keyframe
        self.buffers = {}
        for k, s in corpus["symbols"].items():
            buf = np.full(len(s) + n_m, 0xFF, dtype=np.uint8)
            keep = np.ones(len(buf), dtype=bool)
            keep[off[1:] + np.arange(n_m) - 0] = False  # separator after each motion
            buf[keep] = s.astype(np.uint8)
            self.buffers[k] = buf.tobytes()

    def compile(self, compiled) -> list:
        pats = []
        for a in compiled.atoms:
            text = a.re2_text.replace(".", "[^\\x{ff}]")  # a gap never leaves its motion
            pats.append((a.key, self.re2.compile(text.encode("latin-1"), self.opts)))
        return pats

    def run(self, pats) -> set:
        out = None
        for key, rx in pats:
            pos = np.fromiter((m.start() for m in rx.finditer(self.buffers[key])), dtype=np.int64)
            ids = set(np.unique(np.searchsorted(self.starts, pos, side="right") - 1).tolist())
            out = ids if out is None else out & ids
        return out or set()


# -- one size ------------------------------------------------------------------------------

def bench(hours: float, base: dict, alphabets: dict, queries, workdir: Path, seed: int,
          interleave: bool = False) -> dict:
    from index.build import build_index_arrays
    from index.engine import open_index, query_candidates
    from index.query import compile_query

    t = time.perf_counter()
    corpus = replicate(base, hours, {k: alphabets[k].size for k in KEYS}, seed)
    gen_s = time.perf_counter() - t
    real_h = sum(m["duration"] for m in corpus["motions"]) / 3600
    out = workdir / f"idx-{hours:g}h"
    t = time.perf_counter()
    build_index_arrays(corpus["motions"], corpus["offsets"], corpus["times"], corpus["frames"],
                       corpus["symbols"], {k: alphabets[k] for k in KEYS}, out)
    build_s = time.perf_counter() - t
    baseline = Re2Baseline(corpus)
    n_kf = len(corpus["times"])
    n_motions = len(corpus["motions"])
    del corpus
    gc.collect()
    t = time.perf_counter()
    ix = open_index(out)
    load_s = time.perf_counter() - t
    warm_s = ix.warm()  # per-key runs for the chain matcher, as a server does after loading
    info = ix.info()
    per_key = [k["bytes"] for k in info["keys"]]
    times: dict[str, dict[str, list]] = {c: {"cold": [], "read": [], "json": [], "warm": [], "lookup": [], "re2": [], "total": [], "agree": [],
                                             "timeouts": []} for c in CLASSES}
    from index.query import QueryTimeout

    def timed(search, q):
        """(seconds, page) of one query; page None when it ran out of its budget (then
        counted at the budget)."""
        t = time.perf_counter()
        try:
            page = search(q, limit=100, time_budget_s=BUDGET_S)
        except QueryTimeout:
            page = None
        return time.perf_counter() - t, page

    def index_side(cls, q):
        cold, page = timed(ix.search, q)
        t = time.perf_counter()
        if page is not None:
            page.results  # noqa: B018 - a page's Result objects are made on first read
        read = time.perf_counter() - t
        clear_caches(ix)  # the JSON page cold as well: what a server's first answer costs
        as_json, _ = timed(ix.search_json, q)
        warm, _ = timed(ix.search, q)
        compiled = compile_query(q, ix.alphabets)
        clear_caches(ix)  # the index's own part: factor lookups and candidate sets, uncached
        t = time.perf_counter()
        query_candidates(compiled, ix.source)
        lookup = time.perf_counter() - t
        d = times[cls]
        d["cold"].append(cold)
        d["read"].append(read)
        d["json"].append(as_json)
        d["warm"].append(warm)
        d["lookup"].append(lookup)
        d["timeouts"].append(page is None)
        return compiled, (None if page is None else (page.total, {r.motion_id for r in page.results}))

    def re2_side(cls, compiled, answer):
        pats = baseline.compile(compiled)
        t = time.perf_counter()
        got = baseline.run(pats)
        d = times[cls]
        d["re2"].append(time.perf_counter() - t)
        if answer is not None:
            d["total"].append(answer[0])
            d["agree"].append(answer[1] <= got)  # index motions are re2's too

    if interleave:  # each query's scan right after its index runs (evicting their working set)
        for cls, q in queries:
            re2_side(cls, *index_side(cls, q))
    else:  # every index query back to back, as a server answers them; then every scan
        done = [(cls, *index_side(cls, q)) for cls, q in queries]
        for cls, compiled, answer in done:
            re2_side(cls, compiled, answer)
    ix.close()
    return {"hours": real_h, "motions": n_motions, "keyframes": n_kf, "gen_s": gen_s, "build_s": build_s,
            "load_s": load_s, "warm_s": warm_s, "bytes_per_key": float(np.mean(per_key)), "shared_bytes": info["shared_bytes"],
            "bytes_per_key_per_35h": float(np.mean(per_key)) * 35 / real_h, "times": times}


def clear_caches(ix) -> None:
    """Empty ``ix``'s compiled-query memo, candidate cache and memoised trie ranges
    (``Index.clear_caches``): the next query runs cold."""
    ix.clear_caches()


def report(r: dict) -> None:
    ms = lambda xs, p: 1e3 * float(np.percentile(xs, p))  # noqa: E731
    print(f"\n== {r['hours']:.1f} h: {r['motions']} motions, {r['keyframes']} keyframes per key; "
          f"corpus {r['gen_s']:.1f} s, build {r['build_s']:.1f} s ({len(KEYS)} keys, "
          f"{r['build_s'] / len(KEYS):.1f} s/key), load {1e3 * r['load_s']:.0f} ms, warm-up {1e3 * r['warm_s']:.0f} ms")
    print(f"   index {r['bytes_per_key'] / 1e6:.2f} MB per key = {r['bytes_per_key_per_35h'] / 1e6:.2f} MB per key "
          f"per 35 h (+ {r['shared_bytes'] / 1e6:.1f} MB keyframe times/frames shared by all keys)")
    print("   p50/p99: Index.search cold, the page's Result objects not made (+read: making them); "
          "json: Index.search_json with every cache of the index emptied, the complete page as a server sends it")
    print(f"   {'class':8} {'n':>3} {'p50 ms':>8} {'p99 ms':>8} {'+read':>6} {'json p50':>8} {'json p99':>8} "
          f"{'warm p50':>9} {'lookup':>7} {'re2 p50':>8} {'re2 p99':>8} "
          f"{'ratio p50':>9} {'json ratio':>10} {'results p50':>11} {'subset':>6} {'timeouts':>8}")
    # the four atomic classes pooled as one mix, after the classes themselves
    pooled = {w: [x for c in ATOMIC for x in r["times"][c][w]] for w in ("cold", "read", "json", "warm", "lookup",
                                                                             "re2", "total", "agree", "timeouts")}
    for c, d in [(c, r["times"][c]) for c in CLASSES] + [("atomic", pooled)]:
        if not d["cold"]:
            continue
        ratio = float(np.median(np.array(d["re2"]) / np.array(d["cold"])))
        json_ratio = float(np.median(np.array(d["re2"]) / np.array(d["json"])))
        print(f"   {c:8} {len(d['cold']):3d} {ms(d['cold'], 50):8.2f} {ms(d['cold'], 99):8.2f} {ms(d['read'], 50):6.2f} "
              f"{ms(d['json'], 50):8.2f} {ms(d['json'], 99):8.2f} {ms(d['warm'], 50):9.2f} "
              f"{ms(d['lookup'], 50):7.2f} "
              f"{ms(d['re2'], 50):8.2f} {ms(d['re2'], 99):8.2f} {ratio:8.1f}x {json_ratio:9.1f}x "
              f"{np.median(d['total']):11.0f} "
              f"{np.mean(d['agree']) * 100:5.0f}% {sum(d['timeouts']):8d}")
    sys.stdout.flush()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--hours", default="3.5,35,350")
    ap.add_argument("--queries", type=int, default=30, help="queries per class")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--workdir", default=None, help="where to build the indexes (default: a temp dir, removed)")
    ap.add_argument("--json", default=None, help="also write the figures to this JSON file")
    ap.add_argument("--interleave", action="store_true",
                    help="scan each query with re2 right after its index runs (the order before Dec 14 2026; "
                         "the scan evicts the index's working set from the CPU caches)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if not DATA.is_dir():
        print(f"benchmark needs the reference data at {DATA}", file=sys.stderr)
        return 2
    workdir = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="mk-bench-"))
    workdir.mkdir(parents=True, exist_ok=True)
    try:
        base, alphabets = base_corpus(workdir)
        # queries are cut from the smallest corpus, a prefix of every larger one
        hours = [float(x) for x in args.hours.split(",")]
        small = replicate(base, min(hours), {k: alphabets[k].size for k in KEYS}, args.seed)
        small = {"offsets": small["offsets"], **{"sym:" + k: v for k, v in small["symbols"].items()}}
        queries = make_queries(small, alphabets, args.queries, np.random.default_rng(args.seed))
        del small
        print(f"base: {len(base['offsets']) - 1} clips, {base['durations'].sum() / 3600:.3f} h; "
              f"{len(queries)} queries ({args.queries} per class); keys {', '.join(KEYS)}")
        results = []
        for h in hours:
            r = bench(h, base, alphabets, queries, workdir, args.seed, args.interleave)
            report(r)
            results.append(r)
            shutil.rmtree(workdir / f"idx-{h:g}h", ignore_errors=True)
        if len(results) > 1:
            a, b = results[-2], results[-1]
            print(f"   from {a['hours']:.0f} h to {b['hours']:.0f} h ({b['hours'] / a['hours']:.0f}x the data), p50 grows:")
            for c in CLASSES:
                g = {w: np.median(b["times"][c][w]) / np.median(a["times"][c][w]) for w in ("cold", "lookup", "re2")}
                n = np.median(b["times"][c]["total"]) / max(np.median(a["times"][c]["total"]), 1)
                print(f"   {c:8} search {g['cold']:5.1f}x, index lookup {g['lookup']:5.1f}x, re2 {g['re2']:5.1f}x, "
                      f"results {n:5.1f}x")
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=1, default=float))
    finally:
        if not args.workdir:
            shutil.rmtree(workdir, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
