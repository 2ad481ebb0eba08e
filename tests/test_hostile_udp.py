"""End to end: a real `sr-mav sim` on UDP takes 10,000 hostile datagrams and is still a working autopilot.

Random bytes, mutated and truncated valid frames, valid frames (good CRC) with NaN / infinities / 1e38 in
the float fields of every message and command the FC handles, messages for other system ids. Afterwards the
process is alive, answers a PARAM_REQUEST_READ, and its summary counts the refusals by bounded classes.
"""

from __future__ import annotations

import math
import random
import time

from sitl import free_port, listener, process, read_json, wait_for

from sr_mav.mavlink import validate
from sr_mav.mavlink.fc_commands import COMMAND_HANDLERS
from sr_mav.mavlink.protocol import mavlink

N_DATAGRAMS = 10_000
_FLOATS = (math.nan, math.inf, -math.inf, 1e38, -1e38, 3.4e38, 0.0, 1.0, 4.0, 21330.0, -1.0)


def _hostile_messages(rng: random.Random):
    """Valid frames of every handled type, each float field (and some ints) drawn from :data:`_FLOATS`."""
    f = lambda: rng.choice(_FLOATS)  # noqa: E731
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


def _datagrams(seed: int):
    rng = random.Random(seed)
    for _ in range(N_DATAGRAMS):
        sender = mavlink.MAVLink(None, srcSystem=rng.randrange(256), srcComponent=rng.randrange(256))
        frame = bytearray(_hostile_messages(rng).pack(sender))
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


def _drain(conn, seconds: float) -> None:
    """Read (and drop) what the FC sends for ``seconds``."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        conn.recv_match(blocking=True, timeout=0.01)


def test_ten_thousand_hostile_datagrams_leave_the_fc_alive_answering_and_counting(tmp_path):
    port = free_port()
    summary_path, err_path = tmp_path / "fc.json", tmp_path / "fc.stderr"
    conn = listener(port)
    with process("sim", "--gcs", f"udpout:127.0.0.1:{port}", "--companion", "none", "--speedup", "4",
                 "--summary-out", str(summary_path), stderr_path=err_path) as fc:
        wait_for(conn, "HEARTBEAT", 30)
        fc_addr = next(iter(conn.clients))
        for i, datagram in enumerate(_datagrams(0)):
            conn.port.sendto(datagram, fc_addr)
            if i % 200 == 199:
                time.sleep(0.02)  # let the FC's socket buffer drain: we want the datagrams handled, not dropped
                while conn.recv_match(blocking=False) is not None:
                    pass
        _drain(conn, 0.5)
        assert fc.poll() is None, err_path.read_text()[-3000:]
        conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        value = None
        for _ in range(10):  # the flood may have turned on every stream: a reply can meet a full socket buffer
            _drain(conn, 0.05)
            conn.mav.param_request_read_send(1, 1, b"SR_T_MC", -1)
            value = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
            if value is not None:
                break
        assert value is not None and value.param_id == "SR_T_MC" and abs(value.param_value - 0.2) < 1e-6
        wait_for(conn, "HEARTBEAT", 5)
        fc.terminate()
        fc.wait(timeout=10)
    counters = read_json(summary_path)["counters"]
    assert set(counters["refused"]) <= set(validate.REASONS) and sum(counters["refused"].values()) > 100
    assert set(counters["bad_frame_reasons"]) <= set(validate.FRAME_ERRORS) and counters["bad_frames"] > 1000
    assert counters["statustext_dropped"] > 0 and counters["foreign_target"] > 100
    assert "Traceback" not in err_path.read_text()
