"""Fuzz figures: the last `make fuzz` campaign's build/fuzz.json, copied into build/bench.json.

The campaign itself (tens of minutes) is too long for `make bench`; docs/reliability.md says how to
run it and what each key means (`fuzz_c_execs`, `fuzz_c_crashes`, `fuzz_c_cov_edges`, ...,
`fuzz_py_<target>_examples` / `_findings`).
"""
from __future__ import annotations

import json
from pathlib import Path

FUZZ_JSON = Path("build/fuzz.json")


def measure() -> dict[str, float | int | str]:
    if not FUZZ_JSON.exists():
        raise FileNotFoundError(f"{FUZZ_JSON} missing: run `make fuzz` first (docs/reliability.md)")
    data = json.loads(FUZZ_JSON.read_text())
    return {k: v for k, v in data.items() if k.startswith("fuzz_")}
