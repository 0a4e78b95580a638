"""Tests of piezo_rt.daemon.ipc: line-based JSON over a Unix socket."""

import json
import os
import shutil
import socket
import stat
import tempfile

import pytest

from piezo_rt.daemon import ipc as control
from piezo_rt.daemon.ipc import (
    MAX_LINE, RequestError, ControlServer, DaemonNotRunning, PeerCred,
    peer_allowed, request,
)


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
        s.sendall(payload)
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
        cred = control.get_peer_cred(s)       # our peer is the server (us)
    assert cred.pid == os.getpid() and cred.uid == os.getuid() and cred.gid == os.getgid()


def test_refused_peer_gets_error_and_handler_not_called(server, monkeypatch):
    srv, rec = server
    monkeypatch.setattr(control, "get_peer_cred",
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
                reply = {"exception": type(exc).__name__, "msg": str(exc)}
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
        assert reply["exception"] == "PermissionError"
