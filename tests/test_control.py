"""Tests of the control socket (piezo_rt.daemon.framing, server, peer, connection): line-based JSON over a Unix socket."""

import json
import os
import shutil
import socket
import stat
import subprocess
import sys
import tempfile
import threading
import time
import tracemalloc
from pathlib import Path

import pytest

from piezo_rt.daemon import framing, peer
from piezo_rt.daemon import server as control_server
from piezo_rt.daemon.connection import request
from piezo_rt.daemon.framing import MAX_LINE
from piezo_rt.daemon.peer import PeerCred, peer_allowed
from piezo_rt.daemon.server import ControlServer
from piezo_rt.errors import ConfigError, DaemonNotRunning, RequestError, SocketBusy, UntrustedDaemon, UsageError


@pytest.fixture
def sockdir():
    # Short path (sun_path is limited to 107 bytes) that other users can reach.
    d = tempfile.mkdtemp(prefix="prt-", dir="/tmp")
    os.chmod(d, 0o755)
    yield d
    shutil.rmtree(d, ignore_errors=True)


class Recorder:
    def __init__(self):
        self.calls = []

    def __call__(self, req):
        self.calls.append(req)
        cmd = req["cmd"]
        if cmd == "echo":
            return {"echo": req.get("arg")}
        if cmd == "refuse":
            raise RequestError("stage not armed")
        if cmd == "crash":
            raise RuntimeError("boom")
        if cmd == "explicit":
            return {"ok": False, "error": "handler said no"}
        if cmd == "none":
            return None
        if cmd == "nan":
            return {"x": float("nan"), "y": [1.0, float("inf")]}
        if cmd == "unserialisable":
            return {"x": object()}
        if cmd == "notdict":
            return [1, 2]
        return {}


@pytest.fixture
def server(sockdir):
    rec = Recorder()
    path = os.path.join(sockdir, "ctl.sock")
    srv = ControlServer(path, rec).start()
    yield srv, rec
    srv.close()


def _raw(path, payload: bytes, n_replies=1):
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(10.0)
        s.connect(path)
        try:
            s.sendall(payload)
        except (BrokenPipeError, ConnectionResetError):
            pass                          # refused and closed before we sent: the refusal is still there to read
        buf = b""
        while buf.count(b"\n") < n_replies:
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    return [json.loads(x) for x in buf.splitlines()]


def test_round_trip(server):
    srv, rec = server
    assert request(srv.path, {"cmd": "echo", "arg": [1, "two"]}) == \
        {"echo": [1, "two"], "ok": True}
    assert rec.calls == [{"cmd": "echo", "arg": [1, "two"]}]
    assert request(srv.path, {"cmd": "none"}) == {"ok": True}


def test_several_requests_on_one_connection(server):
    srv, rec = server
    replies = _raw(srv.path, b'{"cmd":"echo","arg":1}\n\n{"cmd":"echo","arg":2}\r\n', 2)
    assert replies == [{"echo": 1, "ok": True}, {"echo": 2, "ok": True}]
    assert len(rec.calls) == 2


@pytest.mark.parametrize("payload, reason", [
    (b"{not json\n", "invalid JSON"),
    (b"[1, 2]\n", "must be a JSON object"),
    (b'"cmd"\n', "must be a JSON object"),
    (b'{"arg": 1}\n', 'no "cmd"'),
    (b'{"cmd": 5}\n', '"cmd" must be a string'),
    (b'{"cmd":"status","cmd":"stop"}\n', "key 'cmd' given twice"),
    (b'{"cmd":"set","values":{"a":1,"a":2}}\n', "key 'a' given twice"),
    (b'{"cmd": "echo\xff"}\n', "not valid UTF-8"),
    (b'{"cmd": "echo", "pad": "' + b"x" * (MAX_LINE + 10) + b'"}\n', "exceeds 65536 bytes"),
])
def test_malformed_requests_rejected_before_handler(server, payload, reason):
    srv, rec = server
    (reply,) = _raw(srv.path, payload)
    assert reply["ok"] is False
    assert reason in reply["error"]
    assert rec.calls == []


def test_over_long_line_keeps_connection_in_sync(server):
    srv, rec = server
    big = b"y" * (3 * MAX_LINE)          # no JSON at all, arrives in many chunks
    replies = _raw(srv.path, big + b"\n" + b'{"cmd":"echo","arg":3}\n', 2)
    assert replies[0]["ok"] is False and "exceeds" in replies[0]["error"]
    assert replies[1] == {"echo": 3, "ok": True}
    assert rec.calls == [{"cmd": "echo", "arg": 3}]


def test_line_at_the_limit_is_accepted(server):
    srv, rec = server
    head = b'{"cmd":"echo","arg":"'
    tail = b'"}'
    line = head + b"z" * (MAX_LINE - len(head) - len(tail)) + tail
    assert len(line) == MAX_LINE
    (reply,) = _raw(srv.path, line + b"\n")
    assert reply["ok"] is True and len(rec.calls) == 1


def test_handler_errors(server):
    srv, _ = server
    assert request(srv.path, {"cmd": "refuse"}) == {"ok": False, "error": "stage not armed"}
    r = request(srv.path, {"cmd": "crash"})
    assert r["ok"] is False and r["error"].startswith("internal error:") and "boom" in r["error"]
    r = request(srv.path, {"cmd": "unserialisable"})
    assert r["ok"] is False and r["error"].startswith("internal error:")
    r = request(srv.path, {"cmd": "notdict"})
    assert r["ok"] is False and r["error"].startswith("internal error:")
    assert request(srv.path, {"cmd": "explicit"}) == {"ok": False, "error": "handler said no"}
    # server still alive after all that
    assert request(srv.path, {"cmd": "echo", "arg": 1})["ok"] is True


def test_non_finite_floats_become_null(server):
    srv, _ = server
    assert request(srv.path, {"cmd": "nan"}) == {"x": None, "y": [1.0, None], "ok": True}


def test_socket_mode_0660(server):
    srv, _ = server
    st = os.stat(srv.path)
    assert stat.S_ISSOCK(st.st_mode)
    assert stat.S_IMODE(st.st_mode) == 0o660


def test_custom_mode(sockdir):
    path = os.path.join(sockdir, "m.sock")
    with ControlServer(path, Recorder(), mode=0o600):
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600


def test_close_removes_socket_file_and_client_reports_not_running(sockdir):
    path = os.path.join(sockdir, "c.sock")
    srv = ControlServer(path, Recorder()).start()
    assert os.path.exists(path)
    srv.close()
    assert not os.path.exists(path)
    with pytest.raises(DaemonNotRunning, match=f"no piezo-rt daemon listening on {path}"):
        request(path, {"cmd": "echo"})
    srv.close()                                        # idempotent


def test_stale_socket_file_is_replaced(sockdir):
    path = os.path.join(sockdir, "stale.sock")
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(path)                       # bound, never listening: refuses
    dead.close()
    assert os.path.exists(path)
    with pytest.raises(DaemonNotRunning):  # refused connection
        request(path, {"cmd": "echo"})
    with ControlServer(path, Recorder()) as srv:
        assert request(srv.path, {"cmd": "echo", "arg": 9})["echo"] == 9


def test_live_socket_is_not_stolen(server):
    srv, _ = server
    with pytest.raises(OSError) as ei:
        ControlServer(srv.path, Recorder())
    assert "another piezo-rt daemon" in str(ei.value)
    assert request(srv.path, {"cmd": "echo", "arg": 1})["ok"] is True


def test_non_socket_file_is_not_removed(sockdir):
    path = os.path.join(sockdir, "file")
    with open(path, "w") as f:
        f.write("keep me")
    with pytest.raises(FileExistsError):
        ControlServer(path, Recorder())
    assert open(path).read() == "keep me"


def test_close_does_not_remove_successor_socket(sockdir):
    path = os.path.join(sockdir, "s.sock")
    old = ControlServer(path, Recorder())
    os.unlink(path)                        # someone else took over the path
    with ControlServer(path, Recorder()) as new:
        old.close()
        assert os.path.exists(path)
        assert request(new.path, {"cmd": "echo", "arg": 2})["echo"] == 2


def test_client_missing_socket(sockdir):
    with pytest.raises(DaemonNotRunning) as ei:
        request(os.path.join(sockdir, "nope.sock"), {"cmd": "status"})
    assert isinstance(ei.value, ConnectionError)
    assert "no piezo-rt daemon listening on" in str(ei.value)


# -- permission checks --------------------------------------------------------

def test_peer_allowed_decision():
    me = 1000
    assert peer_allowed(0, [0], own_uid=me)                    # root
    assert peer_allowed(me, [100], own_uid=me)                 # same user
    assert not peer_allowed(1001, [1001], own_uid=me)
    assert peer_allowed(1001, [1001], allowed_uids=[1001], own_uid=me)
    assert peer_allowed(1001, [1001, 50], allowed_gids=[50], own_uid=me)  # suppl.
    assert not peer_allowed(1001, [1001, 51], allowed_uids=[7], allowed_gids=[50],
                            own_uid=me)
    assert peer_allowed(os.getuid(), [])                       # default own uid


def test_real_peer_credentials(server):
    srv, _ = server
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.connect(srv.path)
        cred = peer.get_peer_cred(s)       # our peer is the server (us)
    assert cred.pid == os.getpid() and cred.uid == os.getuid() and cred.gid == os.getgid()


def test_refused_peer_gets_error_and_handler_not_called(server, monkeypatch):
    srv, rec = server
    monkeypatch.setattr(control_server, "get_peer_cred",
                        lambda sock: PeerCred(4242, 1234, 1234, (1234,)))
    (reply,) = _raw(srv.path, b'{"cmd":"echo"}\n')
    assert reply == {"ok": False, "error": "permission denied: uid 1234 not allowed"}
    assert rec.calls == []


def _as_nobody_request(path, allowed_check=True):
    """Fork, drop to nobody (65534), send one request; returns the reply."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:                                   # child
        try:
            os.close(r)
            os.setgroups([])
            os.setgid(65534)
            os.setuid(65534)
            try:
                reply = request(path, {"cmd": "echo", "arg": "nobody"})
            except Exception as exc:               # report, never raise in child
                reply = {"exception": type(exc).__name__, "msg": str(exc),
                         "permission": isinstance(exc, PermissionError)}
            os.write(w, json.dumps(reply).encode())
        finally:
            os._exit(0)
    os.close(w)
    data = b""
    while True:
        chunk = os.read(r, 65536)
        if not chunk:
            break
        data += chunk
    os.close(r)
    os.waitpid(pid, 0)
    return json.loads(data)


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to impersonate another uid")
def test_real_other_uid_refused_then_allowed(sockdir):
    rec = Recorder()
    path = os.path.join(sockdir, "u.sock")
    with ControlServer(path, rec, mode=0o666):
        assert _as_nobody_request(path) == \
            {"ok": False, "error": "permission denied: uid 65534 not allowed"}
        assert rec.calls == []
    with ControlServer(path, rec, mode=0o666, allowed_uids=[65534]):
        assert _as_nobody_request(path) == {"echo": "nobody", "ok": True}
    with ControlServer(path, rec, mode=0o666, allowed_gids=[65534]):
        assert _as_nobody_request(path) == {"echo": "nobody", "ok": True}
    with ControlServer(path, rec):                 # 0660 root:root -> EACCES
        reply = _as_nobody_request(path)
        assert reply["exception"] == "SocketPermissionError" and reply["permission"]
        assert "permission denied connecting to" in reply["msg"]


# -- a bounded server -----------------------------------------------------------

POLL_S = 30.0          # generous: a hang guard, never a timing expectation


def _poll(cond, what, timeout_s=POLL_S):
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.01)


def _connect(path):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(POLL_S)
    s.connect(path)
    return s


def _read_until_eof(s, limit=1 << 20):
    """Everything the server sends until it closes (a clean close: EOF or a reset after the reply)."""
    buf = b""
    while len(buf) < limit:
        try:
            chunk = s.recv(65536)
        except ConnectionResetError:
            break
        if not chunk:
            break
        buf += chunk
    return buf


def test_idle_connections_cost_no_thread(sockdir):
    path = os.path.join(sockdir, "t.sock")
    with ControlServer(path, Recorder(), max_clients=64) as srv:
        before = threading.active_count()
        tracemalloc.start(25)
        try:
            snap0 = tracemalloc.take_snapshot()
            conns = [_connect(path) for _ in range(50)]
            _poll(lambda: srv.clients == 50, "50 accepted connections")
            assert threading.active_count() == before
            conns[17].sendall(b'{"cmd":"echo","arg":"' + b"p" * 60000 + b'"}\n')    # one big request, answered
            reply = b""
            while not reply.endswith(b"\n"):
                reply += conns[17].recv(65536)
            assert json.loads(reply)["ok"] is True
            assert threading.active_count() == before
            srv.handler.calls.clear()              # (the recorder keeps the requests, not the server)
            only_ipc = [tracemalloc.Filter(True, m.__file__, all_frames=True) for m in (control_server, framing)]

            def grown():
                return sum(d.size_diff for d in tracemalloc.take_snapshot().filter_traces(only_ipc).compare_to(
                    snap0.filter_traces(only_ipc), "filename"))
            # once the threads are done with the big request, 50 idle connections keep < 4 KiB each
            _poll(lambda: grown() < 50 * 4096, "the server to keep less than 4 KiB per idle connection")
        finally:
            tracemalloc.stop()
            for c in conns:
                c.close()
        _poll(lambda: srv.clients == 0, "closed connections to be dropped")


def test_a_new_connection_closes_the_one_idle_longest_when_max_clients_are_open(sockdir):
    """Idle connections cannot lock the operator out: the oldest idle one gives its place."""
    path = os.path.join(sockdir, "m.sock")
    with ControlServer(path, Recorder(), max_clients=2) as srv:
        a = _connect(path)
        _poll(lambda: srv.clients == 1, "the first connection")
        b = _connect(path)
        try:
            _poll(lambda: srv.clients == 2, "2 accepted connections")
            assert request(path, {"cmd": "echo", "arg": 1}) == {"echo": 1, "ok": True}
            assert _read_until_eof(a) == b""                 # the one idle longest was closed, silently
            b.sendall(b'{"cmd":"echo","arg":2}\n')         # the other one still works
            assert json.loads(b.recv(65536)) == {"echo": 2, "ok": True}
        finally:
            a.close()
            b.close()


def test_max_clients_busy_then_the_reserve_then_refused_with_one_line(sockdir):
    """With every connection's request in progress, CONTROL_RESERVE more get in, then one more is refused."""
    path = os.path.join(sockdir, "r.sock")
    h = Slow()
    with ControlServer(path, h, max_clients=2) as srv:
        busy = []
        try:
            for i in range(2 + control_server.CONTROL_RESERVE):
                busy.append(_connect(path))
                busy[-1].sendall(b'{"cmd":"block"}\n')          # the first blocks the handler, the rest queue
                _poll(lambda: srv.clients == i + 1, f"{i + 1} busy connections")
            with _connect(path) as c:
                lines = _read_until_eof(c).splitlines()
            assert len(lines) == 1
            reply = json.loads(lines[0])
            assert reply["ok"] is False and "too many clients: 2 connections at once" in reply["error"]
            assert "daemon.max_clients" in reply["error"]
            h.release.set()
            for c in busy:
                assert json.loads(c.recv(65536)) == {"blocked": True, "ok": True}
        finally:
            h.release.set()
            for c in busy:
                c.close()
        _poll(lambda: srv.clients == 0, "closed connections to be dropped")
        assert request(path, {"cmd": "echo", "arg": 1}) == {"echo": 1, "ok": True}


def test_idle_connection_is_closed(sockdir):
    path = os.path.join(sockdir, "i.sock")
    with ControlServer(path, Recorder(), idle_timeout_s=0.2) as srv:
        with _connect(path) as s:
            s.sendall(b'{"cmd":"echo","arg":1}\n')
            assert json.loads(s.recv(65536))["echo"] == 1
            assert _read_until_eof(s) == b""           # then idle: closed by the server
        slow = _connect(path)                          # a slow sender is cut as well
        with slow:
            slow.sendall(b'{"cmd":')
            assert _read_until_eof(slow) == b""
        _poll(lambda: srv.clients == 0, "no connection left")


@pytest.mark.parametrize("line", [
    b"[" * 20000,
    b'{"cmd":"echo","arg":' + b"[" * 100 + b"]" * 100 + b"}",
    b'{"cmd":"echo","arg":' + b"{\"a\":" * 5000 + b"1" + b"}" * 5000 + b"}",
], ids=["open-20000", "array-100", "object-5000"])
def test_deep_json_is_a_bad_request(server, line):
    srv, rec = server
    (reply,) = _raw(srv.path, line + b"\n")
    assert reply["ok"] is False and "nested deeper than" in reply["error"]
    assert rec.calls == []


def test_brackets_in_strings_and_moderate_depth_are_fine(server):
    srv, rec = server
    arg = "[{" * 5000 + '\\"[['
    assert request(srv.path, {"cmd": "echo", "arg": arg}) == {"echo": arg, "ok": True}
    nested = [[[[[[[[1]]]]]]]]
    assert request(srv.path, {"cmd": "echo", "arg": nested}) == {"echo": nested, "ok": True}


def test_huge_integer_is_a_bad_request_and_connection_stays(server):
    srv, rec = server
    replies = _raw(srv.path, b'{"cmd":"echo","arg":' + b"9" * 5000 + b'}\n{"cmd":"echo","arg":2}\n', 2)
    assert replies[0]["ok"] is False and "bad request" in replies[0]["error"]
    assert "digits" in replies[0]["error"]
    assert replies[1] == {"echo": 2, "ok": True}
    assert rec.calls == [{"cmd": "echo", "arg": 2}]


def test_ten_megabyte_line_gets_a_reply_and_a_clean_close(server):
    srv, rec = server
    with _connect(srv.path) as s:
        def send():
            try:
                s.sendall(b"x" * (10 << 20) + b"\n")
            except OSError:
                pass                                   # the server closed: expected
        t = threading.Thread(target=send, daemon=True)
        t.start()
        data = _read_until_eof(s)
        t.join(POLL_S)
        assert not t.is_alive()
    (line,) = data.splitlines()
    reply = json.loads(line)
    assert reply["ok"] is False and f"exceeds {MAX_LINE} bytes" in reply["error"]
    assert rec.calls == []
    assert request(srv.path, {"cmd": "echo", "arg": 1})["ok"] is True


def test_many_malformed_lines_all_answered(sockdir):
    path = os.path.join(sockdir, "f.sock")
    with ControlServer(path, Recorder(), max_requests_per_s=1e5):
        replies = _raw(path, b"x\n" * 5000, 5000)
        assert len(replies) == 5000 and all("invalid JSON" in r["error"] for r in replies)


def test_requests_per_second_limited(sockdir):
    path = os.path.join(sockdir, "r.sock")
    rec = Recorder()
    with ControlServer(path, rec, max_requests_per_s=5):
        replies = _raw(path, b'{"cmd":"echo","arg":1}\n' * 20, 20)
    assert len(replies) == 20
    refused = [r for r in replies if not r["ok"]]
    assert refused and all("too many requests: at most 5 per second" in r["error"] for r in refused)
    assert len(rec.calls) == 20 - len(refused) < 20


class Slow(Recorder):
    """``wait`` defers its reply until ``release`` is set; ``block`` blocks the handler itself."""

    def __init__(self):
        super().__init__()
        self.release = threading.Event()

    def __call__(self, req):
        if req["cmd"] in ("wait", "block"):
            self.calls.append(req)
        if req["cmd"] == "wait":
            return control_server.Deferred(lambda: {"waited": self.release.wait(POLL_S)})
        if req["cmd"] == "block":
            self.release.wait(POLL_S)
            return {"blocked": True}
        return super().__call__(req)


def test_a_deferred_reply_does_not_hold_up_other_clients(sockdir):
    path = os.path.join(sockdir, "d.sock")
    h = Slow()
    with ControlServer(path, h):
        with _connect(path) as slow:
            slow.sendall(b'{"cmd":"wait"}\n')
            _poll(lambda: h.calls, "the wait request to reach the handler")
            assert request(path, {"cmd": "echo", "arg": 5}) == {"echo": 5, "ok": True}   # answered meanwhile
            h.release.set()
            assert json.loads(slow.recv(65536)) == {"waited": True, "ok": True}


def test_queued_request_answered_busy_when_the_handler_is_stuck(sockdir):
    path = os.path.join(sockdir, "b.sock")
    h = Slow()
    with ControlServer(path, h, request_timeout_s=0.2):
        with _connect(path) as blocker:
            blocker.sendall(b'{"cmd":"block"}\n')
            _poll(lambda: h.calls, "the block request to reach the handler")
            r = request(path, {"cmd": "echo"}, timeout_s=POLL_S)
            assert r["ok"] is False and "daemon busy" in r["error"] and "'block'" in r["error"]
            h.release.set()
            assert json.loads(blocker.recv(65536)) == {"blocked": True, "ok": True}
    assert [c["cmd"] for c in h.calls] == ["block"]


def test_close_lets_a_deferred_reply_out(sockdir):
    path = os.path.join(sockdir, "c.sock")
    h = Slow()
    srv = ControlServer(path, h).start()
    with _connect(path) as s:
        s.sendall(b'{"cmd":"wait"}\n')
        _poll(lambda: h.calls, "the wait request to reach the handler")
        threading.Timer(0.1, h.release.set).start()
        srv.close(drain_s=POLL_S)
        assert json.loads(s.recv(65536)) == {"waited": True, "ok": True}
    assert not os.path.exists(path)


# -- the client: full backlog, untrusted servers ------------------------------------

def test_full_backlog_is_a_clear_client_error(sockdir):
    path = os.path.join(sockdir, "full.sock")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(path)
    listener.listen(0)                                  # never accepts
    fillers = []
    try:
        while True:
            c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            c.setblocking(False)
            fillers.append(c)
            try:
                c.connect(path)
            except BlockingIOError:
                break
            assert len(fillers) < 1000
        with pytest.raises(SocketBusy, match="listen backlog stayed full"):
            request(path, {"cmd": "status"}, timeout_s=POLL_S)
        p = subprocess.run([sys.executable, "-m", "piezo_rt.cli", "status", "--socket", path],
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 2, p
        assert "Traceback" not in p.stderr
        assert p.stderr.startswith("piezo-rt: error: the control socket") and p.stderr.count("\n") == 1
    finally:
        for c in fillers:
            c.close()
        listener.close()


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to serve a socket as another uid")
def test_client_refuses_a_socket_served_by_an_untrusted_uid(sockdir):
    from hostile import NOBODY, fake_daemon
    os.chown(sockdir, NOBODY, NOBODY)               # the other user's directory
    path = os.path.join(sockdir, "fake.sock")
    with fake_daemon(path) as received:
        with pytest.raises(UntrustedDaemon, match="served by uid 65534"):
            request(path, {"cmd": "stop"})
        for cmd in ("stop", "status"):
            p = subprocess.run([sys.executable, "-m", "piezo_rt.cli", cmd, "--socket", path],
                               capture_output=True, text=True, timeout=120)
            assert p.returncode == 2, p
            assert "Traceback" not in p.stderr and "stopped" not in p.stdout
            assert p.stderr.startswith("piezo-rt: error: refusing the control socket")
        assert request(path, {"cmd": "status"}, trusted_uids=[NOBODY])["state"] == "stopped"  # believed if trusted
    assert b"stop" not in b"".join(received)         # nothing was sent to the untrusted one


# -- the socket file ------------------------------------------------------------------

@pytest.mark.skipif(os.getuid() != 0, reason="needs root to chown")
def test_socket_in_a_directory_of_another_uid_is_refused(sockdir):
    os.chown(sockdir, 65534, 65534)
    with pytest.raises(UsageError, match="owned by uid 65534"):
        ControlServer(os.path.join(sockdir, "x.sock"), Recorder())
    assert os.listdir(sockdir) == []


def test_socket_in_a_world_writable_directory_is_refused(sockdir):
    os.chmod(sockdir, 0o777)
    with pytest.raises(UsageError, match="writable by others"):
        ControlServer(os.path.join(sockdir, "x.sock"), Recorder())


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to give the socket another group")
def test_socket_group_lets_members_in(sockdir):
    path = os.path.join(sockdir, "g.sock")
    rec = Recorder()
    with ControlServer(path, rec, group=65534, allowed_gids=[65534]):
        st = os.stat(path)
        assert st.st_gid == 65534 and stat.S_IMODE(st.st_mode) == 0o660
        assert _as_nobody_request(path) == {"echo": "nobody", "ok": True}   # via the group, not the mode


def test_socket_group_we_may_not_use_is_a_clear_error(sockdir):
    if os.getuid() == 0:
        pytest.skip("root may use any group")
    with pytest.raises(UsageError, match="cannot give the control socket group"):
        ControlServer(os.path.join(sockdir, "g.sock"), Recorder(), group=0)
    assert os.listdir(sockdir) == []


def test_resolve_names():
    assert peer.resolve_users(["root"]) == (0,)
    assert peer.resolve_groups(["root"]) == (0,)
    with pytest.raises(ConfigError, match=r"^daemon\.allowed_groups\[1\]: 'no-such-grp' .*no such group"):
        peer.resolve_groups(["root", "no-such-grp"])
    with pytest.raises(ConfigError, match=r"^daemon\.allowed_users\[0\]: 'no-such-usr'"):
        peer.resolve_users(["no-such-usr"])
    assert peer.resolve_users(["no-such-usr", "root"], strict=False) == (0,)


@pytest.mark.parametrize("kind", ["file", "symlink", "symlinked-dir", "too-long"])
def test_check_socket_path_names_the_key_and_the_path(sockdir, kind):
    if kind == "file":
        path = os.path.join(sockdir, "f.sock")
        open(path, "w").close()
        why = "is a file, not a socket"
    elif kind == "symlink":
        path = os.path.join(sockdir, "l.sock")
        os.symlink("/nonexistent", path)
        why = "is a symbolic link, not a socket"
    elif kind == "symlinked-dir":
        os.mkdir(os.path.join(sockdir, "real"))
        os.symlink(os.path.join(sockdir, "real"), os.path.join(sockdir, "dir"))
        path = os.path.join(sockdir, "dir", "c.sock")
        why = "refusing a symbolic link as a directory"
    else:
        path = os.path.join(sockdir, "t" * (control_server.SUN_PATH_MAX + 1 - len(sockdir) - 6) + ".sock")
        assert len(path) == control_server.SUN_PATH_MAX + 1
        why = f"must be at most {control_server.SUN_PATH_MAX}"
    with pytest.raises(ConfigError, match="^daemon.socket_path: ") as ei:
        control_server.check_socket_path(path)
    assert why in str(ei.value) and "\n" not in str(ei.value)
    ok = os.path.join(sockdir, "t" * (control_server.SUN_PATH_MAX - len(sockdir) - 6) + ".sock")
    assert control_server.check_socket_path(ok) == Path(sockdir)         # 107 bytes: fits
    with ControlServer(ok, Recorder()):
        assert request(ok, {"cmd": "echo", "arg": 1})["echo"] == 1
