"""Helpers for the hostile-input tests: what a peer may put in a field, an in-memory link that packs what it
is given (so a message that cannot be packed fails the test, as it would stop the process), a snapshot of
everything a refused message must leave alone; and the UDP fuzz's datagram generator (:func:`hostile_datagrams`),
shared by ``tests/test_hostile_udp.py`` and ``bench/bench_fuzz.py``."""

from __future__ import annotations

import math
import random

import numpy as np

from sr_mav.mavlink.fc_commands import COMMAND_HANDLERS
from sr_mav.mavlink.fc_endpoint import FlightControllerEndpoint
from sr_mav.mavlink.fc_params import make_params
from sr_mav.mavlink.protocol import mavlink
from sr_mav.mavlink.saturate import pack_saturating
from sr_mav.sr.fc_core import FlightControllerCore

NAN, INF = math.nan, math.inf
#: Floats a float32 field can carry on the wire: each one is refused where the field is read.
WIRE_FLOATS = (NAN, INF, -INF, 1e38, -1e38, 3.4028234e38)
#: Values only a direct call (a peer's own decoder, a bug) can put in a field; none may raise either.
DIRECT_VALUES = (1e300, -1e300, 2**64 + 5, -(2**63) - 1, "1", None, [1.0], b"\x00", True)
HOSTILE = WIRE_FLOATS + DIRECT_VALUES

GCS_SYSTEM, GCS_COMPONENT = 255, 190
_SENDER = mavlink.MAVLink(None, srcSystem=GCS_SYSTEM, srcComponent=GCS_COMPONENT)


class PackingLink:
    """Stands in for :class:`sr_mav.mavlink.link.MavLink`: packs every message as the real one does (a field
    that does not fit is clamped, counted in ``saturated``) and keeps it."""

    def __init__(self, name: str):
        self.name = name
        self.sent: list = []
        self.bad_frames = 0
        self.bad_reasons: dict[str, int] = {}
        self.saturated_frames = 0
        self.recorder = None
        self._mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def send(self, msg) -> None:
        self.queue(msg)

    def queue(self, msg) -> None:
        buf, saturated = pack_saturating(msg, self._mav)
        self.saturated_frames += saturated
        self.sent.append(mavlink.MAVLink(None).decode(bytearray(buf)))

    def flush(self) -> None:
        pass

    def only(self, kind: str) -> list:
        return [m for m in self.sent if m.get_type() == kind]

    def clear(self) -> None:
        self.sent.clear()


def make_endpoint(design) -> FlightControllerEndpoint:
    core = FlightControllerCore(design, 0)
    return FlightControllerEndpoint(core, design, make_params(design.config, core, 0, None, 1.0),
                                    PackingLink("gcs"), PackingLink("companion"))


def received(msg, sender=_SENDER):
    """``msg`` as the FC's link hands it over: packed by a ground station (valid CRC), then decoded."""
    return mavlink.MAVLink(None).decode(bytearray(msg.pack(sender)))


def with_field(msg, field: str, value):
    """A decoded message with one field replaced after decoding: what no encoder would let through."""
    out = received(msg)
    setattr(out, field, value)
    return out


def wire_packable(value) -> bool:
    return isinstance(value, float) and (not math.isfinite(value) or abs(value) <= 3.4028234e38)


def snapshot(ep: FlightControllerEndpoint) -> dict:
    """Everything a refused message must not change (the core's flight state, parameters, periods)."""
    core = ep.core
    return {
        "armed": core.armed, "mode": core.mode, "sr_mode": core.sr_mode, "failsafe": core.failsafe,
        "legit_setpoint": core.legit_setpoint.tolist(), "fsw_setpoint": core.fsw.setpoint.tolist(),
        "last_checkpoint_id": core.last_checkpoint_id, "last_rollback_id": core.last_rollback_id,
        "cp_tick": core.cp_tick, "protected_margin": core.protected_margin_ticks,
        "companion_timeout": core.companion_timeout_ticks,
        "params": {name: p.value for name, p in ep.params.items()},
        "periods": {name: dict(p) for name, p in ep.periods.items()},
    }


def state_is_sane(ep: FlightControllerEndpoint) -> bool:
    """What any accepted input may leave: finite setpoints, integer ids and params in range."""
    core = ep.core
    return (bool(np.all(np.isfinite(core.legit_setpoint))) and bool(np.all(np.isfinite(core.fsw.setpoint)))
            and all(isinstance(i, int) for i in (core.mode, core.last_checkpoint_id, core.last_rollback_id))
            and all(math.isfinite(p.value) and abs(p.value) < 2**31 for p in ep.params.values())
            and all(isinstance(n, int) and n >= 0 for per in ep.periods.values() for n in per.values()))


# --- the UDP fuzz (tests/test_hostile_udp.py, bench/bench_fuzz.py) ----------------------------------------
#: What :func:`hostile_message` puts in float fields: the wire's worst, and a few ordinary values.
FUZZ_FLOATS = (math.nan, math.inf, -math.inf, 1e38, -1e38, 3.4e38, 0.0, 1.0, 4.0, 21330.0, -1.0)


def hostile_message(rng: random.Random):
    """Valid frames of every handled type, each float field (and some ints) drawn from :data:`FUZZ_FLOATS`."""
    f = lambda: rng.choice(FUZZ_FLOATS)  # noqa: E731
    target = rng.choice((1, 1, 1, 0, rng.randrange(2, 256)))
    cmd = rng.choice(sorted(COMMAND_HANDLERS) + [rng.randrange(65536)])
    choice = rng.randrange(9)
    if choice == 0:
        return mavlink.MAVLink_command_long_message(target, 1, cmd, rng.randrange(256), *(f() for _ in range(7)))
    if choice == 1:
        return mavlink.MAVLink_command_int_message(target, 1, rng.randrange(256), cmd, 0, 0, *(f() for _ in range(4)),
                                                   rng.randrange(-(2**31), 2**31), rng.randrange(-(2**31), 2**31), f())
    if choice == 2:
        return mavlink.MAVLink_set_mode_message(target, rng.randrange(256), rng.randrange(2**32))
    if choice == 3:
        return mavlink.MAVLink_set_position_target_local_ned_message(
            rng.randrange(2**32), target, 1, rng.randrange(256), rng.choice((3576, 2552, rng.randrange(65536))),
            *(f() for _ in range(11)))
    if choice == 4:
        return mavlink.MAVLink_param_set_message(target, 1, rng.choice((b"SR_PROT_MARGIN", b"SR_COMP_TMO", b"X" * 16,
                                                                        bytes(rng.randrange(256) for _ in range(16)))),
                                                 f(), rng.randrange(256))
    if choice == 5:
        return mavlink.MAVLink_param_request_read_message(target, 1, b"SR_T_MC", rng.randrange(-(2**15), 2**15))
    if choice == 6:
        return mavlink.MAVLink_mission_request_list_message(target, 1, rng.randrange(256))
    if choice == 7:
        return mavlink.MAVLink_file_transfer_protocol_message(0, target, 1, [rng.randrange(256) for _ in range(251)])
    return mavlink.MAVLink_timesync_message(rng.choice((0, rng.randrange(-(2**63), 2**63))),
                                            rng.randrange(-(2**63), 2**63))


def hostile_datagrams(seed: int, n: int):
    """``n`` datagrams from ``random.Random(seed)``: a fifth random bytes, a fifth mutated frames (mostly a bad CRC), a
    fifth truncated frames, two fifths valid frames (good CRC, unsigned) of :func:`hostile_message`, each from a
    random system and component id."""
    rng = random.Random(seed)
    for _ in range(n):
        sender = mavlink.MAVLink(None, srcSystem=rng.randrange(256), srcComponent=rng.randrange(256))
        frame = bytearray(hostile_message(rng).pack(sender))
        kind = rng.randrange(5)
        if kind == 0:
            yield bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))  # noise
        elif kind == 1:
            for _ in range(rng.randrange(1, 4)):
                frame[rng.randrange(len(frame))] = rng.randrange(256)  # mutated: mostly a bad CRC
            yield bytes(frame)
        elif kind == 2:
            yield bytes(frame[: rng.randrange(1, len(frame))])  # truncated
        else:
            yield bytes(frame)  # valid CRC, hostile content
