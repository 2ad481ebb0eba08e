"""The mission summary: the supervisor's half and the FC's half merged into one record (DESIGN.md).

No numpy and no numba: ``sr-mav fly``'s launcher merges the halves its two children wrote, and starts in
a few tens of milliseconds because it imports nothing heavier than this.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field


@dataclass
class MissionSummary:
    """The mission summary of DESIGN.md (pnorms are ``||x - x_sp||_P^2`` on ground truth)."""

    governor: str
    seed: int
    reached_goal: bool
    mission_time_s: float
    cycles: int
    max_pnorm_mc: float
    max_pnorm: float
    b_point_mean: float
    safety_violations: int
    left_safe_set: bool
    terminated: bool
    wall_s: float
    log: str | None = None
    noise_sigma: float = 0.0
    alpha_mean: float = 0.0
    b_point_max: float = 0.0
    final_error_m: float = 0.0
    attack: str = "none"
    max_pnorm_by_phase: dict = field(default_factory=dict)
    protected_timer_rollbacks: int = 0
    sr_commands: bool = True
    shield_interventions: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


def summarize(supervisor: dict, fc: dict, seed: int, wall_s: float, **extra) -> MissionSummary:
    """Merge the supervisor's half (timeline, governor) and the FC's half (ground truth) of a summary."""
    fields = {**supervisor, **fc, "seed": seed, "wall_s": wall_s, **extra}
    known = MissionSummary.__dataclass_fields__
    return MissionSummary(**{k: v for k, v in fields.items() if k in known})
