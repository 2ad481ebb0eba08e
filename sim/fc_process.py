"""``sr-mav sim``: the simulated flight controller as a MAVLink 2 autopilot on UDP.

A thin shell around :class:`sr_mav.sr.fc_core.FlightControllerCore` and its MAVLink side
(:class:`sr_mav.mavlink.fc_endpoint.FlightControllerEndpoint`): it wires the arguments, owns the clock
(real time, or lockstep with the companion), polls the links, and hands each message to
:func:`sr_mav.mavlink.fc_messages.handle`. What the FC answers and sends is in ``sr_mav/mavlink/fc_*.py``;
the wire surface is written down in ``docs/protocol.md``.
"""

from __future__ import annotations

import json
import select
import signal
import time

import numpy as np

from sr_mav import __version__
from sr_mav.config import SRMavConfig
from sr_mav.control.design import build_design
from sr_mav.errors import UsageError
from sr_mav.mavlink.faults import make_faults
from sr_mav.mavlink.fc_endpoint import FlightControllerEndpoint, open_fc_link
from sr_mav.mavlink.fc_messages import handle
from sr_mav.mavlink.fc_params import make_params
from sr_mav.mavlink.fc_telemetry import publish, publish_events, publish_heartbeat, publish_tick, telemetry
from sr_mav.mavlink.link import MavLink, freeze_startup_objects
from sr_mav.mavlink.protocol import COMPANION_COMPONENT_ID, COMPANION_SYSTEM_ID, LOCKSTEP_SPIN_S, mavlink
from sr_mav.mavlink.signing import LinkSigning
from sr_mav.progress_file import Progress
from sr_mav.sr.attacks import make_attack
from sr_mav.sr.fc_core import FlightControllerCore
from sr_mav.sr.mission import fc_summary

#: Lockstep healing: the tick's estimate goes out again after this much wall time without the answer ...
HEAL_FIRST_S = 0.004
#: ... then after twice the previous gap, at most this (also the re-send period before the first answer).
HEAL_MAX_S = 0.05


class FlightControllerProcess:
    """The FC process: the clock and the loop around one :class:`FlightControllerEndpoint`.

    :param config: the run's configuration
    :param seed: sensor-noise seed
    :param attack: attack name during MC windows (or None)
    :param gcs_url: pymavlink URL of the ground-station link, or None
    :param companion_url: pymavlink URL of the companion link, or None
    :param clock: ``realtime`` or ``lockstep``
    :param speedup: simulation seconds per wall second in real time
    :param key: the MAVLink 2 signing secret (:mod:`sr_mav.mavlink.signing`), or None for unsigned links
    """

    def __init__(self, config: SRMavConfig, seed: int, attack: str | None, gcs_url: str | None,
                 companion_url: str | None, clock: str = "realtime", speedup: float = 1.0,
                 lockstep_timeout_s: float = 1.0, duration_s: float | None = None, verbose: bool = False,
                 sr_commands: bool = True, log_path: str | None = None, log_feed_fd: int | None = None,
                 key: bytes | None = None, link_loss: float = 0.0, link_delay: tuple[float, float] | None = None,
                 progress_out: str | None = None, link_seed: int = 0, companion_fd: int | None = None,
                 flight_id: str | None = None):
        if clock == "lockstep" and companion_url in (None, "", "none"):
            raise UsageError("--clock lockstep needs a companion link: the FC advances only when it answers")
        self.design = design = build_design(config)
        self.core = core = FlightControllerCore(design, seed, make_attack(attack, design))
        core.plant.warm_up()
        if companion_url in (None, "", "none"):
            core.companion_timeout_ticks = None  # no companion, no companion failsafe
        self.clock = clock
        self.speedup = speedup
        self.lockstep_timeout_s = lockstep_timeout_s
        self.max_ticks = None if duration_s is None else int(round(duration_s / design.ticks.dt_control_s))
        # one signing state for both links: a stream is the link's it first appeared on (signing.LinkSigning)
        self.link_signing = signing = LinkSigning(key, accept_unsigned=True) if key is not None else None
        gcs, companion = open_fc_link(gcs_url, "gcs", signing), open_fc_link(companion_url, "companion", signing,
                                                                              companion_fd)
        if signing is not None and companion is not None:
            signing.reserve("companion", COMPANION_SYSTEM_ID, COMPANION_COMPONENT_ID)
        self.endpoint = FlightControllerEndpoint(core, design, make_params(config, core, seed, attack, speedup),
                                                 gcs, companion, verbose, sr_commands, signed=key is not None)
        if self.endpoint.companion is not None:  # --link-loss / --link-delay: on what the FC sends its companion
            self.endpoint.companion.faults = make_faults(link_loss, link_delay, link_seed, "companion")
            self.endpoint.companion.bind_peer()  # a private link: udpout hears only the address it sends to
        self.progress = Progress(progress_out)
        self.flight_id = flight_id
        """``sr-mav fly``'s nonce for this flight, written into the summary (the launcher checks it)."""
        self.companion_addresses: dict | None = None
        """The companion link's own and peer address, kept when it closes (the launcher checks the pairing)."""
        self.recorder = None
        if log_path:
            from sr_mav.logs.fc_log import FlightControllerLog  # only a logged flight pays for its imports

            flight_log = FlightControllerLog(log_path, config, design, core, seed, attack, clock, speedup,
                                             log_feed_fd)
            self.endpoint.record_to(flight_log)
            self.recorder = flight_log.recorder
        self.lateness_ms: list[float] = []
        self._lockstep_engaged = False
        self.lockstep_resends = 0
        """Estimates re-sent while waiting for an answer (lockstep healing, after the first answer)."""
        self._stop = False
        self._bad_reported: dict[str, int] = {}
        self._bad_report_wall: dict[str, float] = {}

    def poll(self, timeout_s: float) -> None:
        links = self.endpoint.links
        fds = [link.fileno() for link in links]
        if fds:
            for link in links:
                timeout_s = link.wait_s(timeout_s)
            ready, _, _ = select.select(fds, [], [], max(timeout_s, 0.0))
        else:
            time.sleep(max(timeout_s, 0.0))
            ready = []
        for link in links:
            if link.fileno() in ready:
                for msg in link.receive():
                    handle(self.endpoint, link, msg)
                self._report_bad_frames(link)

    def _report_bad_frames(self, link: MavLink) -> None:
        """One log line per second at most while malformed frames keep arriving on a link."""
        seen = self._bad_reported.get(link.name, 0)
        now = time.monotonic()
        if link.bad_frames > seen and now - self._bad_report_wall.get(link.name, 0.0) >= 1.0:
            reasons = ", ".join(f"{k} x{v}" for k, v in link.bad_reasons.items())
            self.endpoint.log(f"dropped {link.bad_frames - seen} malformed frame(s) on the {link.name} link "
                              f"({link.bad_frames} in all: {reasons})")
            self._bad_reported[link.name] = link.bad_frames
            self._bad_report_wall[link.name] = now

    def run(self) -> dict:
        ep, core = self.endpoint, self.core
        signal.signal(signal.SIGTERM, lambda *_: self.stop())
        signal.signal(signal.SIGINT, lambda *_: self.stop())
        ep.log(f"sr-mav sim {__version__}: {self.clock} clock, speed-up {self.speedup:g}, "
               f"{'signed' if ep.signing is not None else 'unsigned'} links: "
               + ", ".join(f"{link.name} {link.url}" for link in ep.links))
        dt_wall = self.design.ticks.dt_control_s / self.speedup
        freeze_startup_objects()
        self.first_tick_perf_s = time.perf_counter()  # start-up ends here: imports, design, links are done
        publish(ep, log_tick=False)  # the boot state goes out; the log starts with the first tick
        self.progress.tick(core.tick, force=True)  # booted: `fly --timeout` counts from here
        self._next_wall = time.monotonic() + dt_wall
        instability_reported = False
        try:
            while not self._stop and (self.max_ticks is None or core.tick < self.max_ticks):
                if self.clock == "lockstep" and not self._wait_for_ack():
                    continue
                if self.clock == "realtime":
                    polled = False
                    while not self._stop:
                        remaining = self._next_wall - time.monotonic()
                        if remaining <= 0:
                            if not polled:
                                self.poll(0.0)  # behind schedule: each tick still hears its links
                            break
                        if self.recorder is not None and self.recorder.pending and remaining > 0.002:
                            self.recorder.work(64)  # the log is written in the time a tick leaves over
                            continue
                        self.poll(remaining)
                        polled = True
                    if self._stop:
                        break
                    self.lateness_ms.append((time.monotonic() - self._next_wall) * 1000)
                    self._next_wall += dt_wall
                core.step()
                publish_tick(ep, self.clock == "lockstep")
                self.progress.tick(core.tick)
                if core.monitor.terminated and not instability_reported:
                    # the paper's instability rule ends an SR mission, not the autopilot: a GCS may well
                    # command a far setpoint; the summary reports it and the FC flies on
                    instability_reported = True
                    ep.statustext("SR mission terminated: ||x - x_sp||_P^2 > 10", mavlink.MAV_SEVERITY_CRITICAL)
                if not np.isfinite(core.truth).all():
                    ep.statustext("simulation diverged (non-finite state), stopping", mavlink.MAV_SEVERITY_CRITICAL)
                    break
        finally:
            self.poll(0.0)  # what the peers sent last (e.g. the companion's mission report) is handled and logged
            publish_events(ep)
            self.progress.tick(core.tick, force=True)
            if ep.companion is not None:
                self.companion_addresses = {"local": ep.companion.local_address(), "peer": ep.companion.peer}
            for link in ep.links:
                self._bad_report_wall[link.name] = 0.0
                self._report_bad_frames(link)
                link.close()
            if self.recorder is not None:
                self.recorder.close()
        return self.summary()

    def _wait_for_ack(self) -> bool:
        """Lockstep: block until the companion has consumed the current tick. False to re-check stop.

        While waiting, the current estimate is re-sent (a companion that connects late, or a lost datagram
        in either direction, is healed this way): after :data:`HEAL_FIRST_S` of wall time, then at twice the
        previous gap up to :data:`HEAL_MAX_S`; the heartbeat keeps its 1 Hz on the wall clock.
        """
        ep, core = self.endpoint, self.core
        start = last_publish = time.monotonic()
        gap = HEAL_FIRST_S if self._lockstep_engaged else HEAL_MAX_S
        companion = ep.companion
        while ep.ack_tick < core.tick:
            if companion is not None and self._lockstep_engaged:
                idle = self.recorder.work_one if self.recorder is not None else None
                spin = min(LOCKSTEP_SPIN_S, max(last_publish + gap - time.monotonic(), 0.0))  # (up to the heal)
                for msg in companion.receive_spin(spin, idle):
                    handle(ep, companion, msg)
                if ep.ack_tick >= core.tick:
                    break
            self.poll(min(0.05, max(last_publish + gap - time.monotonic(), 0.0)))
            if self._stop:
                return False
            now = time.monotonic()
            if ep.ack_tick >= core.tick:
                break
            if now - ep.last_heartbeat_wall >= 1.0:
                publish_heartbeat(ep)
            if now - last_publish >= gap:
                last_publish, gap = now, min(2 * gap, HEAL_MAX_S)
                if self._lockstep_engaged:
                    self.lockstep_resends += 1
                ep.broadcast(telemetry(ep, "LOCAL_POSITION_NED"))
                ep.broadcast(telemetry(ep, "ATTITUDE"))
                ep.flush()
            if self._lockstep_engaged and now - start > self.lockstep_timeout_s:
                self.clock = "realtime"
                self._next_wall = time.monotonic()
                ep.counters["lockstep_fallbacks"] += 1
                ep.statustext("lockstep peer lost: running in real time", mavlink.MAV_SEVERITY_WARNING)
                return False
        self._lockstep_engaged = True
        return True

    def stop(self) -> None:
        self._stop = True

    def summary(self) -> dict:
        ep = self.endpoint
        lat = np.array(self.lateness_ms) if self.lateness_ms else np.zeros(1)
        return {
            **fc_summary(self.core),
            "fc_ticks": self.core.tick,
            "flight_id": self.flight_id, "companion_link": self.companion_addresses,
            "first_tick_perf_s": getattr(self, "first_tick_perf_s", None),
            "fc_events": [[e.tick, e.kind, e.detail] for e in self.core.events],
            "counters": {**ep.counters, "bad_frames": sum(link.bad_frames for link in ep.links),
                         # records written at once, on the tick's path, because the idle time did not suffice
                         "log_forced_records": self.recorder.forced if self.recorder is not None else 0,
                         "bad_frame_reasons": _merged(link.bad_reasons for link in ep.links),
                         "link_faults": _fault_counters(ep.companion), "lockstep_resends": self.lockstep_resends,
                         **({"foreign_stream": self.link_signing.refused_foreign_stream}
                            if self.link_signing is not None else {}),
                         **_input_counters(ep)},
            "log": str(self.recorder.path) if self.recorder is not None else None,
            "tick_lateness_ms": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                                 "max": float(lat.max()), "n": len(self.lateness_ms)},
        }


def _merged(counts) -> dict[str, int]:
    """Per-link counters by key, summed over the links (the keys are bounded classes)."""
    out: dict[str, int] = {}
    for per_link in counts:
        for key, n in per_link.items():
            out[key] = out.get(key, 0) + n
    return out


def _fault_counters(link: MavLink | None) -> dict:
    """What ``--link-loss``/``--link-delay`` did to the datagrams the FC sent its companion (zeros without)."""
    faults = link.faults if link is not None else None
    return faults.counters() if faults is not None else {"sent": 0, "dropped": 0, "delayed": 0}


def _input_counters(ep: FlightControllerEndpoint) -> dict:
    """The hostile-input counters: ``refused`` by reason class, STATUSTEXTs dropped by the rate cap, frames
    sent saturated (always present, so a summary's keys do not depend on what a peer sent)."""
    return {"refused": dict(sorted(ep.refusals.items())), "statustext_dropped": ep.text_cap.dropped_total,
            "saturated_frames": sum(link.saturated_frames for link in ep.links),
            "foreign_address": sum(link.foreign_datagrams for link in ep.links)}


def run_fc(config: SRMavConfig, seed: int, attack: str | None, gcs_url: str | None, companion_url: str | None,
           clock: str, speedup: float, summary_out: str | None, duration_s: float | None = None,
           lockstep_timeout_s: float = 1.0, verbose: bool = False, sr_commands: bool = True,
           log_path: str | None = None, log_feed_fd: int | None = None, key: bytes | None = None,
           link_loss: float = 0.0, link_delay: tuple[float, float] | None = None,
           progress_out: str | None = None, link_seed: int | None = None, companion_fd: int | None = None,
           flight_id: str | None = None) -> int:
    """Entry point of ``sr-mav sim``."""
    process = FlightControllerProcess(config, seed, attack, gcs_url, companion_url, clock, speedup,
                                      lockstep_timeout_s, duration_s, verbose, sr_commands, log_path, log_feed_fd,
                                      key, link_loss, link_delay, progress_out,
                                      seed if link_seed is None else link_seed, companion_fd, flight_id)
    summary = process.run()
    if summary_out:
        with open(summary_out, "w", encoding="utf-8") as fh:
            json.dump(summary, fh)
    process.endpoint.log(f"stopped after {summary['fc_ticks']} ticks; bad frames {summary['counters']['bad_frames']}, "
                         f"refused setpoints {summary['counters']['refused_setpoints']}")
    return 0
