"""Throughput and latency of `motionkeys serve` on loopback with 1, 8 and 64 concurrent clients.

    python benchmarks/serve.py [--index IDX] [--hours 35] [--workers 2] [--seconds 5]

Each client is its own DEALER socket (its own connection) in a closed loop: one request
outstanding, the next sent when the reply arrives, cycling through a fixed mix of atomic
queries. All clients run in one load-generator thread (epoll over the sockets), so the
generator costs about one request's worth of Python per reply, not a thread per client; it
shares the server's cores, so its CPU per reply is printed and kept small. Every reply is
checked against the answer computed in-process before the run (`ReplyChecker`: a reply that
is byte for byte the expected page's encoding is right without parsing it, any other is
parsed and compared): `wrong` counts replies that differ (printed apart: replies whose id was
not outstanding, and other pages per query), `lost` the requests never answered. Both must be 0.

Backends, side by side: `fake` (server.fake: queries cost nothing, so this is the server's own
overhead), `index` (the 35 h index), and the in-process baseline (`index.search` in a loop on
one core, no server). The index is E's corpus of benchmarks/query.py (the real key sequences
of ../shared/data, replicated and perturbed to 35 h) with its atomic query classes; without
that module or the data (or with --corpus synthetic) a seeded synthetic corpus (the registry's
alphabets for 8 keys). Either is built once and cached under out/bench/.
Runs: closed loop (maximum throughput) and open loop at --rate q/s in all (latency at a load).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import selectors
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zmq
import zmq.backend

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from server import protocol  # noqa: E402
from server.fake import results_for, write_fake  # noqa: E402

#: the fixed mix on the synthetic corpus: atomic queries of the kind a performance produces
MIX = [
    "support: BF+ RF+ BF+ LF+ BF+",
    "support: LF RF LF RF",
    "disp.right_hand: 5 5 4 3",
    "disp.left_foot: 0 5 0 5 0",
    "com_disp: 4 5 4 3 2",
    "weight.right_hand: 5+ 0+ 5+ 0+",
    "shape.body: 5 0 5 0",
    "balance: 4 0 4 0",
    "action.right_arm: moving still moving still moving",
    "support: FL+ BH+ FL",
    "disp.right_hand: (5~1) 0 (5~1) 0",
    "com_disp: 2 3 4 5",
]
KEYS = ["support", "disp.right_hand", "disp.left_foot", "com_disp", "weight.right_hand", "shape.body",
        "action.right_arm", "balance"]
LIMIT = 20

# pyzmq's Cython socket methods, without its Python layer, and int flags
_send, _recv, _get = zmq.backend.Socket.send, zmq.backend.Socket.recv, zmq.backend.Socket.get
_SNDMORE, _EVENTS, _POLLIN = int(zmq.SNDMORE), int(zmq.EVENTS), int(zmq.POLLIN)


def real_corpus(hours: float, cache: Path) -> tuple[Path, list[str]] | None:
    """E's corpus (benchmarks/query.py): the real key sequences of ../shared/data, replicated
    and perturbed to ``hours``, and its atomic query classes (3 queries each, cut from the same
    corpus). None, with a note, when that module or the data is absent or its API changed."""
    path = ROOT / "benchmarks" / "query.py"
    if not path.is_file():
        return None
    spec = importlib.util.spec_from_file_location("bench_query", path)
    bq = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bq)
    if not bq.DATA.is_dir():
        return None
    from index.build import build_index_arrays

    cache.mkdir(parents=True, exist_ok=True)
    out = cache / f"serve-real-{hours:g}h.idx"
    try:
        base, alphabets = bq.base_corpus(cache)
        c = bq.replicate(base, hours, {k: alphabets[k].size for k in bq.KEYS}, 7)
        cut = {"offsets": c["offsets"], **{"sym:" + k: v for k, v in c["symbols"].items()}}
        queries = [q for cls, q in bq.make_queries(cut, alphabets, 3, np.random.default_rng(7))
                   if not cls.startswith("comp")]  # the atomic classes (composites are comp4, comp6)
        if not (out / "manifest.json").is_file():
            build_index_arrays(c["motions"], c["offsets"], c["times"], c["frames"], c["symbols"],
                               {k: alphabets[k] for k in bq.KEYS}, out)
    except (AttributeError, TypeError, KeyError, ValueError) as exc:
        print(f"benchmarks/query.py's corpus is not usable here ({type(exc).__name__}: {exc}); "
              "using the synthetic corpus", flush=True)
        return None
    return out, queries


def synthetic_corpus(hours: float, out: Path) -> Path:
    """A seeded synthetic index of about ``hours`` hours (cached at ``out``)."""
    if (out / "manifest.json").is_file():
        return out
    from index.build import build_index
    from keys.registry import default_registry

    spec = importlib.util.spec_from_file_location("make_golden", ROOT / "tests" / "golden" / "make_golden.py")
    golden = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(golden)
    alphabets = {k: a for k, a in default_registry().alphabets().items() if k in KEYS}
    # ~300 keyframes of 0.13 s per motion: ~40 s clips, like CMU trials
    motions = int(round(hours * 3600 / 40.0))
    db = golden.synthetic_database(35, motions=motions, max_keyframes=600, alphabets=alphabets, run_p=0.8)
    out.parent.mkdir(parents=True, exist_ok=True)
    return build_index(db, alphabets, out, build_info={"benchmark": "serve", "hours": hours})


def expected_pages(index_path: Path, mix: list[str]) -> tuple[dict[str, dict], float]:
    """Each query's first page as JSON (without elapsed_ms), and the in-process q/s."""
    from index.engine import open_index

    index = open_index(index_path)
    expected = {q: _strip(index.search(q, limit=LIMIT, time_budget_s=60).to_json()) for q in mix}
    for q in mix:  # warm (compiled, cached) in-process time of each query: where the engine's time goes
        t0 = time.perf_counter()
        total = index.search(q, limit=LIMIT, time_budget_s=60).total
        print(f"    {(time.perf_counter() - t0) * 1e3:8.2f} ms  {total:6d} results  {q}", flush=True)
    rounds, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < 3.0 or rounds < 1:
        for q in mix:
            index.search(q, limit=LIMIT, time_budget_s=60)
        rounds += 1
    return expected, rounds * len(mix) / (time.perf_counter() - t0)


def _strip(page: dict) -> dict:
    page = json.loads(json.dumps(page))  # the same float round trip as the wire
    page.pop("elapsed_ms", None)
    return page


class ReplyChecker:
    """Checks reply frames against the expected pages (query -> page without ``elapsed_ms``).

    Honest and cheap, since the generator shares the server's cores: a frame that is byte for
    byte the expected page's reply as this code base encodes it (with any request id and any
    ``elapsed_ms`` number) is right without parsing 20 kB of JSON; any other frame (an error
    reply, another encoder's bytes, another page) is parsed and compared as a document."""

    HEAD = b'{"v":1,"id":"'  # how a JSON reply frame starts here, then the id (a string)
    NUMBER = re.compile(rb"-?[0-9]+(\.[0-9]+)?([eE][-+]?[0-9]+)?")

    def __init__(self, expected: dict[str, dict]):
        self.expected = expected
        self.parts: dict[str, tuple[bytes, bytes]] = {}
        for q, page in expected.items():
            frame = protocol.ok_reply("", {"total": page["total"], "offset": page["offset"], "elapsed_ms": 0,
                                           "results": page["results"]})
            cut = frame.index(b'"elapsed_ms":') + len(b'"elapsed_ms":')
            # after the id up to elapsed_ms's value, and after that value ("0")
            self.parts[q] = (frame[len(self.HEAD):cut], frame[cut + 1:])
        self.parsed = 0  # frames that needed parsing
        # what the wrong ones were, to tell a server's mix-up from an engine that answers
        # otherwise than the in-process one: replies whose id was not outstanding (answered
        # twice, or someone else's), and the wrong pages per query (all of one query's replies
        # wrong, the others right: the index code, not the server)
        self.strangers = 0
        self.differs: dict[str, int] = {}
        self.engine_ms = 0.0  # the sum of the right replies' elapsed_ms (the engine's own time)

    def check(self, frame: bytes, outstanding: dict) -> tuple[str | None, float | None, bool | str]:
        """(query, send time, verdict) of one reply frame, popping its id from ``outstanding``
        (None, None when the id is not outstanding); verdict True (the expected page), False
        (anything else) or the code of an error reply."""
        head_len = len(self.HEAD)
        if frame.startswith(self.HEAD):
            end = frame.find(b'"', head_len)
            rid = frame[head_len:end].decode("utf-8", "replace")
            q, _ = outstanding.get(rid, (None, None))
            if q is not None:
                head, tail = self.parts[q]
                number = self.NUMBER.fullmatch(frame, end + len(head), len(frame) - len(tail))
                if number and frame.startswith(head, end) and frame.endswith(tail):
                    self.engine_ms += float(number.group())
                    return (*outstanding.pop(rid), True)
        self.parsed += 1
        doc = protocol.loads(frame, "json")
        q, t_sent = outstanding.pop(doc.get("id"), (None, None)) if isinstance(doc, dict) else (None, None)
        if not isinstance(doc, dict):
            return q, t_sent, False
        if doc.get("ok") is False:  # refused (busy, timeout): counted, not "wrong"
            error = doc.get("error")
            return q, t_sent, str(error.get("code", "?") if isinstance(error, dict) else "?")
        result = doc.get("result")
        elapsed = result.pop("elapsed_ms", 0.0) if isinstance(result, dict) else 0.0
        right = q is not None and result == self.expected[q]
        if q is None:
            self.strangers += 1
        elif not right:
            self.differs[q] = self.differs.get(q, 0) + 1
        if right and isinstance(elapsed, (int, float)):
            self.engine_ms += elapsed
        return q, t_sent, right


def start_server(index: Path, searcher: str, workers: int, budget_s: float,
                 extra: tuple[str, ...] = ()) -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, "-m", "server.cli", "serve", "--index", str(index), "--searcher", searcher, *extra,
           "--bind", "tcp://127.0.0.1:*", "--workers", str(workers), "--time-budget", str(budget_s),
           # deep enough that an open-loop catch-up burst (after the generator was descheduled)
           # shows as latency rather than as 'busy' refusals
           "--max-queue", "100000"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    line = proc.stdout.readline() if sel.select(120) else ""
    if "serving" not in line:
        proc.kill()
        raise SystemExit(f"server did not start: {line!r}")
    return proc, line.split(" on ")[1].split()[0]


def load(endpoint: str, clients: int, seconds: float, expected: dict[str, dict], rate: float | None = None,
         drain_s: float = 10.0) -> dict:
    """Load from ``clients`` DEALER sockets for ``seconds``, every reply checked.

    ``rate`` None: closed loop (each client sends its next request when its reply arrives:
    the server's maximum throughput). ``rate`` R: open loop at R requests/s in all, spread
    evenly over the clients, whatever the replies do; latency counts from the scheduled send
    time, so a server (or generator) that falls behind shows it (no coordinated omission).
    After ``seconds`` no new request is sent; replies are awaited for ``drain_s`` more (more than
    the server's time budget, so that every request is answered or refused): what is still
    missing then is lost.
    """
    mix = list(expected)
    checker = ReplyChecker(expected)
    ctx = zmq.Context.instance()
    socks = []
    for _ in range(clients):
        s = ctx.socket(zmq.DEALER)
        s.setsockopt(zmq.LINGER, 0)
        s.connect(endpoint)
        socks.append(s)
    # Woken by epoll on the sockets' ZMQ_FDs, not zmq_poll: zmq_poll over 64 sockets took
    # ~100 us per call here (half the generator's CPU). A ZMQ_FD is edge-triggered: it only
    # says "look at ZMQ_EVENTS", so every socket we touched (or that the FD named) is read
    # until ZMQ_EVENTS has no POLLIN before the generator sleeps again; a select that times
    # out looks at every socket (a missed wake-up would show as latency, never be hidden).
    sel = selectors.DefaultSelector()
    for i, s in enumerate(socks):
        sel.register(s.getsockopt(zmq.FD), selectors.EVENT_READ, i)
    look: set[int] = set()  # sockets whose ZMQ_EVENTS must be read before sleeping
    outstanding: dict[str, tuple[str, float]] = {}
    latencies: list[float] = []
    wrong = 0
    right_in_time = 0  # right replies received before the end of the run
    errors: dict[str, int] = {}
    sent = 0

    # each request's frame is its query's frame with the id spliced in (the generator shares
    # the server's cores: no encoder per request); checked against encode_request once
    head = b'{"v":1,"id":"'
    tails = {q: protocol.encode_request("", "query", {"q": q, "limit": LIMIT})[len(head) + 1:] for q in mix}
    assert all(head + b'7.9"' + tails[q] == protocol.encode_request("7.9", "query", {"q": q, "limit": LIMIT})
               for q in mix)

    def send(i: int, t_sched: float) -> None:
        nonlocal sent
        q = mix[sent % len(mix)]
        rid = f"{i}.{sent}"
        sent += 1
        outstanding[rid] = (q, t_sched)
        _send(socks[i], b"", _SNDMORE)
        _send(socks[i], head + rid.encode() + b'"' + tails[q], 0)
        look.add(i)  # a send may have read the socket's commands (and reset its FD)

    t_start = time.perf_counter()
    end = t_start + seconds
    g0 = time.process_time()
    if rate is None:
        for i in range(clients):
            send(i, time.perf_counter())
    next_j = 0  # open loop: request j is due at t_start + j / rate, from client j % clients
    drain_until = end + drain_s
    stall, last = 0.0, time.perf_counter()
    while True:
        now = time.perf_counter()
        stall, last = max(stall, now - last), now
        if rate is not None:
            while now < end and t_start + next_j / rate <= now:
                send(next_j % clients, t_start + next_j / rate)
                next_j += 1
            wait = (t_start + next_j / rate - now) if now < end else 0.1
        else:
            wait = 0.1
        if now >= end and not outstanding or now >= drain_until:
            break
        # at least 1 ms: a zero timeout would spin and steal the server's CPU; sends that
        # fall due meanwhile go out together and their latency counts from their due time
        if look:
            ready, timeout = look, 0.0
            look = set()
        else:
            ready, timeout = set(), max(0.001, wait)
        events = sel.select(timeout)
        ready.update(key.data for key, _ in events)
        if not events and timeout >= 0.05:  # a quiet spell: look at every socket
            ready.update(range(clients))
        for i in ready:
            sock = socks[i]
            while _get(sock, _EVENTS) & _POLLIN:
                frame = _recv(sock, 0, False)
                while frame.more:  # the empty delimiter, then the reply
                    frame = _recv(sock, 0, False)
                t = time.perf_counter()
                try:
                    q, t_sent, verdict = checker.check(frame.bytes, outstanding)
                except ValueError:  # not a reply at all
                    q, t_sent, verdict = None, None, False
                if isinstance(verdict, str):
                    errors[verdict] = errors.get(verdict, 0) + 1
                elif not verdict:
                    wrong += 1
                t_sent = t if t_sent is None else t_sent
                latencies.append(t - t_sent)
                if t < end:
                    right_in_time += verdict is True
                    if rate is None:
                        send(i, t)
        look.difference_update(ready)  # read until no POLLIN just now
    elapsed = min(time.perf_counter(), end) - t_start
    generator_cpu = time.process_time() - g0
    for s in socks:
        s.close()
    lat = np.array(latencies) * 1e3
    pct = (lambda p: float(np.percentile(lat, p))) if len(lat) else (lambda p: float("nan"))
    answered = len(latencies) - wrong - sum(errors.values())  # right replies, drain included
    return {"clients": clients, "mode": "closed" if rate is None else f"{rate:g}/s", "replies": len(latencies),
            "qps": right_in_time / max(elapsed, 1e-9), "p50": pct(50), "p99": pct(99), "max": pct(100),
            "lost": len(outstanding), "wrong": wrong, "errors": errors, "generator_cpu": generator_cpu,
            "generator_stall_ms": stall * 1e3, "parsed": checker.parsed, "strangers": checker.strangers,
            "differs": checker.differs,
            "engine_us": checker.engine_ms * 1e3 / max(answered, 1)}


def cpu_seconds(pid: int) -> tuple[float, float]:
    """User + system CPU (s) of ``pid`` (the broker, all its threads) and of its live children
    (the workers), from /proc."""
    children = []
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            children += [int(c) for c in (task / "children").read_text().split()]
    except OSError:
        pass

    def cpu(p: int) -> float:
        try:
            fields = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            return 0.0
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    return cpu(pid), sum(map(cpu, children))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--index", type=Path, help="an existing index (default: build a synthetic one)")
    ap.add_argument("--hours", type=float, default=35.0)
    ap.add_argument("--workers", type=int, default=2 * (os.cpu_count() or 1), help="default: serve's default")
    ap.add_argument("--seconds", type=float, default=5.0, help="per run")
    ap.add_argument("--clients", default="1,8,64")
    ap.add_argument("--rate", type=float, default=2000.0, help="open-loop rate (q/s in all) of the paced runs; 0: none")
    ap.add_argument("--backends", default="fake,index")
    ap.add_argument("--pipeline", type=int, help="serve's --pipeline (default: serve's default)")
    ap.add_argument("--active-workers", type=int, help="serve's --active-workers (default: serve's default)")
    ap.add_argument("--time-budget", type=float, default=2.0, help="the server's per-query budget (s)")
    ap.add_argument("--corpus", choices=("real", "synthetic"), default="real",
                    help="real: benchmarks/query.py's replicated real keys (falls back to synthetic without it)")
    args = ap.parse_args()
    levels = [int(c) for c in args.clients.split(",")]
    modes = [None] + ([args.rate] if args.rate > 0 else [])

    print(f"load average at the start: {' '.join(f'{x:.1f}' for x in os.getloadavg())}", flush=True)
    rows = []
    baseline = None
    with tempfile.TemporaryDirectory() as tmp:
        for backend in args.backends.split(","):
            if backend == "fake":
                index = write_fake(Path(tmp) / "fake.json", "BENCH")
                expected = {q: _strip(results_for("BENCH", q, limit=LIMIT).to_json()) for q in MIX}
                searcher = "server.fake:open_fake"
            else:
                t0 = time.perf_counter()
                cache = ROOT / "out" / "bench"
                real = real_corpus(args.hours, cache) if args.corpus == "real" and not args.index else None
                if real is not None:
                    index, mix = real
                else:
                    index = args.index or synthetic_corpus(args.hours, cache / f"serve-{args.hours:g}h.idx")
                    mix = MIX
                print(f"index {index} ready in {time.perf_counter() - t0:.1f} s; mix: {len(mix)} atomic queries "
                      f"({'real keys' if real else 'synthetic'})", flush=True)
                expected, baseline = expected_pages(index, mix)
                searcher = "index.engine:open_index"
            extra = (("--pipeline", str(args.pipeline)) if args.pipeline else ()) + (
                ("--active-workers", str(args.active_workers)) if args.active_workers is not None else ())
            proc, endpoint = start_server(index, searcher, args.workers, args.time_budget, extra)
            try:
                for rate in modes:
                    for clients in levels:
                        cpu0 = cpu_seconds(proc.pid)
                        row = load(endpoint, clients, args.seconds, expected, rate,
                                   drain_s=2 * args.time_budget + 5.0)
                        cpu1 = cpu_seconds(proc.pid)
                        per_reply = 1e6 / max(row["replies"], 1)
                        row["broker_cpu_us"] = (cpu1[0] - cpu0[0]) * per_reply
                        row["worker_cpu_us"] = (cpu1[1] - cpu0[1]) * per_reply
                        row["generator_cpu_us"] = row["generator_cpu"] / max(row["replies"], 1) * 1e6
                        row["backend"] = backend
                        rows.append(row)
                        print(f"  {backend:5s} {row['mode']:>7s} {clients:3d} clients: {row['qps']:7.0f} q/s  "
                              f"p50 {row['p50']:8.2f} ms  p99 {row['p99']:8.2f} ms  lost {row['lost']}  "
                              f"wrong {row['wrong']}  errors {row['errors'] or 0}  parsed {row['parsed']}", flush=True)
                        if row["wrong"]:  # which: a server's mix-up, or pages unlike the in-process ones
                            print(f"    wrong: {row['strangers']} not outstanding (twice, or another's); "
                                  f"other pages by query: {row['differs']}", flush=True)
            finally:
                proc.terminate()
                proc.wait(30)

    print(f"\nserver on loopback, {args.workers} workers, {os.cpu_count()} CPUs, {args.seconds:g} s per run, "
          f"fixed mix of atomic queries (limit {LIMIT}); goal: p99 <= 20 ms at 64 clients, >= 2000 q/s")
    print(f"{'backend':8s} {'mode':>7s} {'clients':>7s} {'replies':>8s} {'q/s':>7s} {'p50 ms':>8s} {'p99 ms':>8s} "
          f"{'max ms':>8s} {'lost':>5s} {'wrong':>5s} {'errors':>6s} {'brk us/q':>8s} {'wrk us/q':>8s} {'eng us/q':>8s} {'gen us/q':>8s} "
          f"{'gen stall':>9s}")
    for r in rows:
        print(f"{r['backend']:8s} {r['mode']:>7s} {r['clients']:7d} {r['replies']:8d} {r['qps']:7.0f} {r['p50']:8.2f} "
              f"{r['p99']:8.2f} {r['max']:8.2f} {r['lost']:5d} {r['wrong']:5d} {sum(r['errors'].values()):6d} "
              f"{r['broker_cpu_us']:8.0f} {r['worker_cpu_us']:8.0f} {r['engine_us']:8.0f} {r['generator_cpu_us']:8.0f} "
              f"{r['generator_stall_ms']:7.1f}ms")
    print("q/s: right answers per second received within the run (not during the drain after it); errors: error "
          "replies (busy when the queue overflows, query_timeout past the budget; per run above); brk/wrk us/q: CPU "
          "of the broker process (its ZeroMQ I/O thread included) and of the workers per reply; eng us/q: the "
          "engine's own elapsed time per right reply (wall clock inside the worker, so it includes time the worker "
          "was preempted); gen us/q: CPU of this load generator (its I/O thread included); gen stall: the longest "
          "the generator did not run (a descheduled generator sends late in a burst). With a closed loop of N "
          "clients, mean latency = N / throughput (Little's law): p99 <= 20 ms at 64 clients needs > 3,200 q/s, so "
          "the goal is read on the open-loop run at 2,000 q/s.")
    print(f"load average at the end: {' '.join(f'{x:.1f}' for x in os.getloadavg())} (other jobs on this machine "
          "skew every figure)")
    if baseline is not None:
        best = max((r["qps"] for r in rows if r["backend"] == "index" and r["mode"] == "closed"), default=0.0)
        print(f"in-process index.search, 1 core, no server: {baseline:.0f} q/s  "
              f"(served at best / in-process: {best / baseline:.2f}x)")
    bad = sum(r["lost"] + r["wrong"] + sum(r["errors"].values()) for r in rows)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
