"""The rig bench/gcs.py and bench/record.py run the real loop on: a replay camera on synthetic
frames and the host build of the MCU on a pty, in a temporary directory (not a bench module)."""
from __future__ import annotations

import gc
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@contextmanager
def replay_rig(prefix: str, hz: int, **camera):
    """Yields (the temporary directory, a vehicle config for the loop at `hz` on that rig)."""
    sys.path.insert(0, str(REPO))
    from tests.hil_sim.mcu_runner import HostMcu, build
    from tests.support import write_config
    from tests.synth_frames import make_frames

    build("host")
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        tmp = Path(tmp)
        frames = make_frames(tmp / "f", "L" * 12)
        with HostMcu(tmp / "mcu", plant=False) as mcu:
            yield tmp, write_config(tmp / "c.toml", frames, mcu.link_path,
                                    camera={"replay_fps": float(hz), **camera},
                                    loop={"rate_hz": float(hz), "status_period_s": 2.0})


def gc_back(loop) -> None:
    """Undo what the loop did to the GC at READY (froze and disabled it), for the next run."""
    if loop._on_gc in gc.callbacks:
        gc.callbacks.remove(loop._on_gc)
    gc.unfreeze()
    gc.enable()
