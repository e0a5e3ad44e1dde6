"""The resident index server: a ROUTER front end and a pool of worker processes.

Why processes and not threads: the engine walks suffix arrays and automata in Python, so a
query holds the GIL for most of its time; threads would give one core of throughput and let
one long query slow every other. Worker processes each memory-map the same index files, so the
page cache holds the index once however many workers there are, two cores give two queries at
once, and a runaway query (one that ignores its time budget, or crashes) can be killed and
its worker replaced without touching anybody else. Each worker talks to the broker over its
own Unix socket (``server.channel``), not ZeroMQ: a ZeroMQ hop costs two I/O threads' wakeups.

The broker (this module, one thread) does only cheap things: it reads and validates every
request (``server.protocol``), answers ``ping`` and ``info`` itself, queues queries (``query``
and ``fuse``: a fuse runs all its atoms in one worker, where the index is) and hands
each to a worker of the current *generation* (into its pipeline of jobs; which worker, how
many each holds and which are taken back is ``server.dispatch``), forwards the worker's reply
frame untouched, and watches deadlines, worker exits and signals. ``reload`` (or SIGHUP) starts a
new generation of workers on the new index; only when all of them have opened it does the
broker send new queries there (queries in flight finish on the old generation, whose workers
then stop); if any of them fails, the new generation is discarded and the old one keeps
serving. SIGINT/SIGTERM refuse queued and new requests with ``shutting_down``, wait for the
queries in flight (at most ``drain_s``), stop the workers, close the sockets, and return 0.
"""
from __future__ import annotations

import itertools
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import zmq
import zmq.backend

from keys.errors import MotionkeysError
from server import channel, dispatch, protocol
from server.channel import ChannelClosed
from server.dispatch import Job, Worker
from server.protocol import Limits, Request
from server.worker import DEFAULT_SEARCHER

log = logging.getLogger("motionkeys.server")

# pyzmq's Cython socket methods and plain int flags, for the front end's hot path (see
# Server._drain_frontend)
_zmq_base = getattr(zmq.backend, "Socket", zmq.Socket)
if not issubclass(zmq.Socket, _zmq_base):  # pragma: no cover - another pyzmq layout
    _zmq_base = zmq.Socket
_send, _recv = _zmq_base.send, _zmq_base.recv
_NOBLOCK, _SNDMORE_NOBLOCK = int(zmq.NOBLOCK), int(zmq.SNDMORE | zmq.NOBLOCK)


@dataclass(frozen=True)
class ServerConfig:
    """How to serve. ``searcher`` is the dependency-injection point: ``module:callable``
    called in each worker with ``index_path`` (default ``index.engine:open_index``; tests pass
    ``server.fake:open_fake``). ``curve_dir``: serve with CURVE (see ``server.curve``).
    ``pipeline``: jobs a worker holds at once (the one it runs and the next ones, so that it
    never waits for the broker between two), at least: a worker that runs out of jobs within
    one of the saturated broker's ticks may hold twice as many (up to 8x, cheap queries),
    one fewer again when it answers less than half of them in a tick (``dispatch.adapt_depths``);
    ``steal_after_s``: how long a worker's job may run before the jobs waiting behind it are taken back for another worker (and the worker
    gets no new ones until it answers), so that a slow query holds up nobody else's.
    ``active_workers``: how many workers take jobs while none is held up by a slow query (0:
    all of them); the others wait as spares for when some are. One per CPU costs the least CPU
    per reply (the workers run their jobs back to back instead of preempting each other), but
    on a machine that other processes load too, every runnable worker gets its own share of
    the CPUs: there all of them active served more (benchmarks/serve.py, docs/protocol.md)."""

    index_path: str
    bind: str = "tcp://127.0.0.1:5555"
    workers: int = 2
    limits: Limits = Limits()
    searcher: str = DEFAULT_SEARCHER
    max_queue: int = 1024
    drain_s: float = 5.0
    start_timeout_s: float = 120.0
    hard_grace_s: float = 1.0
    curve_dir: str | None = None
    allow_remote: bool = False
    pipeline: int = 4
    steal_after_s: float = 0.005
    active_workers: int = 0


@dataclass
class _Generation:
    number: int
    index_path: str
    workers: dict[bytes, Worker] = field(default_factory=dict)
    info: dict | None = None
    started: float = 0.0
    requester: tuple[list[bytes], Request] | None = None  # who asked for this reload


class Server:
    """Serve ``config`` until SIGINT/SIGTERM. ``run()`` must be called from the main thread
    (it installs the signal handlers); ``on_ready(endpoint)`` is called once serving."""

    def __init__(self, config: ServerConfig, on_ready: Callable[[str], None] | None = None):
        if config.workers < 1:
            raise MotionkeysError(f"--workers must be at least 1, got {config.workers}")
        self.config = config
        self.on_ready = on_ready
        self._tokens = itertools.count(1)
        self._queue: deque[Job] = deque()
        self._in_flight: dict[bytes, Worker] = {}
        self._retired: list[Worker] = []
        self._current: _Generation | None = None
        self._pending: _Generation | None = None
        self._draining = False
        self._drain_deadline = 0.0
        self._respawn_at: list[float] = []
        self._start_failures = 0  # consecutive replacement workers that could not start
        self._started = time.time()
        self._served = 0
        self._next_liveness = 0.0
        self._slots = itertools.count()
        self._links: dict[int, Worker] = {}  # worker socket fd -> worker
        self._active = config.active_workers or config.workers

    # --- lifecycle ------------------------------------------------------------------------

    def run(self) -> int:
        """Bind, start the workers, serve until stopped; returns the exit status (0)."""
        from server.curve import check_bind, server_auth

        check_bind(self.config.bind, self.config.allow_remote, self.config.curve_dir)
        self._ctx = zmq.Context(1)
        self._auth = None
        try:
            self._frontend = self._ctx.socket(zmq.ROUTER)
            self._frontend.setsockopt(zmq.MAXMSGSIZE, max(self.config.limits.hard_request_bytes,
                                                          16 * self.config.limits.max_request_bytes))
            self._frontend.setsockopt(zmq.LINGER, 1000)
            if self.config.curve_dir:
                self._auth = server_auth(self._ctx, self._frontend, self.config.curve_dir)
            try:
                self._frontend.bind(self.config.bind)
            except zmq.ZMQError as exc:
                raise MotionkeysError(f"cannot bind {self.config.bind}: {exc}") from None
            self._poll_all = zmq.Poller()
            self._poll_backend = zmq.Poller()  # the same without the front end: while starting
            self._poll_signals = zmq.Poller()  # signals only: the saturated broker's tick
            with _SignalPipe() as signals:
                for poller in (self._poll_all, self._poll_backend, self._poll_signals):
                    poller.register(signals.fileno, zmq.POLLIN)
                self._poll_all.register(self._frontend, zmq.POLLIN)
                if self._start(signals):
                    self._loop(signals)
            return 0
        finally:
            self._shutdown()

    def _start(self, signals: "_SignalPipe") -> bool:
        """Open the first generation; refuse to serve an index no worker can open. False when
        a signal stopped the server first."""
        gen = self._spawn_generation(1, self.config.index_path)
        self._pending = gen
        while self._pending is gen and not self._draining:
            self._poll(signals, frontend=False)
        if self._draining:
            return False
        if self._current is not gen:
            raise MotionkeysError(f"cannot serve {self.config.index_path}: {self._last_failure}")
        endpoint = self._frontend.getsockopt(zmq.LAST_ENDPOINT).decode()
        log.info("serving %s on %s with %d workers", self.config.index_path, endpoint, self.config.workers)
        if self.on_ready:
            self.on_ready(endpoint)
        return True

    def _loop(self, signals: "_SignalPipe") -> None:
        while not (self._draining and not self._in_flight and self._pending is None):
            self._poll(signals, frontend=True)
            if self._draining and time.monotonic() > self._drain_deadline:
                for worker in self._busy_workers():
                    self._fail_jobs(worker, "shutting_down", "server stopped before this query finished")
                    self._kill(worker)
                break
        # jobs taken back from a worker (held up, or dead) after the signal wait in the queue:
        # none is left unanswered (_dispatch hands them on while any worker can take them)
        self._refuse_queue()

    def _refuse_queue(self) -> None:
        """Answer every queued job ``shutting_down``."""
        while self._queue:
            job = self._queue.popleft()
            self._reply(job.envelope, protocol.error_reply(
                job.request.id, "shutting_down", "server is stopping", job.request.encoding))

    def _shutdown(self) -> None:
        """Stop every worker (STOP, then kill after 2 s), close sockets."""
        workers = self._all_workers()
        for w in workers:
            if w.proc.poll() is None and w.link is not None:
                try:
                    w.link.send(b"S")
                except ChannelClosed:
                    pass
        deadline = time.monotonic() + 2.0
        for w in workers:
            try:
                w.proc.wait(max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                w.proc.kill()
                w.proc.wait()
            self._close_link(w)
        if self._auth is not None:
            self._auth.stop()
        sock = getattr(self, "_frontend", None)
        if sock is not None:
            sock.close()
        if getattr(self, "_ctx", None) is not None:
            self._ctx.term()

    # --- the poll loop --------------------------------------------------------------------

    def _poll(self, signals: "_SignalPipe", frontend: bool) -> None:
        # Saturated (queries queued: every worker holds all the jobs it takes, its next ones
        # among them), nothing can be dispatched before a worker answers: the broker then
        # sleeps a tick (SATURATED_TICK_MS) and reads every worker's replies and the front end's
        # requests in one batch, instead of waking once per reply and per request: each wake-up
        # cost CPU and preempted a worker, whose query then ran on cold caches. (Not while the
        # queue is empty: with a few clients a tick would bound each one's round trip.)
        saturated = frontend and bool(self._queue)  # _dispatch left it so: no worker takes a job
        timeout = self._poll_timeout_ms()
        if saturated:
            for _ in self._poll_signals.poll(min(timeout, self.SATURATED_TICK_MS)):
                for signum in signals.read():
                    self._on_signal(signum)
            for worker in list(self._links.values()):
                if worker.link is not None:
                    self._read_worker(worker)
            self._adapt_depths()
            self._drain_frontend()
        else:
            poller = self._poll_all if frontend else self._poll_backend
            frontend_ready = False
            for what, _ in poller.poll(timeout):
                if what is self._frontend:
                    frontend_ready = frontend
                elif what == signals.fileno:
                    for signum in signals.read():
                        self._on_signal(signum)
                else:
                    worker = self._links.get(what)
                    if worker is not None:
                        self._read_worker(worker)
            if frontend_ready:
                self._drain_frontend()
        self._check_deadlines()
        self._dispatch()

    def _adapt_depths(self) -> None:
        """After a tick's reading: see ``dispatch.adapt_depths``."""
        if self._current is not None:
            dispatch.adapt_depths(list(self._current.workers.values()), self.config.pipeline, bool(self._queue))

    #: while saturated, how long the broker sleeps between two batches (ms): a reply waits
    #: at most this long for the broker, and so do a ping, an info or a refusal (busy, bad
    #: input); ``pipeline`` jobs per worker keep the workers busy meanwhile
    SATURATED_TICK_MS = 1

    def _drain_frontend(self) -> None:
        """Read and handle the requests waiting on the front end: a bounded batch per turn, so
        that the workers' replies are not starved. The socket is called through pyzmq's Cython
        base class with int flags, and frames are read as ``Frame``s (whose ``more`` says
        whether another follows): the Python layer of ``recv_multipart`` (flag enums, a
        ``getsockopt`` per frame) cost as much as the rest of the broker's work on a request."""
        sock = self._frontend
        for _ in range(256):
            try:
                frame = _recv(sock, _NOBLOCK, False)
            except zmq.Again:
                return
            frames = [frame.bytes]
            while frame.more:
                frame = _recv(sock, _NOBLOCK, False)
                frames.append(frame.bytes)
            self._on_frontend(frames)

    def _read_worker(self, worker: Worker) -> None:
        try:
            messages = worker.link.read_messages()
        except ChannelClosed:  # the worker has gone (exited, killed, or it crashed)
            self._close_link(worker)
            if worker.state not in ("gone", "stopping"):
                status = worker.proc.poll()
                self._on_worker_lost(worker, "worker process exited" + (
                    f" with status {status}" if status is not None else " (its connection closed)"))
            return
        for message in messages:
            self._on_backend(worker, message)

    def _poll_timeout_ms(self) -> int:
        now = time.monotonic()
        wake = now + 0.25  # worker liveness checks
        for worker in self._busy_workers():
            wake = min(wake, worker.jobs[0].deadline)
            if len(worker.jobs) > 1:
                wake = min(wake, worker.head_since + self.config.steal_after_s)
        if self._draining:
            wake = min(wake, self._drain_deadline)
        return max(0, int((wake - now) * 1000) + 1)

    def _on_signal(self, signum: int) -> None:
        if signum == signal.SIGHUP:
            log.info("SIGHUP: reloading %s", self._current.index_path if self._current else "")
            self._start_reload(None, None)
        elif signum in (signal.SIGINT, signal.SIGTERM):
            if self._draining:  # a second signal: stop now
                self._drain_deadline = 0.0
                return
            log.info("%s: shutting down", signal.Signals(signum).name)
            self._draining = True
            self._drain_deadline = time.monotonic() + self.config.drain_s
            self._refuse_queue()
            if self._pending is not None:
                self._abandon(self._pending, "shutting_down", "server is stopping")

    # --- front end ------------------------------------------------------------------------

    def _reply(self, envelope: list[bytes], frame: bytes) -> None:
        sock = self._frontend
        try:
            for part in envelope:
                _send(sock, part, _SNDMORE_NOBLOCK)
            _send(sock, frame, _NOBLOCK)
        except zmq.ZMQError as exc:  # peer gone or its queue full: its own retry will ask again
            log.debug("reply dropped: %s", exc)
        self._served += 1

    def _on_frontend(self, frames: list[bytes]) -> None:
        envelope, body = protocol.split_envelope(frames)
        if len(body) != 1:
            self._reply(envelope, protocol.error_reply(
                None, "bad_frames", f"a request is one frame after the envelope, got {len(body)}"))
            return
        frame = body[0]
        try:
            request = protocol.decode_request(frame, self.config.limits)
        except protocol.ProtocolError as exc:
            encoding = protocol.detect_encoding(frame)
            self._reply(envelope, protocol.error_reply(exc.request_id, exc.code, str(exc), encoding))
            return
        if self._draining:
            self._reply(envelope, protocol.error_reply(request.id, "shutting_down", "server is stopping",
                                                       request.encoding))
        elif request.op == "ping":
            self._reply(envelope, protocol.ok_reply(request.id, {
                "pong": True, "generation": self._current.number, "time": time.time()}, request.encoding))
        elif request.op == "info":
            self._reply(envelope, protocol.ok_reply(request.id, self._info(), request.encoding))
        elif request.op == "reload":
            self._start_reload(envelope, request)
        elif len(self._queue) >= self.config.max_queue:
            self._reply(envelope, protocol.error_reply(
                request.id, "busy", f"server queue is full ({self.config.max_queue} queries waiting)",
                request.encoding))
        else:
            token = next(self._tokens).to_bytes(8, "big")
            self._queue.append(Job(token, envelope, request, time.monotonic()))

    def _info(self) -> dict[str, Any]:
        gen = self._current
        limits = self.config.limits
        return {
            "index": gen.info,
            "server": {
                "protocol": protocol.VERSION,
                "ops": list(protocol.OPS),  # what this server answers: clients check before using fuse
                "generation": gen.number,
                "index_path": gen.index_path,
                "workers": self.config.workers,
                "active_workers": self._active,
                "pipeline": self.config.pipeline,
                "jobs_done": [w.done for w in gen.workers.values()],  # per worker of this generation
                "depths": [w.depth for w in gen.workers.values()],
                "pid": os.getpid(),
                "uptime_s": round(time.time() - self._started, 3),
                "served": self._served,
                "queued": len(self._queue),
                "in_flight": len(self._in_flight),
                "limits": {"max_request_bytes": limits.max_request_bytes, "max_limit": limits.max_limit,
                           "max_offset": limits.max_offset, "max_time_budget_s": limits.max_time_budget_s,
                           "max_atoms": limits.max_atoms, "max_atom_limit": limits.max_atom_limit},
            },
        }

    # --- dispatch to workers --------------------------------------------------------------

    def _dispatch(self) -> None:
        """Hand queued jobs to the current generation's workers: each to the worker holding the
        fewest, up to its ``depth`` each, none to a worker whose job has run longer than
        ``steal_after_s``; what one worker gets at once goes in one write."""
        if self._current is None or not self._queue:
            return
        now = time.monotonic()
        open_ = dispatch.open_workers(list(self._current.workers.values()), self._active, now,
                                      self.config.steal_after_s)
        sends: dict[bytes, list[tuple[bytes, ...]]] = {}
        while self._queue and open_:
            job = self._queue.popleft()
            request = job.request
            remaining = self._budget_left(job, now)
            if remaining <= 0:
                continue
            try:  # the whole budget and when it started: the worker counts what it waits too
                payload = protocol.dumps({"id": request.id, "op": request.op, "params": request.params,
                                          "encoding": request.encoding, "t0": job.received})
            except (TypeError, ValueError) as exc:
                self._reply(job.envelope, protocol.error_reply(
                    request.id, "bad_request", f"query tree is not JSON data: {exc}", request.encoding))
                continue
            worker = dispatch.hand(open_, job, now, remaining, self.config.hard_grace_s)
            self._in_flight[job.token] = worker
            sends.setdefault(worker.ident, []).append((b"J", job.token, payload))
        for ident, messages in sends.items():
            worker = self._current.workers[ident]
            try:
                worker.link.send_many(messages)
            except ChannelClosed as exc:  # it died since we last heard: these jobs go to another
                unsent = dispatch.unsend(worker, len(messages))
                for job in unsent:
                    del self._in_flight[job.token]
                self._queue.extendleft(reversed(unsent))
                self._on_worker_lost(worker, f"worker unreachable ({exc})", kill=True)

    def _on_backend(self, worker: Worker, message: bytes) -> None:
        if not message:
            return
        kind = message[:1]
        if kind == b"D":
            token = message[1:9]
            if self._in_flight.get(token) is not worker:  # one we gave up on (timed out, taken back)
                worker.head_since = time.monotonic()  # it starts its next job now
                return
            del self._in_flight[token]
            job = dispatch.answered(worker, token, time.monotonic())
            self._reply(job.envelope, message[9:])
            if not worker.jobs and worker.retiring:
                self._stop(worker)
        elif kind == b"R":
            doc = protocol.loads(message[1:], "json")
            worker.state = "idle"
            if worker.retiring:  # replaced while it was starting
                self._stop(worker)
                return
            gen = self._generation_of(worker)
            if gen is not None and gen.info is None:
                gen.info = doc.get("info")
            if gen is self._pending and all(w.state == "idle" for w in gen.workers.values()):
                self._swap_in(gen)
        elif kind == b"F":
            doc = protocol.loads(message[1:], "json")
            worker.state = "failed"
            self._on_worker_lost(worker, doc.get("message", "worker failed"))

    # --- generations and reload -----------------------------------------------------------

    def _spawn_generation(self, number: int, index_path: str) -> _Generation:
        gen = _Generation(number, index_path, started=time.monotonic())
        for _ in range(self.config.workers):
            self._spawn(gen, next(self._slots))
        return gen

    def _spawn(self, gen: _Generation, slot: int) -> Worker:
        ident = f"g{gen.number}w{slot}-{os.urandom(3).hex()}".encode()
        link, theirs = channel.pair()
        try:
            cmd = [sys.executable, "-m", "server.worker", "--fd", str(theirs.fileno()), "--identity", ident.decode(),
                   "--searcher", self.config.searcher, "--index", gen.index_path, "--generation", str(gen.number),
                   "--log-level", str(logging.getLogger().getEffectiveLevel())]
            proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, pass_fds=(theirs.fileno(),))
        except BaseException:
            link.close()
            raise
        finally:
            theirs.close()  # the worker holds it now: its end of file is the worker's exit
        worker = Worker(ident, gen.number, proc, link, depth=self.config.pipeline)
        gen.workers[ident] = worker
        fd = link.fileno()
        self._links[fd] = worker
        for poller in (self._poll_all, self._poll_backend):
            poller.register(fd, zmq.POLLIN)
        return worker

    def _close_link(self, worker: Worker) -> None:
        """Stop polling a worker's socket and close it (once)."""
        if worker.link is None:
            return
        fd = worker.link.fileno()
        if self._links.get(fd) is worker:
            del self._links[fd]
            for poller in (self._poll_all, self._poll_backend):
                poller.unregister(fd)
        worker.link.close()
        worker.link = None

    def _start_reload(self, envelope: list[bytes] | None, request: Request | None) -> None:
        def refuse(code: str, message: str) -> None:
            log.warning("reload refused: %s", message)
            if envelope is not None:
                self._reply(envelope, protocol.error_reply(request.id, code, message, request.encoding))

        if self._draining:
            return refuse("shutting_down", "server is stopping")
        if self._pending is not None:
            return refuse("busy", "a reload is already under way")
        path = (request.params.get("index") if request else None) or self._current.index_path
        gen = self._spawn_generation(self._current.number + 1, path)
        gen.requester = (envelope, request) if envelope is not None else None
        self._pending = gen

    def _swap_in(self, gen: _Generation) -> None:
        """Make ``gen`` current: new queries go to it from now; the old generation's busy
        workers finish their query first, then stop."""
        old, self._current, self._pending = self._current, gen, None
        if old is not None:
            for worker in old.workers.values():
                worker.retiring = True
                self._retired.append(worker)
                if worker.state != "busy":
                    self._stop(worker)
            log.info("generation %d serving %s", gen.number, gen.index_path)
        if gen.requester is not None:
            envelope, request = gen.requester
            self._reply(envelope, protocol.ok_reply(request.id, {
                "generation": gen.number, "index_path": gen.index_path, "index": gen.info}, request.encoding))
            gen.requester = None

    def _abandon(self, gen: _Generation, code: str, message: str) -> None:
        """Discard a pending generation that failed; the current one keeps serving."""
        for worker in gen.workers.values():
            self._kill(worker)
            worker.state = "gone"
        self._last_failure = message
        if self._pending is gen:
            self._pending = None
        if gen.requester is not None:
            envelope, request = gen.requester
            self._reply(envelope, protocol.error_reply(request.id, code, message, request.encoding))
        log.error("cannot open %s (%s); %s", gen.index_path, message,
                  "keeping the current index" if self._current else "not serving")

    # --- workers: deadlines, exits, replacement -------------------------------------------

    def _check_deadlines(self) -> None:
        now = time.monotonic()
        for worker in self._busy_workers():
            if now > worker.jobs[0].deadline and worker.link is not None:
                self._read_worker(worker)  # it may have answered since the poll: not that job
                if not worker.jobs or worker.state == "gone":
                    continue
            if now > worker.jobs[0].deadline:
                budget = worker.jobs[0].request.params["time_budget_s"]
                self._fail_jobs(worker, "query_timeout", f"query ran past its time budget of {budget:g} s and was "
                                                   "stopped")
                self._on_worker_lost(worker, "killed after overrunning its time budget", kill=True)
            elif len(worker.jobs) > 1 and dispatch.stalled(worker, now, self.config.steal_after_s):
                self._take_back(worker)
        pending = self._pending
        if pending is not None and now - pending.started > self.config.start_timeout_s:
            self._abandon(pending, "reload_failed",
                          f"workers did not open {pending.index_path} within {self.config.start_timeout_s:g} s")
        if now < self._next_liveness:
            return
        self._next_liveness = now + 0.25
        self._expire_queued(now)
        for worker in self._all_workers():
            if worker.state != "gone" and worker.proc.poll() is not None:
                if worker.link is not None:  # the replies it sent before it died count
                    self._read_worker(worker)
                if worker.state != "gone":
                    self._on_worker_lost(worker, f"worker process exited with status {worker.proc.returncode}")
        for worker in self._retired:
            if worker.proc.poll() is not None:
                self._close_link(worker)
        self._retired = [w for w in self._retired if w.proc.poll() is None]
        if self._respawn_at and now >= self._respawn_at[0] and not self._draining:
            self._respawn_at.pop(0)
            if len(self._current.workers) < self.config.workers:
                self._spawn(self._current, next(self._slots))

    def _expire_queued(self, now: float) -> None:
        """Answer ``query_timeout`` to the queued jobs whose budget has gone (while every worker
        is held up by slow queries, nothing else would until one is free)."""
        if self._queue:
            self._queue = deque(job for job in self._queue if self._budget_left(job, now) > 0)

    def _budget_left(self, job: Job, now: float) -> float:
        """Seconds of ``job``'s budget left at ``now``; at none, its client gets
        ``query_timeout`` (here)."""
        budget = job.request.params["time_budget_s"]
        remaining = job.budget_left(now)
        if remaining <= 0:
            self._reply(job.envelope, protocol.error_reply(
                job.request.id, "query_timeout", f"query waited {now - job.received:.3f} s in the queue, longer "
                f"than its time budget of {budget:g} s", job.request.encoding))
        return remaining

    def _busy_workers(self) -> list[Worker]:
        """Every worker holding jobs (each once)."""
        return list({id(w): w for w in self._in_flight.values()}.values())

    def _fail_jobs(self, worker: Worker, code: str, message: str) -> None:
        """Answer the job ``worker`` runs with an error; the ones waiting behind it (never
        started) go back to the front of the queue, once (or get ``shutting_down`` while the
        server stops). The worker holds none afterwards."""
        jobs = [job for job in worker.jobs if self._in_flight.get(job.token) is worker]
        worker.jobs = deque()
        for job in jobs:
            del self._in_flight[job.token]
        failed, refused, again = dispatch.split_lost(jobs, self._draining)
        for job in failed:
            self._reply(job.envelope, protocol.error_reply(job.request.id, code, message, job.request.encoding))
        for job in refused:
            self._reply(job.envelope, protocol.error_reply(job.request.id, "shutting_down", "server is stopping",
                                                           job.request.encoding))
        self._queue.extendleft(reversed(again))

    def _take_back(self, worker: Worker) -> None:
        """The jobs waiting behind ``worker``'s long-running one go back to the front of the
        queue (for the other workers); the worker is told to drop them ("C")."""
        waiting = dispatch.take_back(worker)
        for job in waiting:
            del self._in_flight[job.token]
        self._queue.extendleft(reversed(waiting))
        try:
            worker.link.send(b"C", *(job.token for job in waiting))
        except ChannelClosed as exc:  # dead, or wedged (a half-written message): kill it
            self._on_worker_lost(worker, f"worker unreachable ({exc})", kill=True)

    def _on_worker_lost(self, worker: Worker, reason: str, kill: bool = False) -> None:
        """A worker failed to start, died, or was killed: answer its query, forget it, and
        either fail a pending reload or replace it in the current generation."""
        if worker.state == "gone":
            return
        failed_start = worker.state in ("starting", "failed")
        if kill:
            self._kill(worker)
        self._fail_jobs(worker, "internal", f"the worker answering this query died ({reason})")
        worker.state = "gone"
        gen = self._generation_of(worker)
        if gen is None:
            return
        if gen is self._pending:
            code = "reload_failed"
            self._abandon(gen, code, reason)
            return
        del gen.workers[worker.ident]
        self._retired.append(worker)  # polled until its process is reaped
        if gen is self._current and not worker.retiring and not self._draining:
            # back off while replacements cannot even open the index (e.g. it broke on disk)
            self._start_failures = self._start_failures + 1 if failed_start else 0
            delay = 0.0 if kill else min(30.0, 0.5 * 2 ** self._start_failures)
            log.warning("replacing worker %s in %.1f s: %s", worker.ident.decode(), delay, reason)
            self._respawn_at.append(time.monotonic() + delay)
            self._respawn_at.sort()

    def _stop(self, worker: Worker) -> None:
        worker.state = "stopping"
        try:
            if worker.link is not None:
                worker.link.send(b"S")
        except ChannelClosed:  # gone already: the liveness check reaps it
            pass

    @staticmethod
    def _kill(worker: Worker) -> None:
        if worker.proc.poll() is None:
            worker.proc.kill()

    def _generation_of(self, worker: Worker) -> _Generation | None:
        for gen in (self._current, self._pending):
            if gen is not None and gen.workers.get(worker.ident) is worker:
                return gen
        return None

    def _all_workers(self) -> list[Worker]:
        workers = list(self._retired)
        for gen in (self._current, self._pending):
            if gen is not None:
                workers.extend(gen.workers.values())
        return workers

    _last_failure = "no worker started"


class _SignalPipe:
    """SIGINT/SIGTERM/SIGHUP delivered as bytes on a socket the poll loop watches, so that a
    signal wakes the loop at once and is handled between two messages, never inside one."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)

    def __enter__(self) -> "_SignalPipe":
        self._r, self._w = socket.socketpair()
        self._r.setblocking(False)
        self._w.setblocking(False)
        self._old_fd = signal.set_wakeup_fd(self._w.fileno(), warn_on_full_buffer=False)
        self._old = {sig: signal.signal(sig, lambda *_: None) for sig in self.SIGNALS}
        self.fileno = self._r.fileno()
        return self

    def read(self) -> list[int]:
        try:
            return list(self._r.recv(64))
        except BlockingIOError:
            return []

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        signal.set_wakeup_fd(self._old_fd)
        self._r.close()
        self._w.close()
