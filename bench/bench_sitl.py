#!/usr/bin/env python
"""SITL over UDP: the two-process mission (``sr-mav fly``) in lockstep and in real time.

One run measures:

* **lockstep**: ``sr-mav fly --clock lockstep --json`` (baseline governor, seed 0), ``--repeats`` times,
  interleaved with ``sr-mav mission --json`` (the same mission in one process) so both see the same
  machine state. Reported: the launcher's ``wall_s`` (median, from before the two children are spawned
  until both halves of the summary are merged, so it includes the children's start-up), the real-time
  factor ``mission_time_s / wall_s``, the wall time of the whole command (our ``subprocess.run``, so
  also the launcher's own interpreter start-up and imports), the same two figures for ``mission``, and
  the ratio fly / mission. Parity: ``mission_time_s``, ``cycles`` and ``max_pnorm_mc`` of fly and mission
  must agree exactly.
* **start-up probe**: ``sr-mav sim --clock realtime --duration 0.01 --companion none --gcs none`` (one
  tick, no links), whole-command wall time, to show how much of fly's ``wall_s`` is the start-up of a
  child process (interpreter, imports, design, numba plant warm-up) rather than the flight itself.
* **real time**: one ``sr-mav fly --clock realtime --speedup S --json`` (S = 1 by default: the full
  mission in real time). Reported: FC tick lateness (actual minus scheduled start of each 10 ms tick)
  and companion reaction latency (telemetry datagram received -> setpoint/commands sent), p50/p99/max
  and the number of samples, as the two processes report them.

Every phase also reports how much CPU other processes on the machine used meanwhile (``/proc/stat``
busy time minus our own children's ``getrusage``): on a shared 2-CPU machine a busy neighbour distorts
the lockstep ping-pong and the real-time figures, and ``--wait-quiet S`` waits for a quiet machine first.

Usage: ``python bench/bench_sitl.py [--repeats N] [--realtime-speedup S] [--wait-quiet S] [--no-realtime] [--json]``
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time

TARGET_RTF = 20.0
TARGET_P99_MS = 2.0
GOVERNOR = "baseline"
SEED = 0
PARITY_KEYS = ("mission_time_s", "cycles", "max_pnorm_mc")


def _version(dist: str) -> str:
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "?"


def code_state() -> dict:
    """The commit measured and whether the working tree differs from it (read-only git queries)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", "-C", root, *args], capture_output=True, text=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    dirty = [line[3:] for line in git("status", "--porcelain").splitlines() if line[3:].split("/")[0] in
             ("sr_mav", "sim", "companion", "pyproject.toml")]
    return {"head": git("rev-parse", "--short", "HEAD"), "modified": dirty}


def machine_info() -> dict:
    model = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            for line in fh:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {"cpu_model": model, "cpu_count": os.cpu_count(), "cpus_usable": usable,
            "platform": platform.platform(), "python": platform.python_version(),
            "numpy": _version("numpy"), "pymavlink": _version("pymavlink"), "sr_mav": _version("sr-mav")}


def run_cli(*args: str, timeout_s: float = 900.0, ok_codes: tuple[int, ...] = (0,), env: dict | None = None,
            cwd: str | None = None) -> tuple[dict | None, float]:
    """Run ``python -m sr_mav.cli ARGS`` (``env``: variables added to ours); returns (parsed JSON stdout or
    None, whole-command wall seconds)."""
    cmd = [sys.executable, "-m", "sr_mav.cli", *args]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=cwd,
                          env={**os.environ, **env} if env else None)
    wall = time.perf_counter() - t0
    if proc.returncode not in ok_codes:
        tail = (proc.stderr.strip().splitlines() or ["(no stderr)"])[-1]
        raise RuntimeError(f"{' '.join(args)} exited {proc.returncode}: {tail}")
    out = proc.stdout.strip()
    return (json.loads(out) if out and "--json" in args else None), wall


class CpuWatch:
    """Machine CPU busy seconds (/proc/stat) against our own children's CPU seconds (getrusage).

    The difference is CPU time other processes on the machine used meanwhile; a busy neighbour on a
    2-CPU machine distorts the lockstep ping-pong badly, so every phase reports it.
    """

    def __init__(self):
        self.hz = os.sysconf("SC_CLK_TCK")
        self.t0, self.own0 = time.perf_counter(), self._own()
        self.busy0, self.steal0 = self._stat()

    def _stat(self) -> tuple[float, float]:
        """(busy, steal) CPU seconds of the whole machine since boot."""
        try:
            with open("/proc/stat", encoding="utf-8") as fh:
                v = [int(x) for x in fh.readline().split()[1:9]]
        except OSError:
            return float("nan"), float("nan")
        v += [0] * (8 - len(v))
        user, nice, system, _idle, _iowait, irq, softirq, steal = v
        return (user + nice + system + irq + softirq) / self.hz, steal / self.hz

    def _busy(self) -> float:
        return self._stat()[0]

    @staticmethod
    def _own() -> float:
        r = resource.getrusage(resource.RUSAGE_CHILDREN)
        s = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_utime + r.ru_stime + s.ru_utime + s.ru_stime

    def result(self) -> dict:
        wall = time.perf_counter() - self.t0
        busy1, steal1 = self._stat()
        busy, own = busy1 - self.busy0, self._own() - self.own0
        return {"wall_s": wall, "machine_busy_cpu_s": busy, "own_cpu_s": own, "steal_cpu_s": steal1 - self.steal0,
                "foreign_cpu_s": max(busy - own, 0.0), "foreign_cpu_share": max(busy - own, 0.0) / wall,
                "loadavg_end": open("/proc/loadavg", encoding="utf-8").read().split()[:3]}


def wait_quiet(max_wait_s: float, log, threshold: float = 0.15, sample_s: float = 2.0) -> float:
    """Wait (up to ``max_wait_s``) until other processes use < ``threshold`` of one CPU; returns the share
    seen in the last sample. With ``max_wait_s`` = 0 it only samples."""
    deadline = time.monotonic() + max_wait_s
    while True:
        watch = CpuWatch()
        time.sleep(sample_s)
        share = watch.result()["foreign_cpu_share"]
        if share < threshold or time.monotonic() >= deadline:
            return share
        log(f"machine busy ({share * 100:.0f}% of one CPU used by other processes); waiting")
        time.sleep(8.0)


def _median(values: list[float]) -> float:
    return statistics.median(values)


def bench_lockstep(repeats: int, log, quiet_s: float) -> dict:
    wait_quiet(quiet_s, log)
    log("warm-up: one untimed `sr-mav mission` (numba cache)")
    run_cli("mission", "--governor", GOVERNOR, "--seed", str(SEED), "--json")
    fly_runs, mission_runs = [], []
    watch = CpuWatch()
    for i in range(repeats):
        m, m_cmd = run_cli("mission", "--governor", GOVERNOR, "--seed", str(SEED), "--json")
        mission_runs.append({**{k: m[k] for k in (*PARITY_KEYS, "wall_s", "reached_goal")}, "cmd_wall_s": m_cmd})
        run_watch = CpuWatch()
        f, f_cmd = run_cli("fly", "--clock", "lockstep", "--governor", GOVERNOR, "--seed", str(SEED), "--json",
                           ok_codes=(0, 1))
        foreign = run_watch.result()["foreign_cpu_share"]
        fly_runs.append({**{k: f[k] for k in (*PARITY_KEYS, "wall_s", "reached_goal")}, "cmd_wall_s": f_cmd,
                         "fc_ticks": f["fc"]["fc_ticks"],
                         "lockstep_fallbacks": f["fc"]["counters"]["lockstep_fallbacks"],
                         "bad_frames": f["fc"]["counters"]["bad_frames"] + f["companion"]["bad_frames"],
                         "ack_retries": f["companion"]["ack_retries"],
                         "reaction_latency_ms": f["companion"]["reaction_latency_ms"],
                         "foreign_cpu_share": foreign})
        log(f"lockstep {i + 1}/{repeats}: fly wall_s {f['wall_s']:.2f} s (command {f_cmd:.2f} s), "
            f"mission wall_s {m['wall_s']:.3f} s (command {m_cmd:.2f} s); others used {foreign * 100:.0f}% of a CPU")

    def stats(runs: list[dict]) -> dict:
        wall = _median([r["wall_s"] for r in runs])
        cmd = _median([r["cmd_wall_s"] for r in runs])
        t = runs[0]["mission_time_s"]
        return {"mission_time_s": t, "wall_s_median": wall, "wall_s_min": min(r["wall_s"] for r in runs),
                "wall_s_max": max(r["wall_s"] for r in runs), "rtf": t / wall,
                "cmd_wall_s_median": cmd, "cmd_rtf": t / cmd}

    cpu = watch.result()
    fly, mission = stats(fly_runs), stats(mission_runs)
    parity = {k: {"fly": sorted({r[k] for r in fly_runs}), "mission": sorted({r[k] for r in mission_runs})}
              for k in PARITY_KEYS}
    parity_ok = all(len(v["fly"]) == 1 and v["fly"] == v["mission"] for v in parity.values())
    return {
        "repeats": repeats, "fly": fly, "mission": mission,
        "ratio_wall_fly_over_mission": fly["wall_s_median"] / mission["wall_s_median"],
        "ratio_cmd_fly_over_mission": fly["cmd_wall_s_median"] / mission["cmd_wall_s_median"],
        "parity": parity, "parity_ok": parity_ok, "cpu": cpu,
        "all_reached_goal": all(r["reached_goal"] for r in fly_runs + mission_runs),
        "fly_runs": fly_runs, "mission_runs": mission_runs,
    }


def bench_startup(repeats: int, log) -> dict:
    walls = []
    for _ in range(repeats):
        _, wall = run_cli("sim", "--clock", "realtime", "--duration", "0.01", "--companion", "none",
                          "--gcs", "none", "--seed", str(SEED))
        walls.append(wall)
    log(f"start-up probe: FC process, 1 tick, no links: median {_median(walls):.2f} s")
    return {"fc_process_cmd_wall_s_median": _median(walls), "runs": walls}


def bench_realtime(speedup: float, log, quiet_s: float) -> dict:
    wait_quiet(quiet_s, log)
    log(f"real time: one full `sr-mav fly --clock realtime --speedup {speedup:g}` (about "
        f"{140 / speedup:.0f} s of wall time plus start-up)")
    watch = CpuWatch()
    f, f_cmd = run_cli("fly", "--clock", "realtime", "--speedup", repr(speedup), "--governor", GOVERNOR,
                       "--seed", str(SEED), "--json", ok_codes=(0, 1))
    return {"speedup": speedup, "mission_time_s": f["mission_time_s"], "cycles": f["cycles"],
            "max_pnorm_mc": f["max_pnorm_mc"], "reached_goal": f["reached_goal"], "wall_s": f["wall_s"],
            "cmd_wall_s": f_cmd, "fc_ticks": f["fc"]["fc_ticks"],
            "tick_lateness_ms": f["fc"]["tick_lateness_ms"],
            "reaction_latency_ms": f["companion"]["reaction_latency_ms"],
            "counters": f["fc"]["counters"], "ack_retries": f["companion"]["ack_retries"],
            "ack_failures": f["companion"]["ack_failures"], "cpu": watch.result()}


def verdicts(res: dict) -> dict:
    ls, rt = res["lockstep"], res.get("realtime")
    out = {"lockstep_rtf_ge_20": ls["fly"]["rtf"] >= TARGET_RTF,
           "lockstep_cmd_rtf_ge_20": ls["fly"]["cmd_rtf"] >= TARGET_RTF,
           "parity": ls["parity_ok"]}
    if rt is not None:
        out["fc_tick_lateness_p99_le_2ms"] = rt["tick_lateness_ms"]["p99"] <= TARGET_P99_MS
        out["companion_reaction_p99_le_2ms"] = rt["reaction_latency_ms"]["p99"] <= TARGET_P99_MS
        out["realtime_is_full_speed"] = rt["speedup"] == 1.0
    return out


def _yn(ok: bool) -> str:
    return "met" if ok else "NOT met"


def _print_cpu(cpu: dict) -> None:
    print(f"other processes' CPU during this phase: {cpu['foreign_cpu_s']:.1f} CPU-s over {cpu['wall_s']:.0f} s "
          f"({cpu['foreign_cpu_share'] * 100:.0f}% of one CPU), hypervisor steal {cpu['steal_cpu_s']:.1f} CPU-s; "
          f"load average at end {' '.join(cpu['loadavg_end'])}")


def print_table(res: dict) -> None:
    m = res["machine"]
    print(f"machine: {m['cpu_model'] or '?'}, {m['cpu_count']} CPUs ({m['cpus_usable']} usable), {m['platform']}")
    print(f"python {m['python']}, numpy {m['numpy']}, pymavlink {m['pymavlink']}, sr-mav {m['sr_mav']}")
    c = res.get("code", {})
    print(f"code: HEAD {c.get('head', '?')}"
          + (f", modified: {' '.join(c['modified'])}" if c.get("modified") else ", clean"))
    ls, v = res["lockstep"], res["verdicts"]
    f, mi = ls["fly"], ls["mission"]
    print()
    print(f"Lockstep, {GOVERNOR} seed {SEED}, {ls['repeats']} repeats (medians)")
    print("| run | mission time (s) | wall_s (s) | x real time | whole command (s) | x real time (command) |")
    print("|---|---:|---:|---:|---:|---:|")
    print(f"| fly --clock lockstep (2 processes, UDP) | {f['mission_time_s']:.2f} | {f['wall_s_median']:.2f} "
          f"| {f['rtf']:.1f}x | {f['cmd_wall_s_median']:.2f} | {f['cmd_rtf']:.1f}x |")
    print(f"| mission (1 process) | {mi['mission_time_s']:.2f} | {mi['wall_s_median']:.3f} | {mi['rtf']:.0f}x "
          f"| {mi['cmd_wall_s_median']:.2f} | {mi['cmd_rtf']:.1f}x |")
    print(f"| ratio fly / mission | | {ls['ratio_wall_fly_over_mission']:.1f} | | "
          f"{ls['ratio_cmd_fly_over_mission']:.1f} | |")
    print(f"fly wall_s min/max: {f['wall_s_min']:.2f} / {f['wall_s_max']:.2f} s; per run: "
          + ", ".join(f"{r['wall_s']:.2f} s (others {r['foreign_cpu_share'] * 100:.0f}% CPU)" for r in ls["fly_runs"]))
    su = res["startup"]["fc_process_cmd_wall_s_median"]
    ticks = ls["fly_runs"][0]["fc_ticks"]
    loop = f["wall_s_median"] - su
    print(f"start-up probe (sr-mav sim, 1 tick, no links, whole command): {su:.2f} s; "
          f"fly wall_s minus this: {loop:.2f} s = {f['mission_time_s'] / loop:.1f}x real time, "
          f"{loop / ticks * 1000:.3f} ms per tick over {ticks} ticks (estimate)")
    _print_cpu(ls["cpu"])
    print()
    print("Parity fly vs mission:")
    for k, p in ls["parity"].items():
        print(f"  {k}: fly {p['fly']}  mission {p['mission']}")
    print(f"  -> {'identical' if ls['parity_ok'] else 'DIFFERENT'}; all reached goal: {ls['all_reached_goal']}")
    print()
    rt = res.get("realtime")
    if rt is not None:
        print(f"Real time, speed-up {rt['speedup']:g}: mission {rt['mission_time_s']:.2f} s, {rt['cycles']} cycles, "
              f"wall_s {rt['wall_s']:.1f} s, reached goal {rt['reached_goal']}")
        print("| figure | p50 (ms) | p99 (ms) | max (ms) | samples |")
        print("|---|---:|---:|---:|---:|")
        for name, key in (("FC tick lateness", "tick_lateness_ms"),
                          ("companion reaction latency", "reaction_latency_ms")):
            s = rt[key]
            print(f"| {name} | {s['p50']:.3f} | {s['p99']:.3f} | {s['max']:.3f} | {s['n']} |")
        c = rt["counters"]
        _print_cpu(rt["cpu"])
        print(f"bad frames {c['bad_frames']}, lockstep fallbacks {c['lockstep_fallbacks']}, "
              f"ack retries {rt['ack_retries']}, ack failures {rt['ack_failures']}")
        print()
    print("Targets:")
    print(f"  lockstep >= {TARGET_RTF:g}x real time (fly wall_s): {f['rtf']:.1f}x -> {_yn(v['lockstep_rtf_ge_20'])}; "
          f"whole command {f['cmd_rtf']:.1f}x -> {_yn(v['lockstep_cmd_rtf_ge_20'])}")
    if rt is not None:
        note = "" if v["realtime_is_full_speed"] else f" (at speed-up {rt['speedup']:g}, not the honest 1x run)"
        print(f"  FC tick lateness p99 <= {TARGET_P99_MS:g} ms: {rt['tick_lateness_ms']['p99']:.3f} ms -> "
              f"{_yn(v['fc_tick_lateness_p99_le_2ms'])}{note}")
        print(f"  companion reaction p99 <= {TARGET_P99_MS:g} ms: {rt['reaction_latency_ms']['p99']:.3f} ms -> "
              f"{_yn(v['companion_reaction_p99_le_2ms'])}{note}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="lockstep repeats of fly and of mission (default 3)")
    ap.add_argument("--realtime-speedup", type=float, default=1.0, metavar="S",
                    help="speed-up of the real-time run (default 1: the honest full-length run)")
    ap.add_argument("--no-realtime", action="store_true", help="skip the real-time run")
    ap.add_argument("--wait-quiet", type=float, default=0.0, metavar="S",
                    help="before each phase wait up to S s until other processes use < 15%% of one CPU "
                         "(default 0: do not wait; the CPU used by others is reported either way)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.realtime_speedup <= 0:
        ap.error("--repeats must be >= 1 and --realtime-speedup > 0")

    def log(text: str) -> None:
        print(f"[bench_sitl] {text}", file=sys.stderr, flush=True)

    res: dict = {"date": time.strftime("%Y-%m-%d"), "machine": machine_info(), "code": code_state(),
                 "command": " ".join(["python", "bench/bench_sitl.py", *(argv if argv is not None else sys.argv[1:])])}
    res["lockstep"] = bench_lockstep(args.repeats, log, args.wait_quiet)
    wait_quiet(args.wait_quiet, log)
    res["startup"] = bench_startup(args.repeats, log)
    if not args.no_realtime:
        res["realtime"] = bench_realtime(args.realtime_speedup, log, args.wait_quiet)
    res["verdicts"] = verdicts(res)
    if args.json:
        print(json.dumps(res))
    else:
        print_table(res)
    return 0


if __name__ == "__main__":
    sys.exit(main())
