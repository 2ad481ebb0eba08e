"""The companion's own flight log (``sr-mav companion --log``): its view of the link and the SR commands it sent.

The process opens it here and hands it to its :class:`~sr_mav.mavlink.link.MavLink` (every frame in and
out) and its :class:`~sr_mav.mavlink.companion_link.CompanionLink` (``/companion/sr_commands``), so
``sr_mav.mavlink`` writes a log without importing this package.
"""

from __future__ import annotations

import json

import pymavlink

from sr_mav import __version__
from sr_mav.config import SRMavConfig
from sr_mav.control.design import Design
from sr_mav.control.design_report import design_report, to_jsonable
from sr_mav.logs.recorder import LOG_FORMAT_VERSION, FlightRecorder


def open_companion_log(path: str, config: SRMavConfig, design: Design, governor: str, autopilot_url: str,
                       profile: str, origin_ned=(0.0, 0.0, 0.0)) -> FlightRecorder:
    """A recorder at ``path`` whose metadata says who wrote it (``role: companion``) and with which design.

    ``origin_ned``: where the mission's (0, 0, 0) is in the autopilot's frame (``--origin``); the frames on the
    wire are in the autopilot's frame, the design and the SR commands in mission coordinates."""
    run = {"format_version": LOG_FORMAT_VERSION, "role": "companion", "sr_mav": __version__,
           "pymavlink": pymavlink.__version__, "governor": governor,
           "autopilot_url": autopilot_url, "profile": profile,
           "dt_control_s": design.ticks.dt_control_s, "origin_ned": json.dumps([float(v) for v in origin_ned])}
    report = to_jsonable(design_report(design, reference_check=False))
    return FlightRecorder(path, {"run": run, "config": {k: json.dumps(v) for k, v in config.to_dict().items()},
                                 "design": {k: json.dumps(v) for k, v in report.items()}})
