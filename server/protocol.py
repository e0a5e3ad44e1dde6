"""The request/reply protocol of the index server (written down in docs/protocol.md).

A request is one frame holding a JSON object (or a msgpack map, when msgpack is installed)::

    {"v": 1, "id": "c1-17", "op": "query", "params": {"q": "support: BF+", "limit": 20}}

and every reply, for every op and every failure, has one shape::

    {"v": 1, "id": "c1-17", "ok": true,  "result": {...}}
    {"v": 1, "id": "c1-17", "ok": false, "error": {"code": "query_syntax", "message": "..."}}

Everything here is a pure function of bytes and dicts, so the broker, the workers, the
client and the tests share it. Never pickle: a request is data, not code.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any

from index import fuse
from index.api import ElementMatch, Result, SearchPage
from keys.errors import MotionkeysError

try:  # optional: msgpack is faster to parse but not a declared dependency
    import msgpack
except ImportError:  # pragma: no cover - depends on the environment
    msgpack = None

try:  # orjson encodes a page of results ~10x faster than json; the standard library stays the
    import orjson  # reference (and the fallback) for every document orjson cannot take as is
except ImportError:  # pragma: no cover - depends on the environment
    orjson = None

#: the protocol version this module speaks; bump it (and docs/protocol.md) on any change
#: that an old peer would misread.
VERSION = 1

#: the ops a server answers (``info`` lists them under ``server.ops``: ``fuse`` was added to
#: v1 later, so a client asks before it uses it).
OPS = ("query", "fuse", "info", "ping", "reload")

#: every error code a reply can carry, declared once (docs/protocol.md lists the same table;
#: tests/test_protocol.py checks that they agree).
ERROR_CODES: dict[str, str] = {
    "bad_encoding": "the request frame is not UTF-8 JSON (nor msgpack)",
    "bad_request": "the request is not an object, or a field is missing or has the wrong type",
    "bad_version": "the request's protocol version is not one this server speaks",
    "unknown_op": "the op is not one of query, fuse, info, ping, reload",
    "bad_frames": "the message does not have exactly one body frame after its envelope",
    "too_large": "the request frame is larger than the server's request size limit",
    "limit": "limit, offset or another parameter lies outside the server's bounds",
    "query_timeout": "the query did not finish within its time budget",
    "busy": "the server's queue is full, or a reload is already in progress",
    "shutting_down": "the server is stopping and does not take new requests",
    "reload_failed": "the new index could not be opened; the old one keeps serving",
    "query_syntax": "the query text does not parse",
    "unknown_key": "the query names a key the index does not have",
    "bad_query_value": "the query asks for something impossible (a value outside its key's alphabet, ...)",
    "query_too_large": "the query is too large or too complex to evaluate",
    "bad_query": "another error in the query",
    "bad_input": "a file the server was asked to read is unusable",
    "error": "another error reported by the index",
    "internal": "a bug in the server; the message says what failed",
}

#: engine error classes (index.query.errors) -> code, by class name, for classes that do not
#: declare a ``code`` of this table themselves; looked up along the exception's MRO.
_CODE_BY_CLASS = {
    "QuerySyntaxError": "query_syntax",
    "UnknownKeyError": "unknown_key",
    "QueryValueError": "bad_query_value",
    "QueryLimitError": "query_too_large",
    "QueryTimeout": "query_timeout",
    "QueryError": "bad_query",
    "InputError": "bad_input",
}

_MAX_ID_CHARS = 128


@dataclass(frozen=True)
class Limits:
    """What a server accepts. Exceeding any of them gets an error reply, never a crash.

    max_request_bytes: largest request frame answered with a parsed reply; a larger one gets
    ``too_large`` (and one larger than ``hard_request_bytes`` is dropped by ZeroMQ together with
    the peer's connection, since reading it would already cost the memory).
    default_limit/max_limit: results per page; max_offset: deepest page start.
    default_time_budget_s/max_time_budget_s: per-query wall-clock budget in seconds; a request
    may ask for less than the maximum (more is clamped to it). A ``fuse`` request is one query
    for the budget (its atoms share it).
    max_atoms: atoms per ``fuse`` request; max_atom_limit: results per atom before fusing (they
    stay in the worker, so the bound is the engine's, not the page size).
    """

    max_request_bytes: int = 64 * 1024
    hard_request_bytes: int = 1024 * 1024
    default_limit: int = 100
    max_limit: int = 1000
    max_offset: int = 1_000_000
    default_time_budget_s: float = 2.0
    max_time_budget_s: float = 10.0
    max_atoms: int = fuse.MAX_ATOMS
    max_atom_limit: int = fuse.MAX_ATOM_LIMIT


class ProtocolError(MotionkeysError):
    """A request that cannot be served, with the stable ``code`` of its error reply and the
    request id when it could be read (``None`` otherwise)."""

    def __init__(self, code: str, message: str, request_id: Any = None):
        assert code in ERROR_CODES, code
        self.code = code
        self.request_id = request_id
        super().__init__(message)


class RemoteError(MotionkeysError):
    """An error reply from a server, raised by the client: ``code`` is the server's code."""

    def __init__(self, code: str, message: str):
        self.code = code
        super().__init__(f"server error {code}: {message}")


@dataclass(frozen=True)
class Request:
    """A decoded, validated request. ``encoding`` is how it came (``json`` or ``msgpack``), so
    that the reply goes back the same way."""

    id: Any
    op: str
    params: dict[str, Any] = field(default_factory=dict)
    encoding: str = "json"


@dataclass(frozen=True)
class Reply:
    """A decoded reply (client side): ``result`` when ``ok``, else ``code`` and ``message``."""

    id: Any
    ok: bool
    result: Any = None
    code: str = ""
    message: str = ""


# --- encoding -----------------------------------------------------------------------------

def _reject_constant(name: str) -> None:
    raise ValueError(f"{name} is not JSON")


def detect_encoding(frame: bytes) -> str:
    """``msgpack`` when the frame starts like a msgpack map (and msgpack is installed), else
    ``json``. A JSON object starts with ``{`` or whitespace; a msgpack map with 0x80-0x8f,
    0xde or 0xdf, none of which can start UTF-8 text."""
    if msgpack is not None and frame[:1] and (0x80 <= frame[0] <= 0x8F or frame[0] in (0xDE, 0xDF)):
        return "msgpack"
    return "json"


#: 19 digits in a row: a number orjson might read differently from json (an integer beyond 64
#: bits becomes a float there); such a frame is read by the standard library
_LONG_NUMBER = re.compile(rb"[0-9]{19}")


def loads(frame: bytes, encoding: str) -> Any:
    """Decode one frame; raises ``ValueError`` on anything that is not a clean document.

    JSON is read by orjson when it can take the frame (the same document as ``json.loads``:
    strict JSON, last duplicate key wins); anything it refuses, and any frame holding a long
    run of digits, goes to ``json.loads``, which decides (it reads what JSON allows and orjson
    does not, such as a lone surrogate escape) and words the error."""
    if encoding == "msgpack":
        try:
            return msgpack.unpackb(frame, raw=False, strict_map_key=True)
        except Exception as exc:  # msgpack raises several unrelated types
            raise ValueError(f"not msgpack: {exc}") from None
    if orjson is not None and not _LONG_NUMBER.search(frame):
        try:
            return orjson.loads(frame)
        except orjson.JSONDecodeError:
            pass
    return _loads_std(frame)


def _loads_std(frame: bytes) -> Any:
    try:
        return json.loads(bytes(frame).decode("utf-8"), parse_constant=_reject_constant)
    except UnicodeDecodeError as exc:
        raise ValueError(f"not UTF-8 at byte {exc.start}") from None
    except RecursionError:
        raise ValueError("nested too deeply") from None
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None


def dumps(obj: Any, encoding: str = "json") -> bytes:
    """Encode one document: JSON data, where dataclass instances stand for the map of their
    fields (a page's ``ElementMatch``es go out as they are, without a dict each). NaN and
    infinities are not JSON, so they are refused here (``ValueError``) rather than sent to a
    peer that cannot read them.

    orjson encodes; it writes NaN as ``null``, so a document whose encoding holds ``null``
    anywhere (rare in a reply: a null id, or the word in a name) is encoded again by
    ``json.dumps``, which refuses NaN; so is one orjson cannot encode (an integer beyond 64
    bits, a lone surrogate). Both give the same document (tests/test_protocol.py)."""
    if encoding == "msgpack":
        return msgpack.packb(obj, use_bin_type=True, default=_fields_of)
    if orjson is not None:
        try:
            out = orjson.dumps(obj, option=orjson.OPT_PASSTHROUGH_DATETIME, default=_fields_of)
        except TypeError:  # orjson.JSONEncodeError is one
            pass
        else:
            if b"null" not in out:
                return out
    return _dumps_std(obj)


def _dumps_std(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_fields_of).encode("utf-8")


def _fields_of(obj: Any) -> dict:
    """A dataclass instance as the map of its fields (what orjson does natively); anything
    else is not data."""
    if is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: getattr(obj, f.name) for f in fields(obj)}
    raise TypeError(f"Object of type {type(obj).__name__} is not JSON serializable")


# --- requests -----------------------------------------------------------------------------

def encode_request(request_id: Any, op: str, params: dict | None = None, encoding: str = "json") -> bytes:
    """The frame a client sends."""
    return dumps({"v": VERSION, "id": request_id, "op": op, "params": params or {}}, encoding)


def decode_request(frame: bytes, limits: Limits = Limits()) -> Request:
    """Decode and validate one request frame. Raises ``ProtocolError`` naming what was wrong
    (with the request id when it could be read, so that the error reply carries it)."""
    if len(frame) > limits.max_request_bytes:
        raise ProtocolError(
            "too_large", f"request of {len(frame)} bytes exceeds the limit of {limits.max_request_bytes} bytes"
        )
    encoding = detect_encoding(frame)
    try:
        doc = loads(frame, encoding)
    except ValueError as exc:
        raise ProtocolError("bad_encoding", f"request frame is {exc}") from None
    if not isinstance(doc, dict):
        raise ProtocolError("bad_request", f"request must be an object, got {_type_name(doc)}")
    request_id = doc.get("id")
    if not _valid_id(request_id):
        raise ProtocolError(
            "bad_request", f"request field 'id' must be a string of at most {_MAX_ID_CHARS} characters "
            f"or an integer, got {_describe(request_id)}", None
        )
    if "v" not in doc:
        raise ProtocolError("bad_request", "request field 'v' (protocol version) is missing", request_id)
    version = doc["v"]
    if type(version) is not int or version != VERSION:
        raise ProtocolError(
            "bad_version", f"protocol version {_describe(version)} is not supported; this server speaks v{VERSION}",
            request_id,
        )
    op = doc.get("op")
    if not isinstance(op, str):
        raise ProtocolError("bad_request", f"request field 'op' must be a string, got {_describe(op)}", request_id)
    if op not in OPS:
        raise ProtocolError("unknown_op", f"unknown op {op[:40]!r}; ops are {', '.join(OPS)}", request_id)
    params = doc.get("params", {})
    if params is None:
        params = {}
    if not isinstance(params, dict):
        raise ProtocolError("bad_request", f"request field 'params' must be an object, got {_type_name(params)}",
                            request_id)
    if not doc.keys() <= _REQUEST_FIELDS:
        extra = sorted(map(str, doc.keys() - _REQUEST_FIELDS))
        raise ProtocolError("bad_request", f"unknown request field(s): {', '.join(extra)[:200]}", request_id)
    params = _VALIDATORS[op](params, limits, request_id)
    return Request(request_id, op, params, encoding)


def _valid_id(value: Any) -> bool:
    if isinstance(value, str):
        return len(value) <= _MAX_ID_CHARS
    return type(value) is int and abs(value) < 2**53  # exact in every JSON reader


def _type_name(value: Any) -> str:
    return {dict: "an object", list: "an array", str: "a string", bool: "a boolean", int: "an integer",
            float: "a number", type(None): "null"}.get(type(value), type(value).__name__)


def _describe(value: Any) -> str:
    if value is None or isinstance(value, (bool, int, float)):
        return json.dumps(value)
    if isinstance(value, str):
        return repr(value[:40] + ("..." if len(value) > 40 else ""))
    return _type_name(value)


def _no_params(op: str):
    def check(params: dict, limits: Limits, request_id: Any) -> dict:
        if params:
            raise ProtocolError("bad_request", f"op {op!r} takes no params, got {', '.join(sorted(map(str, params)))}",
                                request_id)
        return {}
    return check


def _int_param(params: dict, name: str, default: int, low: int, high: int, request_id: Any) -> int:
    value = params.get(name, default)
    if type(value) is not int:
        raise ProtocolError("bad_request", f"param {name!r} must be an integer, got {_describe(value)}", request_id)
    if not low <= value <= high:
        raise ProtocolError("limit", f"param {name!r} = {value} is outside [{low}, {high}]", request_id)
    return value


_REQUEST_FIELDS = frozenset(("v", "id", "op", "params"))
_QUERY_PARAMS = frozenset(("q", "limit", "offset", "time_budget_ms"))


def _query_params(params: dict, limits: Limits, request_id: Any) -> dict:
    """``q`` (text or JSON tree), ``limit``, ``offset`` and ``time_budget_ms`` -> normalised params
    with ``time_budget_s`` clamped to the server's maximum."""
    if not params.keys() <= _QUERY_PARAMS:
        extra = sorted(map(str, params.keys() - _QUERY_PARAMS))
        raise ProtocolError("bad_request", f"unknown query param(s): {', '.join(extra)[:200]}", request_id)
    if "q" not in params:
        raise ProtocolError("bad_request", "query param 'q' (the query text or its JSON tree) is missing", request_id)
    q = params["q"]
    if not (isinstance(q, str) and q.strip()) and not (isinstance(q, dict) and q):
        raise ProtocolError("bad_request", f"query param 'q' must be non-empty text or an object, got {_describe(q)}",
                            request_id)
    limit = _int_param(params, "limit", limits.default_limit, 0, limits.max_limit, request_id)
    offset = _int_param(params, "offset", 0, 0, limits.max_offset, request_id)
    return {"q": q, "limit": limit, "offset": offset, "time_budget_s": _budget_param(params, limits, request_id)}


def _budget_param(params: dict, limits: Limits, request_id: Any) -> float:
    """``time_budget_ms`` (default: the server's) -> seconds, clamped to the server's maximum."""
    budget_ms = params.get("time_budget_ms", limits.default_time_budget_s * 1000.0)
    if type(budget_ms) not in (int, float) or not math.isfinite(budget_ms) or budget_ms <= 0:
        raise ProtocolError("bad_request", "param 'time_budget_ms' must be a positive number, "
                            f"got {_describe(budget_ms)}", request_id)
    return min(float(budget_ms) / 1000.0, limits.max_time_budget_s)


def _fuse_params(params: dict, limits: Limits, request_id: Any) -> dict:
    """``atoms`` (query texts or JSON trees), ``limit``, ``atom_limit``, ``length_alpha`` and
    ``time_budget_ms`` -> normalised params (``index.fuse.fuse_search``'s arguments)."""
    extra = sorted(set(params) - {"atoms", "limit", "atom_limit", "length_alpha", "time_budget_ms"})
    if extra:
        raise ProtocolError("bad_request", f"unknown fuse param(s): {', '.join(map(str, extra))[:200]}", request_id)
    atoms = params.get("atoms")
    if not isinstance(atoms, list) or not atoms:
        raise ProtocolError("bad_request", "fuse param 'atoms' must be a non-empty array of queries, "
                            f"got {_describe(atoms)}", request_id)
    if len(atoms) > limits.max_atoms:
        raise ProtocolError("limit", f"fuse asks for {len(atoms)} atoms; the limit is {limits.max_atoms}", request_id)
    for i, q in enumerate(atoms):
        if not (isinstance(q, str) and q.strip()) and not (isinstance(q, dict) and q):
            raise ProtocolError("bad_request", f"fuse atom {i} must be non-empty text or an object, "
                                f"got {_describe(q)}", request_id)
    limit = _int_param(params, "limit", limits.default_limit, 0, limits.max_limit, request_id)
    atom_limit = _int_param(params, "atom_limit", min(fuse.DEFAULT_ATOM_LIMIT, limits.max_atom_limit), 1,
                            limits.max_atom_limit, request_id)
    alpha = params.get("length_alpha", fuse.LENGTH_ALPHA)
    if alpha is not None and (type(alpha) not in (int, float) or not math.isfinite(alpha) or not 0 <= alpha <= 4):
        raise ProtocolError("bad_request", "fuse param 'length_alpha' must be null or a number in [0, 4], "
                            f"got {_describe(alpha)}", request_id)
    return {"atoms": atoms, "limit": limit, "atom_limit": atom_limit,
            "length_alpha": None if alpha is None else float(alpha),
            "time_budget_s": _budget_param(params, limits, request_id)}


def _reload_params(params: dict, limits: Limits, request_id: Any) -> dict:
    """``index``: optional path (on the server's file system) of the index to swap in;
    default: the path the server serves now."""
    extra = sorted(set(params) - {"index"})
    if extra:
        raise ProtocolError("bad_request", f"unknown reload param(s): {', '.join(map(str, extra))[:200]}", request_id)
    index = params.get("index")
    if index is not None and not (isinstance(index, str) and index):
        raise ProtocolError("bad_request", f"reload param 'index' must be a path, got {_describe(index)}", request_id)
    return {"index": index} if index else {}


_VALIDATORS = {
    "query": _query_params,
    "fuse": _fuse_params,
    "info": _no_params("info"),
    "ping": _no_params("ping"),
    "reload": _reload_params,
}


# --- replies ------------------------------------------------------------------------------

def ok_reply(request_id: Any, result: Any, encoding: str = "json") -> bytes:
    """The frame of a successful reply."""
    return dumps({"v": VERSION, "id": request_id, "ok": True, "result": result}, encoding)


def error_reply(request_id: Any, code: str, message: str, encoding: str = "json") -> bytes:
    """The frame of an error reply. Messages are cut to 2,000 characters: a reply must stay
    small whatever the query was."""
    assert code in ERROR_CODES, code
    return dumps({"v": VERSION, "id": request_id, "ok": False,
                  "error": {"code": code, "message": str(message)[:2000]}}, encoding)


def error_code_for(exc: BaseException) -> str:
    """The stable error code of an exception raised while serving: ``ProtocolError`` carries its
    own; a ``MotionkeysError`` takes the nearest class along its MRO that declares a ``code`` of
    ``ERROR_CODES`` (index.query.errors declares them) or is named in ``_CODE_BY_CLASS``, else
    ``error``; anything else is a bug: ``internal``."""
    if isinstance(exc, ProtocolError):
        return exc.code
    if isinstance(exc, fuse.AtomError):  # one atom of a fuse failed: its own error's code
        return error_code_for(exc.cause)
    if not isinstance(exc, MotionkeysError):
        return "internal"
    for cls in type(exc).__mro__:
        code = cls.__dict__.get("code")
        if isinstance(code, str) and code in ERROR_CODES and code != "error":
            return code
        code = _CODE_BY_CLASS.get(cls.__name__)
        if code is not None:
            return code
    return "error"


def decode_reply(frame: bytes) -> Reply:
    """Decode and check a reply frame (client side); raises ``ProtocolError`` (code
    ``bad_encoding`` or ``bad_request``) when the server sent something that is not a reply."""
    try:
        doc = loads(frame, detect_encoding(frame))
    except ValueError as exc:
        raise ProtocolError("bad_encoding", f"reply frame is {exc}") from None
    if not isinstance(doc, dict) or doc.get("v") != VERSION or not isinstance(doc.get("ok"), bool):
        raise ProtocolError("bad_request", f"reply is not a v{VERSION} reply: {str(doc)[:200]}")
    if doc["ok"]:
        return Reply(doc.get("id"), True, doc.get("result"))
    error = doc.get("error")
    if not isinstance(error, dict) or not isinstance(error.get("code"), str):
        raise ProtocolError("bad_request", f"error reply without error.code: {str(doc)[:200]}")
    return Reply(doc.get("id"), False, None, error["code"], str(error.get("message", "")))


def page_from_json(doc: dict) -> SearchPage:
    """Rebuild a ``SearchPage`` from ``SearchPage.to_json()`` (the ``result`` of a query reply)
    or from :func:`fused_to_json` (a fuse reply: its per-atom figures go back into ``stats``)."""
    results = tuple(
        Result(
            motion_id=int(r["motion_id"]),
            motion_name=str(r["motion"]),
            start_keyframe=int(r["start"]["keyframe"]),
            end_keyframe=int(r["end"]["keyframe"]),
            start_time=float(r["start"]["time"]),
            end_time=float(r["end"]["time"]),
            score=float(r.get("score", 1.0)),
            matches=tuple(ElementMatch(**m) for m in r.get("matches", ())),
        )
        for r in doc["results"]
    )
    stats: dict[str, Any] = {}
    if isinstance(doc.get("atoms"), list):
        stats = {"atoms": len(doc["atoms"]), "atom_totals": [int(a["total"]) for a in doc["atoms"]],
                 "atom_ms": [float(a["elapsed_ms"]) for a in doc["atoms"]]}
    return SearchPage(results, int(doc["total"]), int(doc.get("offset", 0)), float(doc.get("elapsed_ms", 0.0)),
                      stats)


def page_result(page: SearchPage, *, native: bool = False) -> dict:
    """The ``result`` of a query reply: ``page.to_json()`` (index/api.py), built here from the
    page's public fields. ``native``: each result's ``matches`` stay the page's ``ElementMatch``
    dataclasses (their fields are the wire's names), which :func:`dumps` encodes as they are;
    without it they are dicts (JSON data for anybody)."""
    return {
        "total": page.total,
        "offset": page.offset,
        "elapsed_ms": page.elapsed_ms,
        "results": [
            {"motion_id": r.motion_id, "motion": r.motion_name,
             "start": {"keyframe": r.start_keyframe, "time": r.start_time},
             "end": {"keyframe": r.end_keyframe, "time": r.end_time},
             "score": r.score, "matches": r.matches if native else [_fields_of(m) for m in r.matches]}
            for r in page.results
        ],
    }


def fused_to_json(page: SearchPage, *, native: bool = False) -> dict:
    """The ``result`` of a fuse reply: the fused page's ``to_json()`` plus ``atoms``, per atom
    its ``total`` and the engine's ``elapsed_ms`` (from ``index.fuse.fuse_pages``' stats);
    ``native`` as for :func:`page_result`."""
    doc = page_result(page, native=native)
    doc["atoms"] = [{"total": t, "elapsed_ms": round(ms, 3)}
                    for t, ms in zip(page.stats.get("atom_totals", ()), page.stats.get("atom_ms", ()))]
    return doc


def page_reply(request_id: Any, page: SearchPage, encoding: str = "json", *, fused: bool = False) -> bytes:
    """The frame of a successful ``query`` (or, ``fused``, ``fuse``) reply holding ``page``:
    ``ok_reply(request_id, page.to_json())`` without a dict per element match."""
    result = fused_to_json(page, native=True) if fused else page_result(page, native=True)
    return ok_reply(request_id, result, encoding)


# --- frames -------------------------------------------------------------------------------

def split_envelope(frames: list[bytes]) -> tuple[list[bytes], list[bytes]]:
    """Split a message read from a ROUTER into (envelope, body).

    The envelope is the peer identity plus, for REQ peers (and proxies in between), every frame
    up to and including the empty delimiter; a DEALER peer that sends no delimiter gets an
    envelope of just its identity. A reply is the envelope followed by one frame.
    """
    for i in range(1, len(frames)):
        if not frames[i]:
            return frames[: i + 1], frames[i + 1:]
    return frames[:1], frames[1:]
