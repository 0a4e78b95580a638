"""Static checks of the systemd units in systemd/ (and of the sysusers file).

``systemd-analyze verify`` and ``systemd-analyze security --offline=true`` work
without a running systemd manager; the tests skip where the tools are absent.
"""

import re
import shutil
import subprocess
from pathlib import Path

import pytest

SYSTEMD_DIR = Path(__file__).resolve().parent.parent / "systemd"
UNITS = ["piezo-rt.service", "piezo-rt@.service"]
# Name to analyse each unit under (a template needs an instance).
INSTANCE = {"piezo-rt.service": "piezo-rt.service", "piezo-rt@.service": "piezo-rt@ci.service"}
MAX_EXPOSURE = 5.0
BINARIES = ("/usr/local/bin/piezo-rt", "/usr/local/bin/piezo-rt-zero")

analyze = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(analyze is None, reason="systemd-analyze not installed")


def parse_unit(path):
    """Return {(section, key): [values...]} of a unit file (no line continuations used)."""
    out, section = {}, None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.setdefault((section, key.strip()), []).append(value.strip())
    return out


def svc(unit, key):
    return unit.get(("Service", key), [])


def is_true(value):
    return value.lower() in ("yes", "true", "1", "on")


@pytest.fixture(params=UNITS)
def unit_name(request):
    return request.param


@pytest.fixture
def unit(unit_name):
    return parse_unit(SYSTEMD_DIR / unit_name)


def test_required_directives(unit, unit_name):
    assert svc(unit, "Type") == ["notify"]
    assert svc(unit, "NotifyAccess") == ["main"]
    assert svc(unit, "WatchdogSec") == ["2"]
    assert svc(unit, "Restart") == ["on-failure"]
    assert svc(unit, "RestartSec") == ["2"]
    assert svc(unit, "KillSignal") == ["SIGTERM"]
    assert svc(unit, "TimeoutStopSec")
    assert svc(unit, "LimitRTPRIO") == ["49"]
    assert svc(unit, "LimitMEMLOCK") == ["infinity"]
    assert svc(unit, "User") == ["piezo-rt"] and svc(unit, "Group") == ["piezo-rt"]
    assert svc(unit, "UMask") == ["0007"]
    assert svc(unit, "CacheDirectory") and svc(unit, "CacheDirectory")[0].split()[0] == "piezo-rt"
    assert "NUMBA_CACHE_DIR=/var/cache/piezo-rt/numba" in svc(unit, "Environment")
    for key in ("RuntimeDirectory", "StateDirectory", "LogsDirectory"):
        assert svc(unit, key) and svc(unit, key)[0].startswith("piezo-rt")
    caps = {"CAP_SYS_NICE", "CAP_IPC_LOCK"}
    assert set(svc(unit, "CapabilityBoundingSet")[0].split()) == caps
    assert set(svc(unit, "AmbientCapabilities")[0].split()) == caps
    assert svc(unit, "RestrictAddressFamilies") == ["AF_UNIX"]
    assert svc(unit, "SystemCallFilter")[0] == "@system-service"
    assert svc(unit, "ProtectSystem") == ["strict"]

    config = "/etc/piezo-rt/%i.yaml" if "@" in unit_name else "/etc/piezo-rt/piezo-rt.yaml"
    assert svc(unit, "ExecStart") == [f"/usr/local/bin/piezo-rt run {config}"]
    assert svc(unit, "ExecStopPost") == [f"/usr/local/bin/piezo-rt-zero {config}"]
    if "@" in unit_name:
        assert svc(unit, "RuntimeDirectory") == ["piezo-rt/%i"]
    else:
        assert svc(unit, "RuntimeDirectory") == ["piezo-rt"]   # /run/piezo-rt/control.sock


def test_hardening_that_breaks_the_service_is_off(unit):
    # SCHED_FIFO, the numba JIT (W+X pages) and /dev/nipalk must keep working.
    for key in ("RestrictRealtime", "MemoryDenyWriteExecute", "PrivateDevices"):
        assert not any(is_true(v) for v in svc(unit, key)), key
    assert "/dev/nipalk rw" in svc(unit, "DeviceAllow")
    assert svc(unit, "DevicePolicy") in ([], ["closed"])


def test_syscall_filter_allows_realtime_calls():
    if analyze is None:
        pytest.skip("systemd-analyze not installed")
    out = subprocess.run([analyze, "syscall-filter", "@system-service"], capture_output=True,
                         text=True, timeout=60, check=True).stdout
    # Expand the groups @system-service lists to see every call it allows.
    groups = [w for w in out.split() if w.startswith("@") and w != "@system-service"]
    expanded = subprocess.run([analyze, "syscall-filter", *groups], capture_output=True,
                              text=True, timeout=60, check=True).stdout
    allowed = set(out.split()) | set(expanded.split())
    for call in ("mlockall", "sched_setscheduler", "sched_setaffinity", "clock_nanosleep",
                 "ioctl", "mmap", "mprotect"):
        assert call in allowed, call
    privileged = subprocess.run([analyze, "syscall-filter", "@privileged"], capture_output=True,
                                text=True, timeout=60, check=True).stdout.split()
    # The unit also denies @privileged: none of the calls the loop needs may be in it.
    for call in ("mlockall", "sched_setscheduler", "sched_setaffinity", "clock_nanosleep"):
        assert call not in privileged, call


def _copy_units(dest, replace_binaries=False):
    for name in UNITS:
        text = (SYSTEMD_DIR / name).read_text()
        if replace_binaries:
            # An executable that exists everywhere, to prove nothing else is wrong.
            true = shutil.which("true") or "/bin/true"
            for binary in sorted(BINARIES, key=len, reverse=True):
                text = text.replace(binary, true)
        (dest / name).write_text(text)


def _verify(cwd, name):
    proc = subprocess.run([analyze, "verify", f"./{name}"], cwd=cwd, capture_output=True,
                          text=True, timeout=120)
    lines = [l for l in (proc.stdout + proc.stderr).splitlines() if l.strip()]
    return proc.returncode, lines


@needs_analyze
def test_verify_only_complains_about_missing_binaries(tmp_path, unit_name):
    _copy_units(tmp_path)
    rc, lines = _verify(tmp_path, INSTANCE[unit_name])
    missing = [b for b in BINARIES if not Path(b).exists()]
    allowed = re.compile(r"Command (%s) is not executable: No such file or directory"
                         % "|".join(map(re.escape, missing))) if missing else None
    unexpected = [l for l in lines if not (allowed and allowed.search(l))]
    assert unexpected == [], unexpected
    if not missing:
        assert rc == 0


@needs_analyze
def test_verify_clean_with_binaries_present(tmp_path, unit_name):
    _copy_units(tmp_path, replace_binaries=True)
    rc, lines = _verify(tmp_path, INSTANCE[unit_name])
    assert (rc, lines) == (0, [])


@needs_analyze
def test_security_exposure_score(tmp_path, unit_name):
    _copy_units(tmp_path)
    name = INSTANCE[unit_name]
    proc = subprocess.run([analyze, "security", "--offline=true", f"./{name}"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    match = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", proc.stdout)
    assert match, proc.stdout + proc.stderr
    score = float(match.group(1))
    assert score <= MAX_EXPOSURE, proc.stdout
    # The deliberately kept exposures show up, and nothing breaks the service.
    assert "RestrictRealtime=" in proc.stdout


@pytest.mark.skipif(shutil.which("systemd-sysusers") is None, reason="systemd-sysusers missing")
def test_sysusers_creates_user_and_group(tmp_path):
    (tmp_path / "etc").mkdir()
    for name in ("passwd", "group", "shadow", "gshadow"):
        (tmp_path / "etc" / name).write_text("")
    (tmp_path / "etc" / "passwd").write_text("root:x:0:0:root:/root:/bin/sh\n")
    (tmp_path / "etc" / "group").write_text("root:x:0:\n")
    subprocess.run(["systemd-sysusers", f"--root={tmp_path}",
                    str(SYSTEMD_DIR / "piezo-rt.sysusers")],
                   check=True, capture_output=True, text=True, timeout=60)
    passwd = (tmp_path / "etc" / "passwd").read_text()
    group = (tmp_path / "etc" / "group").read_text()
    assert re.search(r"^piezo-rt:x:\d+:\d+:.*:/var/lib/piezo-rt:/usr/sbin/nologin$", passwd, re.M)
    assert re.search(r"^piezo-rt:x:\d+:", group, re.M)

    # The tmpfiles sample resolves the new group and creates its directories.
    if shutil.which("systemd-tmpfiles"):
        subprocess.run(["systemd-tmpfiles", f"--root={tmp_path}", "--create",
                        str(SYSTEMD_DIR / "piezo-rt.conf")],
                       check=True, capture_output=True, text=True, timeout=60)
        for d in ("etc/piezo-rt", "run/piezo-rt"):
            assert (tmp_path / d).is_dir(), d


def test_tmpfiles_sample_mentions_config_dir():
    lines = [l.split() for l in (SYSTEMD_DIR / "piezo-rt.conf").read_text().splitlines()
             if l.strip() and not l.lstrip().startswith("#")]
    assert ["d", "/etc/piezo-rt", "0750", "root", "piezo-rt", "-", "-"] in lines


def test_the_group_recipe_lets_members_in():
    """README: `usermod -aG piezo-rt` is enough: the rig's config names the group (the socket's group) and the
    service account (whose replies operators believe); /run/piezo-rt is one the daemon accepts."""
    from piezo_rt import config as C
    cfg = C.load(SYSTEMD_DIR.parent / "hil" / "rig.yaml")
    assert cfg.daemon.allowed_groups[:1] == ("piezo-rt",)
    assert "piezo-rt" in cfg.daemon.allowed_users
    assert cfg.daemon.socket_path == "/run/piezo-rt/control.sock"
    lines = [l.split() for l in (SYSTEMD_DIR / "piezo-rt.conf").read_text().splitlines()
             if l.strip() and not l.lstrip().startswith("#")]
    run = [l for l in lines if l[1] == "/run/piezo-rt"]
    assert run == [["d", "/run/piezo-rt", "0750", "piezo-rt", "piezo-rt", "-", "-"]]   # not group-writable
    for name in UNITS:
        unit = parse_unit(SYSTEMD_DIR / name)
        assert svc(unit, "RuntimeDirectoryMode") == ["0750"] and svc(unit, "Group") == ["piezo-rt"]


def test_a_trip_or_a_bad_config_is_not_restarted_a_crash_is(unit):
    """Exit 2 (config) and 4 (trip, latched until `piezo-rt clear`) stay down; a crash restarts within the limits."""
    codes = " ".join(svc(unit, "RestartPreventExitStatus")).split()
    assert {"2", "4"} <= set(codes) and not {"0", "1", "3"} & set(codes), codes
    assert svc(unit, "Restart") == ["on-failure"]
    assert unit.get(("Unit", "StartLimitBurst")) == ["5"] and unit.get(("Unit", "StartLimitIntervalSec")) == ["120"]
    # the machine-wide lock and latch directory is writable inside ProtectSystem=strict
    assert "-/run/lock/piezo-rt" in svc(unit, "ReadWritePaths")


def test_tmpfiles_makes_the_system_lock_directory_roots_and_sticky():
    from piezo_rt import paths
    lines = [l.split() for l in (SYSTEMD_DIR / "piezo-rt.conf").read_text().splitlines()
             if l.strip() and not l.lstrip().startswith("#")]
    assert ["d", paths.SYSTEM_DIR, "1777", "root", "root", "-", "-"] in lines
