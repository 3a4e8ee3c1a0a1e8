"""`python -m firmware install|uninstall` into a scratch root, through the real command line."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from firmware import install
from firmware.config import load_config

ROOT = Path(__file__).resolve().parent.parent
needs_root = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("useradd") is None,
                                reason="useradd --root needs root and the passwd package")
# Files shadow-utils leaves next to the databases it edits (backups and a lock): not ours to remove.
SHADOW_LEFTOVERS = re.compile(r"etc/(\.pwd\.lock|(passwd|group|shadow|gshadow)-)$")


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "firmware", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)


def snapshot(root: Path) -> dict[str, tuple]:
    """Every path under root with its kind, mode, owner, mtime and content."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if SHADOW_LEFTOVERS.search(rel):
            continue
        st = p.lstat()
        body = p.read_bytes() if p.is_file() else None
        out[rel] = (st.st_mode, st.st_uid, st.st_gid, st.st_mtime_ns, body)
    return out


@pytest.fixture
def sysroot(tmp_path: Path) -> Path:
    """A scratch root holding copies of this machine's user and group databases."""
    root = tmp_path / "root"
    (root / "etc").mkdir(parents=True)
    for name in ("passwd", "group", "shadow", "gshadow"):
        if Path("/etc", name).exists():
            shutil.copy2(Path("/etc", name), root / "etc" / name)
    return root


def test_dry_run_lists_every_action_and_touches_nothing(sysroot: Path) -> None:
    before = snapshot(sysroot)
    proc = run("install", "--root", str(sysroot), "--dry-run")
    assert proc.returncode == 0, proc.stderr
    would = [line for line in proc.stdout.splitlines() if line.startswith("install: would")]
    text = "\n".join(would)
    assert len(would) == 4, proc.stdout
    assert "user ains: create (useradd --root" in text and "--system" in text
    assert f"{sysroot}/etc/ains: create directory" in text
    assert f"{sysroot}/etc/ains/config.toml: write overlay" in text
    assert f"{sysroot}/etc/systemd/system/ains.service: write" in text
    assert "python -m firmware check --overlay /etc/ains/config.toml" in proc.stdout
    assert "systemctl enable --now ains" in proc.stdout
    assert snapshot(sysroot) == before


def test_uninstall_dry_run_touches_nothing(sysroot: Path) -> None:
    run("install", "--root", str(sysroot))
    before = snapshot(sysroot)
    proc = run("uninstall", "--root", str(sysroot), "--purge", "--dry-run")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.count("uninstall: would") >= 3, proc.stdout
    assert snapshot(sysroot) == before


@needs_root
def test_install_is_idempotent_and_uninstall_reverses_it(sysroot: Path) -> None:
    original = snapshot(sysroot)
    proc = run("install", "--root", str(sysroot))
    assert proc.returncode == 0, proc.stderr

    unit = sysroot / "etc/systemd/system/ains.service"
    overlay = sysroot / "etc/ains/config.toml"
    assert unit.read_text().startswith(install.MARKER)
    assert f"ExecStart={install._venv_python()} -m firmware --overlay /etc/ains/config.toml" in unit.read_text()
    passwd = {r[0]: r for r in install._read_db(sysroot / "etc/passwd")}
    assert passwd["ains"][4] == install.GECOS and passwd["ains"][6] == "/usr/sbin/nologin"
    assert int(passwd["ains"][2]) < 1000   # a system user
    groups = {r[0]: r for r in install._read_db(sysroot / "etc/group")}
    for g in install.GROUPS:
        if g in groups:
            assert "ains" in groups[g][3].split(","), g
    gid = int(groups["ains"][2])
    assert overlay.stat().st_gid == gid and overlay.stat().st_mode & 0o777 == 0o664

    # the overlay is valid for load_config, and so is every commented key once uncommented
    cfg = load_config(overlay=overlay)
    assert cfg.sources[-1] == str(overlay)
    defaults = load_config()
    opened = overlay.with_name("uncommented.toml")
    opened.write_text(re.sub(r"^# (\w+ = )", r"\1", overlay.read_text(), flags=re.M))
    assert opened.read_text().count("\n[") == len(install.OPERATOR_KEYS)
    assert load_config(overlay=opened).camera == defaults.camera
    opened.unlink()
    for section, keys in install.OPERATOR_KEYS.items():
        for key in keys:
            assert re.search(rf"^# {key} = ", overlay.read_text(), re.M), f"[{section}] {key}"

    # a second install changes nothing
    after_first = snapshot(sysroot)
    proc = run("install", "--root", str(sysroot))
    assert proc.returncode == 0, proc.stderr
    assert "install: nothing to change" in proc.stdout and "install: doing" not in proc.stdout
    assert snapshot(sysroot) == after_first

    # uninstall keeps the operator's overlay; --purge takes the tree back to where it started
    proc = run("uninstall", "--root", str(sysroot))
    assert proc.returncode == 0, proc.stderr
    assert not unit.exists() and overlay.exists()
    assert "ains" not in {r[0] for r in install._read_db(sysroot / "etc/passwd")}
    assert "ains" not in {r[0] for r in install._read_db(sysroot / "etc/group")}
    proc = run("uninstall", "--root", str(sysroot), "--purge")
    assert proc.returncode == 0, proc.stderr
    now = snapshot(sysroot)
    assert set(now) == set(original)
    for name in ("etc/passwd", "etc/group", "etc/shadow", "etc/gshadow"):
        if name in original:
            assert now[name][4] == original[name][4], name


def test_existing_overlay_is_never_overwritten(tmp_path: Path) -> None:
    root = tmp_path / "root"
    overlay = root / "etc/ains/config.toml"
    overlay.parent.mkdir(parents=True)
    overlay.write_text('[link]\nport = "/dev/ttyUSB0"\n')
    proc = run("install", "--root", str(root))
    assert proc.returncode == 0, proc.stderr
    assert "kept (an overlay exists" in proc.stdout
    assert overlay.read_text() == '[link]\nport = "/dev/ttyUSB0"\n'
    # no /etc/passwd in this root: the user step is reported as skipped, the rest is done
    assert "user ains: skipped" in proc.stdout
    assert (root / "etc/systemd/system/ains.service").exists()
    proc = run("uninstall", "--root", str(root), "--purge")
    assert proc.returncode == 0 and not overlay.exists()


def test_uninstall_leaves_a_unit_it_did_not_write(tmp_path: Path) -> None:
    unit = tmp_path / "etc/systemd/system/ains.service"
    unit.parent.mkdir(parents=True)
    unit.write_text("[Service]\nExecStart=/bin/true\n")
    proc = run("uninstall", "--root", str(tmp_path))
    assert proc.returncode == 0 and "left (not written by install)" in proc.stdout
    assert unit.exists()


def test_checkout_inside_root_is_addressed_as_the_target_sees_it(tmp_path: Path) -> None:
    t = install.Target(root=tmp_path, user="ains", config_dir=install.PurePosixPath("/etc/ains"))
    assert str(t.as_target(tmp_path / "opt/ains")) == "/opt/ains"
    assert str(t.as_target(Path("/srv/x"))) == "/srv/x"


@pytest.mark.parametrize("args, named", [
    (["--root", "/nonexistent/root"], "--root /nonexistent/root"),
    (["--user", "Bad User"], "--user 'Bad User'"),
    (["--config-dir", "etc/ains"], "--config-dir etc/ains"),
])
def test_bad_arguments_get_one_line(args: list[str], named: str) -> None:
    proc = run("install", *args, "--dry-run")
    assert proc.returncode != 0
    assert named in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_unwritable_root_names_the_file(tmp_path: Path) -> None:
    root = tmp_path / "ro"
    (root / "etc").mkdir(parents=True)
    (root / "etc/systemd").write_text("a file where a directory should be")
    proc = run("install", "--root", str(root))
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "etc/systemd/system/ains.service: cannot write" in proc.stderr


def _purge_steps(root: Path) -> dict[str, install.Step]:
    t = install.Target(root=root, user="ains", config_dir=install.PurePosixPath("/etc/ains"))
    return {s.what.split(":")[0]: s for s in install.plan_uninstall(t, purge=True) if s.run}


def test_purge_errors_are_one_line_install_errors(tmp_path: Path, monkeypatch) -> None:
    # main() prints an InstallError as one line (exit 1); a bare OSError was a traceback
    root = tmp_path / "root"
    cfg_dir, state = root / "etc/ains", root / "var/lib/ains"
    cfg_dir.mkdir(parents=True)
    (state / "log").mkdir(parents=True)
    steps = _purge_steps(root)
    (cfg_dir / "notes.txt").write_text("appeared after planning")     # the directory is not empty
    with pytest.raises(install.InstallError, match=r"etc/ains: cannot remove directory: "):
        steps[str(cfg_dir)].run()

    def busy(path, *a, **k):
        raise OSError(16, "Device or resource busy", str(path))        # e.g. a mount point
    monkeypatch.setattr(install.shutil, "rmtree", busy)
    with pytest.raises(install.InstallError, match=r"var/lib/ains: cannot remove: Device or resource busy"):
        steps[str(state)].run()
