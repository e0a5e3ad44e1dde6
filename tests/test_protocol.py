"""The wire protocol: request validation, the one reply shape, error codes, envelopes."""
from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from index.api import ElementMatch, Result, SearchPage
from keys.errors import InputError, MotionkeysError
from server import protocol as p

DOCS = Path(__file__).resolve().parents[1] / "docs" / "protocol.md"


def req(**fields) -> bytes:
    doc = {"v": 1, "id": "r1", "op": "ping", "params": {}}
    doc.update(fields)
    return json.dumps({k: v for k, v in doc.items() if v is not DROP}).encode()


DROP = object()


def code_of(frame: bytes, limits: p.Limits = p.Limits()) -> str:
    with pytest.raises(p.ProtocolError) as info:
        p.decode_request(frame, limits)
    return info.value.code


def test_good_requests_decode_with_defaults():
    r = p.decode_request(req(op="query", params={"q": "support: BF+"}))
    assert (r.id, r.op, r.encoding) == ("r1", "query", "json")
    assert r.params == {"q": "support: BF+", "limit": 100, "offset": 0, "time_budget_s": 2.0}
    r = p.decode_request(req(id=7, op="query", params={"q": {"op": "atom"}, "limit": 5, "offset": 10,
                                                      "time_budget_ms": 250}))
    assert r.id == 7 and r.params == {"q": {"op": "atom"}, "limit": 5, "offset": 10, "time_budget_s": 0.25}
    assert p.decode_request(req(op="info", params=DROP)).params == {}
    assert p.decode_request(req(op="reload", params={"index": "/x.idx"})).params == {"index": "/x.idx"}
    assert p.decode_request(req(op="reload")).params == {}


def test_fuse_requests_decode_with_defaults_and_bounds():
    r = p.decode_request(req(op="fuse", params={"atoms": ["support: BF+", {"op": "atom"}]}))
    assert r.op == "fuse" and r.params == {"atoms": ["support: BF+", {"op": "atom"}], "limit": 100,
                                           "atom_limit": 1000, "length_alpha": 0.5, "time_budget_s": 2.0}
    r = p.decode_request(req(op="fuse", params={"atoms": ["a: 1"] * 16, "limit": 0, "atom_limit": 10_000,
                                                "length_alpha": None, "time_budget_ms": 60_000}))
    assert r.params["length_alpha"] is None and r.params["atom_limit"] == 10_000 and r.params["time_budget_s"] == 10.0
    limits = p.Limits(max_atoms=2, max_atom_limit=50, max_limit=5, default_limit=5)
    assert p.decode_request(req(op="fuse", params={"atoms": ["a: 1"]}), limits).params["atom_limit"] == 50
    assert code_of(req(op="fuse", params={"atoms": ["a: 1"] * 3}), limits) == "limit"
    assert code_of(req(op="fuse", params={"atoms": ["a: 1"], "limit": 6}), limits) == "limit"
    with pytest.raises(p.ProtocolError, match="17 atoms; the limit is 16"):
        p.decode_request(req(op="fuse", params={"atoms": ["a: 1"] * 17}))


def test_fused_page_round_trip_and_atom_errors():
    from index.fuse import AtomError
    from index.query import UnknownKeyError

    page = SearchPage((Result(3, "walk_01", 2, 9, 0.5, 2.25, 0.75, (ElementMatch("support", "1", 2, 4, 0.5, 1.0),)),),
                      total=12, elapsed_ms=1.5, stats={"atoms": 2, "atom_totals": [4, 9], "atom_ms": [0.5, 1.0]})
    doc = json.loads(json.dumps(p.fused_to_json(page)))
    assert doc["atoms"] == [{"total": 4, "elapsed_ms": 0.5}, {"total": 9, "elapsed_ms": 1.0}]
    back = p.page_from_json(doc)
    assert back.results == page.results and back.stats == page.stats and back.total == 12
    cause = UnknownKeyError.__new__(UnknownKeyError)
    assert p.error_code_for(AtomError(1, 3, "suport: BF+", cause)) == "unknown_key"


def test_budget_is_clamped_to_the_server_maximum():
    limits = p.Limits(max_time_budget_s=1.5)
    r = p.decode_request(req(op="query", params={"q": "a: 1", "time_budget_ms": 60_000}), limits)
    assert r.params["time_budget_s"] == 1.5


@pytest.mark.parametrize(
    "frame, code",
    [
        (b"", "bad_encoding"),
        (b"not json", "bad_encoding"),
        (b"\xff\xfe\x00garbage", "bad_encoding"),
        (b'{"v": 1, "id": "x", "op": "ping", "params": {}', "bad_encoding"),
        (b'{"v": NaN, "id": "x", "op": "ping"}', "bad_encoding"),
        (b"[" * 100_00 + b"]" * 100_00, "bad_encoding"),
        (b"[1, 2]", "bad_request"),
        (b'"ping"', "bad_request"),
        (req(v=DROP), "bad_request"),
        (req(v=2), "bad_version"),
        (req(v="1"), "bad_version"),
        (req(v=True), "bad_version"),
        (req(id=DROP), "bad_request"),
        (req(id=[1]), "bad_request"),
        (req(id="x" * 129), "bad_request"),
        (req(id=1.5), "bad_request"),
        (req(op=DROP), "bad_request"),
        (req(op=3), "bad_request"),
        (req(op="drop_tables"), "unknown_op"),
        (req(params=[1]), "bad_request"),
        (req(extra=1), "bad_request"),
        (req(op="ping", params={"x": 1}), "bad_request"),
        (req(op="query", params={}), "bad_request"),
        (req(op="query", params={"q": ""}), "bad_request"),
        (req(op="query", params={"q": 5}), "bad_request"),
        (req(op="query", params={"q": "a: 1", "limit": "5"}), "bad_request"),
        (req(op="query", params={"q": "a: 1", "limit": True}), "bad_request"),
        (req(op="query", params={"q": "a: 1", "limit": 1001}), "limit"),
        (req(op="query", params={"q": "a: 1", "offset": -1}), "limit"),
        (req(op="query", params={"q": "a: 1", "time_budget_ms": 0}), "bad_request"),
        (req(op="query", params={"q": "a: 1", "turbo": True}), "bad_request"),
        (req(op="reload", params={"index": 5}), "bad_request"),
        (req(op="fuse", params={}), "bad_request"),
        (req(op="fuse", params={"atoms": "support: BF+"}), "bad_request"),
        (req(op="fuse", params={"atoms": []}), "bad_request"),
        (req(op="fuse", params={"atoms": ["a: 1", ""]}), "bad_request"),
        (req(op="fuse", params={"atoms": ["a: 1", 5]}), "bad_request"),
        (req(op="fuse", params={"atoms": ["a: 1"] * 17}), "limit"),
        (req(op="fuse", params={"atoms": ["a: 1"], "limit": 1001}), "limit"),
        (req(op="fuse", params={"atoms": ["a: 1"], "atom_limit": 0}), "limit"),
        (req(op="fuse", params={"atoms": ["a: 1"], "atom_limit": 10_001}), "limit"),
        (req(op="fuse", params={"atoms": ["a: 1"], "atom_limit": 2.5}), "bad_request"),
        (req(op="fuse", params={"atoms": ["a: 1"], "length_alpha": -1}), "bad_request"),
        (req(op="fuse", params={"atoms": ["a: 1"], "length_alpha": True}), "bad_request"),
        (req(op="fuse", params={"atoms": ["a: 1"], "length_alpha": "0.5"}), "bad_request"),
        (req(op="fuse", params={"atoms": ["a: 1"], "time_budget_ms": -5}), "bad_request"),
        (req(op="fuse", params={"atoms": ["a: 1"], "offset": 3}), "bad_request"),
        (req(op="fuse", params={"q": "a: 1"}), "bad_request"),
    ],
)
def test_bad_requests_get_their_code(frame, code):
    assert code_of(frame) == code


def test_error_keeps_the_request_id_when_it_could_be_read():
    with pytest.raises(p.ProtocolError) as info:
        p.decode_request(req(id="abc", v=9))
    assert info.value.request_id == "abc" and "v1" in str(info.value)
    with pytest.raises(p.ProtocolError) as info:
        p.decode_request(b"garbage")
    assert info.value.request_id is None


def test_request_size_limit():
    limits = p.Limits(max_request_bytes=100)
    big = req(op="query", params={"q": "a: " + "1 " * 100})
    assert code_of(big, limits) == "too_large"
    assert "exceeds the limit of 100 bytes" in str(pytest.raises(p.ProtocolError, p.decode_request, big, limits).value)


def test_replies_have_one_shape():
    ok = json.loads(p.ok_reply("a", {"pong": True}))
    assert ok == {"v": 1, "id": "a", "ok": True, "result": {"pong": True}}
    err = json.loads(p.error_reply(None, "bad_request", "x" * 5000))
    assert set(err) == {"v", "id", "ok", "error"} and err["ok"] is False
    assert err["error"]["code"] == "bad_request" and len(err["error"]["message"]) == 2000
    assert p.decode_reply(p.ok_reply(3, [1])) == p.Reply(3, True, [1])
    assert p.decode_reply(p.error_reply(3, "busy", "full")) == p.Reply(3, False, None, "busy", "full")
    with pytest.raises(ValueError):
        p.ok_reply(1, {"score": float("nan")})  # refused here, not sent as invalid JSON


@pytest.mark.parametrize("frame", [b"nope", b'{"v": 1}', b'{"v": 1, "ok": false}', b'{"v": 2, "ok": true}'])
def test_decode_reply_refuses_non_replies(frame):
    with pytest.raises(p.ProtocolError):
        p.decode_reply(frame)


def test_error_codes_for_exceptions():
    class QuerySyntaxError(MotionkeysError):  # named like the engine's, no code of its own
        pass

    class SubSyntax(QuerySyntaxError):
        pass

    class QueryTimeout(MotionkeysError):
        pass

    class Declared(MotionkeysError):
        code = "busy"

    class Undeclared(Declared):
        code = "no_such_code"  # not in the table: the nearest base that has one wins

    assert p.error_code_for(SubSyntax("x")) == "query_syntax"
    assert p.error_code_for(QueryTimeout("x")) == "query_timeout"
    assert p.error_code_for(Declared("x")) == "busy"
    assert p.error_code_for(Undeclared("x")) == "busy"
    assert p.error_code_for(InputError("f", "bad")) == "bad_input"
    assert p.error_code_for(MotionkeysError("x")) == "error"
    assert p.error_code_for(p.ProtocolError("limit", "x")) == "limit"
    assert p.error_code_for(ZeroDivisionError()) == "internal"


def test_engine_error_classes_map_to_codes():
    from index.query import errors

    expected = {"QuerySyntaxError": "query_syntax", "UnknownKeyError": "unknown_key",
                "QueryValueError": "bad_query_value", "QueryLimitError": "query_too_large",
                "QueryTimeout": "query_timeout", "QueryError": "bad_query"}
    for name, code in expected.items():
        cls = getattr(errors, name)
        assert issubclass(cls, MotionkeysError)
        assert p.error_code_for(cls.__new__(cls)) == code
        declared = getattr(cls, "code", None)
        assert declared in (None, "error") or declared in p.ERROR_CODES, (name, declared)


def test_envelopes():
    assert p.split_envelope([b"id", b"", b"body"]) == ([b"id", b""], [b"body"])
    assert p.split_envelope([b"id", b"body"]) == ([b"id"], [b"body"])
    assert p.split_envelope([b"id", b"proxy", b"", b"body"]) == ([b"id", b"proxy", b""], [b"body"])
    assert p.split_envelope([b"id", b"", b"a", b"b"]) == ([b"id", b""], [b"a", b"b"])
    assert p.split_envelope([b"id", b""]) == ([b"id", b""], [])


def test_page_round_trip():
    page = SearchPage(
        (Result(3, "walk_01", 2, 9, 0.5, 2.25, 0.75, (ElementMatch("support", "0", 2, 4, 0.5, 1.0),)),
         Result(4, "run", 0, 1, 0.0, 0.1)),
        total=12, offset=2, elapsed_ms=1.5)
    back = p.page_from_json(json.loads(json.dumps(page.to_json())))
    assert back.results == page.results and (back.total, back.offset) == (12, 2)


def test_msgpack_requests_are_answered_in_msgpack():
    msgpack = pytest.importorskip("msgpack")
    frame = p.encode_request("m", "query", {"q": "a: 1"}, encoding="msgpack")
    assert p.detect_encoding(frame) == "msgpack"
    r = p.decode_request(frame)
    assert r.encoding == "msgpack" and r.params["q"] == "a: 1"
    assert msgpack.unpackb(p.ok_reply("m", 1, r.encoding))["result"] == 1
    assert code_of(b"\x81\xc1") == "bad_encoding"


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=20,
)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_only_ever_raise_protocol_errors(frame):
    try:
        p.decode_request(frame)
    except p.ProtocolError as exc:
        assert exc.code in p.ERROR_CODES and str(exc)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["v", "id", "op", "params", "x"]), json_values, max_size=5)
       | st.fixed_dictionaries({"v": st.just(1), "id": st.text(max_size=5), "op": st.sampled_from(p.OPS),
                                "params": st.dictionaries(st.sampled_from(["q", "limit", "offset", "time_budget_ms",
                                                                           "index", "atoms", "atom_limit",
                                                                           "length_alpha"]), json_values)}))
def test_random_documents_decode_or_raise_protocol_errors(doc):
    try:
        r = p.decode_request(json.dumps(doc).encode())
    except p.ProtocolError as exc:
        assert exc.code in p.ERROR_CODES
        reply = json.loads(p.error_reply(exc.request_id, exc.code, str(exc)))
        assert reply["ok"] is False
    else:
        assert r.op in p.OPS and r.id == doc["id"]


@given(st.text(min_size=1, max_size=30).filter(str.strip), st.integers(0, 1000), st.integers(0, 10**6))
def test_encode_decode_round_trip(q, limit, offset):
    r = p.decode_request(p.encode_request("x", "query", {"q": q, "limit": limit, "offset": offset}))
    assert (r.params["q"], r.params["limit"], r.params["offset"]) == (q, limit, offset)


def test_docs_list_every_error_code_and_op():
    text = DOCS.read_text()
    table = text.split("## Error codes", 1)[1]
    documented = set(re.findall(r"^\| `([a-z_]+)` \|", table, flags=re.M))
    assert documented == set(p.ERROR_CODES), documented ^ set(p.ERROR_CODES)
    for op in p.OPS:
        assert f"### `{op}`" in text


# --- orjson and the standard library give the same documents ------------------------------

names = st.text(max_size=12) | st.sampled_from(["null", "walk_null", "é_ü", "\u2028", 'a"b\\c'])
times = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
element_matches = st.builds(ElementMatch, names, st.text("0123456789.", max_size=6), st.integers(0, 10**6),
                            st.integers(0, 10**6), times, times)
results = st.builds(Result, st.integers(0, 2**40), names, st.integers(0, 10**6), st.integers(0, 10**6), times,
                    times, st.floats(0, 1), st.lists(element_matches, max_size=4).map(tuple))
pages = st.builds(SearchPage, st.lists(results, max_size=6).map(tuple), st.integers(0, 10**7),
                  st.integers(0, 10**6), times)
ids = st.none() | st.integers(-(2**53) + 1, 2**53 - 1) | st.text(max_size=10)


def std_only(monkeypatch):
    monkeypatch.setattr(p, "orjson", None)


@settings(max_examples=200, deadline=None)
@given(ids, pages)
def test_page_reply_is_the_to_json_reply(request_id, page):
    fast = p.page_reply(request_id, page)
    reference = json.dumps({"v": 1, "id": request_id, "ok": True, "result": page.to_json()}, allow_nan=False)
    assert json.loads(fast) == json.loads(reference)
    assert p.page_from_json(p.decode_reply(fast).result) == page
    assert p.page_result(page) == page.to_json() == json.loads(json.dumps(p.page_result(page)))


@settings(max_examples=100, deadline=None)
@given(ids, pages)
def test_page_reply_without_orjson_and_in_msgpack(request_id, page):
    fast = p.page_reply(request_id, page)
    saved, p.orjson = p.orjson, None  # (monkeypatch is function-scoped: hypothesis reuses it)
    try:
        std = p.page_reply(request_id, page)
    finally:
        p.orjson = saved
    assert json.loads(std) == json.loads(fast)
    msgpack = pytest.importorskip("msgpack")
    assert msgpack.unpackb(p.page_reply(request_id, page, "msgpack")) == json.loads(fast)


def test_fused_page_reply_matches_fused_to_json():
    page = SearchPage((Result(3, "walk_01", 2, 9, 0.5, 2.25, 0.75, (ElementMatch("support", "1", 2, 4, 0.5, 1.0),)),),
                      total=12, elapsed_ms=1.5, stats={"atoms": 2, "atom_totals": [4, 9], "atom_ms": [0.5, 1.0]})
    doc = p.decode_reply(p.page_reply("f", page, fused=True)).result
    assert doc == json.loads(json.dumps(p.fused_to_json(page))) and doc["atoms"][1] == {"total": 9, "elapsed_ms": 1.0}


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("where", ["score", "start_time", "match"])
def test_non_finite_numbers_are_refused_on_every_path(bad, where, monkeypatch):
    match = ElementMatch("support", "0", 2, 4, bad if where == "match" else 0.5, 1.0)
    page = SearchPage((Result(3, "walk_01", 2, 9, bad if where == "start_time" else 0.5, 2.25,
                              bad if where == "score" else 0.75, (match,)),), total=1)
    with pytest.raises(ValueError):
        p.page_reply(1, page)
    with pytest.raises(ValueError):
        p.dumps({"x": [bad]})
    std_only(monkeypatch)
    with pytest.raises(ValueError):
        p.page_reply(1, page)


def test_dumps_falls_back_to_the_standard_library_for_what_orjson_refuses():
    for doc in ({"n": 2**64 + 1}, {"s": "\ud800"}, {"id": None, "n": -(2**70)}):
        assert p.dumps(doc) == json.dumps(doc, separators=(",", ":")).encode()
    with pytest.raises(TypeError):
        p.dumps({"x": object()})
    with pytest.raises(TypeError):
        p.dumps({"b": b"bytes"})


json_frames = st.one_of(
    json_values.map(lambda v: json.dumps(v).encode()),
    json_values.map(lambda v: json.dumps(v, ensure_ascii=False).encode("utf-8", "surrogatepass")),
    st.sampled_from([b'{"n": 123456789012345678901234567890}', b'{"n": -9223372036854775809}', b"[1e400]",
                     b'"\\ud800"', b'{"a": 1, "a": 2}', b"\xef\xbb\xbf{}", b" {} ", b"-0", b"[1.5e308, 5e-324]",
                     b'{"n": 18446744073709551615}', b"NaN", b"[Infinity]", b'"\\u0000"', b'"a\nb"']),
    st.binary(max_size=30),
)


@settings(max_examples=400, deadline=None)
@given(json_frames)
def test_loads_reads_what_the_standard_library_reads(frame):
    try:
        expected = p._loads_std(frame)
    except ValueError as exc:
        with pytest.raises(ValueError) as info:
            p.loads(frame, "json")
        assert str(info.value) == str(exc)  # the standard library's words
        return
    got = p.loads(frame, "json")
    assert got == expected and json.dumps(got) == json.dumps(expected)  # same types: 1 is not 1.0
