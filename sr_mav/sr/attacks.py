"""Attacks on the flight software during MC windows (the only time it is connected and vulnerable).

The attacker model is the one T_MC is certified against (``sr_mav.control.design.certified_attack_authority``):
the attacker owns the control software, but what it sends can move each rotor from hover by at most
``authority`` times the rotor's headroom (4.06 % for the reference design: the paper's T_MC = 200 ms
is not safe against more, see ``sr-mav design``). Each attack acts from CP until the rollback starts;
RB and the restored image end it.
"""

from __future__ import annotations

from abc import ABC
from typing import ClassVar

import numpy as np

from sr_mav.control.design import Design, attack_input_vertices, certified_attack_authority
from sr_mav.errors import UsageError


class Attack(ABC):
    """Hooks the FC core calls while it is in MC."""

    name: ClassVar[str]

    def __init__(self, design: Design, authority: float | None = None):
        self.design = design
        self.authority = certified_attack_authority(design) if authority is None else authority
        af = design.airframe
        self._mixer, self._mixer_inv = af.mixer(), np.linalg.inv(af.mixer())
        f_hover = af.hover_rotor_thrusts()
        h = np.minimum(f_hover, af.rotor_max_thrust_n - f_hover) * self.authority
        self._f_lo, self._f_hi = f_hover - h, f_hover + h

    def limit(self, u: np.ndarray) -> np.ndarray:
        """``u`` with every rotor clipped to the attacker's admissible band around hover."""
        return self._mixer @ np.clip(self._mixer_inv @ u, self._f_lo, self._f_hi)

    def begin(self, u_last: np.ndarray) -> None:  # noqa: B027 - an optional hook, empty by default
        """MC starts; ``u_last`` is the last output before the window."""

    def setpoint(self, setpoint: np.ndarray) -> np.ndarray:
        """The setpoint the compromised software works with instead of ``setpoint``."""
        return setpoint

    def output(self, u: np.ndarray, estimate: np.ndarray, setpoint: np.ndarray) -> np.ndarray:
        """The wrench the compromised software sends instead of ``u``."""
        return u

    def describe(self) -> dict:
        return {"attack": self.name, "authority": self.authority}


class HijackAttack(Attack):
    """The control output is replaced, every tick of MC, by the admissible input that pushes
    ``||x_hat - x_sp||_P^2`` up fastest (steepest ascent over the vertices of the attacker's input set)."""

    name = "hijack"

    def __init__(self, design: Design, authority: float | None = None):
        super().__init__(design, authority)
        self._w = attack_input_vertices(design, self.authority)  # (16, 4)
        self._pb_w = design.p @ design.b @ self._w.T  # (12, 16)
        self._first = int(np.argmax(np.linalg.norm(self._pb_w, axis=0)))

    def output(self, u, estimate, setpoint):
        e = estimate - setpoint
        gain = e @ self._pb_w
        best = int(np.argmax(gain)) if np.max(np.abs(gain)) > 1e-12 else self._first
        return self.design.u_hover + self._w[best]


class FreezeAttack(Attack):
    """The control output is frozen at its value when MC began (the clean controller's own output, so
    it is not limited further)."""

    name = "freeze"

    def begin(self, u_last):
        self._frozen = np.array(u_last)

    def output(self, u, estimate, setpoint):
        return self._frozen


class SpoofAttack(Attack):
    """A setpoint far off the path (5 m to the side) replaces the real one in the flight software for the
    whole window; the LQR chases it, and its output is limited to the attacker's admissible band."""

    name = "spoof"

    def __init__(self, design: Design, offset_m: float = 5.0, authority: float | None = None):
        super().__init__(design, authority)
        path = design.goal_ned - design.start_ned
        perpendicular = np.cross(path, [0.0, 0.0, 1.0])
        self.offset = offset_m * perpendicular / np.linalg.norm(perpendicular)
        self.offset_m = offset_m

    def setpoint(self, setpoint):
        spoofed = np.array(setpoint)
        spoofed[:3] += self.offset
        return spoofed

    def output(self, u, estimate, setpoint):
        return self.limit(u)

    def describe(self) -> dict:
        return {**super().describe(), "offset_m": self.offset_m}


ATTACKS = {a.name: a for a in (HijackAttack, FreezeAttack, SpoofAttack)}


def make_attack(name: str | None, design: Design) -> Attack | None:
    """An attack by its CLI name (``none`` or None for no attack)."""
    if name in (None, "", "none"):
        return None
    try:
        return ATTACKS[name](design)
    except KeyError:
        raise UsageError(f"unknown attack {name!r} (choose from: none, {', '.join(ATTACKS)})") from None
