"""The FC's MAVLink parameters: what a ground station lists, reads and (for two of them) sets.

Most are read-only records of the run (seed, noise, SR timing, ``SR_PROT_MARGIN``); ``SR_COMP_TMO`` is
live: setting it (within :data:`COMP_TMO_BOUNDS`, while disarmed) retunes the companion failsafe.
"""

from __future__ import annotations

from dataclasses import dataclass

from sr_mav.config import SRMavConfig
from sr_mav.mavlink import validate as v
from sr_mav.mavlink.protocol import FC_SYSTEM_ID, mavlink
from sr_mav.sr.fc_core import FlightControllerCore

#: SR_COMP_TMO's range in control ticks: a failsafe after 0.1 .. 5 s of companion silence (0 = off is
#: only the reading with ``--companion none``, never a value to set).
COMP_TMO_BOUNDS = (10.0, 500.0)


@dataclass
class Param:
    value: float
    ptype: int
    writable: bool = False
    doc: str = ""
    bounds: tuple[float, float] = (0.0, float("inf"))
    """A PARAM_SET outside is refused (nothing stored); writable ones are read-only while armed."""


def make_params(config: SRMavConfig, core: FlightControllerCore, seed: int, attack: str | None,
                speedup: float) -> dict[str, Param]:
    """The parameter table in the order PARAM_REQUEST_LIST sends it (the order gives each its index)."""
    real, i32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32
    sr = config.sr
    return {
        "SYSID_THISMAV": Param(FC_SYSTEM_ID, i32, doc="MAVLink system id"),
        "SR_T_MC": Param(sr.t_mc_s, real, doc="mission-control window (s)"),
        "SR_T_RB": Param(sr.t_rb_s, real, doc="rollback duration (s)"),
        "SR_T_EST": Param(sr.t_est_s, real, doc="minimum secure control after a refresh (s)"),
        "SR_RHO_S": Param(sr.rho_s, real, doc="SC exit level"),
        "SR_RHO_M": Param(sr.rho_m, real, doc="MC safety level"),
        "SR_PROT_MARGIN": Param(core.protected_margin_ticks, i32,
                                doc="protected timer margin after T_MC (control ticks; 0: ends at T_MC)"),
        "SR_COMP_TMO": Param(core.companion_timeout_ticks or 0, i32, True,
                             "companion silence before the failsafe hold (control ticks, 0 = off)",
                             COMP_TMO_BOUNDS),
        "SIM_SEED": Param(seed, i32, doc="sensor-noise seed"),
        "SIM_NOISE": Param(config.noise.sigma, real, doc="position noise std (m)"),
        "SIM_ATTACK": Param(["none", "hijack", "freeze", "spoof"].index(attack or "none"), i32,
                            doc="attack in MC windows: 0 none, 1 hijack, 2 freeze, 3 spoof"),
        "SIM_SPEEDUP": Param(speedup, real, doc="real-time speed-up"),
    }


def param_value(params: dict[str, Param], name: str, index: int):
    """The PARAM_VALUE that reports one parameter (also the echo of a PARAM_SET)."""
    p = params[name]
    return mavlink.MAVLink_param_value_message(name.encode(), float(p.value), p.ptype, len(params), index)


def write_param(core: FlightControllerCore, name: str, p: Param, value: float) -> None:
    """Store a PARAM_SET value (finite, within the parameter's bounds) in the parameter's type, and hand the
    live ones to the core; :class:`~.validate.Refused` (nothing stored) for any other value."""
    lo, hi = p.bounds
    if p.ptype == mavlink.MAV_PARAM_TYPE_INT32:
        p.value = v.integer(v.finite(value, name, lo, hi), name, v.INT32)
    else:
        p.value = v.finite(value, name, lo, hi)
    if name == "SR_COMP_TMO":
        core.companion_timeout_ticks = int(p.value) or None
