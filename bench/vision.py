"""Vision figures: paper vs fast detector time per 640×480 frame, the copy floor, fast-mode allocation.

All figures come from one run on one OpenCV thread, so the speed-up compares like with like.
"""
from __future__ import annotations

import time

import cv2
import numpy as np

from firmware.config import load_config
from firmware.vision import LineDetector
from tests.support import alloc_per_call
from tests.synth_frames import line_frame

FRAMES = 300
WARMUP = 30


def _times_ms(fn, frames: list[np.ndarray], repeats: int) -> np.ndarray:
    """Wall time of fn(frame) in ms for `repeats` calls cycling through `frames`, after warm-up."""
    for i in range(WARMUP):
        fn(frames[i % len(frames)])
    times = np.empty(repeats)
    for i in range(repeats):
        frame = frames[i % len(frames)]
        t0 = time.perf_counter_ns()
        fn(frame)
        times[i] = time.perf_counter_ns() - t0
    return times / 1e6


def scenes() -> list[np.ndarray]:
    """A handful of 640×480 line scenes: straight, curved, offset, with clutter and noise."""
    specs = [dict(), dict(offset=-90, curvature=4e-4), dict(offset=120, angle_deg=-15),
             dict(curvature=-6e-4, distractors=[dict(kind="rect", center=(520, 90), size=(30, 20))]),
             dict(noise=6.0, gradient=0.3), dict(offset=40, motion_blur=9)]
    return [line_frame(seed=i, **spec).frame for i, spec in enumerate(specs)]


def measure() -> dict[str, float | int]:
    """Run the vision bench; returns the figures named in issue 2."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        cfg = load_config()
        frames = scenes()
        paper = LineDetector(cfg, mode="paper")
        fast = LineDetector(cfg, mode="fast")
        # Interleave the two in rounds so machine noise hits both alike; median over all frames.
        rounds = 3
        paper_t, fast_t = [], []
        for _ in range(rounds):
            paper_t.append(_times_ms(paper.detect, frames, FRAMES // rounds))
            fast_t.append(_times_ms(fast.detect, frames, FRAMES // rounds))
        paper_ms = float(np.median(np.concatenate(paper_t)))
        fast_ms = float(np.median(np.concatenate(fast_t)))
        dst = np.empty_like(frames[0])
        copy_ms = float(np.median(_times_ms(lambda fr: np.copyto(dst, fr), frames, FRAMES)))
        alloc = alloc_per_call(fast, frames[3])
    finally:
        cv2.setNumThreads(threads)
    return {
        "vision_paper_ms": round(paper_ms, 4),
        "vision_fast_ms": round(fast_ms, 4),
        "vision_speedup": round(paper_ms / fast_ms, 2),
        "frame_copy_ms": round(copy_ms, 4),
        "vision_fast_alloc_bytes": int(alloc),
    }
