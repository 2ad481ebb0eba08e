"""What the paper's figures show, read off a recorded trace: setpoints, B points, MC windows, SR cycle points.

No matplotlib here: :mod:`sr_mav.logs.plots` draws with these, and so does ``docs/make_figures.py``.
Trace conventions (``sr_mav.sr.mission.MissionTrace``; ``sr_mav.logs.report`` rebuilds the same from a log):
sample ``k`` is tick ``k``, recorded at its end ``t_s[k] = (k + 1) dt``; an event at tick ``k`` happens at
``k dt``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sr_mav.config import MissionConfig, SRMavConfig
from sr_mav.vehicle.frames import ned_to_paper

MARKED_CYCLE = 1
"""The SR cycle whose A, B, C, D points are marked: the second one (0-based), as in the paper."""


def event_ticks(trace, action: str) -> list[int]:
    """The ticks of every ``action`` event (``checkpoint``, ``rollback``, ``resume``, ``finish``)."""
    return [tick for tick, a in trace.events if a == action]


def setpoints_paper(trace) -> np.ndarray:
    """The initial setpoint and the one chosen at every CP, as paper-frame positions."""
    ticks = [0] + event_ticks(trace, "checkpoint")
    return np.array([ned_to_paper(trace.setpoint[k][:3]) for k in ticks])


def pnorm_with_b_points(trace, dt: float):
    """Per-tick pnorm samples (time = end of tick) with each B point inserted at its CP instant.

    A CP at tick k changes the setpoint at t = k dt: the sample ending tick k-1 (old setpoint) and the
    B point (new setpoint) share that time, which draws the jump the paper calls A -> B.
    """
    cp_ticks = event_ticks(trace, "checkpoint")
    b_at = dict(zip(cp_ticks, trace.b_points))
    t, v = [0.0], [trace.pnorm[0]]
    for k, value in enumerate(trace.pnorm):
        if k in b_at:
            t.append(k * dt)
            v.append(b_at[k])
        t.append(trace.t_s[k])
        v.append(value)
    return np.array(t), np.array(v), np.array(cp_ticks) * dt, np.array(trace.b_points)


def line_distance(pos: np.ndarray, mission: MissionConfig | None = None) -> np.ndarray:
    """Distance (m) of each position from the straight line start -> goal (paper frame)."""
    cfg = mission or SRMavConfig().mission
    a, b = np.array(cfg.start), np.array(cfg.goal)
    d = (b - a) / np.linalg.norm(b - a)
    rel = pos - a
    return np.linalg.norm(rel - np.outer(rel @ d, d), axis=1)


def mc_windows(trace, dt: float) -> list[tuple[float, float]]:
    """(start, end) of every MC window: from the CP tick to the rollback tick."""
    out, start = [], None
    for tick, action in trace.events:
        if action == "checkpoint":
            start = tick * dt
        elif action == "rollback" and start is not None:
            out.append((start, tick * dt))
            start = None
    return out


@dataclass(frozen=True)
class CyclePoints:
    """One SR cycle's A, B, C, D points (the paper's p-norm example figure); times in s.

    * A: the local minimum where the setpoint is updated, the last sample before the CP (tick
      ``cp - 1``, old setpoint), at ``a_t = cp dt``;
    * B: the B point of the cycle, right after the CP with the new setpoint, at the same instant;
    * C: the end of MC / start of the rollback, the sample of the rollback tick;
    * D: the maximum during the following SC, before the next A (the last sample before the next CP).
    """

    cycle: int
    a_tick: int
    a_t: float
    a_v: float
    cp_tick: int
    b_t: float
    b_v: float
    c_tick: int
    c_t: float
    c_v: float
    d_tick: int
    d_t: float
    d_v: float
    next_a_tick: int | None
    """The next cycle's A (None when this is the last cycle)."""

    def labelled(self) -> list[tuple[str, float, float]]:
        """(label, t, value) of A, B, C, D."""
        return [("A", self.a_t, self.a_v), ("B", self.b_t, self.b_v), ("C", self.c_t, self.c_v),
                ("D", self.d_t, self.d_v)]


def sr_cycle_points(trace, dt: float, cycle: int = MARKED_CYCLE) -> CyclePoints:
    """The A, B, C, D points of SR cycle ``cycle`` (0-based: the ``cycle``-th CP) of a recorded trace."""
    cps = event_ticks(trace, "checkpoint")
    if not 0 <= cycle < len(cps):
        raise ValueError(f"the trace has {len(cps)} SR cycles, no cycle {cycle}")
    cp = cps[cycle]
    if cp < 1:
        raise ValueError("a CP at tick 0 has no A point")
    rollbacks = [k for k in event_ticks(trace, "rollback") if k > cp]
    next_cp = cps[cycle + 1] if cycle + 1 < len(cps) else None
    if not rollbacks or (next_cp is not None and rollbacks[0] > next_cp):
        raise ValueError(f"SR cycle {cycle} has no rollback")
    rb = rollbacks[0]
    end = next_cp if next_cp is not None else len(trace.pnorm)
    if not rb < len(trace.pnorm):
        raise ValueError(f"SR cycle {cycle} was not recorded up to its rollback")
    pnorm = trace.pnorm
    # SC samples after the rollback and before the next A (A = end - 1 when there is a next CP)
    sc = [k for k in range(rb + 1, end - 1 if next_cp is not None else end) if trace.mode[k] == "SC"]
    if not sc:  # the SC lasted a single tick: that tick is both D and the next A
        sc = [k for k in range(rb + 1, end) if trace.mode[k] == "SC"] or [rb]
    d = max(sc, key=lambda k: pnorm[k])
    a = cp - 1
    return CyclePoints(
        cycle=cycle, a_tick=a, a_t=float(trace.t_s[a]), a_v=float(pnorm[a]),
        cp_tick=cp, b_t=cp * dt, b_v=float(trace.b_points[cycle]),
        c_tick=rb, c_t=float(trace.t_s[rb]), c_v=float(pnorm[rb]),
        d_tick=d, d_t=float(trace.t_s[d]), d_v=float(pnorm[d]),
        next_a_tick=None if next_cp is None else next_cp - 1,
    )
