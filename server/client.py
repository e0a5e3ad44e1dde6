"""A client of the index server with timeouts and retries (the ZeroMQ guide's Lazy Pirate).

A REQ socket that sent a request and never got a reply is stuck (it may not send again), so
on a timeout the client closes it, opens a fresh one and sends the same request (same id)
again, up to ``retries`` more times, then gives up with ``ServerUnavailable``. Every op but
``reload`` is idempotent, so a retried request is harmless; ``reload`` is not retried.
"""
from __future__ import annotations

import itertools
import logging
import os
import time
from typing import Any

import zmq

from index.api import SearchPage
from index.fuse import LENGTH_ALPHA
from keys.errors import MotionkeysError
from server import protocol
from server.protocol import RemoteError

log = logging.getLogger("motionkeys.client")

__all__ = ["Client", "RemoteError", "ServerUnavailable"]


class ServerUnavailable(MotionkeysError):
    """No reply from the server within the timeout, on every attempt."""

    code = "unavailable"


class Client:
    """Talk to ``motionkeys serve`` at ``endpoint`` (e.g. ``tcp://127.0.0.1:5555``).

    timeout_s: how long one attempt waits for its reply; retries: further attempts after a
    timeout (so ``1 + retries`` in all); curve_dir/curve_name: CURVE keys (``server.curve``);
    encoding: ``json`` or ``msgpack``. Methods raise ``RemoteError`` (``.code``) for an error
    reply and ``ServerUnavailable`` when the server does not answer. Not thread-safe: one
    Client per thread (they can share ``context``).
    """

    def __init__(self, endpoint: str, timeout_s: float = 5.0, retries: int = 2, *,
                 curve_dir: str | None = None, curve_name: str = "client", encoding: str = "json",
                 context: zmq.Context | None = None):
        if timeout_s <= 0 or retries < 0:
            raise MotionkeysError(f"client timeout must be > 0 and retries >= 0, got {timeout_s}, {retries}")
        self.endpoint = endpoint
        self.timeout_s = timeout_s
        self.retries = retries
        self.curve_dir = curve_dir
        self.curve_name = curve_name
        self.encoding = encoding
        self._ctx = context or zmq.Context.instance()
        self._sock: zmq.Socket | None = None
        self._ids = itertools.count(1)
        self._prefix = f"{os.getpid():x}.{id(self) & 0xFFFFFF:x}"

    # --- ops ------------------------------------------------------------------------------

    def query(self, q: str | dict, limit: int | None = None, offset: int = 0,
              time_budget_ms: float | None = None) -> SearchPage:
        """One page of results of query ``q`` (text or JSON tree); ``limit`` None: the
        server's default page size."""
        params: dict[str, Any] = {"q": q, "offset": offset}
        if limit is not None:
            params["limit"] = limit
        if time_budget_ms is not None:
            params["time_budget_ms"] = time_budget_ms
        return protocol.page_from_json(self.request("query", params))

    def fuse(self, atoms: list, limit: int | None = None, atom_limit: int | None = None,
             length_alpha: float | None = LENGTH_ALPHA, time_budget_ms: float | None = None) -> SearchPage:
        """The fused search of ``atoms`` (query texts or JSON trees) done by the server
        (``index.fuse.fuse_search``): the best ``limit`` motions (None: the server's default
        page size), each atom searched with ``atom_limit`` results (None: the server's default,
        1000); ``length_alpha`` None = no length discount. The page's ``stats`` hold per atom
        ``atom_totals`` and ``atom_ms``. A server older than the op answers ``unknown_op``
        (``RemoteError``): ``"fuse" in info()["server"].get("ops", ())`` tells beforehand."""
        params: dict[str, Any] = {"atoms": list(atoms), "length_alpha": length_alpha}
        if limit is not None:
            params["limit"] = limit
        if atom_limit is not None:
            params["atom_limit"] = atom_limit
        if time_budget_ms is not None:
            params["time_budget_ms"] = time_budget_ms
        return protocol.page_from_json(self.request("fuse", params))

    def info(self) -> dict:
        """The index's and the server's description (see docs/protocol.md)."""
        return self.request("info")

    def ping(self) -> dict:
        """``{"pong": true, "generation": G, "time": T}`` from the front end."""
        return self.request("ping")

    def reload(self, index: str | None = None, timeout_s: float = 120.0) -> dict:
        """Swap in the index at ``index`` (default: the served path, rebuilt); not retried."""
        return self.request("reload", {"index": index} if index else {}, timeout_s=timeout_s, retries=0)

    # --- transport ------------------------------------------------------------------------

    def request(self, op: str, params: dict | None = None, *, timeout_s: float | None = None,
                retries: int | None = None) -> Any:
        """Send one request and return its ``result``; Lazy Pirate on timeouts."""
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        retries = self.retries if retries is None else retries
        request_id = f"{self._prefix}.{next(self._ids)}"
        frame = protocol.encode_request(request_id, op, params, self.encoding)
        for attempt in range(1 + retries):
            sock = self._socket()
            sock.send(frame)
            reply = self._wait(sock, timeout_s)
            if reply is not None:
                if reply.id not in (request_id, None):
                    raise MotionkeysError(f"server at {self.endpoint} answered request {reply.id!r} "
                                          f"instead of {request_id!r}")
                if not reply.ok:
                    raise RemoteError(reply.code, reply.message)
                return reply.result
            self.close()  # a REQ socket that timed out is stuck: reopen it
            log.info("no reply from %s within %g s (attempt %d of %d)", self.endpoint, timeout_s, attempt + 1,
                     1 + retries)
        raise ServerUnavailable(
            f"no reply from {self.endpoint} to {op!r} after {1 + retries} attempt(s) of {timeout_s:g} s each; "
            "is `motionkeys serve` running there?")

    def _wait(self, sock: zmq.Socket, timeout_s: float) -> protocol.Reply | None:
        deadline = time.monotonic() + timeout_s
        remaining = timeout_s
        while remaining > 0:
            if sock.poll(max(1, int(remaining * 1000))):
                return protocol.decode_reply(sock.recv())
            remaining = deadline - time.monotonic()
        return None

    def _socket(self) -> zmq.Socket:
        if self._sock is None:
            sock = self._ctx.socket(zmq.REQ)
            sock.setsockopt(zmq.LINGER, 0)
            if self.curve_dir:
                from server.curve import client_curve

                client_curve(sock, self.curve_dir, self.curve_name)
            sock.connect(self.endpoint)
            self._sock = sock
        return self._sock

    def close(self) -> None:
        """Close the socket (the next request opens a new one)."""
        if self._sock is not None:
            self._sock.close(linger=0)
            self._sock = None

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
