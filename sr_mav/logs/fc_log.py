"""The FC's flight log: run, config and design metadata, per-tick state rows and SR events on the sim clock.

Built by the process shell (``sim/fc_process.py``) and handed to the FC's MAVLink endpoint, which calls
:meth:`FlightControllerLog.record_tick` after each tick's estimate has gone out and
:meth:`FlightControllerLog.event` for each core event; its links write their frames to :attr:`recorder`.
(``sr_mav.mavlink`` does not import ``sr_mav.logs``: the endpoint only knows these three names.)
"""

from __future__ import annotations

import json
import time

import pymavlink

from sr_mav import __version__
from sr_mav.config import SRMavConfig
from sr_mav.control.design import Design
from sr_mav.control.design_report import design_report, to_jsonable
from sr_mav.logs.recorder import LOG_FORMAT_VERSION, STATE_FIELDS, FlightRecorder
from sr_mav.mavlink.fc_telemetry import HOME_ALT_M, HOME_LAT_DEG, HOME_LON_DEG
from sr_mav.sr.fc_core import FCEvent, FlightControllerCore

EVENT_SCHEMA = {"tick": {"type": "integer"}, "t_s": {"type": "number"}, "kind": {"type": "string"},
                "detail": {"type": "string"}, "value": {"type": ["number", "null"]},
                "decided_tick": {"type": "integer"}}
"""``decided_tick`` only on a checkpoint whose decision tick is known (logs before SR protocol 2 lack it)."""


class FlightControllerLog:
    """The flight log: written here, or (``feed_fd``, from ``sr-mav fly``) streamed to the process that
    writes it in its idle time (:mod:`sr_mav.logs.feed`).

    :param path: the MCAP file (never overwritten)
    :param config: the run's configuration, recorded as metadata
    :param design: its matrices and timing
    :param core: the simulated autopilot whose clock stamps every record
    :param seed: sensor-noise seed, for the ``run`` metadata (as are ``attack``, ``clock`` and ``speedup``)
    :param feed_fd: write end of the record stream of ``sr-mav fly``, or None to write the file here
    """

    def __init__(self, path: str, config: SRMavConfig, design: Design, core: FlightControllerCore, seed: int,
                 attack: str | None, clock: str, speedup: float, feed_fd: int | None = None):
        self.design = design
        self.core = core
        report = to_jsonable(design_report(design, reference_check=False))
        design_meta = {k: json.dumps(v) for k, v in report.items()}
        run = {"format_version": LOG_FORMAT_VERSION, "sr_mav": __version__, "pymavlink": pymavlink.__version__,
               "seed": seed, "attack": attack or "none", "clock": clock, "speedup": speedup,
               "dt_control_s": design.ticks.dt_control_s,
               "protected_margin_ticks": core.protected_margin_ticks, "home_lat_deg": HOME_LAT_DEG,
               "home_lon_deg": HOME_LON_DEG, "home_alt_m": HOME_ALT_M}
        cfg = {k: json.dumps(v) for k, v in config.to_dict().items()}
        self.boot_epoch_ns = time.time_ns()
        """Wall time of tick 0: record times are this plus the simulation time."""
        run["boot_epoch_ns"] = self.boot_epoch_ns
        metadata = {"run": run, "config": cfg, "design": design_meta}
        clock_ns = lambda: self.boot_epoch_ns + core.time_boot_ms * 1_000_000  # noqa: E731
        if feed_fd is not None:
            from sr_mav.logs.feed import FeedBackend

            self.recorder = FlightRecorder(path, metadata, clock=clock_ns, backend=FeedBackend(feed_fd, path))
        else:
            self.recorder = FlightRecorder(path, metadata, clock=clock_ns)
        self._rows = None

    def record_tick(self) -> None:
        """Ground truth, estimate and ||x - x_sp||_P^2 of the tick just simulated, on the sim clock."""
        core, rec = self.core, self.recorder
        if self._rows is None:
            number = {"type": "number"}
            state = {"t_s": number, **{f: number for f in STATE_FIELDS}}
            pnorm = {"t_s": number, "pnorm": number, "phase": {"type": "string"}, "sp_x": number, "sp_y": number,
                     "sp_z": number, "rho_s": number, "rho_m": number}
            self._rows = (rec.rows("/sim/truth", "sr_mav.State", state),
                          rec.rows("/fc/estimate", "sr_mav.State", state),
                          rec.rows("/sr/pnorm", "sr_mav.PNorm", pnorm, strings=("phase",)))
            self._tick_rows = rec.row_group(self._rows)
            from sr_mav.logs.foxglove import ellipsoid_axes

            shadow = ellipsoid_axes(self.design.p, self.design.config.sr.rho_m)
            rec.viz(rec.clock(), {"rho": shadow.rho, "semi_axes_m": shadow.semi_axes_m.tolist(),
                                  "orientation": list(shadow.orientation)},
                    self.design.goal_ned.tolist(), self._rows[0], self._rows[2])
        t_s = core.time_boot_ms / 1000
        sp, sr = core.legit_setpoint, self.design.config.sr
        rec.group_row(self._tick_rows, rec.clock(),
                      (t_s, *core.truth.tolist(), t_s, *core.estimate.tolist(), t_s, float(core.monitor.last),
                       core.sr_mode, float(sp[0]), float(sp[1]), float(sp[2]), sr.rho_s, sr.rho_m))

    def event(self, ev: FCEvent) -> None:
        """One core event on ``/sr/events``, at the time of its tick."""
        record = {"tick": ev.tick, "t_s": ev.tick * self.design.ticks.dt_control_s,
                  "kind": ev.kind, "detail": ev.detail, "value": ev.value}
        if ev.decided_tick is not None:
            record["decided_tick"] = ev.decided_tick
        self.recorder.json("/sr/events", "sr_mav.Event", record,
                           self.boot_epoch_ns + ev.tick * self.core.dt_ms * 1_000_000, EVENT_SCHEMA)
