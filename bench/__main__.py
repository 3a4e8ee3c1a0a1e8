"""`make bench`: run every bench module in one process, side by side, and write build/bench.json.

Each module `bench/<name>.py` has `measure() -> dict[str, float | int | str]`. Figures are merged
into one JSON object; a module that cannot run on this machine reports why under `<name>_error`
instead of a figure, so a missing figure is never silent.

`python -m bench soak [--minutes N ...]` is the one command with options: the soak (bench/soak.py)
runs for as long as it is told, so it is in ON_DEMAND: never part of a plain `python -m bench`, which
copies the last soak's figures from build/soak.json instead (as bench/fuzz.py copies `make fuzz`'s).
"""
import importlib
import json
import pkgutil
import sys
import time
import traceback
from pathlib import Path

import bench

OUT = Path("build/bench.json")
SOAK_JSON = Path("build/soak.json")
ON_DEMAND = {"soak"}        # modules only `python -m bench NAME` runs
COMMANDS = {"alloc_probe"}  # commands other modules run (`python -m bench.alloc_probe`): no measure()


def last_soak_figures() -> dict[str, object]:
    """The soak_* figures of the last `python -m bench soak` (build/soak.json), if there was one."""
    if not SOAK_JSON.exists():
        return {"soak_note": f"{SOAK_JSON} missing: run `python -m bench soak` (docs/reliability.md)"}
    return {k: v for k, v in json.loads(SOAK_JSON.read_text()).items() if k.startswith("soak_")}


def main() -> int:
    figures: dict[str, object] = {"bench_started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    if sys.argv[1:2] == ["soak"]:
        from bench.soak import main as soak
        return soak(sys.argv[2:])
    only = set(sys.argv[1:])
    names = sorted(m.name for m in pkgutil.iter_modules(bench.__path__)
                   if not m.name.startswith("_") and m.name not in COMMANDS)
    failed = 0
    for name in names:
        if only and name not in only:
            continue
        if name in ON_DEMAND and name not in only:
            continue
        print(f"bench: {name} ...", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        try:
            figures.update(importlib.import_module(f"bench.{name}").measure())
        except Exception as exc:  # one failing area must not hide the others' figures
            traceback.print_exc()
            figures[f"{name}_error"] = f"{type(exc).__name__}: {exc}"
            failed += 1
        print(f"bench: {name} done in {time.monotonic() - t0:.1f} s", file=sys.stderr, flush=True)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    if only and OUT.exists():  # a partial run updates the figures it measured
        old = json.loads(OUT.read_text())
        old.update(figures)
        figures = old
    elif not only:             # a full run keeps the last soak's figures, as bench/fuzz.py the fuzz's
        figures.update(last_soak_figures())
    OUT.write_text(json.dumps(figures, indent=2, sort_keys=True) + "\n")
    width = max(len(k) for k in figures)
    for key in sorted(figures):
        value = figures[key]
        text = f"{value:.4g}" if isinstance(value, float) else str(value)
        print(f"{key:<{width}}  {text}")
    print(f"wrote {OUT}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
