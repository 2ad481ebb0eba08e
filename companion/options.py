"""``sr-mav companion``'s options, and the tolerances its take-over of a real autopilot works with."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CompanionOptions:
    """How ``sr-mav companion`` connects and flies (its command-line options, docs/autopilots.md)."""

    url: str = "udpin:127.0.0.1:14540"
    """pymavlink URL of the autopilot (``udpin:127.0.0.1:14540`` listens like an offboard API)."""
    profile: str = "ardupilot"
    """``ardupilot`` (GUIDED, take-off command) or ``px4`` (OFFBOARD, setpoints streamed in every phase)."""
    connect_timeout_s: float = 30.0
    """Wall seconds to wait for the first heartbeat (there is no autopilot clock before it)."""
    ready_timeout_s: float = 120.0
    """Autopilot seconds to wait for it to become ready to arm (ArduCopter's EKF needs about 40)."""
    link_timeout_s: float = 5.0
    """Wall seconds without a message from the autopilot: it is gone."""
    clock: str = "realtime"
    verbose: bool = False
    land: bool = False
    """At the goal, land and wait for the autopilot to disarm; else hold there."""
    design_path: str | None = None
    """An SR design file (``sr-mav identify``): its P and SR levels replace the reference design's."""
    allow_unvalidated: bool = False
    """Fly a design file whose validation flights do not cover the governor (else one line, exit 2)."""
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Where the mission's (0, 0, 0) is in the autopilot's local frame, in mission coordinates (x, y, altitude)."""
    log_feed_fd: int | None = None
    log_path: str | None = None
    key: bytes | None = None
    """The MAVLink 2 signing secret: everything sent is signed, and only frames signed with it are taken from the
    autopilot (the estimate steers the governor: a forged one must not); None: unsigned."""
    link_loss: float = 0.0
    link_delay: tuple[float, float] | None = None
    link_seed: int = 0
    autopilot_address: tuple[str, int] | None = None
    """``--autopilot-address``: a UDP link hears and answers only this (IPv4, port) from the start; None: the
    source of the first autopilot heartbeat taken (``sr-mav fly`` passes its FC's socket, so a reflected frame
    of the FC's, validly signed or not, is never taken for it)."""
    connect_fd: int | None = None
    """``sr-mav fly``: the link's UDP socket, already bound by the launcher (which holds the port)."""
    flight_id: str | None = None
    """``sr-mav fly``'s nonce for this flight, written into the summary."""
    mocap: tuple[float, int] | None = None
    """``--mocap NOISE_M,LATENCY_MS``: feed PX4 SIH its truth as an external-vision position
    (:mod:`sr_mav.mavlink.mocap`); None: no feed."""
    progress_out: str | None = None
    """``sr-mav fly``: the autopilot clock heard, for the launcher's ``--timeout`` (:mod:`sr_mav.progress_file`)."""


#: Settled at the start: within this distance (m) and under this speed (m/s) ...
SETTLE_RADIUS_M = 0.3
SETTLE_SPEED_M_S = 0.2
#: ... for this long (autopilot s) when it had to fly there (a vehicle found settled is not held back).
SETTLE_HOLD_S = 2.0
#: A take-off, the flight to the start and a landing each get this long (autopilot s).
MANEUVER_TIMEOUT_S = 90.0
#: While waiting, a progress line this often (autopilot s) ...
PROGRESS_EVERY_S = 5.0
#: ... and arming is tried again this often while the autopilot refuses it (autopilot s).
ARM_RETRY_S = 2.0
