"""What differs between autopilots when the companion takes one over, and the telemetry it asks every one for.

:data:`PROFILES` holds ArduCopter's and PX4's (docs/autopilots.md): the mode that follows position targets,
how to reach it, take-off, hold at the goal. :data:`STREAMS` are the message intervals the companion asks for
(:func:`streams`: with ground truth outside lockstep).
"""

from __future__ import annotations

from dataclasses import dataclass

from sr_mav.mavlink.protocol import PX4_OFFBOARD_CUSTOM_MODE, mavlink
from sr_mav.sr.wire import GUIDED


@dataclass(frozen=True)
class AutopilotProfile:
    """What differs between autopilots when the companion takes over the flight (docs/autopilots.md)."""

    mode: str
    """The flight mode that follows position targets, as the log line names it."""
    set_mode_params: tuple[float, ...]
    """MAV_CMD_DO_SET_MODE's params for that mode."""
    main_mode: int
    """HEARTBEAT ``custom_mode`` of that mode, as :meth:`main_mode_of` reads it."""
    main_mode_shift: int = 0
    """PX4 keeps its main mode in bits 16-23 of ``custom_mode``; ArduPilot the whole number."""
    setpoints_before_mode_s: float = 0.0
    """How long (autopilot time) the setpoint stream must already run when the mode is asked for."""
    stream_setpoints: bool = False
    """Stream the setpoint in every phase (PX4 leaves OFFBOARD when the stream pauses for COM_OF_LOSS_T)."""
    takeoff_command: bool = True
    """Arming is followed by NAV_TAKEOFF (an idle ArduCopter disarms); PX4's OFFBOARD climbs by itself."""
    hold_mode_params: tuple[float, ...] | None = None
    """DO_SET_MODE to a mode that holds position without the companion, sent at the goal (PX4: AUTO.LOITER,
    else the offboard-loss failsafe fires once the stream stops); None: the mode holds by itself (GUIDED)."""
    truth_message: int = mavlink.MAVLINK_MSG_ID_SIM_STATE
    """Where its simulator's ground truth comes from: ArduCopter SITL's SIM_STATE; PX4 SIH answers SIM_STATE
    FAILED and sends HIL_STATE_QUATERNION (its simulated vehicle's state) instead."""

    def main_mode_of(self, custom_mode: int) -> int:
        return (custom_mode >> self.main_mode_shift) & 0xFF if self.main_mode_shift else custom_mode


PROFILES = {
    "ardupilot": AutopilotProfile("GUIDED", (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED), GUIDED),
    # PX4 wants a setpoint stream > 2 Hz for >= 1 s before OFFBOARD, and all the time in it
    "px4": AutopilotProfile("OFFBOARD", (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, PX4_OFFBOARD_CUSTOM_MODE >> 16, 0),
                            PX4_OFFBOARD_CUSTOM_MODE >> 16, main_mode_shift=16, setpoints_before_mode_s=1.2,
                            stream_setpoints=True, takeoff_command=False,
                            hold_mode_params=(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3),
                            truth_message=mavlink.MAVLINK_MSG_ID_HIL_STATE_QUATERNION),
}

#: Message intervals the companion asks for on its link (0 = one per autopilot tick, -1 = off): the
#: estimate every tick, the pre-arm health once a second (a real ArduCopter streams nothing unasked), and no
#: ground-station streams it does not read. A refused "off" costs nothing (ArduCopter has no ODOMETRY).
STREAMS = ((mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0), (mavlink.MAVLINK_MSG_ID_ATTITUDE, 0),
           (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 1_000_000), (mavlink.MAVLINK_MSG_ID_ODOMETRY, -1),
           (mavlink.MAVLINK_MSG_ID_SIM_STATE, -1),
           (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, -1))
TRUTH_INTERVAL_US = 20_000
"""A simulator's ground truth (SIM_STATE: ArduCopter SITL's, sr-mav sim's; HIL_STATE_QUATERNION: PX4 SIH's)
every 20 ms: in the companion's log ``sr-mav report`` audits on it. Only outside lockstep: there each would be
one more datagram per two ticks (measured: ``sr-mav fly``'s flight loop 1.3-1.7x as long)."""


def streams(truth: bool, truth_message: int = mavlink.MAVLINK_MSG_ID_SIM_STATE) -> tuple[tuple[int, int], ...]:
    """:data:`STREAMS`, with ``truth_message`` at :data:`TRUTH_INTERVAL_US` when ``truth`` (a refusal, as a
    real autopilot's, costs one line)."""
    out = [(m, TRUTH_INTERVAL_US if truth and m == truth_message else us) for m, us in STREAMS]
    if truth and truth_message not in (m for m, _ in STREAMS):
        out.append((truth_message, TRUTH_INTERVAL_US))
    return tuple(out)
