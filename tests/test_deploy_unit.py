"""The shipped systemd unit, as install renders it, against the real systemd-analyze."""
from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path, PurePosixPath

import pytest

from firmware import install

# The exposure score systemd-analyze gives the unit (0 = locked down, 10 = unprotected); "OK" is
# below 4.5 in systemd 252. We hold it to 3.0: the unit measures 2.2 and a regression shows here.
EXPOSURE_MAX = 3.0

ANALYZE = shutil.which("systemd-analyze")
pytestmark = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed (apt-get install systemd)")


@pytest.fixture
def rendered(tmp_path: Path) -> Path:
    """The unit as install writes it: ExecStart is this checkout's venv python, which exists."""
    t = install.Target(root=Path("/"), user="ains", config_dir=PurePosixPath("/etc/ains"))
    path = tmp_path / "ains.service"
    path.write_text(install.checkout_unit(t))
    return path


def _analyze(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([ANALYZE, *args], capture_output=True, text=True, timeout=60)


def test_verify_passes(rendered: Path) -> None:
    proc = _analyze("verify", str(rendered))
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == "", proc.stderr   # no warnings either


def test_verify_catches_a_broken_unit(rendered: Path) -> None:
    """The check above can fail: a unit with a missing ExecStart binary or a bad key is rejected."""
    bad = rendered.with_name("bad.service")
    bad.write_text(rendered.read_text().replace(str(install._venv_python()), "/nonexistent/python"))
    proc = _analyze("verify", str(bad))
    assert proc.returncode != 0 and "/nonexistent/python" in proc.stderr


def test_security_exposure_below_threshold(rendered: Path, record_property) -> None:
    proc = _analyze("security", "--offline=true", "--no-pager", str(rendered))
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+) (\w+)", proc.stdout)
    assert m, proc.stdout + proc.stderr
    score = float(m.group(1))
    record_property("systemd_security_exposure", score)
    print(f"systemd-analyze security exposure: {score} {m.group(2)}")
    assert score <= EXPOSURE_MAX, proc.stdout
    # and systemd's own threshold gate agrees
    assert _analyze("security", "--offline=true", f"--threshold={int(EXPOSURE_MAX * 10)}",
                    "--no-pager", str(rendered)).returncode == 0


def _settings(path: Path) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        if line and not line.startswith(("#", "[")):
            key, _, value = line.partition("=")
            out.setdefault(key, []).append(value)
    return out


def test_unit_keeps_what_the_program_needs(rendered: Path) -> None:
    s = _settings(rendered)
    assert s["Type"] == ["notify"] and s["Restart"] == ["always"]
    assert s["WatchdogSec"] and s["StartLimitBurst"] and s["StartLimitIntervalSec"]
    assert s["ExecStart"] == [f"{install._venv_python()} -m firmware --overlay /etc/ains/config.toml"]
    assert s["User"] == ["ains"] and "Group" not in s
    assert set(s["AmbientCapabilities"][0].split()) == {"CAP_SYS_NICE", "CAP_IPC_LOCK"}
    assert set(s["RestrictAddressFamilies"][0].split()) == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_CAN"}
    # SCHED_FIFO, device nodes and host capabilities must stay reachable
    assert "RestrictRealtime" not in s and "PrivateDevices" not in s and "PrivateUsers" not in s
    allowed = " ".join(s["DeviceAllow"])
    for dev in ("char-ttyAMA", "char-ttyUSB", "char-ttyACM", "char-video4linux"):
        assert dev in allowed


def test_template_is_rendered_only_where_meant(tmp_path: Path) -> None:
    """Rendering changes the path/user lines and nothing else."""
    text = install.render_unit(install.TEMPLATE.read_text(), python=PurePosixPath("/srv/a/.venv/bin/python"),
                               workdir=PurePosixPath("/srv/a"), user="robot",
                               overlay=PurePosixPath("/etc/robot/config.toml"), source=install.TEMPLATE)
    assert text.startswith(install.MARKER)
    assert "ExecStart=/srv/a/.venv/bin/python -m firmware --overlay /etc/robot/config.toml" in text
    assert "User=robot\n" in text and "ReadWritePaths=/etc/robot\n" in text
    assert "\nProtectHome=yes\n" in text and not re.search(r"^BindReadOnlyPaths=", text, re.M)
    changed = set(text.splitlines()[1:]) ^ set(install.TEMPLATE.read_text().splitlines())
    assert {line.partition("=")[0] for line in changed} == {
        "ExecStart", "WorkingDirectory", "User", "ReadWritePaths", "Documentation"}


def test_checkout_under_home_is_bound_back_read_only(tmp_path: Path) -> None:
    text = install.render_unit(install.TEMPLATE.read_text(), python=PurePosixPath("/home/pi/ains/.venv/bin/python"),
                               workdir=PurePosixPath("/home/pi/ains"), user="ains",
                               overlay=PurePosixPath("/etc/ains/config.toml"), source=install.TEMPLATE)
    assert "ProtectHome=tmpfs\nBindReadOnlyPaths=/home/pi/ains\n" in text
    path = tmp_path / "ains.service"
    path.write_text(text.replace("/home/pi/ains/.venv/bin/python", str(install._venv_python()), 1))
    assert _analyze("verify", str(path)).returncode == 0


def test_checkout_under_tmp_survives_private_tmp() -> None:
    """PrivateTmp= hides /tmp from the service: a checkout there is bound back like a home one."""
    text = install.render_unit(install.TEMPLATE.read_text(), python=PurePosixPath("/tmp/ci/.venv/bin/python"),
                               workdir=PurePosixPath("/tmp/ci"), user="ains",
                               overlay=PurePosixPath("/etc/ains/config.toml"), source=install.TEMPLATE)
    assert "\nPrivateTmp=yes\n" in text
    assert "ProtectHome=tmpfs\nBindReadOnlyPaths=/tmp/ci\n" in text


def test_interpreter_under_root_is_bound_back_too() -> None:
    """A venv made from a pyenv python in /root loads its libraries from there."""
    text = install.render_unit(install.TEMPLATE.read_text(), python=PurePosixPath("/opt/ains/.venv/bin/python"),
                               workdir=PurePosixPath("/opt/ains"), user="ains",
                               overlay=PurePosixPath("/etc/ains/config.toml"), source=install.TEMPLATE,
                               base_prefix=PurePosixPath("/root/.pyenv/versions/3.11.7"))
    assert "ProtectHome=tmpfs\nBindReadOnlyPaths=/root/.pyenv/versions/3.11.7\n" in text
    plain = install.render_unit(install.TEMPLATE.read_text(), python=PurePosixPath("/opt/ains/.venv/bin/python"),
                                workdir=PurePosixPath("/opt/ains"), user="ains",
                                overlay=PurePosixPath("/etc/ains/config.toml"), source=install.TEMPLATE,
                                base_prefix=PurePosixPath("/usr"))
    assert "\nProtectHome=yes\n" in plain and not re.search(r"^BindReadOnlyPaths=", plain, re.M)
