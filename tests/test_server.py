"""A real server process on loopback, served by the fake searcher (server.fake), and abused.

Every recv has a timeout and every server is stopped (then killed) in teardown.
"""
from __future__ import annotations

import contextlib
import json
import os
import selectors
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import pytest
import zmq

from server import dispatch, protocol
from server.client import Client, RemoteError, ServerUnavailable
from server.curve import is_loopback
from server.fake import results_for, write_fake

ROOT = Path(__file__).resolve().parents[1]


class Served:
    """One ``python -m server.cli serve`` process and its endpoint."""

    def __init__(self, index: Path, *extra: str, workers: int = 2, searcher: str = "server.fake:open_fake"):
        cmd = [sys.executable, "-m", "server.cli", "serve", "--index", str(index), "--searcher", searcher,
               "--bind", "tcp://127.0.0.1:*", "--workers", str(workers), *extra]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = read_line(self.proc, 20.0)
        assert "serving" in line, (line, self.stop())
        self.endpoint = line.split(" on ")[1].split()[0]
        assert self.endpoint.startswith("tcp://127.0.0.1:")

    def client(self, **kw) -> Client:
        kw.setdefault("timeout_s", 5.0)
        kw.setdefault("retries", 0)
        return Client(self.endpoint, **kw)

    def stop(self) -> str:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.stderr.read() if self.proc.stderr else ""


def read_line(proc: subprocess.Popen, timeout: float) -> str:
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    if not sel.select(timeout):
        return "<no output>"
    return proc.stdout.readline()


def open_warmed_fake(path):
    """``--searcher`` for the warm-up test: a fake whose info says whether it was warmed."""
    from server.fake import open_fake

    fake = open_fake(path)

    class Warmed(type(fake)):
        warmed = False

        def warm(self):
            self.warmed = True
            return 0.0

        def info(self):
            return {**super().info(), "warmed": self.warmed}

    return Warmed(fake.name)


@pytest.fixture
def fakes(tmp_path):
    return {name: write_fake(tmp_path / f"{name}.json", name.upper(), broken=(name == "bad"))
            for name in ("a", "b", "c", "bad")}


@pytest.fixture(scope="module")
def shared_server(tmp_path_factory):
    served = Served(write_fake(tmp_path_factory.mktemp("srv") / "a.json", "A"), "--max-results", "50",
                    "--max-request-bytes", "4096", "--time-budget", "3")
    yield served
    served.stop()


@pytest.fixture
def server(fakes):
    served = Served(fakes["a"])
    yield served
    served.stop()


def _connect(endpoint: str, sock_type: int = zmq.DEALER) -> zmq.Socket:
    """A fresh socket (DEALER unless told) connected to ``endpoint``, no linger: requests by hand."""
    sock = zmq.Context.instance().socket(sock_type)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(endpoint)
    return sock


def raw(endpoint: str, frames: list[bytes], sock_type: int = zmq.REQ, timeout_ms: int = 3000) -> dict | None:
    """Send raw frames from a fresh socket; the decoded reply, or None when none came."""
    sock = _connect(endpoint, sock_type)
    try:
        sock.send_multipart(frames)
        if not sock.poll(timeout_ms):
            return None
        reply = sock.recv_multipart()
        return json.loads(reply[-1])
    finally:
        sock.close()


def request(op: str = "ping", **fields) -> bytes:
    doc = {"v": 1, "id": "t", "op": op, "params": {}}
    doc.update(fields)
    return json.dumps(doc).encode()


# --- bad input ------------------------------------------------------------------------------

@pytest.mark.parametrize("frames, code", [
    ([b"not json"], "bad_encoding"),
    ([bytes(range(256)) * 3], "bad_encoding"),
    ([b"\x93\x01\x02\x03"], "bad_encoding"),
    ([request(v=2)], "bad_version"),
    ([b'{"v": 1, "op": "ping"}'], "bad_request"),
    ([b'{"v": 1, "id": 1}'], "bad_request"),
    ([request(op="shutdown")], "unknown_op"),
    ([request(op="query", params={"q": "x", "limit": 10_000})], "limit"),
    ([request(op="query", params={"q": "x" * 5000})], "too_large"),
    ([request(), request()], "bad_frames"),
    ([request(op="fuse", params={"atoms": []})], "bad_request"),
    ([request(op="fuse", params={"atoms": ["x"] * 17})], "limit"),
    ([request(op="fuse", params={"atoms": ["x"], "atom_limit": 0})], "limit"),
])
def test_bad_requests_get_error_replies(shared_server, frames, code):
    reply = raw(shared_server.endpoint, frames)
    assert reply is not None and reply["ok"] is False and reply["error"]["code"] == code, reply
    assert set(reply) == {"v", "id", "ok", "error"} and reply["error"]["message"]
    assert shared_server.client().ping()["pong"] is True


def test_dealer_framing_and_wrong_frame_counts(shared_server):
    # a DEALER without the empty delimiter is answered the same way
    assert raw(shared_server.endpoint, [request()], zmq.DEALER)["result"]["pong"] is True
    assert raw(shared_server.endpoint, [b"", request()], zmq.DEALER)["ok"] is True
    assert raw(shared_server.endpoint, [b""], zmq.DEALER)["error"]["code"] == "bad_frames"
    assert raw(shared_server.endpoint, [b"", b"a", b"b", b"c"], zmq.DEALER)["error"]["code"] == "bad_frames"


def test_huge_frame_drops_only_its_sender(shared_server):
    # beyond the hard limit ZeroMQ drops the message and the connection: no reply possible
    assert raw(shared_server.endpoint, [b"{" * (4 * 1024 * 1024)], zmq.DEALER, timeout_ms=1000) is None
    assert shared_server.client().query("after huge", limit=3).total == results_for("A", "after huge").total


def test_random_bytes_storm_then_everyone_is_served(shared_server):
    rng = __import__("random").Random(7)
    sock = _connect(shared_server.endpoint)
    sent = 0
    for _ in range(200):
        frames = [bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 300))) for _ in range(rng.randint(1, 3))]
        sock.send_multipart(frames)
        sent += 1
    replies = 0
    while sock.poll(1000):
        frames = sock.recv_multipart()
        doc = protocol.decode_reply(frames[-1])
        assert doc.ok is False or doc.result.get("pong")  # a random frame is almost never a valid ping
        replies += 1
    sock.close()
    assert 0 < replies <= sent
    assert shared_server.client().ping()["pong"] is True


# --- normal service -------------------------------------------------------------------------

def test_query_info_ping_and_paging(shared_server):
    with shared_server.client() as c:
        assert c.ping()["generation"] == 1
        info = c.info()
        assert info["index"]["name"] == "A" and info["server"]["workers"] == 2
        assert info["server"]["limits"]["max_limit"] == 50
        expected = results_for("A", "support: BF+", limit=1000)
        pages, offset = [], 0
        while True:
            page = c.query("support: BF+", limit=7, offset=offset)
            assert page.total == expected.total
            pages.extend(page.results)
            offset += len(page.results)
            if not page.results or offset >= page.total:
                break
        assert tuple(pages) == expected.results
        tree = {"op": "atom", "key": "support", "pattern": "BF+"}
        assert c.query(tree).results == results_for("A", tree).results
        with pytest.raises(RemoteError) as err:
            c.query("syntax")
        assert err.value.code == "query_syntax" and "^" in str(err.value)
        with pytest.raises(RemoteError) as err:
            c.query("unknown")
        assert err.value.code == "unknown_key"
        with pytest.raises(RemoteError) as err:
            c.query("raise")
        assert err.value.code == "internal" and "fake bug" in str(err.value)


def test_fuse_is_the_client_side_fusion_done_by_the_server(shared_server):
    from index.fuse import search_atoms

    atoms = ["support: BF+", "com_disp: 1+", "disp.right_hand: 7"]
    with shared_server.client() as c:
        info = c.info()["server"]
        assert "fuse" in info["ops"] and info["limits"]["max_atoms"] == 16
        want = search_atoms(lambda q, n: results_for("A", q, limit=n), atoms, limit=5, atom_limit=1000)
        got = c.fuse(atoms, limit=5)
        assert got.results == want.results and len(got.results) == 5 and got.total == want.total
        assert got.stats["atom_totals"] == [results_for("A", q).total for q in atoms]
        # the page size limit (--max-results 50) bounds the fused page, not the atoms' pages
        with pytest.raises(RemoteError) as err:
            c.fuse(atoms, limit=51)
        assert err.value.code == "limit"
        assert c.fuse(atoms, atom_limit=2).results == search_atoms(
            lambda q, n: results_for("A", q, limit=n), atoms, limit=50, atom_limit=2).results
        with pytest.raises(RemoteError) as err:
            c.fuse(["support: BF+", "syntax"])
        assert err.value.code == "query_syntax" and "atom 2 of 2" in str(err.value)
        with pytest.raises(RemoteError) as err:
            c.fuse(["raise"])
        assert err.value.code == "internal"
        t0 = time.monotonic()
        with pytest.raises(RemoteError) as err:  # the atoms share one budget
            c.fuse(["sleep 0.3", "sleep 0.3", "sleep 0.3"], time_budget_ms=500)
        assert err.value.code == "query_timeout" and "atom 2 of 3" in str(err.value)
        assert time.monotonic() - t0 < 2.0
        assert c.fuse(atoms, limit=5).results == want.results  # and the workers keep serving


def test_workers_warm_a_searcher_that_can_before_serving(fakes):
    served = Served(fakes["a"], workers=1, searcher="tests.test_server:open_warmed_fake")
    try:
        with served.client() as c:
            assert c.info()["index"]["warmed"] is True
            assert c.query("q", limit=3).results == results_for("A", "q", limit=3).results
    finally:
        served.stop()


def test_msgpack_requests(shared_server):
    pytest.importorskip("msgpack")
    with shared_server.client(encoding="msgpack") as c:
        assert c.query("mp", limit=2).results == results_for("A", "mp", limit=2).results


def test_concurrent_clients_get_their_own_right_answers(shared_server):
    wrong, errors = [], []

    def run(n: int) -> None:
        try:
            with shared_server.client() as c:
                for i in range(30):
                    q = f"disp.right_hand: {n} {i}"
                    page = c.query(q, limit=5)
                    if page.results != results_for("A", q, limit=5).results:
                        wrong.append(q)
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(repr(exc))

    threads = [threading.Thread(target=run, args=(n,)) for n in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert not errors and not wrong


def test_slow_query_does_not_stall_others(shared_server):
    slow = threading.Thread(target=lambda: shared_server.client().query("sleep 1.5"))
    slow.start()
    time.sleep(0.2)  # the slow query is now in a worker
    with shared_server.client(timeout_s=2.0) as c:
        t0 = time.monotonic()
        assert c.ping()["pong"]
        ping_s = time.monotonic() - t0
        t0 = time.monotonic()
        for i in range(10):
            c.query(f"quick {i}")
        quick_s = time.monotonic() - t0
    assert slow.is_alive(), "the slow query ended before the others were tried"
    slow.join(5)
    assert ping_s < 0.5 and quick_s < 1.0, (ping_s, quick_s)  # a stall would take >= 1.3 s


def test_time_budget_cooperative_and_hard(shared_server):
    with shared_server.client() as c:
        with pytest.raises(RemoteError) as err:
            c.query("sleep 5", time_budget_ms=200)
        assert err.value.code == "query_timeout"
        t0 = time.monotonic()
        with pytest.raises(RemoteError) as err:  # ignores its budget: the worker is killed
            c.query("hang 30", time_budget_ms=200)
        assert err.value.code == "query_timeout" and time.monotonic() - t0 < 2.5
        with pytest.raises(RemoteError) as err:
            c.query("crash")
        assert err.value.code == "internal" and "died" in str(err.value)
        for i in range(5):  # the remaining and the replacement workers serve on
            assert c.query(f"after {i}").total == results_for("A", f"after {i}").total
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            slow = [threading.Thread(target=lambda: shared_server.client().query("sleep 0.3")) for _ in range(2)]
            t0 = time.monotonic()
            for t in slow:
                t.start()
            for t in slow:
                t.join(5)
            if time.monotonic() - t0 < 0.55:  # both ran at once: two workers again
                break
        else:
            pytest.fail("dead workers were not replaced")


# --- reload and signals ---------------------------------------------------------------------

def test_reload_good_then_broken(server, fakes):
    with server.client() as c:
        old = threading.Thread(target=lambda: in_flight.append(server.client().query("sleep 1")))
        in_flight: list = []
        old.start()
        time.sleep(0.3)
        reply = c.reload(str(fakes["b"]))
        assert reply["generation"] == 2 and reply["index"]["name"] == "B"
        assert c.query("q").results[0].motion_name.startswith("B/")
        old.join(5)
        assert in_flight and in_flight[0].results[0].motion_name.startswith("A/")  # finished on the old index
        with pytest.raises(RemoteError) as err:
            c.reload(str(fakes["bad"]))
        assert err.value.code == "reload_failed" and "broken" in str(err.value)
        with pytest.raises(RemoteError) as err:
            c.reload(str(fakes["b"].with_name("missing.json")))
        assert err.value.code == "reload_failed"
        info = c.info()
        assert info["server"]["generation"] == 2 and info["index"]["name"] == "B"
        assert c.query("q").results[0].motion_name.startswith("B/")


def test_sighup_reloads_the_same_path(server, fakes):
    write_fake(fakes["a"], "A2")
    server.proc.send_signal(signal.SIGHUP)
    with server.client() as c:
        deadline = time.monotonic() + 15
        while c.info()["server"]["generation"] != 2:
            assert time.monotonic() < deadline, "SIGHUP did not reload"
            time.sleep(0.1)
        assert c.info()["index"]["name"] == "A2"
        write_fake(fakes["a"], "A3", broken=True)
        server.proc.send_signal(signal.SIGHUP)
        time.sleep(3.0)  # a worker start takes well under that, even on a loaded machine
        assert c.info()["index"]["name"] == "A2" and c.query("x").results[0].motion_name.startswith("A2/")
    assert "fake index marked broken" in server.stop()  # the second reload was tried, and refused


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_stop_signal_answers_in_flight_and_exits_0(server, signum):
    sock = _connect(server.endpoint)
    sock.send_multipart([b"", protocol.encode_request("slow", "query", {"q": "sleep 0.8"})])
    time.sleep(0.3)
    server.proc.send_signal(signum)
    time.sleep(0.1)
    sock.send_multipart([b"", protocol.encode_request("late", "ping")])
    replies = {}
    while len(replies) < 2 and sock.poll(3000):
        reply = protocol.decode_reply(sock.recv_multipart()[-1])
        replies[reply.id] = reply
    sock.close()
    assert replies["slow"].ok and replies["slow"].result["total"] >= 1
    assert replies["late"].code == "shutting_down"
    assert server.proc.wait(10) == 0
    out = server.proc.stdout.read()
    assert "server stopped" in out
    with pytest.raises(ServerUnavailable):  # the port is closed
        server.client(timeout_s=0.3).ping()


def test_broken_index_at_start_exits_2(fakes):
    proc = subprocess.run([sys.executable, "-m", "server.cli", "serve", "--index", str(fakes["bad"]),
                           "--searcher", "server.fake:open_fake", "--bind", "tcp://127.0.0.1:*"],
                          cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and "fake index marked broken" in proc.stderr
    assert proc.stderr.count("Traceback") == 0


def test_non_loopback_bind_is_refused_before_binding(fakes):
    proc = subprocess.run([sys.executable, "-m", "server.cli", "serve", "--index", str(fakes["a"]),
                           "--searcher", "server.fake:open_fake", "--bind", "tcp://0.0.0.0:1"],
                          cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and "refusing to bind tcp://0.0.0.0:1" in proc.stderr


@pytest.mark.parametrize("endpoint, local", [
    ("tcp://127.0.0.1:5555", True), ("tcp://127.3.4.5:1", True), ("tcp://localhost:5555", True),
    ("tcp://[::1]:5555", True), ("ipc:///tmp/x", True), ("inproc://x", True),
    ("tcp://0.0.0.0:5555", False), ("tcp://*:5555", False), ("tcp://eth0:5555", False),
    ("tcp://10.0.0.2:5555", False), ("tcp://[::]:5555", False), ("udp://127.0.0.1:5", False),
])
def test_is_loopback(endpoint, local):
    assert is_loopback(endpoint) is local


def test_no_worker_outlives_its_server(fakes):
    served = Served(fakes["a"])
    info = served.client().info()
    worker_pid = info["index"]["pid"]
    served.proc.kill()  # no clean shutdown at all
    served.proc.wait(5)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        if not alive(worker_pid):
            break
        time.sleep(0.1)
    else:
        pytest.fail(f"worker {worker_pid} still running after its server was killed")


def alive(pid: int) -> bool:
    """Running (not gone, not a zombie waiting for a reaper)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return "State:\tZ" not in status


# --- CURVE ----------------------------------------------------------------------------------

def test_keygen_and_curve_on_loopback(fakes, tmp_path):
    keys = tmp_path / "keys"
    out = subprocess.run([sys.executable, "-m", "server.cli", "keygen", str(keys)], cwd=ROOT,
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    assert {p.name for p in keys.iterdir()} == {"server.key", "server.key_secret", "client.key",
                                               "client.key_secret", "authorized"}
    assert (keys / "client.key_secret").stat().st_mode & 0o077 == 0
    again = subprocess.run([sys.executable, "-m", "server.cli", "keygen", str(keys)], cwd=ROOT,
                           capture_output=True, text=True, timeout=30)
    assert again.returncode == 2 and "--force" in again.stderr  # never overwrites silently
    stranger = tmp_path / "stranger"
    subprocess.run([sys.executable, "-m", "server.cli", "keygen", str(stranger)], cwd=ROOT, check=True,
                   capture_output=True, timeout=30)
    (stranger / "server.key").write_bytes((keys / "server.key").read_bytes())  # knows the server, not authorised

    served = Served(fakes["a"], "--curve", str(keys))
    try:
        with Client(served.endpoint, timeout_s=5.0, retries=0, curve_dir=str(keys)) as c:
            assert c.query("secure", limit=2).results == results_for("A", "secure", limit=2).results
        with pytest.raises(ServerUnavailable):  # no CURVE at all: the handshake never completes
            served.client(timeout_s=0.5).ping()
        with pytest.raises(ServerUnavailable):  # a key pair the server does not know
            Client(served.endpoint, timeout_s=0.5, retries=0, curve_dir=str(stranger)).ping()
        cli = subprocess.run([sys.executable, "-m", "server.cli", "query", "--server", served.endpoint,
                              "--curve", str(keys), "secure", "--limit", "2"], cwd=ROOT, capture_output=True,
                             text=True, timeout=30)
        assert cli.returncode == 0 and "A/m000" in cli.stdout, cli.stderr
    finally:
        served.stop()


def test_curve_without_keys_is_refused(fakes, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "server.cli", "serve", "--index", str(fakes["a"]),
                           "--searcher", "server.fake:open_fake", "--bind", "tcp://127.0.0.1:*",
                           "--curve", str(tmp_path / "nokeys")], cwd=ROOT, capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2 and "cannot read CURVE key" in proc.stderr and "keygen" in proc.stderr


# --- motionkeys query -----------------------------------------------------------------------

def run_query(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "server.cli", "query", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=30)


def test_cli_query_prints_a_table_or_json(shared_server):
    q = "support: BF+ RF+"
    expected = results_for("A", q, limit=1000)
    assert expected.total > 3
    out = run_query("--server", shared_server.endpoint, q, "--limit", "3", "--offset", "1")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0].split() == ["#", "motion", "start", "end", "score"]
    first = expected.results[1]
    assert lines[1].split()[:2] == ["2", first.motion_name] and f"{first.score:.3f}" in lines[1]
    assert f"(kf {first.start_keyframe})" in lines[1] and f"{first.end_time:.2f} s" in lines[1]
    assert lines[-1] == f"{expected.total} result(s); showing 2-4; next page: --offset 4"
    js = run_query("--server", shared_server.endpoint, q, "--limit", "2", "--json")
    doc = json.loads(js.stdout)
    assert doc["total"] == expected.total and [r["motion"] for r in doc["results"]] == [
        r.motion_name for r in expected.results[:2]]
    bad = run_query("--server", shared_server.endpoint, "syntax")
    assert bad.returncode == 2 and bad.stderr.startswith("motionkeys: error: server error query_syntax")
    tree = run_query("--server", shared_server.endpoint, '{"op": "atom"', "--json")
    assert tree.returncode == 2 and "not a JSON tree" in tree.stderr


# --- the real engine ------------------------------------------------------------------------

def _golden():
    import importlib.util

    spec = importlib.util.spec_from_file_location("make_golden", ROOT / "tests" / "golden" / "make_golden.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


REAL_QUERIES = ["support: BF+", "support: BF+ RF+", "disp.right_hand: _* (7~1) _*", "com_disp: 2 3",
                "support: BF+ AND com_disp: 1+", "support: LF+ | RF+"]


def all_results(page_of, q: str, step: int = 7) -> tuple:
    out, offset = [], 0
    while True:
        page = page_of(q, step, offset)
        out.extend(page.results)
        offset += len(page.results)
        if not page.results or offset >= page.total:
            return tuple(out)


def test_real_index_is_served_as_the_oracle_answers(tmp_path):
    golden = _golden()
    from index.build import build_index
    from index.oracle import Oracle

    db = golden.synthetic_database(1, motions=30)
    idx = build_index(db, golden.ALPHABETS, tmp_path / "one.idx")
    oracle = Oracle(db, golden.ALPHABETS)
    served = Served(idx, searcher="index.engine:open_index")
    try:
        with served.client() as c:
            assert c.info()["index"]["motions"] == 30
            for q in REAL_QUERIES:
                want = oracle.search(q, limit=1000)
                got = all_results(lambda q, n, o: c.query(q, limit=n, offset=o), q)
                assert got == want.results, q
            # fuse == each atom queried and fused in the client == the oracle, fused in process
            from index.fuse import fuse_search, search_atoms

            atoms = ["support: BF+ RF+", "com_disp: (2~1)+ (3~1)+", "disp.right_hand: _* (7~1) _*"]
            keyframes = np.asarray(c.info()["index"]["key_stats"]["keyframes"])
            for alpha, discount in ((0.5, keyframes), (None, None)):
                want = search_atoms(lambda q, n: c.query(q, limit=n), atoms, limit=20, atom_limit=1000,
                                    keyframes=discount)
                got = c.fuse(atoms, limit=20, length_alpha=alpha)
                assert got.results == want.results and got.total == want.total and len(got.results) == 20
                assert got.results == fuse_search(oracle, atoms, limit=20, keyframes=discount).results
            with pytest.raises(RemoteError) as err:
                c.fuse(["support: BF+", "suport: BF+"])
            assert err.value.code == "unknown_key" and "atom 2 of 2" in str(err.value)
            with pytest.raises(RemoteError) as err:
                c.query("support: BF+ (")
            assert err.value.code == "query_syntax" and "^" in str(err.value)
            with pytest.raises(RemoteError) as err:
                c.query("suport: BF+")
            assert err.value.code == "unknown_key" and "support" in str(err.value)

            # rebuilt in place (build_index swaps the directory atomically), then reload
            db2 = golden.synthetic_database(2, motions=20)
            build_index(db2, golden.ALPHABETS, idx)
            assert c.reload()["generation"] == 2
            oracle2 = Oracle(db2, golden.ALPHABETS)
            for q in REAL_QUERIES[:3]:
                assert c.query(q, limit=1000).results == oracle2.search(q, limit=1000).results, q

            broken = tmp_path / "broken.idx"
            shutil.copytree(idx, broken)
            (broken / "manifest.json").write_text("{not json")
            with pytest.raises(RemoteError) as err:
                c.reload(str(broken))
            assert err.value.code == "reload_failed" and "manifest" in str(err.value)
            assert c.info()["index"]["motions"] == 20 and c.ping()["generation"] == 2

        local = run_query("--index", str(idx), REAL_QUERIES[0], "--json", "--limit", "1000")
        assert local.returncode == 0, local.stderr
        assert json.loads(local.stdout)["total"] == oracle2.search(REAL_QUERIES[0], limit=0).total
    finally:
        served.stop()


def test_replacements_that_cannot_start_do_not_stop_the_others(server, fakes):
    write_fake(fakes["a"], "A", broken=True)  # the index "breaks on disk" under a running server
    with server.client() as c:
        with pytest.raises(RemoteError):
            c.query("crash")
        time.sleep(1.5)  # a replacement tried to start, failed, and is retried with a back-off
        for i in range(5):
            assert c.query(f"still {i}").total == results_for("A", f"still {i}").total
        assert c.ping()["pong"]
    assert "replacing worker" in server.stop()


def test_sigterm_while_opening_the_index_exits_0(tmp_path):
    slow = write_fake(tmp_path / "slow.json", "SLOW", open_delay_s=30)
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--index", str(slow), "--searcher",
                             "server.fake:open_fake", "--bind", "tcp://127.0.0.1:*", "--workers", "2"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 15
        while not children(proc.pid):  # workers spawned: the broker's handlers are installed
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.05)
        workers = children(proc.pid)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(15) == 0 and time.monotonic() - t0 < 5  # did not wait for the 30 s open
        assert not any(alive(pid) for pid in workers)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def children(pid: int) -> list[int]:
    try:
        return [int(c) for task in Path(f"/proc/{pid}/task").iterdir()
                for c in (task / "children").read_text().split()]
    except OSError:
        return []


def test_a_full_queue_answers_busy(fakes):
    served = Served(fakes["a"], "--max-queue", "1", workers=1)
    try:
        sock = _connect(served.endpoint)
        for rid, q in (("running", "sleep 0.6"), ("queued", "q"), ("refused", "q")):
            sock.send_multipart([b"", protocol.encode_request(rid, "query", {"q": q})])
            time.sleep(0.1)  # in this order: the first is in the worker before the others arrive
        replies = {}
        while len(replies) < 3 and sock.poll(3000):
            reply = protocol.decode_reply(sock.recv_multipart()[-1])
            replies[reply.id] = reply
        sock.close()
        assert replies["refused"].code == "busy" and "queue is full" in replies["refused"].message
        assert replies["running"].ok and replies["queued"].ok
        assert list(replies)[0] == "refused"  # refused at once, not after the slow query
    finally:
        served.stop()


# --- the broker <-> worker link (server.channel) ------------------------------------------

from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from server import channel  # noqa: E402


def read_all(link: channel.Channel, count: int, timeout: float = 5.0) -> list[bytes]:
    sel = selectors.DefaultSelector()
    sel.register(link.sock, selectors.EVENT_READ)
    got: list[bytes] = []
    deadline = time.monotonic() + timeout
    while len(got) < count and time.monotonic() < deadline:
        if sel.select(0.5):
            got += link.read_messages()
    return got


@settings(max_examples=40, deadline=None)
@given(st.lists(st.sampled_from([0, 1, 3, 4, 5, 1000, 65_535, 65_536, 65_541, 300_000]), min_size=1, max_size=6),
       st.integers(0, 2**32 - 1))
def test_channel_messages_arrive_whole_whatever_the_chunking(sizes, seed):
    rng = np.random.default_rng(seed)
    messages = [rng.integers(0, 256, n, dtype=np.uint8).tobytes() for n in sizes]
    link, theirs = channel.pair()
    peer = channel.Channel(theirs)
    # the writer splits each message in two parts at random (send joins them, scatter-gather)
    cuts = [int(rng.integers(0, len(m) + 1)) for m in messages]
    writer = threading.Thread(target=lambda: [peer.send(m[:c], m[c:]) for m, c in zip(messages, cuts)])
    writer.start()
    try:
        got = read_all(link, len(messages))
    finally:
        writer.join(10)
    assert got == messages
    peer.close()
    with pytest.raises(channel.ChannelClosed):
        for _ in range(100):  # end of file once everything was read
            read_all(link, 1, timeout=0.2)
    link.close()


def test_channel_blocking_end_reads_what_the_broker_sends_and_sees_it_go():
    link, theirs = channel.pair()
    peer = channel.Channel(theirs)
    link.send(b"J", b"\x00" * 8, b'{"id": 1}')
    link.send(b"S")
    got = peer.read_messages(wait=True)
    got += [] if len(got) == 2 else peer.read_messages(wait=True)
    assert got == [b"J" + b"\x00" * 8 + b'{"id": 1}', b"S"]
    link.close()
    with pytest.raises(channel.ChannelClosed):
        peer.read_messages(wait=True)
    peer.close()


def test_channel_refuses_a_corrupt_length():
    link, theirs = channel.pair()
    theirs.sendall((channel.MAX_MESSAGE + 1).to_bytes(4, "little") + b"xx")
    with pytest.raises(channel.ChannelClosed, match="message of"):
        read_all(link, 1)
    link.close()
    theirs.close()


@contextlib.contextmanager
def _worker_process(index, identity: str):
    """A real worker process (``python -m server.worker``, the fake searcher on ``index``) on
    one end of a channel pair: yields ``(link, proc)``; the link is closed and a worker still
    running is killed afterwards."""
    link, theirs = channel.pair()
    cmd = [sys.executable, "-m", "server.worker", "--fd", str(theirs.fileno()), "--identity", identity,
           "--searcher", "server.fake:open_fake", "--index", str(index), "--generation", "1"]
    proc = subprocess.Popen(cmd, cwd=ROOT, pass_fds=(theirs.fileno(),))
    theirs.close()
    try:
        yield link, proc
    finally:
        link.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_worker_exits_when_its_broker_closes_the_link(fakes):
    with _worker_process(fakes["a"], "t1") as (link, proc):
        ready = read_all(link, 1, timeout=20)
        assert ready and ready[0][:1] == b"R" and json.loads(ready[0][1:])["generation"] == 1
        job = protocol.dumps({"id": "x", "op": "query", "params": {"q": "hello", "limit": 3, "offset": 0,
                                                                      "time_budget_s": 1.0}})
        link.send(b"J", b"12345678", job)
        done = read_all(link, 1)
        assert done and done[0][:9] == b"D12345678"
        assert protocol.decode_reply(done[0][9:]).result == results_for("A", "hello", 3).to_json() | {
            "elapsed_ms": protocol.decode_reply(done[0][9:]).result["elapsed_ms"]}
        link.close()  # the broker "dies": the idle worker reads end of file and exits 0
        assert proc.wait(5) == 0


class _ChunkedSocket:
    """Stands in for a non-blocking socket: ``recv_into`` hands out ``chunks`` one per call,
    then b"" (end of file)."""

    def __init__(self, chunks: list[bytes]):
        self.chunks = list(chunks)

    def recv_into(self, view: memoryview, nbytes: int = 0, flags: int = 0) -> int:
        if not self.chunks:
            return 0
        chunk = self.chunks.pop(0)
        assert len(chunk) <= len(view)
        view[:len(chunk)] = chunk
        return len(chunk)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=70) | st.sampled_from([b"", b"x" * 70_000]), min_size=1, max_size=8),
       st.lists(st.integers(1, 65_536), min_size=1, max_size=40))
def test_channel_reassembles_messages_split_anywhere(messages, cuts):
    stream = b"".join(len(m).to_bytes(4, "little") + m for m in messages)
    chunks, at = [], 0
    for cut in cuts * (len(stream) // 1000 + 1):  # cycle the cut sizes until the stream is used up
        if at >= len(stream):
            break
        chunks.append(stream[at:at + cut])
        at += cut
    if at < len(stream):
        chunks += [stream[i:i + 65_536] for i in range(at, len(stream), 65_536)]
    link = channel.Channel(_ChunkedSocket(chunks))
    got: list[bytes] = []
    with pytest.raises(channel.ChannelClosed):
        while True:
            got += link.read_messages()
    assert got == messages


def test_channel_end_of_file_inside_a_message_loses_only_that_message():
    partial = (10).to_bytes(4, "little") + b"abc"
    link = channel.Channel(_ChunkedSocket([(2).to_bytes(4, "little") + b"ok" + partial]))
    assert link.read_messages() == [b"ok"]
    with pytest.raises(channel.ChannelClosed):
        link.read_messages()


def test_ping_and_refusals_do_not_wait_while_every_worker_is_busy(fakes):
    served = Served(fakes["a"], "--max-queue", "2", workers=1)
    try:
        sock = _connect(served.endpoint)
        sent = {}
        for rid, op, params in (("running", "query", {"q": "sleep 0.8"}), ("queued", "query", {"q": "a"}),
                                ("queued2", "query", {"q": "b"}), ("refused", "query", {"q": "c"}),
                                ("ping", "ping", {}), ("bad", "query", {})):
            sock.send_multipart([b"", protocol.encode_request(rid, op, params)])
            sent[rid] = time.monotonic()
            time.sleep(0.05)  # in this order: the first is running before the others arrive
        took = {}
        while len(took) < 6 and sock.poll(3000):
            reply = protocol.decode_reply(sock.recv_multipart()[-1])
            took[reply.id] = (time.monotonic() - sent[reply.id], reply)
        sock.close()
        assert took["ping"][1].ok and took["refused"][1].code == "busy" and took["bad"][1].code == "bad_request"
        for rid in ("ping", "refused", "bad"):  # the broker reads the front end while saturated
            assert took[rid][0] < 0.3, (rid, took[rid][0])
        assert took["queued"][1].ok and took["queued2"][1].ok and took["queued"][0] > 0.4
    finally:
        served.stop()


# --- pipelined workers: each holds its next jobs (--pipeline) ------------------------------

def _burst(endpoint: str, requests: list[tuple[str, str]], timeout_s: float = 5.0) -> dict:
    """Send ``(id, query text)`` requests back to back on one socket; {id: (seconds, Reply)}."""
    sock = _connect(endpoint)
    t0 = time.monotonic()
    for rid, q in requests:
        sock.send_multipart([b"", protocol.encode_request(rid, "query", {"q": q})])
    got = {}
    while len(got) < len(requests) and sock.poll(int(timeout_s * 1000)):
        reply = protocol.decode_reply(sock.recv_multipart()[-1])
        got[reply.id] = (time.monotonic() - t0, reply)
    sock.close()
    return got


def test_queries_queued_behind_a_slow_one_in_a_worker_go_to_another(fakes):
    served = Served(fakes["a"], "--pipeline", "4", workers=2)
    try:
        quick = [(f"q{i}", f"quick {i}") for i in range(9)]
        got = _burst(served.endpoint, [("slow", "sleep 1.0"), *quick])
        assert got["slow"][1].ok and got["slow"][0] > 0.9
        for rid, q in quick:  # some were handed to the slow query's worker and taken back
            seconds, reply = got[rid]
            assert reply.ok and reply.result["total"] == results_for("A", q).total and seconds < 0.5, (rid, seconds)
    finally:
        served.stop()


def test_jobs_a_crashed_worker_had_not_started_are_answered_by_another(fakes):
    served = Served(fakes["a"], "--pipeline", "4", workers=2)
    try:
        quick = [(f"q{i}", f"quick {i}") for i in range(7)]
        got = _burst(served.endpoint, [("crash", "crash"), *quick])
        assert got["crash"][1].code == "internal" and "died" in got["crash"][1].message
        for rid, q in quick:
            assert got[rid][1].ok and got[rid][1].result["total"] == results_for("A", q).total, got[rid]
    finally:
        served.stop()


def test_a_queued_query_whose_budget_runs_out_is_answered_while_every_worker_is_held_up(fakes):
    served = Served(fakes["a"], workers=1)
    try:
        sock = _connect(served.endpoint)
        t0 = time.monotonic()
        sock.send_multipart([b"", protocol.encode_request("slow", "query", {"q": "sleep 1.2"})])
        sock.send_multipart([b"", protocol.encode_request("short", "query", {"q": "x", "time_budget_ms": 200})])
        assert sock.poll(3000)
        reply = protocol.decode_reply(sock.recv_multipart()[-1])
        took = time.monotonic() - t0
        assert reply.id == "short" and reply.code == "query_timeout" and "in the queue" in reply.message
        assert took < 0.8, took  # not when the slow one is done (1.2 s)
        assert sock.poll(3000) and protocol.decode_reply(sock.recv_multipart()[-1]).ok
        sock.close()
    finally:
        served.stop()


def _job(request_id: str, q: str, budget_s: float = 1.0, **extra) -> bytes:
    return protocol.dumps({"id": request_id, "op": "query", "params": {"q": q, "limit": 3, "offset": 0,
                                                                      "time_budget_s": budget_s}, **extra})


def test_a_job_s_budget_counts_from_when_the_broker_received_it(fakes):
    from server.fake import open_fake
    from server.worker import run_job

    fake = open_fake(fakes["a"])
    ok = protocol.decode_reply(run_job(fake, _job("a", "hello", 1.0, t0=time.monotonic())))
    assert ok.ok and ok.result["total"] == results_for("A", "hello", 3).total
    waited = protocol.decode_reply(run_job(fake, _job("b", "hello", 1.0, t0=time.monotonic() - 1.5)))
    assert waited.code == "query_timeout" and "waited 1.5" in waited.message and waited.id == "b"
    t0 = time.monotonic()  # 0.8 s of its 1 s gone: a 0.5 s query now overruns what is left
    late = protocol.decode_reply(run_job(fake, _job("c", "sleep 0.5", 1.0, t0=time.monotonic() - 0.8)))
    assert late.code == "query_timeout" and time.monotonic() - t0 < 0.45


def test_a_worker_runs_its_jobs_in_order_and_drops_the_ones_taken_back(fakes):
    with _worker_process(fakes["a"], "t2") as (link, proc):
        assert read_all(link, 1, timeout=20)[0][:1] == b"R"
        link.send_many([(b"J", b"token001", _job("s", "sleep 0.4")), (b"J", b"token002", _job("a", "a")),
                        (b"J", b"token003", _job("b", "b")), (b"J", b"token004", _job("c", "c"))])
        link.send(b"C", b"token002", b"token004")  # arrives while the first one runs
        done = read_all(link, 2) + read_all(link, 1, timeout=0.5)
        assert [m[:9] for m in done] == [b"Dtoken001", b"Dtoken003"]
        assert [protocol.decode_reply(m[9:]).id for m in done] == ["s", "b"]
        link.send(b"S")
        assert proc.wait(5) == 0


def test_channel_reads_everything_queued_in_one_call_and_can_wait():
    link, theirs = channel.pair()
    peer = channel.Channel(theirs)
    messages = [bytes([i]) * 30_000 for i in range(6)]  # more than the read buffer holds
    peer.send_many([(m[:5], m[5:]) for m in messages])
    time.sleep(0.05)
    assert link.read_messages() == messages
    assert link.read_messages() == []  # nothing more, and the non-blocking read does not wait
    threading.Timer(0.2, lambda: link.send(b"late")).start()
    t0 = time.monotonic()
    assert peer.read_messages(wait=True) == [b"late"] and time.monotonic() - t0 > 0.15
    assert peer.read_messages() == []  # a blocking end read without waiting returns at once
    link.close()
    with pytest.raises(channel.ChannelClosed):
        peer.read_messages(wait=True)
    peer.close()


def test_spare_workers_take_jobs_only_while_an_active_one_is_held_up(fakes):
    served = Served(fakes["a"], "--active-workers", "1", workers=3)
    try:
        with served.client() as c:
            for i in range(12):
                assert c.query(f"quick {i}").total == results_for("A", f"quick {i}").total
            server = c.info()["server"]
            assert server["active_workers"] == 1 and server["pipeline"] == 4
            assert sorted(server["jobs_done"]) == [0, 0, 12]  # one worker ran them all
        slow = threading.Thread(target=lambda: served.client().query("sleep 1.0"))
        slow.start()
        time.sleep(0.2)  # the active worker is held up now: a spare takes the next ones
        with served.client() as c:
            t0 = time.monotonic()
            for i in range(5):
                assert c.query(f"more {i}").total == results_for("A", f"more {i}").total
            assert time.monotonic() - t0 < 0.6 and slow.is_alive()
            slow.join(5)
            assert sorted(c.info()["server"]["jobs_done"])[1:] == [5, 13]
    finally:
        served.stop()


def test_pipelines_deepen_for_cheap_queries_and_shrink_back_for_slow_ones(fakes):
    served = Served(fakes["a"], "--pipeline", "2", "--active-workers", "2", workers=2)
    try:
        cheap = [(f"c{i}", f"cheap {i}") for i in range(400)]
        got = _burst(served.endpoint, cheap, timeout_s=10.0)
        assert len(got) == 400 and all(got[rid][1].ok and got[rid][1].result["total"] == results_for("A", q).total
                                       for rid, q in cheap)
        with served.client() as c:
            grown = c.info()["server"]["depths"]
        assert max(grown) > 2 and max(grown) <= 16, grown  # ran dry within a tick: may hold more
        # 2 ms each: many ticks' worth, and under the 5 ms after which the jobs behind one are
        # taken back (the fake's "sleep" polls every 5 ms: it would be taken back at times)
        slow = [(f"s{i}", "hang 0.002") for i in range(100)]
        got = _burst(served.endpoint, slow, timeout_s=10.0)
        assert len(got) == 100 and all(reply.ok for _, reply in got.values())
        with served.client() as c:
            assert c.info()["server"]["depths"] == [2, 2]  # back to --pipeline
    finally:
        served.stop()


# --- stress: every reply to its own request, exactly once, through kills, reload, SIGTERM ------

def _expected_result(name: str, q: str) -> dict:
    """The ``result`` of the fake ``name``'s reply to ``q`` at limit 5, without ``elapsed_ms``."""
    doc = json.loads(protocol.page_reply("", results_for(name, q, limit=5)))["result"]
    doc.pop("elapsed_ms", None)
    return doc


class _Load:
    """Clients (DEALER sockets, one thread) each keeping ``depth`` requests outstanding, a mix
    of quick and slow queries, every reply checked against the fake's own answer."""

    MIX = ("quick", "quick", "quick", "sleep 0.012", "quick", "quick", "sleep 0.03", "quick")

    def __init__(self, endpoint: str, clients: int = 6, depth: int = 4):
        self.socks = [_connect(endpoint) for _ in range(clients)]
        self.depth = depth
        self.mix = self.MIX
        self.sent = 0
        self.outstanding: dict[str, tuple[str, int, float]] = {}  # id -> (query, socket, sent at)
        self.replies: dict[str, protocol.Reply] = {}
        self.problems: list[str] = []  # duplicates, strangers, wrong sockets, wrong pages
        self.names: dict[str, str] = {}  # id -> the fake that answered it

    def send(self, i: int) -> None:
        word = self.mix[self.sent % len(self.mix)]
        rid = f"{i}.{self.sent}"
        q = f"{word} {self.sent}" if word == "quick" else word
        self.sent += 1
        self.outstanding[rid] = (q, i, time.monotonic())
        self.socks[i].send_multipart([b"", protocol.encode_request(rid, "query", {"q": q, "limit": 5})])

    def run(self, seconds: float, feed: bool = True) -> None:
        """Receive (and, ``feed``, keep every client ``depth`` deep) for ``seconds``."""
        if feed:
            for i in range(len(self.socks)):
                while sum(1 for _, s, _ in self.outstanding.values() if s == i) < self.depth:
                    self.send(i)
        poller = zmq.Poller()
        for s in self.socks:
            poller.register(s, zmq.POLLIN)
        end = time.monotonic() + seconds
        while time.monotonic() < end and (feed or self.outstanding):
            for sock, _ in poller.poll(50):
                i = self.socks.index(sock)
                while sock.poll(0):
                    refused = self.check(i, sock.recv_multipart()[-1]) == "shutting_down"
                    if feed and not refused:
                        self.send(i)

    def check(self, i: int, frame: bytes) -> str | None:
        """Check one reply that client ``i`` received; its error code (None: ok)."""
        reply = protocol.decode_reply(frame)
        if reply.id in self.replies or reply.id not in self.outstanding:
            self.problems.append(f"reply to {reply.id!r} not outstanding (a duplicate or a stranger)")
            return None
        q, owner, _ = self.outstanding.pop(reply.id)
        self.replies[reply.id] = reply
        if owner != i:
            self.problems.append(f"reply to {reply.id} went to client {i}")
        if reply.ok:
            result = dict(reply.result)
            result.pop("elapsed_ms", None)
            name = result["results"][0]["motion"].split("/")[0] if result["results"] else "?"
            self.names[reply.id] = name
            if result != _expected_result(name, q):
                self.problems.append(f"reply to {reply.id} ({q!r}) is not {name}'s page")
        return reply.code or None

    def close(self) -> None:
        for s in self.socks:
            s.close()


def test_stress_every_reply_is_its_request_s_once_through_kill_reload_and_sigterm(fakes):
    served = Served(fakes["a"], "--pipeline", "4", "--time-budget", "2", workers=3)
    load = _Load(served.endpoint)
    try:
        load.run(0.6)
        victims = children(served.proc.pid)
        assert len(victims) == 3
        load.mix = ("quick",)  # nothing slow for a while: every worker holds a full pipeline
        load.run(0.3)
        os.kill(victims[0], signal.SIGKILL)
        load.run(0.2)
        load.mix = load.MIX
        load.run(0.4)
        with served.client() as c:
            assert c.reload(str(fakes["b"]))["index"]["name"] == "B"
        after_reload = load.sent  # requests from here on were sent after the reload's reply
        load.run(0.6)
        slow = _connect(served.endpoint)  # keeps the server draining while the clients send on
        slow.send_multipart([b"", protocol.encode_request("slow", "query", {"q": "sleep 0.6"})])
        load.run(0.1)
        served.proc.send_signal(signal.SIGTERM)
        load.run(0.15)  # still sending: the late ones are refused
        load.run(5.0, feed=False)
        assert slow.poll(3000) and protocol.decode_reply(slow.recv_multipart()[-1]).ok
        slow.close()
        assert served.proc.wait(10) == 0
        time.sleep(0.2)
        load.run(0.1, feed=False)  # anything sent twice would be here
        assert not load.problems, load.problems[:5]
        assert not load.outstanding, f"{len(load.outstanding)} never answered: {list(load.outstanding)[:5]}"
        codes = {}
        for reply in load.replies.values():
            codes[reply.code or None] = codes.get(reply.code or None, 0) + 1
        assert set(codes) <= {None, "internal", "shutting_down"}, codes
        assert codes.get("internal", 0) <= 1, codes  # only the job the killed worker was running
        assert codes[None] > 200, codes  # it was a load
        late = [rid for rid in load.names if int(rid.split(".")[1]) >= after_reload]
        assert late and all(load.names[rid] == "B" for rid in late)
        assert {"A", "B"} <= set(load.names.values())
    finally:
        load.close()
        served.stop()


# --- the broker's scheduling, without sockets (server.dispatch) -----------------------------

def _worker(name: str, depth: int = 4, state: str = "idle") -> "dispatch.Worker":
    return dispatch.Worker(name.encode(), 1, None, None, state=state, depth=depth)


def _sched_job(n: int, budget_s: float = 1.0, received: float = 0.0) -> "dispatch.Job":
    request = protocol.Request(f"r{n}", "query", {"q": f"q {n}", "time_budget_s": budget_s}, "json")
    return dispatch.Job(n.to_bytes(8, "big"), [b"client"], request, received)


def test_dispatch_open_workers_skip_stalled_and_full_ones_and_keep_the_running_ones_active():
    a, b, c, spare = _worker("a"), _worker("b", depth=1), _worker("c"), _worker("s")
    a.jobs.append(_sched_job(1)), b.jobs.append(_sched_job(2)), c.jobs.append(_sched_job(3))
    a.head_since, b.head_since, c.head_since = 0.999, 0.999, 0.990  # c's job has run 10 ms
    opened = dispatch.open_workers([spare, a, b, c], active=2, now=1.0, steal_after_s=0.005)
    assert opened == [a]  # b is full, c stalled; a and b (running) are the two active, not the spare
    assert dispatch.open_workers([spare, c], active=1, now=1.0, steal_after_s=0.005) == [spare]
    assert dispatch.open_workers([_worker("x", state="starting")], 4, 1.0, 0.005) == []


def test_dispatch_hand_answer_take_back_and_lose():
    a, b = _worker("a", depth=2), _worker("b", depth=2)
    open_ = [a, b]
    jobs = [_sched_job(n) for n in range(4)]
    got = [dispatch.hand(open_, job, now=0.5, remaining=0.5, hard_grace_s=1.0) for job in jobs]
    assert got == [a, b, a, b] and open_ == [] and a.state == b.state == "busy" and a.head_since == 0.5
    assert jobs[0].deadline == 0.5 + 0.5 + 1.0
    assert dispatch.take_back(a) == [jobs[2]] and list(a.jobs) == [jobs[0]]
    assert dispatch.answered(a, jobs[0].token, now=0.7) is jobs[0] and a.state == "idle" and a.done == 1
    b.jobs.append(jobs[2])
    assert dispatch.answered(b, jobs[3].token, now=0.8) is jobs[3]  # out of order
    assert list(b.jobs) == [jobs[1], jobs[2]] and b.head_since == 0.8
    assert dispatch.unsend(b, 1) == [jobs[2]]
    jobs[3].requeued = True
    assert dispatch.split_lost([jobs[0], jobs[1], jobs[3]], draining=False) == ([jobs[0], jobs[3]], [], [jobs[1]])
    assert jobs[1].requeued
    assert dispatch.split_lost([jobs[0], jobs[2]], draining=True) == ([jobs[0]], [jobs[2]], [])
    assert _sched_job(9, budget_s=0.3, received=1.0).budget_left(1.2) == pytest.approx(0.1)


def test_dispatch_depths_grow_for_workers_that_ran_dry_and_shrink_back():
    dry, slow, base = _worker("d", depth=4), _worker("s", depth=16, state="busy"), 4
    slow.jobs.extend(_sched_job(n) for n in range(12))
    for _ in range(5):
        dispatch.adapt_depths([dry, slow], base, waiting=True)
    assert dry.depth == 32 and slow.depth == 11  # 8 x base at most; one fewer a tick
    dispatch.adapt_depths([dry], base, waiting=False)
    assert dry.depth == 32  # nothing waited: no sign it could have held more


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.sampled_from("hatl"), st.integers(0, 2)), max_size=60))
def test_dispatch_every_job_is_in_exactly_one_place_whatever_happens(ops):
    """Hand (h), answer a head (a), take back (t), lose a worker (l) in any order: each job is
    queued, held by one worker, or answered/refused once, never two of these."""
    workers = [_worker(f"w{i}", depth=3, state="busy") for i in range(3)]
    queue = deque(_sched_job(n) for n in range(30))
    done: list = []
    for op, w in ops:
        worker = workers[w]
        if op == "h" and queue:
            open_ = dispatch.open_workers(workers, 3, now=0.0, steal_after_s=1.0)
            if open_:
                dispatch.hand(open_, queue.popleft(), 0.0, 1.0, 1.0)
        elif op == "a" and worker.jobs:
            done.append(dispatch.answered(worker, worker.jobs[0].token, 0.0))
        elif op == "t" and worker.jobs:
            queue.extendleft(reversed(dispatch.take_back(worker)))
        elif op == "l":
            failed, refused, again = dispatch.split_lost(list(worker.jobs), draining=False)
            worker.jobs = deque()
            done.extend(failed + refused)
            queue.extendleft(reversed(again))
        places = [j.token for j in queue] + [j.token for x in workers for j in x.jobs] + [j.token for j in done]
        assert sorted(places) == sorted(n.to_bytes(8, "big") for n in range(30))
