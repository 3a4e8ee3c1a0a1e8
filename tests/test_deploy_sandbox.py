"""The loop inside the unit's sandbox, emulated without systemd (this machine has no systemd as
PID 1): the settings of the rendered ains.service that decide whether the program can run at all.

Emulated from the unit: an unprivileged user with only the groups it needs, ambient and bounding
capabilities CAP_SYS_NICE + CAP_IPC_LOCK, NoNewPrivileges, MemoryDenyWriteExecute (the kernel's
PR_SET_MDWE, same refusal of W+X mappings as systemd's seccomp rule), UMask, ProtectSystem=strict
(every mount read-only but /proc, /sys, /dev), PrivateTmp, InaccessiblePaths=/dev/shm,
ProtectHome= with BindReadOnlyPaths=, WorkingDirectory, Environment, and SystemCallFilter= +
SystemCallErrorNumber= + RestrictAddressFamilies= as a seccomp filter built with libseccomp (the
library systemd uses) from the groups `systemd-analyze syscall-filter` lists. Not emulated: the
device ACL, RestrictNamespaces=, LockPersonality= and the Protect{Kernel*,Clock,Proc} options
(checked by systemd-analyze only). With [realtime] sched_priority and mlockall on, the
test reads back SCHED_FIFO, the locked memory, the uid and the capabilities of the running loop.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import errno
import grp
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
from pathlib import Path, PurePosixPath

import cv2
import pytest

from firmware import install
from tests.support import wait_until
from tests.synth_frames import line_frame
from tests.test_deploy_notify_loop import NotifyListener

ROOT = Path(__file__).resolve().parent.parent
UID = 64_123                       # no such user: nothing on this machine is owned by it
CAP_IPC_LOCK, CAP_SYS_NICE = 14, 23

SANDBOX = r'''
import json, os, subprocess, sys
spec = json.loads(sys.argv[1])
def mount(*args):
    subprocess.run(["mount", *args], check=True, pass_fds=list(held.values()))
# hold the paths to bind back before anything covers them
held = {p: os.open(p, os.O_RDONLY | os.O_DIRECTORY) for p in spec["bind_ro"]}
# ProtectSystem=strict
for mp in sorted({line.split()[4] for line in open("/proc/self/mountinfo")}, key=len):
    if not mp.startswith(("/proc", "/sys", "/dev")):
        mount("-o", "remount,bind,ro", mp)
# PrivateTmp=yes
for d in ("/tmp", "/var/tmp"):
    mount("-t", "tmpfs", "-o", "mode=1777,nosuid,nodev", "tmpfs", d)
# InaccessiblePaths=-/dev/shm
mount("-t", "tmpfs", "-o", "ro,mode=000", "tmpfs", "/dev/shm")
# ProtectHome=tmpfs (or yes) + BindReadOnlyPaths=
homes = [h for h in ("/home", "/root", "/run/user") if os.path.isdir(h)]
for h in homes:
    mount("-t", "tmpfs", "-o", "mode=0755", "tmpfs", h)
for path, fd in held.items():
    os.makedirs(path, exist_ok=True)
    # -c: no realpath() of the magic link, which would name the covered path, not the held one
    mount("-c", "--bind", "/proc/%d/fd/%d" % (os.getpid(), fd), path)
    mount("-o", "remount,bind,ro", path)
for h in homes:
    mount("-o", "remount,ro", h)
# the sandbox holds: the checkout is read-only, /dev/shm is gone
try:
    open(os.path.join(spec["workdir"], ".sandbox-probe"), "w")
    sys.exit("sandbox: the checkout is writable")
except OSError as exc:
    assert exc.errno == 30, exc
assert not os.access("/dev/shm", os.W_OK | os.X_OK)
print("sandbox: ready", flush=True)
os.execvp(spec["argv"][0], spec["argv"])
'''

EXEC = r'''
import ctypes, json, os, sys
spec = json.load(open(sys.argv[1]))
os.umask(int(spec["umask"], 8))
os.chdir(spec["workdir"])
libc = ctypes.CDLL(None, use_errno=True)
if libc.prctl(65, 1, 0, 0, 0) != 0:          # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN
    sys.exit("exec: PR_SET_MDWE: " + os.strerror(ctypes.get_errno()))
# SystemCallFilter= / SystemCallErrorNumber= / RestrictAddressFamilies= (needs no_new_privs: set)
sc = ctypes.CDLL("libseccomp.so.2")
sc.seccomp_init.restype = ctypes.c_void_p
class Cmp(ctypes.Structure):
    _fields_ = [("arg", ctypes.c_uint), ("op", ctypes.c_int), ("a", ctypes.c_uint64), ("b", ctypes.c_uint64)]
ALLOW, ERRNO = 0x7FFF0000, 0x00050000
ctx = ctypes.c_void_p(sc.seccomp_init(ERRNO | spec["errno"]))
socket_nr = sc.seccomp_syscall_resolve_name(b"socket")
for name in spec["allow"]:
    nr = sc.seccomp_syscall_resolve_name(name.encode())
    if nr < 0 or nr == socket_nr:
        continue                             # not on this architecture / handled below
    rc = sc.seccomp_rule_add_array(ctx, ALLOW, nr, 0, None)
    if rc != 0:
        sys.exit("exec: seccomp_rule_add %s: %d" % (name, rc))
if "socket" in spec["allow"]:
    for fam in spec["families"]:
        cmp = Cmp(0, 4, fam, 0)              # arg0 == family (SCMP_CMP_EQ)
        if sc.seccomp_rule_add_array(ctx, ALLOW, socket_nr, 1, ctypes.byref(cmp)) != 0:
            sys.exit("exec: seccomp socket rule failed")
if sc.seccomp_load(ctx) != 0:
    sys.exit("exec: seccomp_load failed")
import socket
try:                                         # the filter holds: netlink is not on the list
    socket.socket(socket.AF_NETLINK, socket.SOCK_RAW)
    sys.exit("exec: AF_NETLINK socket allowed")
except PermissionError:
    print("exec: seccomp filter loaded (%d syscalls)" % len(spec["allow"]), flush=True)
os.execv(spec["argv"][0], spec["argv"])
'''


def syscall_groups() -> dict[str, list[str]]:
    """Every `@group` of `systemd-analyze syscall-filter` with its members (syscalls or groups)."""
    out = subprocess.run(["systemd-analyze", "syscall-filter", "--no-pager"], capture_output=True,
                         text=True, timeout=30).stdout
    groups: dict[str, list[str]] = {}
    current = None
    for line in out.splitlines():
        if line.startswith("@"):
            current = groups.setdefault(line.split()[0], [])
        elif current is not None and line.strip() and not line.strip().startswith("#"):
            current.append(line.strip())
    return groups


def expand(names: list[str], groups: dict[str, list[str]]) -> set[str]:
    out: set[str] = set()
    for n in names:
        out |= expand(groups[n], groups) if n.startswith("@") else {n}
    return out


def seccomp_spec(unit: dict[str, list[str]]) -> tuple[list[str], list[int], int]:
    """The unit's filter as systemd builds it: the allow-list, minus every ~ deny-list after it."""
    groups = syscall_groups()
    allow: set[str] = set()
    for entry in unit["SystemCallFilter"]:
        if entry.startswith("~"):
            allow -= expand(entry[1:].split(), groups)
        else:
            allow |= expand(entry.split(), groups)
    families = [getattr(socket, f) for f in unit["RestrictAddressFamilies"][0].split()]
    return sorted(allow), families, getattr(errno, unit["SystemCallErrorNumber"][0])


def _settings(text: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        if line and not line.startswith(("#", "[")):
            key, _, value = line.partition("=")
            out.setdefault(key, []).append(value)
    return out


def _can(cmd: list[str]) -> bool:
    try:
        return subprocess.run(cmd, capture_output=True, timeout=10).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def _mdwe_supported() -> bool:
    libc = ctypes.CDLL(None, use_errno=True)
    return libc.prctl(66, 0, 0, 0, 0) >= 0      # PR_GET_MDWE: Linux >= 6.3


pytestmark = pytest.mark.skipif(
    os.geteuid() != 0 or not all(shutil.which(c) for c in ("unshare", "setpriv", "mount", "systemd-analyze"))
    or ctypes.util.find_library("seccomp") is None
    or not _can(["unshare", "-m", "--propagation", "private", "true"]) or not _mdwe_supported(),
    reason="needs root, unshare/setpriv/mount, mount namespaces and PR_SET_MDWE (Linux >= 6.3)")


def test_loop_runs_in_the_units_sandbox(tmp_path: Path, host_binary: Path) -> None:
    from tests.hil_sim.mcu_runner import HostMcu
    unit = _settings(install.checkout_unit(
        install.Target(root=Path("/"), user="ains", config_dir=PurePosixPath("/etc/ains"))))
    # the settings emulated here are the unit's own
    assert unit["ProtectSystem"] == ["strict"] and unit["PrivateTmp"] == ["yes"]
    assert unit["NoNewPrivileges"] == ["yes"] and unit["MemoryDenyWriteExecute"] == ["yes"]
    assert unit["InaccessiblePaths"] == ["-/dev/shm"] and unit["ProtectHome"][0] in ("yes", "tmpfs")
    caps = set(unit["AmbientCapabilities"][0].split())
    assert caps == set(unit["CapabilityBoundingSet"][0].split()) == {"CAP_SYS_NICE", "CAP_IPC_LOCK"}
    python, *args = unit["ExecStart"][0].split()
    workdir = unit["WorkingDirectory"][0]
    env = dict(kv.split("=", 1) for kv in unit["Environment"][0].split())
    binds = unit.get("BindReadOnlyPaths", [""])[0].split()

    os.chmod(tmp_path, 0o755)
    frames = tmp_path / "frames"
    frames.mkdir(mode=0o755)
    for i in range(4):
        cv2.imwrite(str(frames / f"f{i}.png"), line_frame(offset=8 * i).frame)
    groups = [grp.getgrnam(g).gr_gid for g in install.GROUPS if _has_group(g)]
    with HostMcu(tmp_path / "mcu", clock="realtime", plant=False, binary=host_binary) as mcu:
        # the port as on the vehicle: root:dialout 0660, reachable through the dialout group only
        dialout = grp.getgrnam("dialout").gr_gid
        os.chown(mcu.uart_slave, 0, dialout)
        os.chmod(mcu.uart_slave, 0o660)
        os.chmod(tmp_path / "mcu", 0o755)
        listener = NotifyListener(str(tmp_path / "notify"))
        os.chmod(listener.path, 0o666)          # as /run/systemd/notify is for every service
        overlay = tmp_path / "overlay.toml"
        overlay.write_text(f'[camera]\nbackend = "replay"\nreplay_path = "{frames}"\n'
                           f'[link]\nport = "{mcu.link_path}"\n[loop]\nstatus_period_s = 0.5\n'
                           f'[realtime]\nsched_priority = 10\nmlockall = true\n')
        (tmp_path / "sandbox.py").write_text(SANDBOX)
        (tmp_path / "exec.py").write_text(EXEC)
        args = [a if a != "/etc/ains/config.toml" else str(overlay) for a in args]
        service = ["setpriv", f"--reuid={UID}", f"--regid={UID}",
                   "--groups=" + ",".join(map(str, groups)),
                   "--inh-caps=-all,+sys_nice,+ipc_lock", "--ambient-caps=+sys_nice,+ipc_lock",
                   "--bounding-set=-all,+sys_nice,+ipc_lock", "--no-new-privs", "--",
                   "env", "-i", "PATH=/usr/bin:/bin", f"NOTIFY_SOCKET={listener.path}",
                   "WATCHDOG_USEC=1000000", *(f"{k}={v}" for k, v in env.items()),
                   python, str(tmp_path / "exec.py"), str(tmp_path / "exec.json")]
        allow, families, err = seccomp_spec(unit)
        assert "sched_setscheduler" in allow and "mlockall" in allow and "mount" not in allow
        (tmp_path / "exec.json").write_text(json.dumps({
            "umask": unit["UMask"][0], "workdir": workdir, "allow": allow, "families": families,
            "errno": err, "argv": [python, *args]}))
        spec = {"bind_ro": binds + [str(tmp_path)], "workdir": workdir, "argv": service}
        proc = subprocess.Popen(["unshare", "-m", "--propagation", "private", sys.executable,
                                 str(tmp_path / "sandbox.py"), json.dumps(spec)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            t_ready = listener.first("READY=1", 20.0)
            if t_ready is None:
                proc.kill()
                out, err = proc.communicate(timeout=10)
                pytest.fail(f"no READY=1 in the sandbox (exit {proc.returncode}):\n{out}\n{err[-3000:]}")
            status = _status(proc.pid)     # unshare and setpriv exec: the pid is the loop's
            assert status["Uid"].split()[:2] == [str(UID)] * 2
            assert status["NoNewPrivs"] == "1"
            want = (1 << CAP_SYS_NICE) | (1 << CAP_IPC_LOCK)
            assert int(status["CapEff"], 16) == want and int(status["CapBnd"], 16) == want
            assert set(int(g) for g in status["Groups"].split()) == set(groups)
            assert os.sched_getscheduler(proc.pid) == os.SCHED_FIFO      # CAP_SYS_NICE did it
            assert os.sched_getparam(proc.pid).sched_priority == 10
            assert int(status["VmLck"].split()[0]) > 0                   # mlockall: CAP_IPC_LOCK
            wait_until(lambda: len([t for t in listener.times("WATCHDOG=1") if t > t_ready]) >= 2, 10.0,
                       "two WATCHDOG=1 pings after READY=1 from the sandboxed loop")
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=15)
            listener.close()
    assert "sandbox: ready" in out and "exec: seccomp filter loaded" in out, out + err
    assert proc.returncode == 0, err[-3000:]
    assert "Traceback" not in err and "realtime:" not in err, err[-3000:]
    assert "ReadOnly" not in err and "Permission denied" not in err, err[-3000:]


def _has_group(name: str) -> bool:
    try:
        grp.getgrnam(name)
        return True
    except KeyError:
        return False


def _status(pid: int) -> dict[str, str]:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        out[key] = value.strip()
    return out
