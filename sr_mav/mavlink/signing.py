"""MAVLink 2 signing: the key file, a signed pymavlink link, and the FC's accept rule.

The cryptography is pymavlink's (``setup_signing``, ``check_signature``: SHA-256 over key + frame, a
48-bit timestamp in 10 µs units since 2015-01-01 UTC, a link id, per-stream replay rejection); this
module only chooses its parameters and decides what a signature is required for.

**Key file**: one line, a passphrase of printable ASCII without spaces; the 32-byte secret is
SHA-256(passphrase), exactly what MAVProxy's ``signing key PASSPHRASE`` / ``signing setup PASSPHRASE``
derive, so the same file works for ``sr-mav`` and for MAVProxy. ``sr-mav keygen`` writes 64 random hex
digits (256 bits), mode 0600, and never prints them; a file that others can read is refused, as ssh does.

**Accept rule** (:class:`SigningGate`): with a key, the FC follows a message of a state-changing type
only if its signature is good and fresh. Read-only requests (:data:`READ_ONLY_TYPES`) are answered
whether signed or not: signing authenticates, it does not encrypt, so an unsigned ground station can
watch everything anyway. The table is an allow-list: a message type added later needs a signature
unless it is put here.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

from sr_mav.mavlink.protocol import mavlink
from sr_mav.mavlink.signing_keys import (  # noqa: F401 (the key file and the secret's pipe, here as well)
    MAX_PASSPHRASE,
    SIGNING_EPOCH_UNIX_S,
    check_passphrase,
    key_pipe,
    load_key_fd,
    load_key_file,
    new_passphrase,
    passphrase_to_key,
    signing_timestamp,
    write_key_file,
)

READ_ONLY_TYPES = frozenset({
    "HEARTBEAT", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "MISSION_REQUEST_LIST", "TIMESYNC",
    "FILE_TRANSFER_PROTOCOL",  # NAKs only: no MAVFTP here (a real MAVFTP writes files: then remove it)
    "RADIO_STATUS",  # telemetry radios inject it unsigned (ArduPilot and MAVProxy accept it unsigned too)
})
"""Message types the FC answers without a good signature; every other type needs one."""

#: The link id each named endpoint signs with (the spec: one per channel, so a frame captured on one link
#: cannot be replayed on another as the same stream).
LINK_IDS = {"gcs": 1, "companion": 2, "fc": 3}


# --- a signed pymavlink connection --------------------------------------------------------------
#: The most a received frame may move our own signing clock ahead of the wall clock. The spec has a receiver
#: raise its clock to any good frame's timestamp (so a peer whose clock is ahead is not taken for a replayer);
#: unbounded, one key holder's frame stamped a day ahead would make every new stream at the true time look a
#: day old and be refused.
MAX_CLOCK_LEAD_S = 60.0
#: Streams (link id, system, component) a process tracks at most; a new one beyond is refused. Only a key
#: holder can open a stream (a frame that fails its signature opens none), so this bounds what it can allocate.
MAX_STREAMS = 256


@dataclass
class LinkSigning:
    """How one process signs its links (:class:`sr_mav.mavlink.link.MavLink` takes it).

    :param key: the 32-byte secret
    :param accept_unsigned: True hands unsigned and badly signed frames on, marked ``msg.get_signed() is
        False``, for a :class:`SigningGate` to judge (the FC); False lets pymavlink drop them as bad data (the
        companion, which takes nothing unsigned from its autopilot)
    :param owners: the link each signed stream (link id, system, component) first appeared on, one table for
        all links of the process. Replay state is kept per link (each connection's own
        ``stream_timestamps``); a stream that belongs to another link is refused, so a frame captured on one
        link and replayed on another is refused, and a key holder on one link cannot claim (and so silence)
        the stream of a peer on another
    """

    key: bytes
    accept_unsigned: bool = False
    owners: dict = field(default_factory=dict)
    reserved: dict = field(default_factory=dict)
    """(system, component) -> the link every stream of that sender belongs to, whatever its link id, from the
    start (:meth:`reserve`): a key holder's frame that comes before the peer's first cannot claim it."""
    refused_foreign_stream: int = 0
    """Well-signed frames refused because their stream belongs to another link (or the stream table is full)."""

    def reserve(self, link_name: str, system: int, component: int) -> None:
        """Every stream of ``system``/``component`` belongs to ``link_name`` (the FC: its companion's)."""
        self.reserved[(system, component)] = link_name

    def owner(self, stream: tuple[int, int, int]) -> str | None:
        """The link ``stream`` (link id, system, component) belongs to, or None (a new stream)."""
        return self.owners.get(stream) or self.reserved.get(stream[1:])


def sign_connection(conn, signing: LinkSigning, link_id: int, link_name: str) -> None:
    """Sign everything ``conn`` (a pymavlink connection) sends with ``link_id``; check what it receives."""
    # a callback either way: with one, pymavlink counts what it refuses (``signing.reject_count``)
    conn.setup_signing(signing.key, sign_outgoing=True,
                       allow_unsigned_callback=_accept_all if signing.accept_unsigned else _accept_none,
                       initial_timestamp=signing_timestamp(), link_id=link_id)
    conn.mav.signing.stream_timestamps = {}  # this link's replay state
    _guard_signature_check(conn.mav, signing, link_name)


def _accept_all(mav, msg_id: int) -> bool:
    return True


def _accept_none(mav, msg_id: int) -> bool:
    return False


def refused_frames(conn) -> int:
    """Frames a signed connection without ``accept_unsigned`` dropped: unsigned, wrong key or replayed."""
    return conn.mav.signing.reject_count


def keep_timestamp_current(mav) -> None:
    """Keep our outgoing timestamp at least the wall clock's (as MAVProxy does every 10 s).

    pymavlink adds one unit (10 µs) per frame sent, slower than time passes at a few hundred frames a
    second; a peer that joins later would take our frames for a stream more than a minute old and drop them.
    """
    signing = mav.signing
    signing.timestamp = max(signing.timestamp, signing_timestamp())


def _guard_signature_check(mav, signing: LinkSigning, link_name: str) -> None:
    """pymavlink's signature check (untouched) inside the rules it lacks, per link.

    - A stream that belongs to another link, or a new one beyond :data:`MAX_STREAMS`, is refused before the
      check (a well-signed frame there is a replay across links, or a key holder claiming a peer's stream).
    - pymavlink (2.4.50) stores a frame's timestamp before it checks the signature, so one forged frame with
      a far-future timestamp would make every later genuine frame of that stream look like a replay; the
      MAVLink C library records it only for a good signature. The stored value is restored on failure.
    - A good frame raises our own clock to its timestamp (the spec) but never more than
      :data:`MAX_CLOCK_LEAD_S` ahead of the wall clock.
    - A good frame makes its stream this link's.
    """
    check = mav.check_signature
    lead = int(MAX_CLOCK_LEAD_S * 100_000)

    def checked(msgbuf, src_system, src_component):
        stream = (msgbuf[-13], src_system, src_component)
        owner = signing.owner(stream)
        if owner is not None and owner != link_name or owner is None and len(signing.owners) >= MAX_STREAMS:
            signing.refused_foreign_stream += 1
            return False
        timestamps = mav.signing.stream_timestamps
        before, clock = timestamps.get(stream), mav.signing.timestamp
        ok = check(msgbuf, src_system, src_component)
        if not ok:
            if before is None:
                timestamps.pop(stream, None)
            else:
                timestamps[stream] = before
            return False
        mav.signing.timestamp = min(mav.signing.timestamp, max(clock, signing_timestamp() + lead))
        signing.owners[stream] = link_name
        return True

    mav.check_signature = checked


def frame_claims_signature(msg) -> bool:
    """True if the frame carried a signature block (good or not): the MAVLink 2 incompat flag."""
    header = getattr(msg, "_header", None)
    return bool(header is not None and getattr(header, "incompat_flags", 0) & mavlink.MAVLINK_IFLAG_SIGNED)


# --- the FC's accept rule ----------------------------------------------------------------------
class SigningGate:
    """Decides, before any handler, whether the FC may act on a received message.

    :param counters: the FC's counters; refusals go to ``unsigned_refused`` (no signature) and
        ``bad_signature`` (wrong key, or a stale timestamp: a replay)
    :param notify: tells a refusal to the operator (STATUSTEXT and log): the first, then at most one per
        :attr:`NOTIFY_EVERY_S` of wall time, so a flood of forged frames cannot flood the links
    """

    NOTIFY_EVERY_S = 10.0

    def __init__(self, counters: dict[str, int], notify: Callable[[str], None]):
        self.counters = counters
        counters.setdefault("unsigned_refused", 0)
        counters.setdefault("bad_signature", 0)
        self.notify = notify
        self._last_notice = -float("inf")

    def admit(self, msg) -> bool:
        """True: hand ``msg`` to its handler. False: refused, counted, not answered (as ArduPilot)."""
        if msg.get_signed() or msg.get_type() in READ_ONLY_TYPES:
            return True
        kind = "bad_signature" if frame_claims_signature(msg) else "unsigned_refused"
        self.counters[kind] += 1
        now = time.monotonic()
        if now - self._last_notice >= self.NOTIFY_EVERY_S:
            self._last_notice = now
            what = "badly signed" if kind == "bad_signature" else "unsigned"
            total = self.counters["unsigned_refused"] + self.counters["bad_signature"]
            # the count before the type name: STATUSTEXT's 50 characters may cut a long name, never the count
            self.notify(f"refused {total} {what}, last {msg.get_type()}")
        return False
