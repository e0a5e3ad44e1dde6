"""``motionkeys demo``: the whole tool on one machine, with nothing but this repository.

It runs the real parts as real processes on loopback, the way a user would wire them:

1. an index of the built-in sample corpus (``keys.synth``), built once and reused, or of a
   database folder given with ``--db``;
2. ``motionkeys serve`` on that index;
3. ``motionkeys perform`` subscribed to pose frames, asking that server;
4. ``motionkeys replay`` of the bundled performances in ``recordings/`` (or ``motionkeys
   capture`` on a live sensor with ``--device``) publishing the pose frames;

then prints the ranked results and timings that ``perform`` reports and shuts everything down.
Nothing here re-implements a stage: the demo only starts, waits for and stops the commands.
"""
from __future__ import annotations

import argparse
import hashlib
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from keys.errors import MotionkeysError

log = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[1]
RECORDINGS = ROOT / "recordings"
#: the bundled performances replayed by default (made by recordings/make_recordings.py).
DEFAULT_PERFORMANCES = ("jump.npz", "wave-right.npz")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``demo`` to the ``motionkeys`` parser."""
    p = sub.add_parser(
        "demo", help="build/reuse a sample index, serve it, replay a performance and query by it",
        description="Run the whole query-by-performance path on loopback: index (built-in sample corpus, "
                    "or --db), server, a replayed performance (or --device for a live sensor), ranked results.")
    p.add_argument("--db", nargs="+", metavar="PATH", help="index these motion files/folders instead of the samples")
    p.add_argument("--performance", nargs="+", metavar="REC",
                   help="recordings or motion files to perform (default: the bundled recordings/)")
    p.add_argument("--device", metavar="URI", help="perform live on this OpenNI2 device (needs NiTE2) instead")
    p.add_argument("--keys", metavar="K1,K2,...", help="keys to query on (default: chosen per performance)")
    p.add_argument("--work", metavar="DIR", help="where indexes are kept (default ~/.cache/motionkeys)")
    p.add_argument("--rebuild", action="store_true", help="rebuild the index even if one is cached")
    p.add_argument("--speed", default="max", help="replay speed: 1 = real time, max = as fast as possible")
    p.add_argument("--limit", type=int, default=5, help="results to print per performance (default 5)")
    p.add_argument("--timeout", type=float, default=120.0, metavar="S",
                   help="give up when the performances are not done after S seconds (default 120)")
    p.set_defaults(func=run_demo)


def _work_dir(arg: str | None) -> Path:
    if arg:
        return Path(arg)
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "motionkeys"


def _code_fingerprint() -> str:
    """A hash of the extraction and index code: a cached index built by other code is stale."""
    h = hashlib.sha256()
    for folder in ("keys", "index"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            h.update(path.relative_to(ROOT).as_posix().encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:12]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _command(*args: str) -> list[str]:
    """The ``motionkeys`` command line, run with this very interpreter."""
    return [sys.executable, "-m", "server.cli", *args]


def _say(text: str) -> None:
    print(f"demo: {text}", flush=True)


def _ensure_index(args: argparse.Namespace, work: Path) -> Path:
    """Build (or reuse) the index the demo serves; returns its path."""
    from index.build import build_from_files
    from index.engine import open_index

    fingerprint = _code_fingerprint()
    if args.db:
        sources = sorted(str(Path(p).resolve()) for p in args.db)
        tag = hashlib.sha256("\n".join(sources).encode()).hexdigest()[:8]
        out = work / f"db-{tag}-{fingerprint}.idx"
        corpus = [Path(p) for p in args.db]
    else:
        out = work / f"sample-{fingerprint}.idx"
        corpus = [work / "sample-corpus"]
    if out.exists() and not args.rebuild:
        try:
            idx = open_index(out)
            info = idx.info()
            idx.close()
            _say(f"reusing index {out} ({info.get('motions')} motions, {info.get('hours', 0) * 60:.1f} min)")
            return out
        except MotionkeysError as exc:  # a damaged cache is rebuilt, never trusted
            _say(f"cached index {out} unusable ({exc}); rebuilding")
    t0 = time.monotonic()
    if not args.db:
        from keys import synth
        from keys.show import write_corpus

        motions = synth.sample_corpus(seed=0)
        write_corpus(corpus[0], motions, "npz", force=True)
        _say(f"wrote the sample corpus: {len(motions)} synthetic motions, {len(synth.KINDS)} kinds -> {corpus[0]}")
    path, skipped = build_from_files(corpus, out, jobs=min(2, os.cpu_count() or 1))
    extra = f", {len(skipped)} unreadable file(s) skipped" if skipped else ""
    _say(f"built index {path} in {time.monotonic() - t0:.1f} s{extra}")
    return path


def _performances(args: argparse.Namespace, work: Path) -> list[Path]:
    if args.performance:
        paths = [Path(p) for p in args.performance]
        missing = [str(p) for p in paths if not p.exists()]
        if missing:
            raise MotionkeysError(f"no such performance file: {', '.join(missing)}")
        return paths
    bundled = [RECORDINGS / n for n in DEFAULT_PERFORMANCES if (RECORDINGS / n).exists()]
    if bundled:
        return bundled
    # An installed copy without recordings/: make an equivalent simulated session.
    from capture.simulate import simulate, write_track
    from keys import synth

    out = work / "performances"
    out.mkdir(parents=True, exist_ok=True)
    path = out / "jump.npz"
    if not path.exists():
        write_track(simulate(synth.generate("jump", seed=1), seed=1), path)
    return [path]


def _check_args(args: argparse.Namespace) -> None:
    """Refuse bad flag values here, before any process starts (a child would fail later, with
    the demo's own error line after its one)."""
    if args.limit < 0:
        raise MotionkeysError(f"--limit must be >= 0, got {args.limit}")
    if not args.timeout > 0:
        raise MotionkeysError(f"--timeout must be positive seconds, got {args.timeout}")
    if args.device and args.performance:
        raise MotionkeysError("give --device or --performance, not both")
    from capture.cli import parse_speed

    parse_speed(args.speed)
    if args.device:  # the same checks capture makes, before a server is started for nothing
        from capture.openni_env import find_nite2, find_openni2

        find_nite2()
        find_openni2()


def _check_performances(paths: list[Path]) -> None:
    """Read each performance once here, so that a bad file is one clear error up front."""
    from capture.replay import open_source

    for path in paths:
        open_source(path)


def _check_keys(args: argparse.Namespace, index: Path) -> None:
    if not args.keys:
        return
    from capture.perform import check_keys
    from index.engine import open_index

    names = [k.strip() for k in args.keys.split(",") if k.strip()]
    if not names:
        raise MotionkeysError("--keys names no key")
    idx = open_index(index)
    try:
        check_keys(names, idx.alphabets)
    finally:
        idx.close()


#: how long the demo waits for its index server: the first start on a machine compiles the
#: engine's kernels (numba, cached on disk after that: ~10-15 s of CPU per worker, and longer
#: on a busy machine); later starts take a second or two
SERVER_START_S = 300.0
#: after this long without an answer the demo says why it is still waiting
SERVER_PATIENCE_S = 5.0


def _wait_for_server(endpoint: str, proc: subprocess.Popen, timeout_s: float = SERVER_START_S) -> None:
    from server.client import Client

    start = time.monotonic()
    deadline, told = start + timeout_s, False
    while time.monotonic() < deadline:
        if not told and time.monotonic() - start > SERVER_PATIENCE_S:
            _say("waiting for the index server: its first start on this machine compiles the query "
                 "kernels (once, cached after that; up to a minute)")
            told = True
        if proc.poll() is not None:
            raise MotionkeysError(f"the index server exited with status {proc.returncode} before it answered")
        try:
            with Client(endpoint, timeout_s=1.0, retries=0) as c:
                c.ping()
                return
        except MotionkeysError:
            time.sleep(0.2)
    raise MotionkeysError(f"the index server at {endpoint} did not answer within {timeout_s:.0f} s")


def _start_perform(cmd: list[str], timeout_s: float = SERVER_START_S) -> subprocess.Popen:
    """Start ``motionkeys perform`` and return once it listens for pose frames (it plans a
    made-up performance first, ``Performer.warm``: on a machine's first run that compiles
    the query planner, ~11 s of CPU, longer on a busy machine; said after a few seconds).

    Its standard error is copied to ours by a thread; the first line there says it is subscribed,
    and a pose source started before that would publish into the void (ZeroMQ drops what a
    PUB socket sends before a subscriber is connected)."""
    proc = subprocess.Popen(_command(*cmd), stderr=subprocess.PIPE, text=True, bufsize=1)
    ready, listening = threading.Event(), threading.Event()

    def copy() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            if line.startswith("listening for pose frames"):
                listening.set()
                ready.set()
            sys.stderr.write(line)
            sys.stderr.flush()
        ready.set()

    threading.Thread(target=copy, daemon=True).start()
    if not ready.wait(min(SERVER_PATIENCE_S, timeout_s)):
        _say("waiting for perform: its first start on this machine compiles the query planner "
             "(once, cached after that)")
        if not ready.wait(max(timeout_s - SERVER_PATIENCE_S, 0.0)):
            raise MotionkeysError(f"perform did not start listening within {timeout_s:.0f} s")
    if not listening.is_set():  # its standard error ended: it exited (and said why there)
        raise MotionkeysError(f"perform exited with status {proc.wait(timeout_s)} before it listened")
    time.sleep(0.3)  # the subscription itself travels to the publisher asynchronously
    return proc


def _stop(proc: subprocess.Popen | None, name: str, timeout_s: float = 10.0) -> int | None:
    """SIGTERM (clean shutdown), then SIGKILL if it does not go."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop on SIGTERM; killing it", name)
            proc.kill()
            proc.wait()
    return proc.returncode


def run_demo(args: argparse.Namespace) -> int:
    """Handler of ``motionkeys demo``."""
    t_start = time.monotonic()
    _check_args(args)
    work = _work_dir(args.work)
    if work.exists() and not work.is_dir():
        raise MotionkeysError(f"--work {work}: exists and is not a folder")
    work.mkdir(parents=True, exist_ok=True)
    performances = [] if args.device else _performances(args, work)
    _check_performances(performances)
    index = _ensure_index(args, work)
    _check_keys(args, index)

    server_ep = f"tcp://127.0.0.1:{_free_port()}"
    poses_ep = f"tcp://127.0.0.1:{_free_port()}"
    server = perform = source = None
    try:
        t0 = time.monotonic()
        server = subprocess.Popen(_command("serve", "--index", str(index), "--bind", server_ep, "--workers", "2"))
        _wait_for_server(server_ep, server)
        _say(f"index server up on {server_ep} in {time.monotonic() - t0:.2f} s")

        perform_cmd = ["perform", "--source", poses_ep, "--server", server_ep, "--limit", str(args.limit)]
        if args.keys:
            perform_cmd += ["--keys", args.keys]
        if args.device:
            perform = _start_perform([*perform_cmd, "--keep-listening"])
            _say(f"capturing live from {args.device}; perform, then stand still; Ctrl-C to stop")
            source = subprocess.Popen(_command("capture", "--device", args.device, "--publish", poses_ep))
            if source.wait() != 0:
                raise MotionkeysError(f"capture from {args.device} exited with status {source.returncode}")
        for rec in performances:
            # One perform per recording: it flushes and exits at the replay's end-of-stream marker.
            perform = _start_perform(perform_cmd)
            _say(f"performing {rec.name} (replayed as a live sensor on {poses_ep})")
            source = subprocess.Popen(_command("replay", str(rec), "--publish", poses_ep, "--speed", args.speed))
            try:
                status = source.wait(timeout=args.timeout)
            except subprocess.TimeoutExpired:
                raise MotionkeysError(f"the replay of {rec} did not end within {args.timeout:g} s "
                                      "(--timeout)") from None
            if status != 0:
                raise MotionkeysError(f"replay of {rec} exited with status {status}")
            try:
                perform.wait(timeout=args.timeout)
            except subprocess.TimeoutExpired:
                raise MotionkeysError(f"perform gave no result for {rec} within {args.timeout:.0f} s") from None
            if perform.returncode != 0:
                raise MotionkeysError(f"perform exited with status {perform.returncode}")
    except KeyboardInterrupt:
        _say("interrupted")
    finally:
        _stop(source, "the pose source")
        _stop(perform, "perform")
        status = _stop(server, "the index server")
    _say(f"done in {time.monotonic() - t_start:.1f} s; server exited with status {status}")
    return 0
