"""Link binding over real UDP: the companion hears and answers only the autopilot whose heartbeat it took,
and the FC's companion link only the address it sends to. Without a key, this is what keeps a stranger
who finds the port out (with a key, signing does; docs/security.md)."""

from __future__ import annotations

import select
import socket
import time

from pymavlink import mavutil
from sitl import free_port, listener, mission_summary, process, read_json, start_mission, wait_for

from sr_mav.mavlink.link import MavLink
from sr_mav.mavlink.protocol import SR_EVENT_CODES, mavlink


def test_a_bound_udpout_link_drops_a_strangers_datagrams_and_hears_its_peer():
    peer_port = free_port()
    peer = listener(peer_port)
    link = MavLink(f"udpout:localhost:{peer_port}", 1, 1, "companion")  # a host name: bound to its address
    link.bind_peer()
    link.send(mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3))
    wait_for(peer, "HEARTBEAT", 5)
    own = ("127.0.0.1", link.conn.port.getsockname()[1])
    stranger = mavutil.mavlink_connection(f"udpout:{own[0]}:{own[1]}", source_system=66, dialect="common")
    stranger.mav.heartbeat_send(6, 8, 0, 0, 4, 3)
    peer.mav.heartbeat_send(6, 8, 0, 0, 4, 3)
    deadline, got = time.monotonic() + 5, []
    while time.monotonic() < deadline and not got:
        got = link.receive()
        time.sleep(0.01)
    assert [m.get_srcSystem() for m in got] == [1]  # the peer's, not system 66's
    assert link.foreign_datagrams == 1 and got[0].source_address[1] == peer_port
    link.close()


def test_the_companion_ignores_a_stranger_that_speaks_as_the_autopilot(tmp_path):
    """Mid-mission (lockstep, unsigned), a stranger on the companion's port claims to be system 1/1: it
    sends heartbeats and a fake estimate 4e9 ms ahead, and listens. It gets nothing, and the mission is the
    in-process one."""
    comp_port, gcs_port = free_port(), free_port()
    gcs = listener(gcs_port)
    comp_json = tmp_path / "companion.json"
    start_mission("--governor", "baseline", "--seed", "0")  # beside the flight
    with process("sim", "--clock", "lockstep", "--companion", f"udpout:127.0.0.1:{comp_port}",
                 "--gcs", f"udpout:127.0.0.1:{gcs_port}"):
        with process("companion", "--clock", "lockstep", "--connect", f"udpin:127.0.0.1:{comp_port}",
                     "--summary-out", str(comp_json)) as comp:
            wait_for(gcs, "NAMED_VALUE_INT", 60,
                     lambda m: m.name == "SR_EVENT" and m.value == SR_EVENT_CODES["checkpoint"])
            stranger = mavutil.mavlink_connection(f"udpout:127.0.0.1:{comp_port}", source_system=1,
                                                  source_component=1, dialect="common")
            heard = 0
            for i in range(50):
                stranger.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3)
                stranger.mav.local_position_ned_send(4_000_000_000 + i, 900, 900, -900, 0, 0, 0)
                stranger.mav.attitude_send(4_000_000_000 + i, 0, 0, 0, 0, 0, 0)
                time.sleep(0.01)
                while stranger.port.recv_into(bytearray(2048)) if _ready(stranger.port) else 0:
                    heard += 1
            assert comp.wait(timeout=120) == 0
    summary = read_json(comp_json)
    assert heard == 0, "the companion answered a stranger"
    assert summary["foreign_address"] >= 150 and summary["reached_goal"]
    mission = mission_summary("--governor", "baseline", "--seed", "0")  # (once a session: test_lossy_links's too)
    assert (summary["cycles"], summary["mission_time_s"]) == (mission["cycles"], mission["mission_time_s"])


def _ready(sock: socket.socket) -> bool:
    return bool(select.select([sock], [], [], 0)[0])
