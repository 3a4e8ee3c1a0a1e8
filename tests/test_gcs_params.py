"""The parameter protocol: MAVLink ids ↔ config keys, validated like the loader, saved, reloaded."""
from __future__ import annotations

import math
import tomllib

import pytest

from firmware.config import load_config
from firmware.gcs import PARAMS, GcsError, GcsLink, ParamStore
from firmware.overlay import set_keys
from firmware.gcs.params import as_float32
from tests.test_gcs_support import Gcs, VehicleDouble, gcs_config, mav, wait_until

pytestmark = pytest.mark.timeout(60)


def set_param(gcs: Gcs, pid: str, value: float):
    gcs.m.mav.param_set_send(1, 1, pid.encode(), value, mav.MAV_PARAM_TYPE_REAL32)
    return gcs.param(pid)


def test_param_set_is_live_persisted_and_survives_a_restart(tmp_path):
    cfg, overlay = gcs_config(tmp_path)
    before = overlay.read_text()
    vehicle = VehicleDouble()
    with GcsLink(cfg, vehicle, overlay=overlay) as link:
        gcs = Gcs(link)
        gcs.connect()
        pv = set_param(gcs, "LOOP_SPEED", 0.7)
        assert pv is not None and pv.param_value == pytest.approx(as_float32(0.7))
        assert wait_until(lambda: vehicle.params)
        changes, new_cfg = vehicle.params[-1]
        assert changes == {"loop.speed_m_s": 0.7}          # the decimal, not 0.699999988
        assert new_cfg.loop.speed_m_s == 0.7
        gcs.close()
    text = overlay.read_text()
    assert "speed_m_s = 0.7" in text
    # the other keys and the comments of the overlay are still there
    for line in before.splitlines():
        assert line in text
    assert load_config(overlay=overlay).loop.speed_m_s == 0.7
    # a restart: a new link from the reloaded config reports the new value
    cfg2 = load_config(overlay=overlay)
    with GcsLink(cfg2, VehicleDouble(), overlay=overlay) as link2:
        gcs2 = Gcs(link2)
        gcs2.connect()
        gcs2.m.mav.param_request_read_send(1, 1, b"LOOP_SPEED", -1)
        pv = gcs2.param("LOOP_SPEED")
        assert pv is not None and pv.param_value == pytest.approx(as_float32(0.7))
        gcs2.close()


def test_out_of_range_and_malformed_values_are_refused(tmp_path):
    cfg, overlay = gcs_config(tmp_path)
    vehicle = VehicleDouble()
    with GcsLink(cfg, vehicle, overlay=overlay) as link:
        gcs = Gcs(link)
        gcs.connect()
        before = overlay.read_text()
        pv = set_param(gcs, "LOOP_SPEED", 50.0)         # [loop] speed_m_s is 0..10
        assert pv is not None and pv.param_value == pytest.approx(0.5)   # the old value
        text = gcs.text(lambda t: t.startswith("refused LOOP_SPEED"))
        assert text is not None and "[loop] speed_m_s" in text and "out of range" in text
        pv = set_param(gcs, "LOST_REACQ", 2.5)         # an integer key
        assert pv.param_value == 3
        assert gcs.text(lambda t: "LOST_REACQ" in t and "integer" in t) is not None
        pv = set_param(gcs, "VIS_S_MIN", 256)
        assert pv.param_value == 102
        pv = set_param(gcs, "STR_OUT_MAX", -30.0)       # equal ends: the loader's 'distinct' rule
        assert pv.param_value == 30.0
        assert gcs.text(lambda t: "STR_OUT_MAX" in t and "equal" in t) is not None
        pv = set_param(gcs, "DRV_ACCEL", math.nan)
        assert pv.param_value == 3.0
        assert gcs.text(lambda t: "DRV_ACCEL" in t and "finite" in t) is not None
        gcs.m.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, mav.MAV_PARAM_TYPE_REAL32)
        assert gcs.text(lambda t: "no parameter NO_SUCH_PARAM" in t) is not None
        assert overlay.read_text() == before and vehicle.params == []
        assert link.stats()["params_refused"] == 5
        gcs.close()


def test_colour_range_of_the_tracked_profile(tmp_path):
    cfg, overlay = gcs_config(tmp_path)
    vehicle = VehicleDouble()
    with GcsLink(cfg, vehicle, overlay=overlay) as link:
        gcs = Gcs(link)
        gcs.connect()
        assert set_param(gcs, "VIS_H_MAX", 45).param_value == 45
        assert wait_until(lambda: vehicle.params)
        assert vehicle.params[-1][0] == {"vision.colors.yellow.h": (20, 45)}
        gcs.close()
    data = tomllib.loads(overlay.read_text())
    assert data["vision"]["colors"]["yellow"]["h"] == [20, 45]
    assert load_config(overlay=overlay).vision.colors["yellow"].h == (20, 45)


def test_param_list_and_read_by_index(tmp_path):
    cfg, overlay = gcs_config(tmp_path)
    with GcsLink(cfg, VehicleDouble(), overlay=overlay) as link:
        gcs = Gcs(link)
        gcs.connect()
        gcs.m.mav.param_request_list_send(1, 1)
        got = {}
        while len(got) < len(PARAMS):
            pv = gcs.recv("PARAM_VALUE", timeout=3)
            assert pv is not None, f"only {len(got)} of {len(PARAMS)} parameters"
            assert pv.param_count == len(PARAMS) and len(pv.param_id) <= 16
            got[pv.param_index] = (pv.param_id, pv.param_value)
        assert [got[i][0] for i in range(len(PARAMS))] == [p.pid for p in PARAMS]
        assert got[[p.pid for p in PARAMS].index("DRV_MAX_SPEED")][1] == pytest.approx(2.5)
        gcs.m.mav.param_request_read_send(1, 1, b"", 0)
        pv = gcs.recv("PARAM_VALUE", lambda m: m.param_index == 0)
        assert pv.param_id == "VIS_H_MIN" and pv.param_value == 20
        gcs.close()


def test_without_a_param_file_changes_are_live_only(tmp_path):
    cfg, overlay = gcs_config(tmp_path)
    vehicle = VehicleDouble()
    with GcsLink(cfg, vehicle, overlay=None) as link:   # no --overlay, no [gcs] param_file
        gcs = Gcs(link)
        gcs.connect()
        assert set_param(gcs, "LOOP_SPEED", 1.25).param_value == 1.25
        assert gcs.text(lambda t: "live only" in t) is not None
        assert wait_until(lambda: vehicle.params)
        gcs.close()
    assert "speed_m_s" not in overlay.read_text()


def test_explicit_param_file_is_used(tmp_path):
    pf = tmp_path / "params.toml"
    cfg, overlay = gcs_config(tmp_path)
    # the vehicle started with overlay=params.toml (missing yet) and a main config file
    main = tmp_path / "vehicle.toml"
    main.write_text(overlay.read_text() + f'param_file = "{pf}"\n')
    cfg = load_config(main)
    store = ParamStore(cfg, pf)
    ok, why, changes = store.set(store.index_of("DRV_DECEL"), 4.5)
    assert ok and changes == {"drive.decel_m_s2": 4.5}
    assert load_config(main, pf).drive.decel_m_s2 == 4.5
    assert ParamStore(load_config(main, overlay), None).param_file == overlay   # the overlay by default
    with pytest.raises(GcsError, match="param_file"):
        ParamStore(load_config(main, overlay), pf)       # started from two files, saving to a third


def test_set_keys_keeps_comments_and_adds_tables():
    text = "# mine\n[loop]   # the loop\nspeed_m_s = 0.5   # cruise\nauto_arm = true\n"
    new = set_keys(text, {"loop.speed_m_s": 0.75, "drive.wheel_kp": 1.5})
    assert "# mine" in new and "# the loop" in new and "# cruise" in new and "auto_arm = true" in new
    data = tomllib.loads(new)
    assert data["loop"]["speed_m_s"] == 0.75 and data["drive"]["wheel_kp"] == 1.5
    # a layout the line editor does not handle (dotted keys) still ends up right
    odd = 'loop.speed_m_s = 0.5\n'
    assert tomllib.loads(set_keys(odd, {"loop.speed_m_s": 0.9}))["loop"]["speed_m_s"] == 0.9
