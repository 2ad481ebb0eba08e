"""10,000 hostile files of each kind a user hands sr-mav (configuration, campaign spec, design file), each
loaded in-process as the CLI loads it, under a time bound.

    PYTHONPATH=$PWD .venv/bin/python bench/bench_fuzz_files.py [--files 10000] [--seed 0] [--time-bound 10]
        [--trace-every 10] [--kinds config,campaign,design] [--json]

The files are mutations of the shipped ones (``tests/hostile_files.py``: numbers replaced by 1e300, 1e-300,
1e999, NaN, inf, strings, dates, 400- and 5,000-digit ints, "0-999999999"; keys dropped or renamed; values
nested 17 to 100,000 deep; dotted keys of up to 100,000 parts; arrays of up to 100,000 elements; truncation;
byte flips; in a design, P replaced by c I or scaled by 1e300 or 1e-300, skewed levels, other shapes), each
written to a real file in a temporary folder. Counted per kind: clean loads, one-line refusals (an
``SRMavError``: the CLI's exit 2), refusals of more than one line, tracebacks (any other exception) and hangs
(past ``--time-bound``); the slowest load; the peak of Python allocations during a load (tracemalloc, on
every ``--trace-every``-th file: tracing costs about ten times the load) and the process's peak RSS.
``--build N`` also builds the design of the first N configurations that load (LQR, observer, the safe-set
programs: what every command that flies does next), under a 120-s bound. Exit status 1 if anything but a
clean load or a one-line refusal happened.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
import tracemalloc
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from hostile_files import load_one, mutants  # noqa: E402 - the generator of tests/test_hostile_files.py

BAD = ("multiline", "traceback", "hang")


def fuzz_kind(kind: str, files: int, seed: int, time_bound_s: float, trace_every: int, folder: Path,
              build: int = 0) -> dict:
    """Every outcome of ``files`` mutants of ``kind``, with the worst time and memory and a sample of failures;
    ``build``: the design of the first that many configurations that load is built too."""
    counts: Counter[str] = Counter()
    built: Counter[str] = Counter()
    failures: Counter[str] = Counter()
    slowest, slowest_head, peak, total_bytes = 0.0, b"", 0, 0
    start = time.perf_counter()
    for i, (suffix, data) in enumerate(mutants(kind, files, seed)):
        path = folder / f"{kind}-{i}{suffix}"
        path.write_bytes(data)
        total_bytes += len(data)
        traced = trace_every > 0 and i % trace_every == 0
        if traced:
            tracemalloc.start()
        outcome = load_one(kind, path, time_bound_s, trace_memory=traced)
        if traced:
            tracemalloc.stop()
        if kind == "config" and outcome.kind == "ok" and sum(built.values()) < build:
            design = load_one("config+design", path, max(time_bound_s, 120.0), trace_memory=False)
            built[design.kind] += 1
            if design.kind in BAD:
                failures[f"design {design.kind}: {design.message[:160]}"] += 1
        path.unlink()
        counts[outcome.kind] += 1
        peak = max(peak, outcome.peak_bytes)
        if outcome.seconds > slowest:
            slowest, slowest_head = outcome.seconds, data[:60]
        if outcome.kind in BAD:
            failures[f"{outcome.kind}: {outcome.message[:160]}"] += 1
    return {"kind": kind, "files": files, "mean_file_bytes": total_bytes / files, **{k: counts[k] for k in
            ("ok", "refused", *BAD)}, "slowest_load_s": slowest, "slowest_file_head": slowest_head.decode("utf-8",
            "replace"), "peak_traced_bytes": peak, "wall_s": time.perf_counter() - start,
            "built": dict(built), "failures": dict(failures.most_common(10))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--files", type=int, default=10_000, help="files per kind")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-bound", type=float, default=10.0, help="seconds a load may take before it is a hang")
    ap.add_argument("--trace-every", type=int, default=10, help="trace the allocations of every Nth load (0: none)")
    ap.add_argument("--kinds", default="config,campaign,design")
    ap.add_argument("--build", type=int, default=0, help="build the design of this many loaded configurations")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with tempfile.TemporaryDirectory() as tmp:
        rows = [fuzz_kind(kind, args.files, args.seed, args.time_bound, args.trace_every, Path(tmp), args.build)
                for kind in args.kinds.split(",")]
    rss_after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    report = {"rows": rows, "peak_rss_mb_before": rss_before / 1024, "peak_rss_mb_after": rss_after / 1024}
    if args.json:
        print(json.dumps(report))
    else:
        print("| kind | files | loaded | refused (1 line) | multi-line | tracebacks | hangs | slowest load | "
              "peak traced | wall |")
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for r in rows:
            print(f"| {r['kind']} | {r['files']:,} | {r['ok']:,} | {r['refused']:,} | {r['multiline']} | "
                  f"{r['traceback']} | {r['hang']} | {r['slowest_load_s'] * 1000:.0f} ms | "
                  f"{r['peak_traced_bytes'] / 1e6:.1f} MB | {r['wall_s']:.0f} s |")
        print(f"\npeak RSS of the process: {rss_before / 1024:.0f} MB after imports, "
              f"{rss_after / 1024:.0f} MB at the end")
        for r in rows:
            if r["built"]:
                print(f"{r['kind']}: designs built of loaded files: {r['built']}")
            print(f"slowest {r['kind']} file begins {r['slowest_file_head']!r}")
            for failure, n in r["failures"].items():
                print(f"  {n} x {failure}")
    return 1 if any(r[k] or r["built"].get(k) for r in rows for k in BAD) else 0


if __name__ == "__main__":
    sys.exit(main())
