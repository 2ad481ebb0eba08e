"""``sr-mav ardupilot-applet DIR``: the onboard SR applet for ArduCopter, and the parameters that run it.

``DIR/scripts/sr_fc.lua`` is the applet (package data, ``sr_mav/autopilots/ardupilot/sr_fc.lua``) with the
defaults of its ``SRFC_*`` parameters set from the configuration, so the timing the autopilot enforces is the
one the companion's supervisor counts. ``DIR/sr_fc.parm`` turns scripting on with enough heap, and lists the
same ``SRFC_*`` values: ArduCopter applies a defaults file only to parameters that exist at boot, and the
applet creates its own later, so the script's defaults are what a fresh autopilot runs, and the file is for a
ground station's ``param load`` on a board whose saved values differ. ArduCopter SITL boots with both from
that folder (``EXTRA_DEFAULTS=DIR/sr_fc.parm run-arducopter PORT -w``); a real board takes the script in
``APM/scripts/`` on its SD card and the parameters from a ground station (docs/autopilots.md).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from sr_mav.config import SRMavConfig
from sr_mav.errors import UsageError

APPLET_NAME = "sr_fc.lua"
PARM_NAME = "sr_fc.parm"
SCRIPT_HEAP_BYTES = 120_000
"""``SCR_HEAP_SIZE``: the applet with its receive queue runs in this (ArduCopter's default, 43-100 kB by
board, is too small on some)."""
PARAM_PREFIX = "SRFC_"
ATTACK_CODES = {"none": 0, "hijack": 1, "freeze": 2, "spoof": 3}
"""``SRFC_ATTACK``: the attacks the applet can inject during MC windows (experiments only)."""


def applet_source() -> str:
    """The applet's Lua text, as shipped."""
    return resources.files("sr_mav.autopilots.ardupilot").joinpath(APPLET_NAME).read_text(encoding="utf-8")


def applet_version(source: str | None = None) -> str:
    """The ``VERSION`` the applet reports (STATUSTEXT at boot, NAMED_VALUE_INT ``SR_APPLET``)."""
    match = re.search(r'^local VERSION = "([0-9.]+)"', applet_source() if source is None else source, re.M)
    if match is None:
        raise RuntimeError("sr_fc.lua has no VERSION line")
    return match.group(1)


def version_code(version: str) -> int:
    """``major * 10000 + minor * 100 + patch``: how ``SR_APPLET`` carries a version (the inverse of
    :func:`sr_mav.mavlink.protocol.version_text`)."""
    major, minor, patch = (int(part) for part in version.split("."))
    return major * 10000 + minor * 100 + patch


@dataclass(frozen=True)
class AppletSettings:
    """The attack an experiment injects through the applet (``SRFC_ATTACK``, ``SRFC_ATK_PWM``,
    ``SRFC_SPOOF_M``, ``SRFC_ATK_LEN``); none by default."""

    attack: str = "none"
    hijack_pwm_us: float = 50.0
    spoof_offset_m: float = 5.0
    attack_length_s: float = 0.0
    """0: exactly the MC window; longer: the attack outlives the rollback (the comparison without SR)."""


_PARAM_LINE = re.compile(r'^(  \{"(\w+)", )([^,]+)(, ([^,]+), ([^}]+)\},)', re.M)
"""One entry of the applet's ``PARAMS`` table: name, default, lowest, highest (the one place they are set)."""


def applet_ranges(source: str | None = None) -> dict[str, tuple[float, float, float]]:
    """``SRFC_NAME``: (default, lowest, highest) of each applet parameter, read from its ``PARAMS`` table."""
    text = applet_source() if source is None else source
    return {PARAM_PREFIX + m[2]: (float(m[3]), float(m[5]), float(m[6])) for m in _PARAM_LINE.finditer(text)}


def applet_parameters(config: SRMavConfig, settings: AppletSettings = AppletSettings()) -> dict[str, float]:
    """Every parameter ``sr_fc.parm`` sets, in file order: scripting, then ``SRFC_*`` from the configuration;
    a value the applet would not take (outside its range: it would read its default instead) is one line."""
    if settings.attack not in ATTACK_CODES:
        raise UsageError(f"unknown attack {settings.attack!r} (choose from: {', '.join(ATTACK_CODES)})")
    sr = config.sr
    srfc = {"SRFC_ENABLE": 1, "SRFC_T_MC": sr.t_mc_s, "SRFC_T_RB": sr.t_rb_s, "SRFC_CP_AGE": sr.cp_max_age_s,
            "SRFC_TICK_MS": round(config.control.dt_control_s * 1000),
            "SRFC_ATTACK": ATTACK_CODES[settings.attack], "SRFC_ATK_PWM": settings.hijack_pwm_us,
            "SRFC_SPOOF_M": settings.spoof_offset_m, "SRFC_ATK_LEN": settings.attack_length_s}
    ranges = applet_ranges()
    for name, value in srfc.items():
        _, lo, hi = ranges[name]
        if not (math.isfinite(value) and lo <= value <= hi):
            raise UsageError(f"{name} = {value:g} is outside what the applet takes ({lo:g} to {hi:g})")
    return {"SCR_ENABLE": 1, "SCR_HEAP_SIZE": SCRIPT_HEAP_BYTES, **srfc}


def configured_source(params: dict[str, float], source: str | None = None) -> str:
    """The applet's text with the defaults of its ``SRFC_*`` parameters replaced by ``params``' values."""
    def default(m: re.Match) -> str:
        value = params.get(PARAM_PREFIX + m[2])
        return m[0] if value is None else f"{m[1]}{value!r}{m[4]}"

    return _PARAM_LINE.sub(default, applet_source() if source is None else source)


def write_applet(directory: str | Path, config: SRMavConfig, settings: AppletSettings = AppletSettings()
                 ) -> tuple[Path, Path]:
    """``directory/scripts/sr_fc.lua`` and ``directory/sr_fc.parm``; returns both paths."""
    root = Path(directory)
    params = applet_parameters(config, settings)
    try:
        (root / "scripts").mkdir(parents=True, exist_ok=True)
        script = root / "scripts" / APPLET_NAME
        script.write_text(configured_source(params), encoding="utf-8")
        parm = root / PARM_NAME
        lines = [f"# sr-mav {APPLET_NAME} {applet_version()}: scripting on at boot; the SRFC_* values are also the "
                 "script's defaults (for 'param load' on a board with other saved values)"]
        lines += [f"{name} {value:g}" for name, value in params.items()]
        parm.write_text("\n".join(lines) + "\n", encoding="utf-8")
    except OSError as exc:
        raise UsageError(f"cannot write the applet into {root}: {exc.strerror or exc}") from None
    return script, parm
