"""Length-prefixed messages over a Unix stream socket: the broker <-> worker link.

Each message is a 4-byte little-endian length and that many bytes. One socketpair per
worker, made by the broker and inherited by the worker (``pass_fds``), instead of a ZeroMQ
ipc:// endpoint: a ZeroMQ message crosses two extra I/O threads (the sender's and the
receiver's) and wakes each, which cost ~90 us of CPU per round trip here against ~12 us for
a plain socket (2 cores: that CPU is the engine's). The socket also tells each side at once
when the other has gone (end of file): a worker whose broker died exits, and the broker sees
a dead worker without waiting for its next liveness check.

The broker's end is non-blocking and read whenever its poller says so (``read_messages``);
the worker's end blocks, and reads with ``read_messages(wait=...)``: without waiting while it
has jobs queued (to pick up what else came meanwhile), waiting when it has none.
"""
from __future__ import annotations

import socket
import struct

_HEADER = struct.Struct("<I")
#: the largest message either side accepts (a page of 1,000 results with their matches is
#: ~1 MB; this bound only guards against a corrupt length)
MAX_MESSAGE = 1 << 30


class ChannelClosed(Exception):
    """The other end has gone (or sent a length beyond ``MAX_MESSAGE``)."""


def pair() -> tuple["Channel", socket.socket]:
    """(the broker's channel, the worker's socket to pass to its process)."""
    mine, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    mine.setblocking(False)
    theirs.set_inheritable(True)
    return Channel(mine), theirs


class Channel:
    """One end of a link. ``send`` writes one message, ``send_many`` several; both ends read
    with ``read_messages`` (a worker's blocking end may wait for some)."""

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self._view = memoryview(bytearray(1 << 16))
        self._partial: list[bytes] = []  # an incomplete message's bytes so far (header included)
        self._have = 0  # their length
        self._need = 0  # the length of the whole message (4 while its header is incomplete)

    def fileno(self) -> int:
        return self.sock.fileno()

    def send(self, *parts: bytes) -> None:
        """Write one message made of ``parts`` (joined; scatter-gather, no copy). On a
        non-blocking end whose peer has stopped reading, waits up to 2 s, then raises
        ``ChannelClosed``: a peer that reads nothing for that long is wedged."""
        self._write([_HEADER.pack(sum(map(len, parts))), *parts])

    def send_many(self, messages: list[tuple[bytes, ...]]) -> None:
        """Write several messages (each a tuple of parts, as for ``send``) with one system
        call: what the broker hands a worker at once costs one write, not one per job."""
        data = []
        for parts in messages:
            data.append(_HEADER.pack(sum(map(len, parts))))
            data.extend(parts)
        self._write(data)

    def _write(self, data: list[bytes]) -> None:
        total = sum(map(len, data))
        try:
            sent = self.sock.sendmsg(data)
        except BlockingIOError:
            sent = 0
        except OSError as exc:
            raise ChannelClosed(str(exc)) from None
        if sent < total:  # the socket buffer is full: finish blocking, with a bound
            rest = b"".join(data)[sent:]
            blocking = self.sock.gettimeout()
            self.sock.settimeout(2.0)
            try:
                self.sock.sendall(rest)
            except OSError as exc:  # socket.timeout is one
                raise ChannelClosed(str(exc)) from None
            finally:
                self.sock.settimeout(blocking)

    def read_messages(self, wait: bool = False) -> list[bytes]:
        """Every complete message readable now; raises ``ChannelClosed`` at end of file (once
        the messages before it have been returned). ``wait`` (a blocking end only): sleep until
        some bytes come first; without it the read never blocks, and [] means nothing (or only
        part of a message) has come. Reads into one reusable buffer (a fresh 256 kB ``recv``
        per read would be an mmap and page faults each time), again while a read fills it, so
        that everything queued is read at once (a broker that reads its workers once a tick
        must not leave replies behind for the next); an incomplete message waits in
        ``_partial`` until all its bytes are there, so a large one is joined once."""
        messages: list[bytes] = []
        flags = 0 if wait else socket.MSG_DONTWAIT
        while True:
            try:
                n = self.sock.recv_into(self._view, 0, flags)
            except (BlockingIOError, InterruptedError):
                return messages
            except OSError as exc:
                raise ChannelClosed(str(exc)) from None
            if not n:
                if messages:
                    return messages
                raise ChannelClosed("end of file")
            self._split(n, messages)
            if n < len(self._view):
                return messages
            flags = socket.MSG_DONTWAIT

    def _split(self, n: int, messages: list[bytes]) -> None:
        """Append the messages completed by the ``n`` bytes just read into the buffer."""
        data: bytes | memoryview = self._view[:n]
        if self._partial:
            self._partial.append(bytes(data))
            self._have += n
            if self._have < self._need:
                return
            data = b"".join(self._partial)
            self._partial = []
        start, end = 0, len(data)
        need = 4
        while end - start >= 4:
            (size,) = _HEADER.unpack_from(data, start)
            if size > MAX_MESSAGE:
                raise ChannelClosed(f"message of {size} bytes")
            if end - start - 4 < size:
                need = 4 + size
                break
            messages.append(bytes(data[start + 4:start + 4 + size]))
            start += 4 + size
        if start < end:  # the beginning of the next message
            self._partial = [bytes(data[start:])]
            self._have, self._need = end - start, need

    def close(self) -> None:
        self.sock.close()
