"""Real-time settings from `[realtime]`: SCHED_FIFO priority, CPU affinity, mlockall.

Each setting that the OS refuses (no CAP_SYS_NICE / rtprio limit, no such CPU, RLIMIT_MEMLOCK too
small) gives one clear warning and the loop runs on without it: a bench PC or a CI container must
still run the vehicle program, only with more jitter.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

from firmware.config import RealtimeConfig

MCL_CURRENT = 1
MCL_FUTURE = 2


def _mlockall() -> int:
    """mlockall(MCL_CURRENT | MCL_FUTURE) through libc; 0 or the errno."""
    libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        return ctypes.get_errno()
    return 0


def apply_realtime(cfg: RealtimeConfig, log: logging.Logger) -> list[str]:
    """Apply what is configured; returns the names of the settings that took effect."""
    applied = []
    if cfg.cpu_affinity:
        try:
            os.sched_setaffinity(0, cfg.cpu_affinity)
            applied.append("affinity")
        except OSError as exc:
            log.warning("realtime: [realtime] cpu_affinity %s refused (%s); running on any CPU",
                        list(cfg.cpu_affinity), exc.strerror)
    if cfg.sched_priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.sched_priority))
            applied.append("sched_fifo")
        except PermissionError:
            log.warning("realtime: [realtime] sched_priority %d: SCHED_FIFO not permitted (needs "
                        "CAP_SYS_NICE or an rtprio limit, e.g. LimitRTPRIO= in the unit); running "
                        "with the default scheduler", cfg.sched_priority)
        except OSError as exc:
            log.warning("realtime: [realtime] sched_priority %d refused (%s); running with the "
                        "default scheduler", cfg.sched_priority, exc.strerror)
    if cfg.mlockall:
        err = _mlockall()
        if err:
            log.warning("realtime: [realtime] mlockall refused (%s; raise RLIMIT_MEMLOCK, e.g. "
                        "LimitMEMLOCK=infinity); memory stays pageable", os.strerror(err))
        else:
            applied.append("mlockall")
    return applied
