"""Do two flight logs hold the same flight? The messages every reader uses, compared one by one.

Two flights of one seed are the same simulation, but not the same bytes: each has its own boot epoch (every
log time and Foxglove timestamp is offset by it), its own signing key (the raw frames' signatures), and a few
messages sent on the wall clock (HEARTBEAT at 1 Hz, TIMESYNC, SYSTEM_TIME), which fall at other ticks. So:

- every topic's messages (sequence, log time from the boot epoch, data) must be equal, raw frames by count
  only and the wall-clock messages by presence only;
- the state, view and event records (:data:`ORDERED`) must come in the same order in the file;
- the ``config`` and ``design`` metadata must be equal.

Usage: ``python bench/log_content.py A.mcap B.mcap`` (exit 1 and the differences if they are not the same).
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict

from mcap.reader import make_reader

WALL_TIMED = ("HEARTBEAT", "TIMESYNC", "SYSTEM_TIME")
ORDERED = ("/sim/truth", "/fc/estimate", "/sr/pnorm", "/viz/pose", "/viz/scene", "/tf", "/sr/events")
FOXGLOVE = ("/tf", "/viz/pose", "/viz/scene")


def _from_boot(obj, boot_ns: int):
    """A Foxglove record with each ``timestamp`` as nanoseconds from the boot epoch."""
    if isinstance(obj, dict):
        return {k: v["sec"] * 10**9 + v["nsec"] - boot_ns if k == "timestamp" else _from_boot(v, boot_ns)
                for k, v in obj.items()}
    if isinstance(obj, list):
        return [_from_boot(v, boot_ns) for v in obj]
    return obj


def read(path: str) -> tuple[dict[str, list], list, dict]:
    """(topic -> its messages, the file order of the :data:`ORDERED` records, the metadata)."""
    topics: dict[str, list] = defaultdict(list)
    order = []
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        boot = int(meta["run"]["boot_epoch_ns"])
        for _, channel, msg in reader.iter_messages(log_time_order=False):
            topic = channel.topic
            raw = topic.startswith("/mavlink/") and not topic.startswith("/mavlink/decoded/")
            if raw or any(w in topic for w in WALL_TIMED):
                topics[topic].append(None)
                continue
            data = bytes(msg.data)
            if topic in FOXGLOVE:
                data = json.dumps(_from_boot(json.loads(data), boot), sort_keys=True).encode()
            topics[topic].append((msg.sequence, msg.log_time - boot, data))
            if topic in ORDERED:
                order.append((topic, msg.sequence))
    return topics, order, meta


def differences(a_path: str, b_path: str) -> list[str]:
    """What differs between the two logs' flights (empty: the same)."""
    a, a_order, a_meta = read(a_path)
    b, b_order, b_meta = read(b_path)
    out = []
    for topic in sorted(set(a) | set(b)):
        if any(w in topic for w in WALL_TIMED):
            if bool(a[topic]) != bool(b[topic]):
                out.append(f"{topic}: in one log only")
        elif a[topic] != b[topic]:
            first = next((i for i, (x, y) in enumerate(zip(a[topic], b[topic])) if x != y),
                         min(len(a[topic]), len(b[topic])))
            out.append(f"{topic}: {len(a[topic])} against {len(b[topic])} messages, the first difference at {first}")
    if a_order != b_order:
        out.append("the state, view and event records come in another order")
    out += [f"metadata {k} differs" for k in ("config", "design") if a_meta.get(k) != b_meta.get(k)]
    return out


if __name__ == "__main__":
    found = differences(sys.argv[1], sys.argv[2])
    print("\n".join(found) if found else "the same flight")
    sys.exit(1 if found else 0)
