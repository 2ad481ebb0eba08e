"""The FC's MAVLink parameters: what a ground station lists, reads and (for two of them) sets.

Most are read-only records of the run (seed, noise, SR timing); ``SR_PROT_MARGIN`` and ``SR_COMP_TMO``
are live: setting them retunes the core's protected timer and companion failsafe.
"""

from __future__ import annotations

from dataclasses import dataclass

from sr_mav.config import SRMavConfig
from sr_mav.mavlink import validate as v
from sr_mav.mavlink.protocol import FC_SYSTEM_ID, mavlink
from sr_mav.sr.fc_core import FlightControllerCore


@dataclass
class Param:
    value: float
    ptype: int
    writable: bool = False
    doc: str = ""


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
        "SR_PROT_MARGIN": Param(core.protected_margin_ticks, i32, True,
                                "protected timer margin after T_MC (control ticks)"),
        "SR_COMP_TMO": Param(core.companion_timeout_ticks or 0, i32, True,
                             "companion silence before the failsafe hold (control ticks, 0 = off)"),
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
    """Store a PARAM_SET value (finite, >= 0, an INT32's within int32) in the parameter's type, and hand the
    live ones to the core; :class:`~.validate.Refused` (nothing stored) for any other value."""
    if p.ptype == mavlink.MAV_PARAM_TYPE_INT32:
        p.value = v.integer(v.finite(value, name, 0.0), name, v.INT32)
    else:
        p.value = v.finite(value, name, 0.0)
    if name == "SR_PROT_MARGIN":
        core.protected_margin_ticks = int(p.value)
    elif name == "SR_COMP_TMO":
        core.companion_timeout_ticks = int(p.value) or None
