"""The loop inside the unit's sandbox, emulated without systemd (this machine has no systemd as
PID 1): the settings of the rendered ains.service that decide whether the program can run at all.

Emulated from the unit: an unprivileged user with only the groups it needs, ambient and bounding
capabilities CAP_SYS_NICE + CAP_IPC_LOCK, NoNewPrivileges, MemoryDenyWriteExecute (the kernel's
PR_SET_MDWE, same refusal of W+X mappings as systemd's seccomp rule), UMask, ProtectSystem=strict
(every mount read-only but /proc, /sys, /dev), PrivateTmp, InaccessiblePaths=/dev/shm,
ProtectHome= with BindReadOnlyPaths=, WorkingDirectory, Environment. Not emulated: the system call
filter, RestrictAddressFamilies, the device ACL and the Protect{Kernel*,Clock,Proc} options (their
effect is checked by systemd-analyze only). With [realtime] sched_priority and mlockall on, the
test reads back SCHED_FIFO, the locked memory, the uid and the capabilities of the running loop.
"""
from __future__ import annotations

import ctypes
import grp
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path, PurePosixPath

import cv2
import pytest

from firmware import install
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
import ctypes, os, sys
spec = {"umask": int(sys.argv[1], 8), "workdir": sys.argv[2]}
os.umask(spec["umask"])
libc = ctypes.CDLL(None, use_errno=True)
if libc.prctl(65, 1, 0, 0, 0) != 0:          # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN
    sys.exit("exec: PR_SET_MDWE: " + os.strerror(ctypes.get_errno()))
os.chdir(spec["workdir"])
os.execv(sys.argv[3], sys.argv[3:])
'''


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
    os.geteuid() != 0 or not all(shutil.which(c) for c in ("unshare", "setpriv", "mount"))
    or not _can(["unshare", "-m", "--propagation", "private", "true"]) or not _mdwe_supported(),
    reason="needs root, unshare/setpriv/mount, mount namespaces and PR_SET_MDWE (Linux >= 6.3)")


def test_loop_runs_in_the_units_sandbox(tmp_path: Path) -> None:
    from tests.hil_sim.mcu_runner import HostMcu, build
    build("host")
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
    with HostMcu(tmp_path / "mcu", clock="realtime", plant=False) as mcu:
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
                   python, str(tmp_path / "exec.py"), unit["UMask"][0], workdir, python, *args]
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
            time.sleep(1.0)
            assert len([t for t in listener.times("WATCHDOG=1") if t > t_ready]) >= 2
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=15)
            listener.close()
    assert "sandbox: ready" in out, err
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
