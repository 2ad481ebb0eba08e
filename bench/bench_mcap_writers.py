#!/usr/bin/env python
"""MCAP writers on a flight's worth of records: mcap's pure-Python ``Writer`` (as
``sr_mav.logs.mcap_records.McapFile``) against Foxglove's Rust-backed ``foxglove-sdk`` (not a dependency:
measured to size the option, skipped when it is not installed: ``pip install foxglove-sdk==0.30.3``).

Both write the same 146,000 JSON records of about 200 bytes on 10 channels, zstd chunks of 512 KiB, in
this process; the figure is the time a record takes in the writer's call (what the lockstep peers pay
in their idle time), then the file is read back with mcap's reader and its CRCs checked.

Usage: ``python bench/bench_mcap_writers.py [--records N] [--json]``
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_sitl import machine_info  # noqa: E402

CHANNELS = 10
SCHEMA = b'{"type": "object", "title": "sr_mav.State"}'


def records(n: int) -> list[bytes]:
    return [(f'{{"t_s": {i / 100:.17g}, "x": {i * 1e-3:.17g}, "y": {i * 2e-3:.17g}, "z": {-1 - i * 1e-4:.17g}, '
             f'"vx": 0.12345678901234568, "vy": 0.2, "vz": 0.3, "roll": 0.01, "pitch": 0.02, "yaw": 0.03}}').encode()
            for i in range(n)]


def with_mcap(path: Path, data: list[bytes]) -> float:
    from sr_mav.logs.mcap_records import McapFile  # the file sr-mav writes: same writer, chunks, CRCs and indexes

    f = McapFile(path)
    schema = f.register_schema("sr_mav.State", "jsonschema", SCHEMA)
    channels = [f.register_channel(f"/t{k}", "json", schema) for k in range(CHANNELS)]
    t0 = time.perf_counter()
    for i, d in enumerate(data):
        t = 1_000_000_000 + i * 1_000_000
        f.add_message(channels[i % CHANNELS], t, d, t, 0)
    f.finish()
    return time.perf_counter() - t0


def with_foxglove_sdk(path: Path, data: list[bytes]) -> float:
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions

    ctx = foxglove.Context()
    options = MCAPWriteOptions(compression=MCAPCompression.Zstd, chunk_size=512 * 1024)
    writer = foxglove.open_mcap(str(path), context=ctx, writer_options=options)
    schema = foxglove.Schema(name="sr_mav.State", encoding="jsonschema", data=SCHEMA)
    channels = [foxglove.Channel(f"/t{k}", schema=schema, message_encoding="json", context=ctx)
                for k in range(CHANNELS)]
    t0 = time.perf_counter()
    for i, d in enumerate(data):
        channels[i % CHANNELS].log(d, log_time=1_000_000_000 + i * 1_000_000)
    writer.close()
    return time.perf_counter() - t0


def read_back(path: Path) -> int:
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return sum(1 for _ in make_reader(fh, validate_crcs=True).iter_messages(log_time_order=False))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--records", type=int, default=146_000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    data = records(args.records)
    out = {"machine": machine_info(), "records": args.records}
    with tempfile.TemporaryDirectory() as tmp:
        for name, write in (("mcap", with_mcap), ("foxglove-sdk", with_foxglove_sdk)):
            path = Path(tmp) / f"{name}.mcap"
            try:
                seconds = write(path, data)
            except ImportError as exc:
                out[name] = {"skipped": str(exc)}
                continue
            out[name] = {"us_per_record": seconds / len(data) * 1e6, "bytes": path.stat().st_size,
                         "read_back": read_back(path)}
    if "us_per_record" in out.get("foxglove-sdk", {}):
        out["ratio_mcap_over_sdk"] = out["mcap"]["us_per_record"] / out["foxglove-sdk"]["us_per_record"]
    if args.json:
        print(json.dumps(out))
        return 0
    for name in ("mcap", "foxglove-sdk"):
        r = out[name]
        print(f"{name}: " + (f"skipped ({r['skipped']})" if "skipped" in r else
                             f"{r['us_per_record']:.2f} us a record, {r['bytes'] / 1e6:.1f} MB, "
                             f"{r['read_back']} records read back with CRCs"))
    if "ratio_mcap_over_sdk" in out:
        print(f"mcap / foxglove-sdk: {out['ratio_mcap_over_sdk']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
