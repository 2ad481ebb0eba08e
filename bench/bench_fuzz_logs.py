"""10,000 hostile flight logs through the four log tools: tracebacks, hangs, peak memory.

    PYTHONPATH=$PWD .venv/bin/python bench/bench_fuzz_logs.py [--files 10000] [--seed 0] [--log LOG.mcap]
        [--shard I/N] [--subprocess 40] [--json OUT]

The base is a real ``sr-mav fly`` log (flown here with a short mission when ``--log`` is not given) cut to its
boot and its first SR cycle (:data:`BASE_S`), rewritten by mcap's writer in 16-KiB chunks. Each file is one
mutation of it (``tests/hostile_logs.py``, the kinds in turn: byte flips, cuts, a chunk's length fields set to extremes,
a chunk replaced by one that inflates to 256 MiB / 1 MiB / 256 KiB and declares that or a lie (or by an
uncompressed one of 1 MiB of 9-byte empty records), a metadata
field rewritten with hostile JSON or deleted, a JSON payload of a report topic rewritten, a raw MAVLink frame
mutated; the last three with valid MCAP framing). Each tool (``report --json``, ``replay --speed max``,
``replay --governor baseline``, ``export-tlog``) runs in this process on each file, through its command
function as the CLI calls it, with a time bound (``HANG_S``); anything but exit 0 or one ``sr-mav: error:``
line with exit 2 is a traceback. Peak memory is this process's ``ru_maxrss``, under an address-space limit
(``--memory-mib``) that turns an unbounded allocation into a counted MemoryError. ``--subprocess N`` runs N
of the files (every kind) through the real ``sr-mav`` command lines too, with the children's peak RSS.
``--shard I/N`` runs every N-th file from the I-th (two shards on two cores cover the same files);
``--max-wall S`` stops taking files after S seconds (the result says how many were run).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from hostile_logs import (  # noqa: E402 - the generator of tests/test_hostile_logs.py
    HANG_S,
    TOOLS,
    FlightLog,
    Outcome,
    mutations,
    run_all,
    small_log,
    tool_argv,
)

SHORT_MISSION = "[mission]\ngoal = [1.2, 1.2, 1.2]\n"
BASE_S, BASE_SKIP, BASE_CHUNK = 1.95, (0.3, 1.6), 16 * 1024
"""The base: the flight's first 1.95 s without 0.3-1.6 s (boot, channels and parameters; then the SR cycle,
checkpoint at 1.7 s, rollback at 1.9 s), in 16-KiB chunks: 130 KB, 9 chunks."""


def base_log(work: Path, log: str | None) -> Path:
    """The small base log: from ``log``, or from a short mission flown now."""
    if log is None:
        config = work / "short.toml"
        config.write_text(SHORT_MISSION)
        log = str(work / "flight.mcap")
        subprocess.run([sys.executable, "-m", "sr_mav.cli", "fly", "--governor", "baseline", "--seed", "1",
                        "--config", str(config), "--log", log, "--json"], check=True, capture_output=True, cwd=ROOT)
    return small_log(Path(log), work / "base.mcap", BASE_S, BASE_CHUNK, BASE_SKIP)


def run_subprocess(files: list[tuple[str, bytes]], work: Path) -> dict:
    """Each file through the four real command lines: outcomes, and the children's peak RSS."""
    counts: Counter = Counter()
    failures = []
    for i, (kind, data) in enumerate(files):
        path = work / f"sub{i}.mcap"
        path.write_bytes(data)
        for tool in TOOLS:
            argv = tool_argv(tool, path, work, 9)  # port 9 (discard): nothing listens, nothing is kept
            try:
                out = subprocess.run([sys.executable, "-m", "sr_mav.cli", *argv], capture_output=True, text=True,
                                     timeout=HANG_S * 3, cwd=ROOT)
            except subprocess.TimeoutExpired:
                counts["hang"] += 1
                continue
            lines = out.stderr.strip().splitlines()
            if out.returncode == 0:
                counts["ok"] += 1
            elif out.returncode == 2 and len(lines) == 1 and lines[0].startswith("sr-mav: error: "):
                counts["error"] += 1
            else:
                counts["traceback"] += 1
                failures.append({"tool": tool, "mutation": kind, "stderr": out.stderr[-800:]})
        path.unlink()
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return {"files": len(files), "runs": sum(counts.values()), "counts": dict(counts),
            "peak_child_rss_mib": round(peak, 1), "failures": failures[:10]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--files", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--log", help="a real sr-mav fly log to cut the base from (default: fly a short mission)")
    parser.add_argument("--shard", default="0/1", help="I/N: every N-th file from the I-th")
    parser.add_argument("--subprocess", type=int, default=40, help="files also run through the real CLI")
    parser.add_argument("--memory-mib", type=int, default=3072, help="address-space limit of this process")
    parser.add_argument("--json", help="write the result here")
    parser.add_argument("--max-wall", type=float, help="stop taking new files after this many seconds")
    args = parser.parse_args()
    shard, shards = (int(x) for x in args.shard.split("/"))
    limit = args.memory_mib << 20
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        base = base_log(work, args.log)
        data, log = base.read_bytes(), FlightLog.read(base)
        by_kind: dict[str, Counter] = {}
        slow: list[tuple[float, str, str]] = []

        def seen(kind: str, tool: str, outcome: Outcome) -> None:
            by_kind.setdefault(kind, Counter())[outcome.kind] += 1
            runs = sum(sum(c.values()) for c in by_kind.values())
            if runs % 2000 == 0:
                print(f"{runs // len(TOOLS)} files, {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
            slow.append((outcome.seconds, tool, kind))
            slow.sort(reverse=True)
            del slow[5:]

        t0 = time.perf_counter()

        def files():
            for i, f in enumerate(mutations(data, log, args.files, args.seed)):
                if args.max_wall is not None and time.perf_counter() - t0 > args.max_wall:
                    return
                if i % shards == shard:
                    yield f

        result = run_all(files(), work, on_outcome=seen)
        wall = time.perf_counter() - t0
        sample = [f for i, f in enumerate(mutations(data, log, args.subprocess, args.seed + 1))]
        sub = run_subprocess(sample, work) if args.subprocess else None
    totals = Counter()
    for c in result["counts"].values():
        totals.update(c)
    report = {"files": result["files"], "runs": sum(totals.values()), "base_bytes": len(data),
              "shard": args.shard, "seed": args.seed, "totals": dict(totals), "by_tool": result["counts"],
              "by_mutation": {k: dict(v) for k, v in by_kind.items()}, "slowest_runs": slow,
              "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
              "address_space_limit_mib": args.memory_mib, "wall_s": round(wall, 1),
              "failures": result["failures"], "subprocess": sub, "cpus": os.cpu_count(),
              "python": sys.version.split()[0]}
    text = json.dumps(report, indent=1)
    if args.json:
        Path(args.json).write_text(text)
    print(text)
    return 0 if not totals["traceback"] and not totals["hang"] else 1


if __name__ == "__main__":
    sys.exit(main())
