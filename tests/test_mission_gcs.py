"""The mission on the MAVLink link: the snapshot's mission fields (STATUSTEXT on change, NAMED_VALUE
MIS_STEP / MIS_STN) from a MissionRunner."""
from firmware import mission as M
from firmware.config import load_config
from firmware.gcs.loop_port import _mission
from firmware.gcs.port import GcsView
from firmware.mission import MissionRunner, load_mission
from firmware.snapshot import VehicleSnapshot

CFG = load_config()


def published(r: MissionRunner) -> VehicleSnapshot:
    """The mission fields as the loop publishes them at the end of a tick."""
    s = VehicleSnapshot()
    s.mission_loaded, s.mission_index, s.mission_steps = True, r.index, r.n_steps
    s.mission_stations, s.mission_fault, s.mission_done = r.stations, r.fault, r.done
    return s


def test_snapshot_mission_fields():
    assert _mission(VehicleSnapshot(), None) == {} and GcsView().mission_step == 0
    r = MissionRunner(CFG, load_mission("tests/hil_sim/missions/no_green.json", CFG))
    f = _mission(published(r), r)
    assert f == {"mission_step": 2, "mission_stations": 0,
                 "mission_text": "mission step 2/3: fork: take green (within 3.5 m)"}
    r.tick(0, 0.5)
    r.tick(8_000_000_000, 0.5)                   # 4 m at 0.5 m/s: no green fork
    assert r.fault == M.M_FAULT_FORK and r.hold and r.speed_cap_m_s == 0.0
    f = _mission(published(r), r)
    assert f["mission_text"] == "mission FAULT: no fork (step 2/3)"
    assert GcsView(**f).mission_text == f["mission_text"]
