"""How much a validation flight flies and how far it may widen a design (``sr-mav identify``).

Its own module, numpy-free, so that the CLI's parser can show the defaults without importing the validation.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ValidationConfig:
    """How much is flown and how the levels are narrowed."""

    cycles: int = 30
    """SR cycles per governor and round, at least: the mission is flown again until there are as many."""
    max_rounds: int = 4
    """Rounds of flights (each narrows what failed in the one before); a family still failing is refused."""
    headroom: float = 1.1
    """A flight passes with its worst value at most bound / headroom (the worst of the next flight is the
    worst of other noise); a widened margin aims at bound / headroom^2. Not for the paper's own baseline
    (margin 0) in its MC windows: it steps to the edge of E(rho_m) on the estimate by construction, so its
    bound there is rho_m itself."""
    max_margin: float = 0.8
    """The widest margin: a loop that needs more is refused (its steps would reach a fifth of rho_m)."""
    error_factor: float = 2.0
    """The estimation error another boot may have, in multiples of the largest seen in the flights:
    ``||x_hat - x||_P`` (the autopilot's estimate against the simulator's truth). ArduCopter SITL, identified
    design: at most 0.035-0.047 in the validation flights, 0.084-0.089 on fresh boots (an EKF yaw 1.5 deg
    off in its first minutes)."""
    max_rho_m: float = 0.5
    """rho_m is widened for the estimation error at most to this (E(rho_m) well inside E(1))."""
    cycle_timeout_s: float = 120.0
    """A flight whose next SR cycle has not come after this much of its mission time is stopped: the SC
    condition (the estimate within rho_s of the setpoint) does not hold on this autopilot, and the rest of the
    mission's time limit would only say so later (the reference design on PX4 SIH: 0 cycles in 600 s)."""
