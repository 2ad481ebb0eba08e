"""End to end: a real `sr-mav sim` on UDP takes 10,000 hostile datagrams and is still a working autopilot.

Random bytes, mutated and truncated valid frames, valid frames (good CRC) with NaN / infinities / 1e38 in
the float fields of every message and command the FC handles, messages for other system ids. Afterwards the
process is alive, answers a PARAM_REQUEST_READ, and its summary counts the refusals by bounded classes.
"""

from __future__ import annotations

import time

from hostile import hostile_datagrams
from sitl import free_port, listener, process, read_json, wait_for

from sr_mav.mavlink import validate
from sr_mav.mavlink.protocol import mavlink

N_DATAGRAMS = 10_000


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
        for i, datagram in enumerate(hostile_datagrams(0, N_DATAGRAMS)):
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
