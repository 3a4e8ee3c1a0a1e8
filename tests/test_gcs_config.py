"""Bad [gcs] input gives one clear line naming the key, URL or file; good input works."""
from __future__ import annotations

import hashlib
import socket

import pytest

from firmware.config import ConfigError, load_config
from firmware.gcs import GcsError, GcsLink, load_key
from tests.test_gcs_support import VehicleDouble, gcs_config

pytestmark = pytest.mark.timeout(30)


def one_line(exc: BaseException) -> str:
    text = str(exc)
    assert "\n" not in text and "Traceback" not in text
    return text


@pytest.mark.parametrize("url", ["udpin:127.0.0.1", "udpin:localhost:notaport", "udpout::14550",
                                 "http://example.com", "14550", "udpin:127.0.0.1:99999"])
def test_bad_url_is_named(tmp_path, url):
    cfg, _ = gcs_config(tmp_path, url=url)
    with pytest.raises(GcsError) as err:
        GcsLink(cfg, VehicleDouble()).start()
    text = one_line(err.value)
    assert "[gcs] url" in text and repr(url) in text


def test_unopenable_endpoints_are_named(tmp_path):
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        cfg, _ = gcs_config(tmp_path, url=f"udpin:127.0.0.1:{busy.getsockname()[1]}")   # in use
        with pytest.raises(GcsError) as err:
            GcsLink(cfg, VehicleDouble()).start()
        assert "cannot open" in one_line(err.value) and str(busy.getsockname()[1]) in str(err.value)
        cfg, _ = gcs_config(tmp_path, url="udpin:192.0.2.1:14550")   # not an address of ours
        with pytest.raises(GcsError) as err:
            GcsLink(cfg, VehicleDouble()).start()
        assert "cannot open" in one_line(err.value) and "192.0.2.1" in str(err.value)
        cfg, _ = gcs_config(tmp_path, url="/dev/ttyNOSUCH0")
        with pytest.raises(GcsError) as err:
            GcsLink(cfg, VehicleDouble()).start()
        assert "/dev/ttyNOSUCH0" in one_line(err.value)
    finally:
        busy.close()


def test_key_files(tmp_path):
    key = hashlib.sha256(b"correct horse").digest()
    raw = tmp_path / "raw.key"
    raw.write_bytes(key)
    hexf = tmp_path / "hex.key"
    hexf.write_text(key.hex() + "\n")
    assert load_key(raw) == key and load_key(hexf) == key
    bad = {
        "missing.key": None,
        "short.key": b"0123456789abcdef",
        "nothex.key": b"z" * 64,
        "zero.key": bytes(32),
    }
    for name, content in bad.items():
        path = tmp_path / name
        if content is not None:
            path.write_bytes(content)
        with pytest.raises(GcsError) as err:
            load_key(path)
        assert "[gcs] key_file" in one_line(err.value) and name in str(err.value)
    cfg, _ = gcs_config(tmp_path, key_file=str(tmp_path / "short.key"))
    with pytest.raises(GcsError, match="short.key"):
        GcsLink(cfg, VehicleDouble())


@pytest.mark.parametrize("key,value,needle", [
    ("failsafe_action", "land", "[gcs] failsafe_action"),
    ("timeout_s", 0.0, "[gcs] timeout_s"),
    ("system_id", 0, "[gcs] system_id"),
    ("no_such_key", 1, "[gcs] no_such_key"),
])
def test_config_loader_checks_the_gcs_section(tmp_path, key, value, needle):
    with pytest.raises(ConfigError) as err:
        gcs_config(tmp_path, **{key: value})
    assert needle in one_line(err.value)


def test_defaults_are_valid():
    g = load_config().gcs
    assert not g.enabled and g.timeout_s == 1.5 and g.failsafe_action == "hold" and g.key_file == ""


def test_disabled_link_opens_nothing(tmp_path):
    cfg, _ = gcs_config(tmp_path, enabled=False)
    link = GcsLink(cfg, VehicleDouble()).start()
    assert not link.alive and link.local_address is None
    link.stop()
    link.stop()                                   # safe twice


def run_check(*args: str):
    import subprocess
    import sys
    from pathlib import Path
    repo = Path(__file__).resolve().parents[1]
    return subprocess.run([sys.executable, "-m", "firmware.gcs", *args], cwd=repo,
                          capture_output=True, text=True, timeout=30)


def test_check_command_one_line_for_bad_input(tmp_path):
    short = tmp_path / "short.key"
    short.write_bytes(b"abc")
    _, overlay = gcs_config(tmp_path, key_file=str(short))
    r = run_check("--overlay", str(overlay))
    assert r.returncode == 1 and "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "short.key" in r.stderr
    _, overlay = gcs_config(tmp_path, url="udpin:nowhere")
    r = run_check("--overlay", str(overlay))
    assert r.returncode == 1 and "[gcs] url 'udpin:nowhere'" in r.stderr and "Traceback" not in r.stderr
    overlay = tmp_path / "bad.toml"                 # the loader refuses it: exit 2
    overlay.write_text("[gcs]\ntimeout_s = -1.0\n")
    r = run_check("--overlay", str(overlay))
    assert r.returncode == 2 and "[gcs] timeout_s" in r.stderr and "Traceback" not in r.stderr


def test_check_command_reports_what_would_run(tmp_path):
    key = tmp_path / "k.hex"
    key.write_text("ab" * 32)
    _, overlay = gcs_config(tmp_path, key_file=str(key), required=True)
    r = run_check("--overlay", str(overlay))
    assert r.returncode == 0, r.stderr
    assert "signing on" in r.stdout and "20 parameters saved to" in r.stdout and "GCS required" in r.stdout
