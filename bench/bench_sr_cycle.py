#!/usr/bin/env python
"""Wall time to simulate one SR cycle (1.91 s of flight) in process, against straightforward references.

One run measures:

* ``mission``: the full baseline mission (``run_mission("baseline", seed=0)``); wall seconds per SR
  cycle (``wall_s / cycles``) and the real-time factor (``mission_time_s / wall_s``).
* ``fast``: one isolated SR cycle of 191 control ticks -- CP, 20 MC, 1 RB, 170 SC -- of sensors,
  :class:`FlightSoftware` and :meth:`QuadrotorPlant.advance` (numba RK4, 10 x 1 ms per tick).
* the same closed loop with the plant integrated by straightforward references, per 10 ms tick under a
  zero-order-hold, rotor-saturated wrench: ``scipy.integrate.solve_ivp`` (RK45, rtol 1e-6, atol 1e-9) on
  :func:`sr_mav.vehicle.dynamics.derivatives`, and a numpy fixed-step RK4 at 1 ms (with the compiled and with the
  uncompiled right-hand side).

Every path flies the same cycle from the same state with the same sensor-noise sequence, and the table
shows how far each reference's final state is from the fast path's.

Usage: ``python bench/bench_sr_cycle.py [--repeats N] [--ref-repeats M] [--json]``
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numba
import numpy as np
import scipy
from scipy.integrate import solve_ivp

from sr_mav.control.design import Design, build_design
from sr_mav.control.flight_software import FlightSoftware
from sr_mav.sr.governors import BaselineGovernor, governor_input, next_setpoint
from sr_mav.sr.mission import run_mission
from sr_mav.vehicle.dynamics import _derivatives, derivatives
from sr_mav.vehicle.plant import QuadrotorPlant
from sr_mav.vehicle.sensors import Sensors
from sr_mav.vehicle.state import N_STATES

TARGET_RTF = 200.0
TARGET_MS = 10.0
SEED = 0

#: Advances ``plant.state`` in place by one control tick under the commanded wrench ``u_cmd``.
TickStep = Callable[[QuadrotorPlant, np.ndarray], None]
Rhs = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


# --------------------------------------------------------------------------------------------------
# Plant integrators for one control tick


def fast_step(steps: int) -> TickStep:
    """The simulator's own path: :meth:`QuadrotorPlant.advance` (numba RK4, ``steps`` plant steps)."""

    def step(plant: QuadrotorPlant, u_cmd: np.ndarray) -> None:
        plant.advance(u_cmd, steps)

    return step


def solve_ivp_step(dt_s: float, rtol: float = 1e-6, atol: float = 1e-9) -> TickStep:
    """Reference: adaptive RK45 over one tick on the saturated wrench, held constant (zero-order hold)."""

    def step(plant: QuadrotorPlant, u_cmd: np.ndarray) -> None:
        u = plant.saturate(np.asarray(u_cmd, dtype=float))
        params = plant.params
        sol = solve_ivp(lambda _t, x: derivatives(x, u, params), (0.0, dt_s), plant.state,
                        method="RK45", rtol=rtol, atol=atol)
        if not sol.success:
            raise RuntimeError(f"solve_ivp failed: {sol.message}")
        plant.state[:] = sol.y[:, -1]

    return step


def _uncompiled_derivatives(x: np.ndarray, u: np.ndarray, params: np.ndarray) -> np.ndarray:
    """The plant's right-hand side run as plain Python (numba's ``py_func``), for a no-JIT reference."""
    out = np.empty(N_STATES)
    getattr(_derivatives, "py_func", _derivatives)(x, u, params, out)
    return out


def numpy_rk4_step(rhs: Rhs, dt_s: float, steps: int) -> TickStep:
    """Reference: classical RK4 written with numpy array operations, ``steps`` steps of ``dt_s``."""

    def step(plant: QuadrotorPlant, u_cmd: np.ndarray) -> None:
        u = plant.saturate(np.asarray(u_cmd, dtype=float))
        prm = plant.params
        x = plant.state.copy()
        for _ in range(steps):
            k1 = rhs(x, u, prm)
            k2 = rhs(x + 0.5 * dt_s * k1, u, prm)
            k3 = rhs(x + 0.5 * dt_s * k2, u, prm)
            k4 = rhs(x + dt_s * k3, u, prm)
            x = x + dt_s / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        plant.state[:] = x

    return step


# --------------------------------------------------------------------------------------------------
# One SR cycle


@dataclass
class CycleRig:
    """Everything one SR cycle needs, built fresh (outside the timed region) for every repetition."""

    design: Design
    plant: QuadrotorPlant
    fsw: FlightSoftware
    sensors: Sensors


def new_rig(design: Design, seed: int = SEED) -> CycleRig:
    """Vehicle hovering at the mission start, estimate exact, sensor noise seeded with ``seed``."""
    plant = QuadrotorPlant(design.airframe, design.config.control.dt_plant_s, design.start_state)
    sensors = Sensors(design.config.noise, np.random.default_rng(seed))
    return CycleRig(design, plant, FlightSoftware(design, design.start_state), sensors)


def cycle_ticks(design: Design) -> int:
    t = design.ticks
    return t.n_mc + t.n_rb + t.n_est


def fly_cycle(rig: CycleRig, step: TickStep) -> np.ndarray:
    """CP (baseline governor step + checkpoint), then n_mc MC, n_rb RB and n_est SC ticks; returns the state."""
    d, fsw, plant, sensors = rig.design, rig.fsw, rig.plant, rig.sensors
    sr = d.config.sr
    inp = governor_input(fsw.estimate, fsw.setpoint, d.goal_state, d.p, sr)
    setpoint, _ = next_setpoint(fsw.setpoint, d.goal_state, BaselineGovernor().alpha(inp), d.p)
    fsw.set_setpoint(setpoint)
    fsw.checkpoint()
    for tick in range(cycle_ticks(d)):
        if tick == d.ticks.n_mc:
            fsw.begin_rollback()
        u = fsw.tick(sensors.measure(plant.state))
        step(plant, u)
    return plant.state.copy()


def time_cycles(design: Design, step: TickStep, repeats: int) -> tuple[list[float], np.ndarray]:
    """Seconds per cycle of ``repeats`` timed cycles (after one untimed warm-up) and the final state."""
    fly_cycle(new_rig(design), step)  # warm-up: JIT compile / cache load, first-call overheads
    times: list[float] = []
    final = np.empty(N_STATES)
    for _ in range(repeats):
        rig = new_rig(design)
        gc.collect()
        t0 = time.perf_counter()
        final = fly_cycle(rig, step)
        times.append(time.perf_counter() - t0)
    return times, final


# --------------------------------------------------------------------------------------------------
# Results


@dataclass
class PathResult:
    """One row of the table."""

    name: str
    description: str
    repeats: int
    ms_per_cycle_median: float
    ms_per_cycle_min: float
    realtime_factor: float
    fast_speedup: float | None = None
    """Median reference time over median fast-path time (None for the fast path and the mission)."""
    max_abs_state_diff: float | None = None
    """``max |x_ref - x_fast|`` over the 12 states at the end of the cycle."""


def path_result(name: str, description: str, times: list[float], flight_s: float) -> PathResult:
    med = statistics.median(times)
    return PathResult(name, description, len(times), med * 1e3, min(times) * 1e3, flight_s / med)


def bench_mission(repeats: int) -> tuple[PathResult, dict]:
    """Full baseline mission, seed 0: median over ``repeats`` runs after one warm-up run."""
    run_mission("baseline", seed=SEED)
    summaries = [run_mission("baseline", seed=SEED)[0] for _ in range(repeats)]
    walls = [s.wall_s for s in summaries]
    s = summaries[0]
    med = statistics.median(walls)
    row = PathResult("mission", "run_mission('baseline', seed=0), wall_s / cycles", repeats,
                     med / s.cycles * 1e3, min(walls) / s.cycles * 1e3, s.mission_time_s / med)
    info = {"cycles": s.cycles, "mission_time_s": s.mission_time_s, "reached_goal": s.reached_goal,
            "wall_s_median": med, "wall_s_all": walls, "mean_cycle_flight_s": s.mission_time_s / s.cycles,
            "ms_per_1p91s_flight": 1.91 / (s.mission_time_s / med) * 1e3}
    return row, info


def machine_info() -> dict:
    model = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            model = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), "")
    except OSError:
        pass
    return {"processor": platform.processor() or platform.machine(), "cpu_model": model,
            "cpu_count": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
            "numpy": np.__version__, "scipy": scipy.__version__, "numba": numba.__version__}


def run(repeats: int, ref_repeats: int, with_uncompiled: bool) -> dict:
    """Every benchmark of this file; returns the JSON-able report."""
    design = build_design()
    ctl = design.config.control
    steps = design.plant_steps_per_tick
    n_ticks = cycle_ticks(design)
    flight_s = n_ticks * design.ticks.dt_control_s

    mission_row, mission_info = bench_mission(repeats)
    fast_times, x_fast = time_cycles(design, fast_step(steps), repeats)
    fast = path_result("fast", f"FlightSoftware.tick + QuadrotorPlant.advance (numba RK4, {steps} x "
                       f"{ctl.dt_plant_s * 1e3:g} ms)", fast_times, flight_s)

    refs: list[tuple[str, str, TickStep]] = [
        ("solve_ivp", "scipy solve_ivp RK45 rtol 1e-6 atol 1e-9 per tick, jitted derivatives",
         solve_ivp_step(ctl.dt_control_s)),
        ("numpy_rk4", f"numpy RK4 {ctl.dt_plant_s * 1e3:g} ms, jitted derivatives",
         numpy_rk4_step(derivatives, ctl.dt_plant_s, steps)),
    ]
    if with_uncompiled:
        refs.append(("numpy_rk4_nojit", f"numpy RK4 {ctl.dt_plant_s * 1e3:g} ms, uncompiled derivatives",
                     numpy_rk4_step(_uncompiled_derivatives, ctl.dt_plant_s, steps)))
    rows = [mission_row, fast]
    for name, desc, step in refs:
        times, x_ref = time_cycles(design, step, ref_repeats)
        row = path_result(name, desc, times, flight_s)
        row.fast_speedup = row.ms_per_cycle_median / fast.ms_per_cycle_median
        row.max_abs_state_diff = float(np.max(np.abs(x_ref - x_fast)))
        rows.append(row)

    return {
        "benchmark": "sr_cycle",
        "date": time.strftime("%Y-%m-%d"),
        "machine": machine_info(),
        "cycle": {"ticks": n_ticks, "n_mc": design.ticks.n_mc, "n_rb": design.ticks.n_rb,
                  "n_est": design.ticks.n_est, "flight_s": flight_s, "dt_control_s": ctl.dt_control_s,
                  "dt_plant_s": ctl.dt_plant_s, "noise_sigma": design.config.noise.sigma, "seed": SEED},
        "mission": mission_info,
        "target": {"realtime_factor_min": TARGET_RTF, "ms_per_cycle_max": TARGET_MS,
                   "met_by_fast": fast.ms_per_cycle_median <= TARGET_MS and fast.realtime_factor >= TARGET_RTF,
                   "met_by_mission_per_1p91s": mission_info["ms_per_1p91s_flight"] <= TARGET_MS},
        "paths": [asdict(r) for r in rows],
    }


def print_table(report: dict) -> None:
    m, c, mi, tg = report["machine"], report["cycle"], report["mission"], report["target"]
    print(f"SR cycle benchmark, {report['date']}")
    print(f"machine: {m['cpu_model'] or '?'} ({m['processor']}), {m['cpu_count']} CPUs, {m['platform']}")
    print(f"python {m['python']}, numpy {m['numpy']}, scipy {m['scipy']}, numba {m['numba']}")
    print(f"cycle: {c['ticks']} ticks = {c['flight_s']:.2f} s of flight (CP + {c['n_mc']} MC + {c['n_rb']} RB"
          f" + {c['n_est']} SC), control {c['dt_control_s'] * 1e3:g} ms, plant {c['dt_plant_s'] * 1e3:g} ms,"
          f" noise {c['noise_sigma']:g} m, seed {c['seed']}")
    print(f"mission: {mi['cycles']} cycles, {mi['mission_time_s']:.2f} s of flight "
          f"(mean cycle {mi['mean_cycle_flight_s']:.3f} s), wall {mi['wall_s_median']:.3f} s median, "
          f"= {mi['ms_per_1p91s_flight']:.2f} ms per 1.91 s of flight")
    print()
    head = (f"{'path':<16} {'N':>3} {'ms/cycle':>10} {'min ms':>10} {'x real time':>12} {'fast speed-up':>14} "
            f"{'max |dx|':>10}")
    print(head)
    print("-" * len(head))
    for r in report["paths"]:
        speed = f"{r['fast_speedup']:.1f}x" if r["fast_speedup"] is not None else "-"
        diff = f"{r['max_abs_state_diff']:.1e}" if r["max_abs_state_diff"] is not None else "-"
        print(f"{r['name']:<16} {r['repeats']:>3} {r['ms_per_cycle_median']:>10.3f} {r['ms_per_cycle_min']:>10.3f}"
              f" {r['realtime_factor']:>11.0f}x {speed:>14} {diff:>10}")
    print()
    for r in report["paths"]:
        print(f"  {r['name']:<16} {r['description']}")
    print()
    print(f"target: >= {tg['realtime_factor_min']:g}x real time, <= {tg['ms_per_cycle_max']:g} ms per cycle: "
          f"isolated cycle {'MET' if tg['met_by_fast'] else 'NOT MET'}, full mission per 1.91 s of flight "
          f"{'MET' if tg['met_by_mission_per_1p91s'] else 'NOT MET'}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20, help="timed repeats of the mission and the fast cycle")
    ap.add_argument("--ref-repeats", type=int, default=5, help="timed repeats of each reference cycle")
    ap.add_argument("--no-uncompiled", action="store_true", help="skip the numpy RK4 reference without numba")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.ref_repeats < 1:
        ap.error("--repeats and --ref-repeats must be >= 1")
    report = run(args.repeats, args.ref_repeats, not args.no_uncompiled)
    if args.json:
        json.dump(report, sys.stdout)
        print()
    else:
        print_table(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
