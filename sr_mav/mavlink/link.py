"""A MAVLink 2 endpoint over pymavlink: non-blocking receive of whole datagrams, counted errors.

pymavlink does the framing, CRC and encoding; this class only adds the bookkeeping a simulator needs:
every frame that fails to parse is counted and reported, never raised, and raw bytes stay available.
"""

from __future__ import annotations

import gc
import json
import os
import time
from pathlib import Path

from pymavlink import mavutil  # noqa: E402

from sr_mav.errors import UsageError  # noqa: E402
from sr_mav.mavlink import protocol  # noqa: F401  (sets MAVLINK20 before pymavlink is imported)
from sr_mav.mavlink.endpoint import Endpoint, parse_endpoint, udp_socket
from sr_mav.mavlink.saturate import pack_saturating
from sr_mav.mavlink.signing import LINK_IDS, LinkSigning, keep_timestamp_current, sign_connection
from sr_mav.mavlink.validate import frame_error_class

TIMELINE_ENV = "SR_MAV_TIMELINE"
#: Datagrams one :meth:`MavLink.receive` reads at most: the rest wait in the socket's buffer for the next call,
#: so a flood on one link cannot hold its owner (the FC's tick, the other link) for longer than this many.
MAX_DATAGRAMS_PER_RECEIVE = 256


def freeze_startup_objects() -> None:
    """Move everything built so far (modules, the design, pymavlink's dialect) out of the garbage
    collector's reach (:func:`gc.freeze`): a full collection then scans only what the flight allocates,
    instead of pausing a lockstep peer for tens of milliseconds several times a flight. No collection first:
    after the FC's imports it took 42 ms to find 7 unreachable objects, on the start-up's critical path."""
    gc.freeze()


LINK_LABELS = {"gcs": "the GCS link (--gcs)", "companion": "the companion link (--companion)",
               "fc": "the autopilot link (--connect)"}
"""How a bad URL or socket names the link it is for (by :attr:`MavLink.name`)."""


def _open(endpoint: Endpoint, system_id: int, component_id: int, what: str, fd: int | None):
    """pymavlink's connection for ``endpoint``; a UDP one around the socket :mod:`.endpoint` opened (bound without
    ``SO_REUSEADDR``, or the launcher's ``fd``), so that a port in use is refused, never shared."""
    url = endpoint.pymavlink_url
    if not endpoint.udp:
        return mavutil.mavlink_connection(url, source_system=system_id, source_component=component_id,
                                          dialect="common", autoreconnect=False)
    sock = udp_socket(endpoint, what, fd)
    try:
        # pymavlink's sending form opens an unbound socket and binds nothing: ours replaces it
        sending = "udpbcast" if endpoint.scheme == "udpbcast" else "udpout"
        conn = mavutil.mavlink_connection(f"{sending}:{endpoint.address}:{endpoint.port}", source_system=system_id,
                                          source_component=component_id, dialect="common", autoreconnect=False)
    except BaseException:
        sock.close()
        raise
    conn.port.close()
    conn.port, conn.fd = sock, sock.fileno()
    conn.udp_server = endpoint.listening
    return conn


class MavLink:
    """One MAVLink endpoint (``udpin:``, ``udpout:``, ``tcp:`` ... as pymavlink spells them).

    :param url: pymavlink connection string
    :param system_id: our MAVLink system id
    :param component_id: our component id
    :param name: a label for logs and counters (``gcs``, ``companion``, ``fc``)
    :param signing: sign every frame and check received ones (:mod:`sr_mav.mavlink.signing`), or None
    """

    def __init__(self, url: str, system_id: int, component_id: int, name: str, signing: LinkSigning | None = None,
                 fd: int | None = None, peer: tuple[str, int] | None = None):
        self.url = url
        self.name = name
        label = LINK_LABELS.get(name, f"the {name} link")
        self.endpoint = endpoint = parse_endpoint(url, label)  # one line for a bad URL, before any socket
        try:
            self.conn = _open(endpoint, system_id, component_id, f"{label} {url!r}", fd)
        except UsageError:
            raise
        except (OSError, ValueError, OverflowError) as exc:
            raise UsageError(f"cannot open MAVLink endpoint {url!r}: {exc}") from None
        except Exception as exc:  # pymavlink raises bare Exceptions for unknown schemes
            raise UsageError(f"cannot open MAVLink endpoint {url!r}: {exc}") from None
        self.mav = self.conn.mav
        self.mav.robust_parsing = True
        self.signed = signing is not None
        if signing is not None:
            sign_connection(self.conn, signing, LINK_IDS.get(name, 0), name)
        self.rx_frames = 0
        self.tx_frames = 0
        self.bad_frames = 0
        self.saturated_frames = 0
        """Frames sent with fields clamped to their type (:func:`.saturate.saturated_copy`)."""
        self.bad_reasons: dict[str, int] = {}
        self.last_rx_wall = 0.0
        self.recorder = None
        """A :class:`sr_mav.logs.recorder.FlightRecorder` that gets every frame in and out, or None."""
        self._datagrams = endpoint.udp
        self.timeline: list[tuple[float, int, str]] | None = [] if os.environ.get(TIMELINE_ENV) else None
        """With ``$SR_MAV_TIMELINE`` set (a directory): (perf_counter, 1 sent / 0 received, first message
        type) of every datagram, written there on :meth:`close` (``bench/bench_lockstep.py`` reads them)."""
        self._queue: list[bytes] = []
        self._queued_msgs: list = []
        """The messages of ``_queue``: a recorder logs them after the datagram has left."""
        self._queued_bytes = 0
        self.faults = None
        """A :class:`sr_mav.mavlink.faults.LinkFaults` on the datagrams sent (``--link-loss``/``--link-delay``)."""
        self.peer: tuple[str, int] | None = None
        """Once bound (:meth:`bind_peer`), the one UDP address this link hears and answers."""
        self.foreign_datagrams = 0
        """Datagrams from another address than :attr:`peer`, dropped unread."""
        if peer is not None:
            self.bind_peer(peer)  # told who the peer is (``--autopilot-address``): nobody else is ever heard

    def bind_peer(self, address: tuple[str, int] | None = None) -> None:
        """Hear only ``address`` from now on (default: a ``udpout`` link's destination) and, on a ``udpin``
        link, answer only it: pymavlink's server socket otherwise copies every frame it sends to every
        address that ever sent it a datagram."""
        conn = self.conn
        if not isinstance(conn, mavutil.mavudp):
            return
        if address is None:
            if conn.udp_server:
                return  # a server learns its peer from the first valid message (the caller binds then)
            address = (self.endpoint.address, self.endpoint.port)  # resolved when the URL was checked
        self.peer = (str(address[0]), int(address[1]))
        if conn.udp_server:
            conn.clients = {self.peer}
            conn.clients_last_alive = {self.peer: time.time()}

    def _recv(self) -> tuple[bytes | None, tuple | None]:
        """One datagram and its sender; ``b""`` when none is waiting, None for one dropped (not our peer)."""
        conn = self.conn
        if not isinstance(conn, mavutil.mavudp):
            return conn.recv() or b"", None
        try:
            data, address = conn.port.recvfrom(mavutil.UDP_MAX_PACKET_LEN)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return b"", None
        if self.peer is not None and address != self.peer:
            self.foreign_datagrams += 1
            return None, address
        if conn.udp_server:  # what pymavlink's recv does
            conn.clients.add(address)
            conn.clients_last_alive[address] = time.time()
        elif conn.broadcast:
            conn.last_address = address
        return data, address

    def local_address(self) -> tuple[str, int] | None:
        """The (address, port) our UDP socket is bound to (None before a ``udpout`` socket's first datagram, or
        not UDP): the launcher and the summaries use it to check that two processes flew with each other."""
        conn = self.conn
        if not isinstance(conn, mavutil.mavudp):
            return None
        address = conn.port.getsockname()
        return (str(address[0]), int(address[1])) if address[1] else None

    def fileno(self) -> int:
        return self.conn.fd

    #: Frames queued with :meth:`queue` go out together, in datagrams of at most this many bytes.
    MAX_DATAGRAM = 1200

    def send(self, msg) -> None:
        """Send one message now, in a datagram of its own."""
        self.queue(msg)
        self.flush()

    def queue(self, msg) -> None:
        """Pack ``msg`` (with this link's sequence number) for the next :meth:`flush`.

        Several MAVLink frames in one UDP datagram are valid and cut the per-tick system calls and
        wake-ups of both ends; frames keep their order.
        """
        if self.signed:
            keep_timestamp_current(self.mav)
        buf, saturated = pack_saturating(msg, self.mav)  # a field beyond its C type is clamped, never raised
        self.saturated_frames += saturated
        self.mav.seq = (self.mav.seq + 1) % 256
        self.mav.total_packets_sent += 1
        self.mav.total_bytes_sent += len(buf)
        if self._queued_bytes + len(buf) > self.MAX_DATAGRAM:
            self.flush()
        self._queue.append(buf)
        self._queued_msgs.append(msg)
        self._queued_bytes += len(buf)
        self.tx_frames += 1

    def flush(self) -> None:
        """Send the queued frames in one datagram; then hand them to the recorder, so that recording
        never delays a frame (the peer can start on it while we log it)."""
        if not self._queue:
            return
        data = b"".join(self._queue)
        try:
            if self.faults is not None:
                self._release_delayed()
                data = self.faults.outgoing(data)
            if data is not None:
                self.conn.write(data)
            if self.timeline is not None:
                self.timeline.append((time.perf_counter(), 1, self._queued_msgs[0].get_type()))
        except OSError:
            # a UDP peer that is not there yet (ECONNREFUSED) must not stop the sender
            self.bad_reasons["send_error"] = self.bad_reasons.get("send_error", 0) + 1
        if self.recorder is not None:
            for buf, msg in zip(self._queue, self._queued_msgs):
                self.recorder.frame(self.name, "tx", buf, msg)
        self._queue.clear()
        self._queued_msgs.clear()
        self._queued_bytes = 0

    def _release_delayed(self) -> None:
        """Send the delayed datagrams that are due (fault injection: the owner's polling releases them)."""
        for data in self.faults.due():
            try:
                self.conn.write(data)
            except OSError:
                self.bad_reasons["send_error"] = self.bad_reasons.get("send_error", 0) + 1

    def wait_s(self, timeout_s: float) -> float:
        """``timeout_s``, or less if a delayed datagram falls due sooner: the longest a poll may block."""
        due = self.faults.next_release_in() if self.faults is not None else None
        return timeout_s if due is None else min(timeout_s, due)

    def receive(self) -> list:
        """The complete, valid messages of the datagrams waiting on the socket, at most
        :data:`MAX_DATAGRAMS_PER_RECEIVE` of them (never blocks)."""
        if self.faults is not None:
            self._release_delayed()
        out = []
        for _ in range(MAX_DATAGRAMS_PER_RECEIVE):
            try:
                data, address = self._recv()
            except OSError:
                break
            if data is None:
                continue  # a stranger's datagram
            if not data:
                break
            if self._datagrams:
                self._reset_parser()
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 - malformed input must never crash the endpoint
                self._bad("undecodable")
                if self.recorder is not None:
                    self.recorder.frame(self.name, "rx", data, None)
                continue
            tail = None
            if self._datagrams and self.mav.buf_len() > 0:
                self._bad("truncated frame")  # a frame never spans UDP datagrams
                tail = bytes(self.mav.buf[self.mav.buf_index:])
            for msg in msgs:
                if msg.get_type() == "BAD_DATA":
                    self._bad(frame_error_class(getattr(msg, "reason", "")))
                    if self.recorder is not None:
                        self.recorder.frame(self.name, "rx", bytes(msg.data), None)
                    continue
                if self.recorder is not None:
                    self.recorder.frame(self.name, "rx", msg.get_msgbuf(), msg)
                self.rx_frames += 1
                self.last_rx_wall = time.monotonic()
                msg.source_address = address  # who sent it (UDP), for a caller that binds to its peer
                out.append(msg)
            if tail is not None and self.recorder is not None:  # kept as rx_invalid, like any byte that did not parse
                self.recorder.frame(self.name, "rx", tail, None)
        if out and self.timeline is not None:
            self.timeline.append((time.perf_counter(), 0, out[0].get_type()))
        return out

    def receive_spin(self, spin_s: float, idle=None) -> list:
        """Like :meth:`receive`, but keep polling the socket for up to ``spin_s`` until a message comes.

        Spinning keeps the lockstep ping-pong off the scheduler's sleep/wake path, which costs more
        than the work itself on small virtual machines; it only runs while a peer's answer is due.
        ``idle``, if given, is called between polls: a short piece of deferred work (the flight log).
        """
        deadline = time.perf_counter() + spin_s
        while True:
            msgs = self.receive()
            if msgs or time.perf_counter() >= deadline:
                return msgs
            if idle is not None:
                idle()

    def _reset_parser(self) -> None:
        """Forget any partial frame: on UDP the next datagram starts afresh, so junk at the end of one
        datagram (a stray 0xFD start byte, say) can never swallow the frames of the next."""
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        self.mav.expected_length = 8  # HEADER_LEN_V1 + 2, pymavlink's initial value
        self.mav.have_prefix_error = False

    def _bad(self, reason: str) -> None:
        """Count a dropped frame under ``reason``, one of :data:`.validate.FRAME_ERRORS` (a bounded set: the
        parser's own text embeds CRC values, so keying by it grew a key per bad frame)."""
        self.bad_frames += 1
        self.bad_reasons[reason] = self.bad_reasons.get(reason, 0) + 1

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError:
            pass
        if self.timeline:
            path = Path(os.environ[TIMELINE_ENV]) / f"{self.name}-{os.getpid()}.json"
            path.write_text(json.dumps(self.timeline))
            self.timeline = None
