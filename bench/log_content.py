"""Do two flight logs hold the same flight? The records every reader uses, compared one by one.

Two flights of one seed are the same simulation, but not the same bytes: each has its own boot epoch (every
log time and Foxglove timestamp is offset by it) and its own signing key (the raw frames' signatures), and in
lockstep the frames depend on wall-clock timing: an estimate re-sent while an answer is late, a repeated
answer, HEARTBEAT at 1 Hz of wall time, what the FC sends while it is being stopped (two runs of one commit
differ there). So:

- the state, view and event records (:data:`ORDERED`: every tick's truth, estimate and P-norm, the Foxglove
  views, the SR events) must be equal (sequence, log time from the boot epoch, data) and in the same order;
- the ``config`` and ``design`` metadata must be equal;
- the frames are counted per topic, for information (:func:`frame_counts`).

``bench/bench_fly_command.py`` also compares ``sr-mav report --json`` of the two logs (the summary and the
audit recomputed from each, frames included).

Usage: ``python bench/log_content.py A.mcap B.mcap`` (exit 1 and the differences if they are not the same).
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict

from mcap.reader import make_reader

WALL_TIMED = ("HEARTBEAT", "TIMESYNC", "SYSTEM_TIME")
"""Frames sent on the wall clock: their content is not the simulation's."""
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
    for topic in ORDERED:
        if a[topic] != b[topic]:
            first = next((i for i, (x, y) in enumerate(zip(a[topic], b[topic])) if x != y),
                         min(len(a[topic]), len(b[topic])))
            out.append(f"{topic}: {len(a[topic])} against {len(b[topic])} records, the first difference at {first}")
    if a_order != b_order:
        out.append("the state, view and event records come in another order")
    out += [f"metadata {k} differs" for k in ("config", "design") if a_meta.get(k) != b_meta.get(k)]
    return out


def frame_counts(a_path: str, b_path: str) -> dict[str, tuple[int, int]]:
    """The frame topics whose message counts differ: (A's, B's)."""
    a, b = read(a_path)[0], read(b_path)[0]
    return {t: (len(a[t]), len(b[t])) for t in sorted(set(a) | set(b))
            if t.startswith("/mavlink/") and len(a[t]) != len(b[t])}


if __name__ == "__main__":
    found = differences(sys.argv[1], sys.argv[2])
    print("\n".join(found) if found else "the same flight")
    for topic, (n_a, n_b) in frame_counts(sys.argv[1], sys.argv[2]).items():
        print(f"(frames {topic}: {n_a} against {n_b})")
    sys.exit(1 if found else 0)
