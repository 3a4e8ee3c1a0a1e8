"""`make fuzz`: one fuzz campaign, C and Python, with its figures in build/fuzz.json.

    python mcu/fuzz/campaign.py [--runs N | --runs 0 --seconds S] [--jobs J] [--examples N] [--c-only|--python-only]

C: libFuzzer's `mcu/build/fuzz/fuzz_frames` (frame decoder + command handler under ASan/UBSan, built by
`make -C mcu fuzz`) from the kept corpus (mcu/fuzz/corpus/ and mcu/fuzz/regressions/) in a scratch copy
(build/fuzz/work/), for `--seconds` (FUZZ_SECONDS) or `--runs` (FUZZ_RUNS) in `--jobs` processes; then
`-merge=1` of the kept corpus and the work directory into an empty one keeps the smallest set with
every feature, which replaces the hash-named files of mcu/fuzz/corpus/ (the named seeds stay; commit
the change). A crash stops the run and leaves its input in
build/fuzz/artifacts/: keep it in mcu/fuzz/regressions/ under a name saying what broke.

Python: `python -m tests.fuzz_targets --examples N` (hypothesis; the same targets `make test` runs
with a few examples each).

build/fuzz.json gets `fuzz_c_execs`, `fuzz_c_crashes`, `fuzz_c_seconds`, `fuzz_c_execs_per_s`,
`fuzz_c_cov_edges`, `fuzz_c_features`, `fuzz_c_corpus_files` / `_added` / `_bytes`, and per Python
target `fuzz_py_<target>_examples` / `_findings`; `python -m bench fuzz` copies them into build/bench.json.
Exit 0 when nothing was found.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
FUZZER = REPO / "mcu" / "build" / "fuzz" / "fuzz_frames"
CORPUS = REPO / "mcu" / "fuzz" / "corpus"
REGRESSIONS = REPO / "mcu" / "fuzz" / "regressions"
OUT = REPO / "build" / "fuzz"
JSON_OUT = REPO / "build" / "fuzz.json"
ARTIFACT_PREFIXES = ("crash-", "leak-", "timeout-", "oom-", "slow-unit-")


def _inputs(d: Path) -> list[Path]:
    return [p for p in d.iterdir() if p.is_file() and not p.name.startswith(".") and p.suffix != ".md"]


def c_campaign(seconds: int | None, runs: int | None, jobs: int) -> dict:
    """Run libFuzzer once, merge into the kept corpus; the figures."""
    if not FUZZER.exists():
        raise SystemExit(f"fuzz: {FUZZER.relative_to(REPO)} missing: run `make -C mcu fuzz` (needs clang)")
    work, artifacts = OUT / "work", OUT / "artifacts"
    for d in (work, artifacts):
        shutil.rmtree(d, ignore_errors=True)
        d.mkdir(parents=True)
    for old in OUT.glob("fuzz-*.log"):          # an earlier -jobs run's: not this campaign's figures
        old.unlink()
    for p in _inputs(CORPUS) + _inputs(REGRESSIONS):
        shutil.copy(p, work / ("reg-" + p.name if p.parent == REGRESSIONS else p.name))
    # --runs is the campaign's total: each of the `jobs` processes runs its share
    budget = ["-runs=%d" % -(-runs // jobs)] if runs else ["-max_total_time=%d" % seconds]
    args = [str(FUZZER), *budget, "-timeout=10", "-rss_limit_mb=1024", "-print_final_stats=1",
            "-artifact_prefix=%s/" % artifacts, str(work)]
    if jobs > 1:                   # each job prints its own final stats into fuzz-N.log
        args[1:1] = ["-jobs=%d" % jobs, "-workers=%d" % jobs]
    log = OUT / "libfuzzer.log"
    t0 = time.monotonic()
    with open(log, "w") as f:
        rc = subprocess.run(args, stdout=f, stderr=subprocess.STDOUT, cwd=OUT).returncode
    seconds_run = time.monotonic() - t0
    # -jobs: each job's own log holds its final stats, and the parent's log repeats them all
    logs = sorted(OUT.glob("fuzz-*.log")) if jobs > 1 else [log]
    text = "\n".join(p.read_text(errors="replace") for p in logs)
    execs = sum(int(m) for m in re.findall(r"stat::number_of_executed_units:\s*(\d+)", text))
    cov = [(int(a), int(b)) for a, b in re.findall(r"\bcov: (\d+) ft: (\d+)", text)]
    found = sorted(p.name for p in artifacts.iterdir() if p.name.startswith(ARTIFACT_PREFIXES))
    before = {p.name for p in _inputs(CORPUS)}
    if not found:
        minimise(work)
    added = sorted({p.name for p in _inputs(CORPUS)} - before)
    figures = {
        "fuzz_c_execs": execs, "fuzz_c_crashes": len(found), "fuzz_c_seconds": round(seconds_run, 1),
        "fuzz_c_execs_per_s": round(execs / seconds_run) if seconds_run else 0,
        "fuzz_c_cov_edges": max((c for c, _ in cov), default=0),
        "fuzz_c_features": max((f for _, f in cov), default=0),
        "fuzz_c_corpus_files": len(_inputs(CORPUS)), "fuzz_c_corpus_added": len(added),
        "fuzz_c_corpus_bytes": sum(p.stat().st_size for p in _inputs(CORPUS)),
        "fuzz_c_jobs": jobs, "fuzz_c_exit": rc,
    }
    if found:
        figures["fuzz_c_artifacts"] = ", ".join(found)
    return figures


def minimise(work: Path) -> int:
    """`-merge=1` of the kept corpus and `work` into an empty directory (the smallest set libFuzzer
    finds with every feature of both); the kept corpus becomes the named seeds plus that set."""
    merged = OUT / "merged"
    shutil.rmtree(merged, ignore_errors=True)
    merged.mkdir(parents=True)
    proc = subprocess.run([str(FUZZER), "-merge=1", str(merged), str(CORPUS), str(work)],
                          capture_output=True, text=True, cwd=OUT)
    (OUT / "merge.log").write_text(proc.stderr)
    if proc.returncode != 0:
        raise SystemExit(f"fuzz: -merge=1 failed ({proc.returncode}); see {OUT / 'merge.log'}")
    hashed = re.compile(r"^[0-9a-f]{40}$")
    seeds = {hashlib.sha1(p.read_bytes()).hexdigest() for p in _inputs(CORPUS) if not hashed.match(p.name)}
    for p in _inputs(CORPUS):
        if hashed.match(p.name):
            p.unlink()
    for p in _inputs(merged):
        if p.name not in seeds:
            shutil.copy(p, CORPUS / p.name)
    return len(_inputs(CORPUS))


def python_campaign(examples: int) -> dict:
    out = OUT / "python.json"
    rc = subprocess.run([sys.executable, "-m", "tests.fuzz_targets", "--examples", str(examples),
                         "--json", str(out)], cwd=REPO).returncode
    figures = json.loads(out.read_text()) if out.exists() else {}
    figures["fuzz_py_exit"] = rc
    return figures


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=int, default=2400, help="C budget in seconds, with --runs 0")
    ap.add_argument("--runs", type=int, default=10_000_000,
                    help="C budget in executions, all jobs together (default 10 M; 0: use --seconds)")
    ap.add_argument("--jobs", type=int, default=2, help="parallel libFuzzer processes (default 2)")
    ap.add_argument("--examples", type=int, default=2000, help="hypothesis examples per Python target")
    ap.add_argument("--c-only", action="store_true")
    ap.add_argument("--python-only", action="store_true")
    ap.add_argument("--minimise-only", action="store_true",
                    help="only re-minimise mcu/fuzz/corpus with the last campaign's build/fuzz/work")
    args = ap.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    if args.minimise_only:
        print(f"mcu/fuzz/corpus: {minimise(OUT / 'work')} files")
        return 0
    figures = json.loads(JSON_OUT.read_text()) if JSON_OUT.exists() else {}
    if not args.python_only:
        figures.update(c_campaign(args.seconds, args.runs, args.jobs))
    if not args.c_only:
        figures.update(python_campaign(args.examples))
    figures["fuzz_finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    JSON_OUT.write_text(json.dumps(figures, indent=2, sort_keys=True) + "\n")
    for key in sorted(figures):
        print(f"{key:<34} {figures[key]}")
    print(f"wrote {JSON_OUT.relative_to(REPO)}")
    bad = figures.get("fuzz_c_crashes", 0) + sum(v for k, v in figures.items()
                                                 if k.startswith("fuzz_py_") and k.endswith("_findings"))
    return 1 if bad or figures.get("fuzz_py_exit", 0) else 0


if __name__ == "__main__":
    sys.exit(main())
