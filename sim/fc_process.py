"""``sr-mav sim``: the simulated flight controller as a MAVLink 2 autopilot on UDP.

A thin shell around :class:`sr_mav.sr.fc_core.FlightControllerCore`: it decodes commands, answers the
protocols ground stations expect (heartbeat, parameters, missions, FTP, timesync, message intervals),
streams telemetry on the simulation clock, and advances the core either in real time or in lockstep
with the companion. The wire surface is written down in ``docs/protocol.md``.
"""

from __future__ import annotations

import json
import math
import select
import signal
import sys
import time
from dataclasses import dataclass

import numpy as np

from sr_mav import __version__
from sr_mav.config import SRMavConfig
from sr_mav.control.design import build_design
from sr_mav.errors import UsageError
from sr_mav.mavlink.link import MavLink, freeze_startup_objects
from sr_mav.mavlink.protocol import (
    CMD_SR_CHECKPOINT,
    CMD_SR_ROLLBACK,
    FC_COMPONENT_ID,
    FC_SYSTEM_ID,
    SR_EVENT_CODES,
    SR_EVENT_NAME,
    SR_MODE_CODES,
    SR_MODE_NAME,
    SR_PROTOCOL_TAG,
    TYPE_MASK_POSITION_ONLY,
    check_position_target,
    euler_to_quaternion,
    mavlink,
    setpoint_state,
    uses_yaw,
)
from sr_mav.sr.attacks import make_attack
from sr_mav.sr.fc_core import ACCEPTED, DENIED, FlightControllerCore
from sr_mav.sr.mission import fc_summary
from sr_mav.sr.wire import GUIDED

#: Home of the local NED frame (Carnegie Mellon University, the authors' lab), ground level.
HOME_LAT_DEG = 40.4433
HOME_LON_DEG = -79.9436
HOME_ALT_M = 300.0
_EARTH_RADIUS_M = 6378137.0
_FORCE_DISARM = 21196.0

#: Default telemetry periods in control ticks (10 ms); SET_MESSAGE_INTERVAL changes them, 0 = off.
DEFAULT_PERIODS = {
    "HEARTBEAT": 100, "SYS_STATUS": 100, "SYSTEM_TIME": 100, "ATTITUDE": 1, "LOCAL_POSITION_NED": 1,
    "ODOMETRY": 1, "GLOBAL_POSITION_INT": 10, "SIM_STATE": 4, "HIL_STATE_QUATERNION": 0,
    "HOME_POSITION": 0, "NAMED_VALUE_INT": 10, "NAMED_VALUE_FLOAT": 10,
}
MESSAGE_IDS = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in DEFAULT_PERIODS}
MESSAGE_NAMES = {msg_id: name for name, msg_id in MESSAGE_IDS.items()}
#: Field names of the logged state (sr_mav.vehicle.dynamics order, Euler angles named as in MAVLink's ATTITUDE).
LOG_STATE_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "roll", "pitch", "yaw", "p", "q", "r")


EVENT_SCHEMA = {"tick": {"type": "integer"}, "t_s": {"type": "number"}, "kind": {"type": "string"},
                "detail": {"type": "string"}, "value": {"type": ["number", "null"]}}


@dataclass
class Param:
    value: float
    ptype: int
    writable: bool = False
    doc: str = ""


class FlightControllerProcess:
    """The FC process: links, clock, protocol handlers around one :class:`FlightControllerCore`.

    :param config: the run's configuration
    :param seed: sensor-noise seed
    :param attack: attack name during MC windows (or None)
    :param gcs_url: pymavlink URL of the ground-station link, or None
    :param companion_url: pymavlink URL of the companion link, or None
    :param clock: ``realtime`` or ``lockstep``
    :param speedup: simulation seconds per wall second in real time
    """

    def __init__(self, config: SRMavConfig, seed: int, attack: str | None, gcs_url: str | None,
                 companion_url: str | None, clock: str = "realtime", speedup: float = 1.0,
                 lockstep_timeout_s: float = 1.0, duration_s: float | None = None, verbose: bool = False,
                 sr_commands: bool = True, log_path: str | None = None, log_feed_fd: int | None = None):
        if clock == "lockstep" and companion_url in (None, "", "none"):
            raise UsageError("--clock lockstep needs a companion link: the FC advances only when it answers")
        self.design = build_design(config)
        self.core = FlightControllerCore(self.design, seed, make_attack(attack, self.design))
        self.core.plant.warm_up()
        if companion_url in (None, "", "none"):
            self.core.companion_timeout_ticks = None  # no companion, no companion failsafe
        self.clock = clock
        self.speedup = speedup
        self.lockstep_timeout_s = lockstep_timeout_s
        self.max_ticks = None if duration_s is None else int(round(duration_s / self.design.ticks.dt_control_s))
        self.verbose = verbose
        self.sr_commands = sr_commands
        """False: answer UNSUPPORTED to checkpoint/rollback, like a stock autopilot."""
        self.links: list[MavLink] = []
        self.gcs = self._open(gcs_url, "gcs")
        self.companion = self._open(companion_url, "companion")
        self.recorder = self._open_log(log_path, config, seed, attack, log_feed_fd) if log_path else None
        self._rows = None
        for link in self.links:
            link.recorder = self.recorder
        self.periods = {link.name: dict(DEFAULT_PERIODS) for link in self.links}
        """Telemetry periods per link: SET_MESSAGE_INTERVAL changes the requesting link's, as ArduPilot does."""
        self.params = self._make_params(config, seed, attack)
        self.counters = {"bad_frames": 0, "foreign_target": 0, "refused_setpoints": 0, "unsupported_commands": 0,
                         "lockstep_fallbacks": 0}
        self.lateness_ms: list[float] = []
        self._events_seen = 0
        self._last_heartbeat_wall = 0.0
        self._last_heartbeat_tick = -10**9
        self._ack_tick = -1
        self._lockstep_engaged = False
        self._stop = False
        self._boot_wall = time.monotonic()
        self._last_sr_mode = None
        self._instability_reported = False
        self._bad_reported: dict[str, int] = {}
        self._bad_report_wall: dict[str, float] = {}

    def _open_log(self, path: str, config: SRMavConfig, seed: int, attack: str | None, feed_fd: int | None):
        """The flight log: written here, or (``feed_fd``, from ``sr-mav fly``) streamed to the process
        that writes it in its idle time (:mod:`sr_mav.logs.feed`)."""
        import pymavlink

        from sr_mav.control.design_report import design_report, to_jsonable
        from sr_mav.logs.recorder import LOG_FORMAT_VERSION, FlightRecorder

        report = to_jsonable(design_report(self.design, reference_check=False))
        design = {k: json.dumps(v) for k, v in report.items()}
        run = {"format_version": LOG_FORMAT_VERSION, "sr_mav": __version__, "pymavlink": pymavlink.__version__,
               "seed": seed, "attack": attack or "none", "clock": self.clock, "speedup": self.speedup,
               "dt_control_s": self.design.ticks.dt_control_s,
               "protected_margin_ticks": self.core.protected_margin_ticks, "home_lat_deg": HOME_LAT_DEG,
               "home_lon_deg": HOME_LON_DEG, "home_alt_m": HOME_ALT_M}
        cfg = {k: json.dumps(v) for k, v in config.to_dict().items()}
        self._boot_epoch_ns = time.time_ns()
        run["boot_epoch_ns"] = self._boot_epoch_ns
        core = self.core
        metadata = {"run": run, "config": cfg, "design": design}
        clock = lambda: self._boot_epoch_ns + core.time_boot_ms * 1_000_000  # noqa: E731
        if feed_fd is not None:
            from sr_mav.logs.feed import FeedBackend

            return FlightRecorder(path, metadata, clock=clock, backend=FeedBackend(feed_fd, path))
        return FlightRecorder(path, metadata, clock=clock)

    def _record_tick(self) -> None:
        """Ground truth, estimate and ||x - x_sp||_P^2 of the tick just simulated, on the sim clock."""
        core, rec = self.core, self.recorder
        if self._rows is None:
            number = {"type": "number"}
            state = {"t_s": number, **{f: number for f in LOG_STATE_FIELDS}}
            pnorm = {"t_s": number, "pnorm": number, "phase": {"type": "string"}, "sp_x": number, "sp_y": number,
                     "sp_z": number, "rho_s": number, "rho_m": number}
            self._rows = (rec.rows("/sim/truth", "sr_mav.State", state),
                          rec.rows("/fc/estimate", "sr_mav.State", state),
                          rec.rows("/sr/pnorm", "sr_mav.PNorm", pnorm, strings=("phase",)))
            from sr_mav.logs.foxglove import ellipsoid_axes

            shadow = ellipsoid_axes(self.design.p, self.design.config.sr.rho_m)
            rec.viz(rec.clock(), {"rho": shadow.rho, "semi_axes_m": shadow.semi_axes_m.tolist(),
                                  "orientation": list(shadow.orientation)},
                    self.design.goal_ned.tolist(), self._rows[0], self._rows[2])
        truth, estimate, pnorm = self._rows
        t_ns = rec.clock()
        t_s = core.time_boot_ms / 1000
        rec.row(truth, t_ns, (t_s, *core.truth.tolist()))
        rec.row(estimate, t_ns, (t_s, *core.estimate.tolist()))
        sp, sr = core.legit_setpoint, self.design.config.sr
        rec.row(pnorm, t_ns, (t_s, float(core.monitor.last), core.sr_mode, float(sp[0]), float(sp[1]), float(sp[2]),
                              sr.rho_s, sr.rho_m))

    def _open(self, url: str | None, name: str) -> MavLink | None:
        if url in (None, "", "none"):
            return None
        link = MavLink(url, FC_SYSTEM_ID, FC_COMPONENT_ID, name)
        self.links.append(link)
        return link

    # --- parameters ---------------------------------------------------------------------------
    def _make_params(self, config: SRMavConfig, seed: int, attack: str | None) -> dict[str, Param]:
        real, i32 = mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_INT32
        sr = config.sr
        return {
            "SYSID_THISMAV": Param(FC_SYSTEM_ID, i32, doc="MAVLink system id"),
            "SR_T_MC": Param(sr.t_mc_s, real, doc="mission-control window (s)"),
            "SR_T_RB": Param(sr.t_rb_s, real, doc="rollback duration (s)"),
            "SR_T_EST": Param(sr.t_est_s, real, doc="minimum secure control after a refresh (s)"),
            "SR_RHO_S": Param(sr.rho_s, real, doc="SC exit level"),
            "SR_RHO_M": Param(sr.rho_m, real, doc="MC safety level"),
            "SR_PROT_MARGIN": Param(self.core.protected_margin_ticks, i32, True,
                                    "protected timer margin after T_MC (control ticks)"),
            "SR_COMP_TMO": Param(self.core.companion_timeout_ticks or 0, i32, True,
                                 "companion silence before the failsafe hold (control ticks, 0 = off)"),
            "SIM_SEED": Param(seed, i32, doc="sensor-noise seed"),
            "SIM_NOISE": Param(config.noise.sigma, real, doc="position noise std (m)"),
            "SIM_ATTACK": Param(["none", "hijack", "freeze", "spoof"].index(attack or "none"), i32,
                                doc="attack in MC windows: 0 none, 1 hijack, 2 freeze, 3 spoof"),
            "SIM_SPEEDUP": Param(self.speedup, real, doc="real-time speed-up"),
        }

    def _param_value(self, name: str, index: int):
        p = self.params[name]
        return mavlink.MAVLink_param_value_message(name.encode(), float(p.value), p.ptype, len(self.params), index)

    # --- sending ------------------------------------------------------------------------------
    def broadcast(self, msg) -> None:
        for link in self.links:
            link.queue(msg)

    def flush(self) -> None:
        for link in self.links:
            link.flush()

    def statustext(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.broadcast(mavlink.MAVLink_statustext_message(severity, text[:50].encode()))
        self.flush()
        self.log(text)

    def log(self, text: str) -> None:
        print(f"[fc {self.core.tick * self.design.ticks.dt_control_s:8.2f} s] {text}", file=sys.stderr, flush=True)

    def heartbeat(self):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.core.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        state = mavlink.MAV_STATE_ACTIVE if self.core.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                 base, self.core.mode, state, 3)

    def _global(self, ned: np.ndarray) -> tuple[float, float, float]:
        lat = HOME_LAT_DEG + math.degrees(ned[0] / _EARTH_RADIUS_M)
        lon = HOME_LON_DEG + math.degrees(ned[1] / (_EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
        return lat, lon, HOME_ALT_M - ned[2]

    def telemetry(self, name: str):
        core, t_ms = self.core, self.core.time_boot_ms
        est, truth = core.estimate, core.truth
        if name == "HEARTBEAT":
            return self.heartbeat()
        # Python floats, not numpy scalars: packed (and logged) every tick, they are several times cheaper
        if name == "ATTITUDE":
            return mavlink.MAVLink_attitude_message(t_ms, *est[6:12].tolist())
        if name == "LOCAL_POSITION_NED":
            return mavlink.MAVLink_local_position_ned_message(t_ms, *est[0:6].tolist())
        if name == "ODOMETRY":
            nan_cov = [float("nan")] + [0.0] * 20
            return mavlink.MAVLink_odometry_message(
                t_ms * 1000, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, *est[0:3],
                euler_to_quaternion(*est[6:9]), *est[3:6], *est[9:12], nan_cov, nan_cov, core.fsw.rollbacks,
                mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)
        if name == "GLOBAL_POSITION_INT":
            lat, lon, alt = self._global(est[:3])
            hdg = int(math.degrees(est[8]) % 360 * 100)
            return mavlink.MAVLink_global_position_int_message(
                t_ms, int(lat * 1e7), int(lon * 1e7), int(alt * 1000), int(-est[2] * 1000),
                int(est[3] * 100), int(est[4] * 100), int(est[5] * 100), hdg)
        if name == "SIM_STATE":
            lat, lon, alt = self._global(truth[:3])
            q = euler_to_quaternion(*truth[6:9])
            return mavlink.MAVLink_sim_state_message(
                *q, *truth[6:9], 0.0, 0.0, -self.design.airframe.gravity_m_s2, *truth[9:12], lat, lon, alt,
                0.0, 0.0, *truth[3:6], int(lat * 1e7), int(lon * 1e7))
        if name == "HIL_STATE_QUATERNION":
            lat, lon, alt = self._global(truth[:3])
            return mavlink.MAVLink_hil_state_quaternion_message(
                t_ms * 1000, euler_to_quaternion(*truth[6:9]), *truth[9:12], int(lat * 1e7), int(lon * 1e7),
                int(alt * 1000), *(int(v * 100) for v in truth[3:6]), 0, 0, 0, 0, 0)
        if name == "SYS_STATUS":
            sensors = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_GPS
                       | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
            errors = sum(link.bad_frames for link in self.links)
            return mavlink.MAVLink_sys_status_message(sensors, sensors, sensors, 0, 16800, -1, -1, 0,
                                                      min(errors, 65535), 0, 0, 0, 0)
        if name == "SYSTEM_TIME":
            return mavlink.MAVLink_system_time_message(int(time.time() * 1e6), t_ms)
        if name == "HOME_POSITION":
            return mavlink.MAVLink_home_position_message(int(HOME_LAT_DEG * 1e7), int(HOME_LON_DEG * 1e7),
                                                         int(HOME_ALT_M * 1000), 0, 0, 0, [1, 0, 0, 0], 0, 0, 0)
        if name == "NAMED_VALUE_INT":
            return mavlink.MAVLink_named_value_int_message(t_ms, SR_MODE_NAME, SR_MODE_CODES[core.sr_mode])
        if name == "NAMED_VALUE_FLOAT":
            return mavlink.MAVLink_named_value_float_message(t_ms, b"SIM_PNORM", core.monitor.last)
        raise KeyError(name)

    def publish(self, after_estimate=None) -> None:
        """Telemetry due at the current tick: the estimate first, in a datagram of its own so the
        companion can start on it at once, then ``after_estimate()`` if given (the tick's log rows, off
        the lockstep critical path), then everything else (heartbeat, streams, events)."""
        tick = self.core.tick
        built: dict[str, object] = {}
        for name in ("LOCAL_POSITION_NED", "ATTITUDE"):
            for link in self.links:
                period = self.periods[link.name][name]
                if period > 0 and tick % period == 0:
                    if name not in built:
                        built[name] = self.telemetry(name)
                    link.queue(built[name])
        self.flush()
        if after_estimate is not None:
            after_estimate()
        wall = time.monotonic()
        if tick - self._last_heartbeat_tick >= DEFAULT_PERIODS["HEARTBEAT"] or wall - self._last_heartbeat_wall >= 1.0:
            self.broadcast(self.heartbeat())
            self._last_heartbeat_tick, self._last_heartbeat_wall = tick, wall
        for link in self.links:
            for name, period in self.periods[link.name].items():
                if name in ("LOCAL_POSITION_NED", "ATTITUDE", "HEARTBEAT") or period <= 0 or tick % period:
                    continue
                if name not in built:
                    built[name] = self.telemetry(name)
                link.queue(built[name])
        self._publish_events()
        self.flush()

    def _publish_events(self) -> None:
        events = self.core.events
        while self._events_seen < len(events):
            ev = events[self._events_seen]
            self._events_seen += 1
            if self.recorder is not None:
                self.recorder.json("/sr/events", "sr_mav.Event",
                                   {"tick": ev.tick, "t_s": ev.tick * self.design.ticks.dt_control_s,
                                    "kind": ev.kind, "detail": ev.detail, "value": ev.value},
                                   self._boot_epoch_ns + ev.tick * self.core.dt_ms * 1_000_000, EVENT_SCHEMA)
            if ev.kind in SR_EVENT_CODES:
                self.broadcast(mavlink.MAVLink_named_value_int_message(
                    self.core.time_boot_ms, SR_EVENT_NAME, SR_EVENT_CODES[ev.kind]))
            loud = ev.kind in ("protected_timer", "failsafe", "failsafe_cleared", "refused", "armed", "disarmed",
                               "mode")
            if loud:
                severity = mavlink.MAV_SEVERITY_WARNING if ev.kind in ("protected_timer", "failsafe", "refused") \
                    else mavlink.MAV_SEVERITY_INFO
                self.statustext(f"{ev.kind.replace('_', ' ')}: {ev.detail}".strip(": "), severity)
            elif self.verbose:
                self.log(f"{ev.kind} {ev.detail}")
        if self.core.sr_mode != self._last_sr_mode:
            self._last_sr_mode = self.core.sr_mode
            self.broadcast(mavlink.MAVLink_named_value_int_message(self.core.time_boot_ms, SR_MODE_NAME,
                                                                    SR_MODE_CODES[self.core.sr_mode]))

    # --- receiving ----------------------------------------------------------------------------
    def handle(self, link: MavLink, msg) -> None:
        kind = msg.get_type()
        if link is self.companion:
            self.core.heard_from_companion()
        handler = getattr(self, f"_on_{kind.lower()}", None)
        if handler is not None:
            handler(link, msg)

    def _for_us(self, msg, kind: str) -> bool:
        target = getattr(msg, "target_system", 0)
        if target not in (0, FC_SYSTEM_ID):
            self.counters["foreign_target"] += 1
            if self.counters["foreign_target"] in (1, 10, 100) or self.counters["foreign_target"] % 1000 == 0:
                self.log(f"ignored {kind} for system {target} (we are {FC_SYSTEM_ID}); "
                         f"{self.counters['foreign_target']} so far")
            return False
        return True

    def _ack(self, link: MavLink, msg, result: int) -> None:
        link.send(mavlink.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                      msg.get_srcComponent()))

    def _on_command_long(self, link: MavLink, msg) -> None:
        if not self._for_us(msg, "COMMAND_LONG"):
            return
        self._ack(link, msg, self._command(link, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4,
                                                               msg.param5, msg.param6, msg.param7]))

    def _on_command_int(self, link: MavLink, msg) -> None:
        if not self._for_us(msg, "COMMAND_INT"):
            return
        self._ack(link, msg, self._command(link, msg.command, [msg.param1, msg.param2, msg.param3, msg.param4,
                                                               msg.x, msg.y, msg.z]))

    def _command(self, link: MavLink, command: int, p: list[float]) -> int:
        """Carry out one COMMAND_LONG/COMMAND_INT; the MAV_RESULT goes into its COMMAND_ACK."""
        core = self.core
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return core.arm(p[0] > 0.5, force=abs(p[1] - _FORCE_DISARM) < 0.5)
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            return core.set_mode(int(p[1]))
        if command == mavlink.MAV_CMD_NAV_TAKEOFF:
            if not core.armed or core.mode != GUIDED or not math.isfinite(p[6]) or not 0 < p[6] <= 100:
                return DENIED
            core.position_target(setpoint_state([core.legit_setpoint[0], core.legit_setpoint[1], -p[6]],
                                                core.legit_setpoint[8]))
            return ACCEPTED
        if command in (CMD_SR_CHECKPOINT, CMD_SR_ROLLBACK):
            if abs(p[0] - SR_PROTOCOL_TAG) > 0.5 or not self.sr_commands:
                self.counters["unsupported_commands"] += 1
                return mavlink.MAV_RESULT_UNSUPPORTED  # some other protocol on MAV_CMD_USER_n
            cycle = int(p[1])
            if command == CMD_SR_ROLLBACK:
                return core.sr_rollback(cycle)
            position = np.array(p[4:7], dtype=float)
            yaw = float(p[3]) if math.isfinite(p[3]) else 0.0
            problem = check_position_target(mavlink.MAV_FRAME_LOCAL_NED, TYPE_MASK_POSITION_ONLY, position, 0.0)
            if problem:
                self.counters["refused_setpoints"] += 1
                self.statustext(f"checkpoint refused: {problem}", mavlink.MAV_SEVERITY_WARNING)
                return DENIED
            return core.sr_checkpoint(cycle, setpoint_state(position, yaw))
        if command in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                       mavlink.MAV_CMD_GET_HOME_POSITION):
            msg_id = {mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                      mavlink.MAV_CMD_GET_HOME_POSITION: mavlink.MAVLINK_MSG_ID_HOME_POSITION}.get(command, int(p[0]))
            reply = self._requested(msg_id)
            if reply is None:
                return DENIED
            link.send(reply)
            return ACCEPTED
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            name = MESSAGE_NAMES.get(int(p[0]))
            if name is None:
                return DENIED
            interval_us, periods = p[1], self.periods[link.name]
            if interval_us < 0:
                periods[name] = 0
            elif interval_us == 0:
                periods[name] = DEFAULT_PERIODS[name]
            else:
                periods[name] = max(1, int(round(interval_us / 1e6 / self.design.ticks.dt_control_s)))
            return ACCEPTED
        self.counters["unsupported_commands"] += 1
        if self.counters["unsupported_commands"] <= 10 or self.verbose:
            self.log(f"command {command} unsupported")
        return mavlink.MAV_RESULT_UNSUPPORTED

    def _requested(self, msg_id: int):
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT)
            major, minor, patch = (int(v) for v in __version__.split("."))
            version = (major << 24) | (minor << 16) | (patch << 8) | 255
            return mavlink.MAVLink_autopilot_version_message(caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                             0, 0, 0)
        if msg_id in MESSAGE_NAMES:
            return self.telemetry(MESSAGE_NAMES[msg_id])
        return None

    def _on_set_mode(self, link: MavLink, msg) -> None:
        if self._for_us(msg, "SET_MODE"):
            self.core.set_mode(int(msg.custom_mode))

    def _on_set_position_target_local_ned(self, link: MavLink, msg) -> None:
        if not self._for_us(msg, "SET_POSITION_TARGET_LOCAL_NED"):
            return
        position = np.array([msg.x, msg.y, msg.z], dtype=float)
        if msg.coordinate_frame == mavlink.MAV_FRAME_LOCAL_OFFSET_NED:
            position = position + self.core.estimate[:3]
        elif msg.coordinate_frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED):
            # as ArduCopter: an offset from the current position, x forward / y right rotated by yaw
            c, s_ = math.cos(self.core.estimate[8]), math.sin(self.core.estimate[8])
            position = self.core.estimate[:3] + np.array([c * msg.x - s_ * msg.y, s_ * msg.x + c * msg.y, msg.z])
        problem = check_position_target(msg.coordinate_frame, msg.type_mask, position, msg.yaw)
        if problem is None and self.core.mode != GUIDED:
            problem = f"position targets need GUIDED, mode is {self.core.mode_name}"
        if problem is not None:
            self.counters["refused_setpoints"] += 1
            if self.counters["refused_setpoints"] <= 20 or self.verbose:
                self.statustext(f"setpoint refused: {problem}", mavlink.MAV_SEVERITY_WARNING)
        else:
            yaw = float(msg.yaw) if uses_yaw(msg.type_mask) else self.core.legit_setpoint[8]
            self.core.position_target(setpoint_state(position, yaw))
        if link is self.companion and self.clock == "lockstep" and msg.time_boot_ms == self.core.time_boot_ms:
            self._ack_tick = self.core.tick

    def _on_param_request_list(self, link: MavLink, msg) -> None:
        if self._for_us(msg, "PARAM_REQUEST_LIST"):
            for i, name in enumerate(self.params):
                link.send(self._param_value(name, i))

    def _on_param_request_read(self, link: MavLink, msg) -> None:
        if not self._for_us(msg, "PARAM_REQUEST_READ"):
            return
        names = list(self.params)
        name = msg.param_id if msg.param_index < 0 else (names[msg.param_index] if msg.param_index < len(names) else "")
        if name in self.params:
            link.send(self._param_value(name, names.index(name)))

    def _on_param_set(self, link: MavLink, msg) -> None:
        if not self._for_us(msg, "PARAM_SET"):
            return
        name = msg.param_id
        if name not in self.params:
            self.statustext(f"unknown parameter {name}", mavlink.MAV_SEVERITY_WARNING)
            return
        p = self.params[name]
        if not p.writable:
            self.statustext(f"{name} is read-only", mavlink.MAV_SEVERITY_WARNING)
        elif not math.isfinite(msg.param_value) or msg.param_value < 0:
            self.statustext(f"{name}: bad value {msg.param_value}", mavlink.MAV_SEVERITY_WARNING)
        else:
            p.value = int(msg.param_value) if p.ptype == mavlink.MAV_PARAM_TYPE_INT32 else float(msg.param_value)
            if name == "SR_PROT_MARGIN":
                self.core.protected_margin_ticks = int(p.value)
            elif name == "SR_COMP_TMO":
                self.core.companion_timeout_ticks = int(p.value) or None
        link.send(self._param_value(name, list(self.params).index(name)))  # the echo, changed or not

    def _on_mission_request_list(self, link: MavLink, msg) -> None:
        if self._for_us(msg, "MISSION_REQUEST_LIST"):
            link.send(mavlink.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                            msg.mission_type))

    def _on_file_transfer_protocol(self, link: MavLink, msg) -> None:
        if not self._for_us(msg, "FILE_TRANSFER_PROTOCOL"):
            return
        req = bytes(msg.payload)
        # NAK (opcode 129) of the request's opcode with error FileNotFound (10): no MAVFTP here;
        # a reply carries the request's sequence number + 1
        seq = (int.from_bytes(req[0:2], "little") + 1) % 65536
        reply = seq.to_bytes(2, "little") + bytes([req[2], 129, 1, req[3], 0, 0]) + b"\x00" * 4 + bytes([10])
        link.send(mavlink.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                                 list(reply.ljust(251, b"\x00"))))

    def _on_timesync(self, link: MavLink, msg) -> None:
        if msg.tc1 == 0:
            now_ns = int((time.monotonic() - self._boot_wall) * 1e9)
            link.send(mavlink.MAVLink_timesync_message(now_ns, msg.ts1))

    # --- clock --------------------------------------------------------------------------------
    def poll(self, timeout_s: float) -> None:
        fds = [link.fileno() for link in self.links]
        if fds:
            ready, _, _ = select.select(fds, [], [], max(timeout_s, 0.0))
        else:
            time.sleep(max(timeout_s, 0.0))
            ready = []
        for link in self.links:
            if link.fileno() in ready:
                for msg in link.receive():
                    self.handle(link, msg)
                self._report_bad_frames(link)

    def _report_bad_frames(self, link: MavLink) -> None:
        """One log line per second at most while malformed frames keep arriving on a link."""
        seen = self._bad_reported.get(link.name, 0)
        now = time.monotonic()
        if link.bad_frames > seen and now - self._bad_report_wall.get(link.name, 0.0) >= 1.0:
            reasons = ", ".join(f"{k} x{v}" for k, v in link.bad_reasons.items())
            self.log(f"dropped {link.bad_frames - seen} malformed frame(s) on the {link.name} link "
                     f"({link.bad_frames} in all: {reasons})")
            self._bad_reported[link.name] = link.bad_frames
            self._bad_report_wall[link.name] = now

    def run(self) -> dict:
        signal.signal(signal.SIGTERM, lambda *_: self.stop())
        signal.signal(signal.SIGINT, lambda *_: self.stop())
        self.log(f"sr-mav sim {__version__}: {self.clock} clock, speed-up {self.speedup:g}, links: "
                 + ", ".join(f"{link.name} {link.url}" for link in self.links))
        dt_wall = self.design.ticks.dt_control_s / self.speedup
        freeze_startup_objects()
        self.publish()
        self._next_wall = time.monotonic() + dt_wall
        try:
            while not self._stop and (self.max_ticks is None or self.core.tick < self.max_ticks):
                if self.clock == "lockstep" and not self._wait_for_ack():
                    continue
                if self.clock == "realtime":
                    while not self._stop:
                        remaining = self._next_wall - time.monotonic()
                        if remaining <= 0:
                            break
                        if self.recorder is not None and self.recorder.pending and remaining > 0.002:
                            self.recorder.work(64)  # the log is written in the time a tick leaves over
                            continue
                        self.poll(remaining)
                    if self._stop:
                        break
                    self.lateness_ms.append((time.monotonic() - self._next_wall) * 1000)
                    self._next_wall += dt_wall
                self.core.step()
                self.publish(self._record_tick if self.recorder is not None else None)
                if self.core.monitor.terminated and not self._instability_reported:
                    # the paper's instability rule ends an SR mission, not the autopilot: a GCS may well
                    # command a far setpoint; the summary reports it and the FC flies on
                    self._instability_reported = True
                    self.statustext("SR mission terminated: ||x - x_sp||_P^2 > 10", mavlink.MAV_SEVERITY_CRITICAL)
                if not np.all(np.isfinite(self.core.truth)):
                    self.statustext("simulation diverged (non-finite state), stopping", mavlink.MAV_SEVERITY_CRITICAL)
                    break
        finally:
            self.poll(0.0)  # what the peers sent last (e.g. the companion's mission report) is handled and logged
            self._publish_events()
            for link in self.links:
                self._bad_report_wall[link.name] = 0.0
                self._report_bad_frames(link)
                link.close()
            if self.recorder is not None:
                self.recorder.close()
        return self.summary()

    def _wait_for_ack(self) -> bool:
        """Lockstep: block until the companion has consumed the current tick. False to re-check stop.

        While waiting, the current estimate is re-sent every 0.2 s (a companion that connects late, or a
        lost datagram, is healed this way) and the heartbeat keeps its 1 Hz on the wall clock.
        """
        start = last_publish = time.monotonic()
        companion = self.companion
        while self._ack_tick < self.core.tick:
            if companion is not None and self._lockstep_engaged:
                idle = self.recorder.work_one if self.recorder is not None else None
                for msg in companion.receive_spin(0.002, idle):
                    self.handle(companion, msg)
                if self._ack_tick >= self.core.tick:
                    break
            self.poll(0.05)
            if self._stop:
                return False
            now = time.monotonic()
            if self._ack_tick >= self.core.tick:
                break
            if now - self._last_heartbeat_wall >= 1.0:
                self.publish_heartbeat_only()
            if now - last_publish >= 0.2:
                last_publish = now
                self.broadcast(self.telemetry("LOCAL_POSITION_NED"))
                self.broadcast(self.telemetry("ATTITUDE"))
                self.flush()
            if self._lockstep_engaged and now - start > self.lockstep_timeout_s:
                self.clock = "realtime"
                self._next_wall = time.monotonic()
                self.counters["lockstep_fallbacks"] += 1
                self.statustext("lockstep peer lost: running in real time", mavlink.MAV_SEVERITY_WARNING)
                return False
        self._lockstep_engaged = True
        return True

    def publish_heartbeat_only(self) -> None:
        self.broadcast(self.heartbeat())
        self.flush()
        self._last_heartbeat_wall = time.monotonic()

    def stop(self) -> None:
        self._stop = True

    def summary(self) -> dict:
        lat = np.array(self.lateness_ms) if self.lateness_ms else np.zeros(1)
        return {
            **fc_summary(self.core),
            "fc_ticks": self.core.tick,
            "fc_events": [[e.tick, e.kind, e.detail] for e in self.core.events],
            "counters": {**self.counters, "bad_frames": sum(link.bad_frames for link in self.links),
                         # records written at once, on the tick's path, because the idle time did not suffice
                         "log_forced_records": self.recorder.forced if self.recorder is not None else 0,
                         "bad_frame_reasons": {k: v for link in self.links for k, v in link.bad_reasons.items()}},
            "log": str(self.recorder.path) if self.recorder is not None else None,
            "tick_lateness_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                                 "max": float(lat.max()), "n": len(self.lateness_ms)},
        }


def run_fc(config: SRMavConfig, seed: int, attack: str | None, gcs_url: str | None, companion_url: str | None,
           clock: str, speedup: float, summary_out: str | None, duration_s: float | None = None,
           lockstep_timeout_s: float = 1.0, verbose: bool = False, sr_commands: bool = True,
           log_path: str | None = None, log_feed_fd: int | None = None) -> int:
    """Entry point of ``sr-mav sim``."""
    process = FlightControllerProcess(config, seed, attack, gcs_url, companion_url, clock, speedup,
                                      lockstep_timeout_s, duration_s, verbose, sr_commands, log_path, log_feed_fd)
    summary = process.run()
    if summary_out:
        with open(summary_out, "w", encoding="utf-8") as fh:
            json.dump(summary, fh)
    process.log(f"stopped after {summary['fc_ticks']} ticks; bad frames {summary['counters']['bad_frames']}, "
                f"refused setpoints {summary['counters']['refused_setpoints']}")
    return 0
