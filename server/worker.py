"""One worker process of the index server: opens the index (and warms it, when the searcher
has a ``warm()``), answers jobs one at a time.

Run by the broker (``server.app``) as ``python -m server.worker ...``; never by hand. It
talks to the broker over a Unix socket it inherits (``--fd``), one length-prefixed message at
a time (``server.channel``):

    worker -> broker   "R" + json{generation, pid, info}      index opened (ready)
                       "F" + json{code, message}              index refused; the worker exits
                       "D" + token + reply-frame              one job done
    broker -> worker   "J" + token + json{id, op, params, encoding, t0}   one job (token: 8
                                                              bytes; op "query" or "fuse")
                       "C" + token...                         take these jobs back (not started)
                       "S"                                    finish and exit (stop)

The broker may hand a worker its next job(s) while it still runs one (``ServerConfig.
pipeline``): the worker then goes from one job to the next without sleeping in between (a
query that starts on a core whose caches the broker and the load have just used costs ~40 %
more), and a reply and the next job cost one read and one write. Jobs run in the order they
came; before each, the worker reads whatever else has come without waiting, so a "C" (the
broker gave a job that waited behind a slow query to another worker) removes it before it
starts. A job's time budget counts from ``t0``, when the broker received the request
(``time.monotonic()``, one clock for every process of the machine): time spent waiting here
is part of it, and a job whose budget is gone before it starts gets ``query_timeout``.

Workers ignore SIGINT/SIGTERM/SIGHUP: the broker decides when they stop (a Ctrl-C reaches
the whole process group, and in-flight queries must still be answered), and a worker whose
broker has gone away reads the end of its socket and exits (at once when idle, after its
query when busy).
"""
from __future__ import annotations

import argparse
import importlib
import logging
import os
import signal
import socket
import sys
import time
from collections import deque
from typing import Any, Callable

import numpy as np

from index.fuse import fuse_search
from server import protocol
from server.channel import Channel, ChannelClosed

log = logging.getLogger("motionkeys.worker")

#: the default searcher factory: ``module:callable`` called with the index path.
DEFAULT_SEARCHER = "index.engine:open_index"


def load_factory(spec: str) -> Callable[[str], Any]:
    """Import ``module:callable`` (the dependency-injection point for the searcher)."""
    module, sep, name = spec.partition(":")
    if not sep or not module or not name:
        raise ValueError(f"searcher must be 'module:callable', got {spec!r}")
    return getattr(importlib.import_module(module), name)


def answer(searcher: Any, job: dict, keyframes: Any = None) -> bytes:
    """Run one job (``op`` ``query``, the default, or ``fuse``) and return its reply frame;
    never raises. ``keyframes``: keyframes per motion of the served index, for the length
    discount of ``fuse`` (``index.fuse.motion_keyframes``; None = the index has none)."""
    request_id, encoding = job.get("id"), job.get("encoding", "json")
    params = job["params"]
    try:
        if job.get("op", "query") == "fuse":
            alpha = params["length_alpha"]
            page = fuse_search(searcher, params["atoms"], limit=params["limit"], atom_limit=params["atom_limit"],
                               keyframes=keyframes if alpha is not None else None,
                               alpha=alpha if alpha is not None else 0.0, time_budget_s=params["time_budget_s"])
            return protocol.page_reply(request_id, page, encoding, fused=True)
        search_json = getattr(searcher, "search_json", None)  # optional: the page's document, no Results
        if search_json is not None:
            doc = search_json(params["q"], limit=params["limit"], offset=params["offset"],
                              time_budget_s=params["time_budget_s"])
            return protocol.ok_reply(request_id, doc, encoding)
        page = searcher.search(params["q"], limit=params["limit"], offset=params["offset"],
                               time_budget_s=params["time_budget_s"])
        return protocol.page_reply(request_id, page, encoding)
    except Exception as exc:  # every failure becomes an error reply, the worker keeps serving
        code = protocol.error_code_for(exc)
        if code == "internal":
            log.exception("%s %r failed", job.get("op", "query"), params.get("q", params.get("atoms")))
            message = f"{type(exc).__name__}: {exc}"
        else:
            message = str(exc)
        return protocol.error_reply(request_id, code, message, encoding)


def run_job(searcher: Any, payload: bytes, keyframes: Any = None) -> bytes:
    """The reply frame of one job as the broker sends it (``J``'s JSON: the request's ``id``,
    ``op``, ``encoding``, its ``params`` with the whole ``time_budget_s``, and ``t0``): its budget
    counts from ``t0``; a job that has used it all waiting gets ``query_timeout`` unrun."""
    job = protocol.loads(payload, "json")
    params = job["params"]
    budget = params["time_budget_s"]
    waited = time.monotonic() - job.get("t0", time.monotonic())
    if waited >= budget:
        return protocol.error_reply(job.get("id"), "query_timeout", f"query waited {waited:.3f} s in the queue, "
                                    f"longer than its time budget of {budget:g} s", job.get("encoding", "json"))
    if waited > 0:
        params["time_budget_s"] = budget - waited
    return answer(searcher, job, keyframes)


def serve(fd: int, identity: str, searcher_spec: str, index_path: str, generation: int) -> int:
    """Open the index, report READY (or FAILED), then answer jobs until STOP (or until the
    broker has gone)."""
    link = Channel(socket.socket(fileno=fd))
    try:
        try:
            searcher = load_factory(searcher_spec)(index_path)
            warm = getattr(searcher, "warm", None)
            if callable(warm):  # optional: build what first queries would (Index: every key's runs)
                log.debug("worker %s warmed its index in %.3f s", identity, warm() or 0.0)
                from index import fuse

                fuse.warm()  # the fuse op's compiled ranking (its first use cost ~0.8 s on a fresh machine)
            info = searcher.info()
            ready = protocol.dumps({"generation": generation, "pid": os.getpid(), "info": info})
            stats = (info.get("key_stats") or {}) if isinstance(info, dict) else {}
            keyframes = np.asarray(stats["keyframes"], np.int64) if stats.get("keyframes") is not None else None
        except Exception as exc:
            code = protocol.error_code_for(exc)
            message = str(exc) if code != "internal" else f"{type(exc).__name__}: {exc}"
            link.send(b"F", protocol.dumps({"code": code, "message": message}))
            return 1
        link.send(b"R", ready)
        jobs: deque[bytes] = deque()  # "J" messages not started yet, in order
        while True:
            for message in link.read_messages(wait=not jobs):
                kind = message[:1]
                if kind == b"J":
                    jobs.append(message)
                elif kind == b"C":
                    taken = {message[i:i + 8] for i in range(1, len(message), 8)}
                    jobs = deque(m for m in jobs if m[1:9] not in taken)
                elif kind == b"S":
                    return 0
            if jobs:
                message = jobs.popleft()
                link.send(b"D", message[1:9], run_job(searcher, message[9:], keyframes))
    except ChannelClosed:  # the broker died without telling us
        log.warning("broker gone; worker %s exits", identity)
        return 0
    finally:
        close = getattr(locals().get("searcher"), "close", None)
        if callable(close):
            close()
        link.close()


def main(argv: list[str] | None = None) -> int:
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    parser = argparse.ArgumentParser(prog="python -m server.worker")
    parser.add_argument("--fd", type=int, required=True, help="the inherited Unix socket to the broker")
    parser.add_argument("--identity", required=True)
    parser.add_argument("--searcher", default=DEFAULT_SEARCHER)
    parser.add_argument("--index", required=True)
    parser.add_argument("--generation", type=int, required=True)
    parser.add_argument("--log-level", type=int, default=logging.WARNING)
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="motionkeys: %(levelname)s: %(message)s")
    return serve(args.fd, args.identity, args.searcher, args.index, args.generation)


if __name__ == "__main__":
    sys.exit(main())
