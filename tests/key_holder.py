"""A ground station that holds the flight's key and uses it against the companion: the issue's probe.

It listens where ``sr-mav fly --gcs udpout:127.0.0.1:PORT`` sends and, at the FC's first datagram, answers
from its own socket with frames signed with the right key:

1. a HEARTBEAT claiming the companion's stream (link id 3, system 1, component 191), stamped one day ahead:
   with one replay table for both links, every later genuine frame of the companion looked like a replay;
2. a HEARTBEAT on its own stream (system 66, link id 5), stamped one day ahead: it used to raise the FC's own
   signing clock by a day, so that:
3. a new, correctly signed stream (link id 6) at the true time was refused as "a stream more than a minute
   old". It sends a SET_MESSAGE_INTERVAL (the GCS link's SYS_STATUS at its default 1 s) and records the ACK.

Used by tests/test_signing.py and bench/bench_key_holder.py.
"""

from __future__ import annotations

import socket
import threading
import time

from sr_mav.mavlink.protocol import COMPANION_COMPONENT_ID, COMPANION_SYSTEM_ID, mavlink
from sr_mav.mavlink.signing import signing_timestamp

DAY = 86_400 * 100_000  # one day in signing units (10 µs)
STATION_SYSTEM, STATION_COMPONENT = 66, 190


def packer(key: bytes, system: int, component: int, link_id: int, ahead: int = 0):
    """A pymavlink packer signing as (``system``, ``component``, ``link_id``), ``ahead`` units in the future."""
    mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
    mav.signing.secret_key, mav.signing.sign_outgoing = key, True
    mav.signing.link_id, mav.signing.timestamp = link_id, signing_timestamp() + ahead
    return mav


class KeyHolder(threading.Thread):
    """Drains the FC's GCS telemetry for the whole flight; fires the three probes once, at its first datagram."""

    def __init__(self, key: bytes):
        super().__init__(daemon=True)
        self.key = key
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.fired_at: float | None = None
        self.acks: list[int] = []
        """Results of the FC's COMMAND_ACKs of SET_MESSAGE_INTERVAL (the new stream's command)."""
        self.texts: list[str] = []
        self._done = threading.Event()

    def _fire(self, fc_address) -> None:
        claim = packer(self.key, COMPANION_SYSTEM_ID, COMPANION_COMPONENT_ID, 3, ahead=DAY)
        own = packer(self.key, STATION_SYSTEM, STATION_COMPONENT, 5, ahead=DAY)
        heartbeat = mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                                      mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
        self.sock.sendto(heartbeat.pack(claim), fc_address)
        self.sock.sendto(heartbeat.pack(own), fc_address)
        time.sleep(0.05)
        fresh = packer(self.key, STATION_SYSTEM, STATION_COMPONENT, 6)
        interval = mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                        mavlink.MAVLINK_MSG_ID_SYS_STATUS, 1_000_000, 0, 0, 0, 0, 0)
        self.sock.sendto(interval.pack(fresh), fc_address)
        self.fired_at = time.monotonic()

    def run(self) -> None:
        while not self._done.is_set():
            try:
                data, address = self.sock.recvfrom(65536)
            except (TimeoutError, OSError):
                continue
            if self.fired_at is None:
                self._fire(address)
            for msg in self.parser.parse_buffer(data) or []:
                if msg.get_type() == "COMMAND_ACK" and msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                    self.acks.append(msg.result)
                elif msg.get_type() == "STATUSTEXT":
                    self.texts.append(msg.text)

    def stop(self) -> None:
        self._done.set()
        self.join(timeout=5)
        self.sock.close()
