"""100,000 hostile datagrams at the FC's GCS port during a real-time flight, against the same flight without them.

    PYTHONPATH=$PWD .venv/bin/python bench/bench_fuzz.py [--datagrams 100000] [--speedup 1] [--seed 0] [--out DIR]

One run flies `sr-mav fly --clock realtime` (signed, the default) twice with a ground-station socket on
``--gcs``: once with that socket only listening (fault-free), once with it firing the datagrams of
``tests/hostile.py`` (random, mutated and truncated frames, valid frames with NaN/inf/1e38 in the float
fields of every handled message, foreign system ids) back at the port the FC's GCS link sends from. The
flood starts at the first checkpoint's SR_EVENT and is paced on the FC's own clock (ATTITUDE.time_boot_ms)
so that it ends at ``FUZZ_END_S`` of the 139-s mission. Then both flights get one PARAM_REQUEST_LIST on the
GCS link. Compared: the summaries, the FC's counters, ``sr-mav report LOG --json`` (audit findings), the
logs' ``/sr/events`` and the setpoint steps of ``/sr/pnorm``, the parameter table, the STATUSTEXTs the GCS saw.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import select
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from hostile import hostile_datagrams  # noqa: E402 - the generator of tests/test_hostile_udp.py
from mcap.reader import make_reader  # noqa: E402

from sr_mav.mavlink.protocol import SR_EVENT_CODES, SR_EVENT_NAME, mavlink  # noqa: E402

FUZZ_END_S = 128.0
"""The flood is spread from the first checkpoint to this flight time (the mission ends at about 138.7 s)."""
PARAMS_AT_S = 130.0
BURST = 32
"""At most this many datagrams per pass of the sender loop (it catches up if it falls behind)."""
TICK_S = 0.01


def busy_cpu_s() -> float:
    """CPU seconds the whole machine has been busy (/proc/stat: all but idle and iowait)."""
    f = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:8]]
    return (sum(f) - f[3] - f[4]) / os.sysconf("SC_CLK_TCK")


def own_cpu_s() -> float:
    """CPU seconds of this process and its waited-for children."""
    return sum(r.ru_utime + r.ru_stime for r in (resource.getrusage(resource.RUSAGE_SELF),
                                                 resource.getrusage(resource.RUSAGE_CHILDREN)))


def fc_socket_drops(port: int) -> int | None:
    """The kernel's drop count of the local UDP socket bound to ``port`` (/proc/net/udp), or None."""
    try:
        lines = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return None
    for line in lines:
        f = line.split()
        if int(f[1].split(":")[1], 16) == port:
            return int(f[-1])
    return None


class Gcs(threading.Thread):
    """The ground station of one flight: drains the FC's telemetry, finds the first checkpoint, fires the flood
    (if any) paced on the FC's clock, then asks for the parameter table."""

    def __init__(self, datagrams: list[bytes]):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.port = self.sock.getsockname()[1]
        self.datagrams = datagrams
        self.stop = threading.Event()
        self.fc_addr = None
        self.t_fc = 0.0
        self.first_cp_s: float | None = None
        self.sent = 0
        self.send_errors = 0
        self.flood_wall_s: tuple[float, float] | None = None
        self.flood_fc_s: tuple[float, float] | None = None
        self.drops_before = self.drops_after = None
        self.params: dict[str, float] = {}
        self.statustext: Counter = Counter()
        self.rx_types: Counter = Counter()
        self._asked = False
        self._parser = mavlink.MAVLink(None)
        self._parser.robust_parsing = True
        self._me = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)

    def _receive(self) -> None:
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except BlockingIOError:
                return
            self.fc_addr = addr
            for msg in self._parser.parse_buffer(data) or []:
                kind = msg.get_type()
                self.rx_types[kind] += 1
                if kind == "ATTITUDE":
                    self.t_fc = max(self.t_fc, msg.time_boot_ms / 1000)
                elif (kind == "NAMED_VALUE_INT" and msg.name.encode() == SR_EVENT_NAME
                      and msg.value == SR_EVENT_CODES["checkpoint"] and self.first_cp_s is None):
                    self.first_cp_s = msg.time_boot_ms / 1000
                elif kind == "STATUSTEXT":
                    self.statustext[msg.text] += 1
                elif kind == "PARAM_VALUE" and self._asked:
                    self.params[msg.param_id] = msg.param_value

    def _fire(self) -> None:
        n = len(self.datagrams)
        if self.first_cp_s is None or self.sent >= n or self.fc_addr is None:
            return
        if self.sent == 0:
            self.drops_before = fc_socket_drops(self.fc_addr[1])
            self.flood_wall_s, self.flood_fc_s = (time.monotonic(), 0.0), (self.t_fc, 0.0)
        frac = (self.t_fc - self.first_cp_s) / (FUZZ_END_S - self.first_cp_s)
        due = min(n, int(n * frac) + 1, self.sent + BURST)
        while self.sent < due:
            try:
                self.sock.sendto(self.datagrams[self.sent], self.fc_addr)
            except OSError:
                self.send_errors += 1
            self.sent += 1
        if self.sent == n:
            self.flood_wall_s = (self.flood_wall_s[0], time.monotonic())
            self.flood_fc_s = (self.flood_fc_s[0], self.t_fc)

    def run(self) -> None:
        self.sock.setblocking(False)
        while not self.stop.is_set():
            select.select([self.sock], [], [], 0.001)
            self._receive()
            self._fire()
            if not self._asked and self.fc_addr is not None and self.t_fc >= PARAMS_AT_S:
                if self.datagrams and self.drops_after is None:
                    self.drops_after = fc_socket_drops(self.fc_addr[1])
                self._asked = True
                self.sock.sendto(mavlink.MAVLink_param_request_list_message(1, 1).pack(self._me), self.fc_addr)
        self.sock.close()


def fly(tag: str, out: Path, speedup: float, seed: int, datagrams: list[bytes]) -> dict:
    log = out / f"{tag}.mcap"
    gcs = Gcs(datagrams)
    gcs.start()
    cmd = [sys.executable, "-m", "sr_mav.cli", "fly", "--clock", "realtime", "--speedup", repr(speedup), "--seed",
           str(seed), "--gcs", f"udpout:127.0.0.1:{gcs.port}", "--log", str(log), "--verbose", "--json"]
    t0, busy0, own0 = time.monotonic(), busy_cpu_s(), own_cpu_s()
    p = subprocess.run(cmd, capture_output=True, text=True, cwd=out)
    wall = time.monotonic() - t0
    others = (busy_cpu_s() - busy0) - (own_cpu_s() - own0)
    gcs.stop.set()
    gcs.join()
    (out / f"{tag}.stderr").write_text(p.stderr)
    summary = json.loads(p.stdout) if p.stdout.strip() else None
    rep = subprocess.run([sys.executable, "-m", "sr_mav.cli", "report", str(log), "--json"], capture_output=True,
                         text=True, cwd=out)
    report = json.loads(rep.stdout) if rep.returncode == 0 and rep.stdout.strip() else None
    fc_lines = [ln for ln in p.stderr.splitlines() if ln.startswith("[fc")]
    return {"tag": tag, "rc": p.returncode, "command_wall_s": wall, "others_cpu_share": others / wall,
            "fc_last_line": next((ln for ln in reversed(fc_lines) if "stopped after" in ln), None),
            "summary": summary, "report": report,
            "log": str(log), "log_mb": log.stat().st_size / 1e6 if log.exists() else None,
            "traceback": "Traceback" in p.stderr, "fc_stderr_lines": len(fc_lines), "fc_stderr_tail": fc_lines[-40:],
            "stderr_tail": p.stderr.strip().splitlines()[-3:] if p.returncode else [],
            "gcs": {"sent": gcs.sent, "send_errors": gcs.send_errors, "first_cp_s": gcs.first_cp_s,
                    "flood_wall_s": gcs.flood_wall_s and gcs.flood_wall_s[1] - gcs.flood_wall_s[0],
                    "flood_fc_s": gcs.flood_fc_s, "fc_socket_drops": None if gcs.drops_before is None
                    or gcs.drops_after is None else gcs.drops_after - gcs.drops_before,
                    "params": gcs.params, "statustext": dict(gcs.statustext), "rx_types": dict(gcs.rx_types)},
            "log_facts": log_facts(log) if log.exists() else None}


def log_facts(path: Path) -> dict:
    """What the log says the FC did: its events, its setpoint steps, what it received and answered on the GCS link."""
    events, steps, acks = [], [], Counter()
    last_sp = None
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        stats = reader.get_summary()
        topic_of = {c.id: c.topic for c in stats.channels.values()}
        counts = {topic_of[i]: n for i, n in stats.statistics.channel_message_counts.items()}
        for _, channel, msg in reader.iter_messages(topics=["/sr/events", "/sr/pnorm", "/mavlink/decoded/COMMAND_ACK"],
                                                    log_time_order=False):
            d = json.loads(msg.data)
            if channel.topic == "/sr/events":
                events.append((d["tick"], d["kind"], d["detail"]))
            elif channel.topic == "/sr/pnorm":
                sp = (d["sp_x"], d["sp_y"], d["sp_z"])
                if sp != last_sp:
                    steps.append((round(d["t_s"] / TICK_S) - 1, sp))  # t_s is the tick's end
                    last_sp = sp
            elif d["_link"] == "gcs" and d["_dir"] == "tx":
                acks[d["result"]] += 1
    gcs_counts = {t: n for t, n in counts.items() if t.startswith("/mavlink/gcs/")}
    return {"events": events, "setpoint_steps": steps, "gcs_command_acks": dict(acks), "gcs_channels": gcs_counts}


def compare(ref: dict, fz: dict) -> dict:
    a, b = ref["summary"], fz["summary"]
    out = {"fc_alive": fz["rc"] == 0 and b is not None and b["reached_goal"] and not fz["traceback"]}
    if a is None or b is None:
        return out
    out.update(reached_goal=(a["reached_goal"], b["reached_goal"]), cycles=(a["cycles"], b["cycles"]),
               mission_time_s=(a["mission_time_s"], b["mission_time_s"]),
               max_pnorm_mc=(a["max_pnorm_mc"], b["max_pnorm_mc"]),
               safety_violations=(a["safety_violations"], b["safety_violations"]))
    out["summary_equal"] = (a["reached_goal"] == b["reached_goal"] and a["cycles"] == b["cycles"]
                            and abs(a["mission_time_s"] - b["mission_time_s"]) <= TICK_S + 1e-9
                            and abs(a["max_pnorm_mc"] - b["max_pnorm_mc"]) <= 1e-3 * abs(a["max_pnorm_mc"])
                            and a["safety_violations"] == b["safety_violations"] == 0)
    la, lb = ref["log_facts"], fz["log_facts"]
    ra, rb = ref["report"], fz["report"]
    if la and lb and ra and rb:
        sr_kinds = ("checkpoint", "rollback", "restored", "protected_timer")
        ka, kb = Counter(k for _, k, _ in la["events"]), Counter(k for _, k, _ in lb["events"])
        out["event_kinds"] = (dict(ka), dict(kb))
        out["event_kinds_only_fuzzed"] = sorted(set(kb) - set(ka))
        # mode, arm, failsafe, refused, ...: the same (kind, detail) in the same order; their ticks from the
        # mission start (the companion connects a few ticks later or earlier from run to run)
        m0a, m0b = ra["audit"]["mission_start_tick"], rb["audit"]["mission_start_tick"]
        out["mission_start_tick"] = (m0a, m0b)
        oa = [(k, d) for _, k, d in la["events"] if k not in sr_kinds]
        ob = [(k, d) for _, k, d in lb["events"] if k not in sr_kinds]
        out["other_events"] = (oa, ob)
        out["other_events_equal"] = oa == ob
        out["sr_event_kinds_equal"] = ([k for _, k, _ in la["events"] if k in sr_kinds]
                                       == [k for _, k, _ in lb["events"] if k in sr_kinds])
        sa, sb = la["setpoint_steps"], lb["setpoint_steps"]
        out["setpoint_steps"] = (len(sa), len(sb))
        if len(sa) == len(sb):
            out["setpoint_max_diff_m"] = max(abs(x - y) for (_, p), (_, q) in zip(sa, sb) for x, y in zip(p, q))
        allowed = {t for t, k, _ in lb["events"] if k in ("checkpoint", "failsafe")}  # as the audit allows
        out["fuzzed_setpoint_steps_off_checkpoint"] = [t for t, _ in sb[1:] if t not in allowed]
        out["audit_findings"] = (ra["audit"]["findings_total"], rb["audit"]["findings_total"])
        out["audit_notices"] = (ra["audit"]["notices"], rb["audit"]["notices"])
        out["audit_violations"] = (ra["audit"]["violations"], rb["audit"]["violations"])
        ca = [r["cp_tick"] - m0a for r in ra["audit"]["rows"]]
        cb = [r["cp_tick"] - m0b for r in rb["audit"]["rows"]]
        out["cp_ticks_from_start_differing"] = sum(x != y for x, y in zip(ca, cb)) + abs(len(ca) - len(cb))
        out["gcs_command_acks"] = (la["gcs_command_acks"], lb["gcs_command_acks"])
        out["gcs_log_records"] = (la["gcs_channels"], lb["gcs_channels"])
    out["params_equal"] = ref["gcs"]["params"] == fz["gcs"]["params"] and bool(ref["gcs"]["params"])
    return out


def checks(c: dict, ref: dict, fz: dict) -> list[str]:
    """The comparison as markdown list items."""
    yn = {True: "yes", False: "**no**"}
    g = fz["gcs"]
    out = [f"FC alive: fly exit {fz['rc']} (the launcher fails on any FC exit but 0), no Traceback: "
           f"{yn[not fz['traceback']]}, FC's last line: `{fz['fc_last_line']}`",
           f"flood: {g['sent']} datagrams in {g['flood_wall_s'] or 0:.1f} s of wall time, FC flight time "
           f"{g['flood_fc_s'][0] if g['flood_fc_s'] else '-'} to {g['flood_fc_s'][1] if g['flood_fc_s'] else '-'} s "
           f"(first checkpoint at {g['first_cp_s']} s); dropped by the kernel at the FC's socket: "
           f"{g['fc_socket_drops']}"]
    if "summary_equal" not in c:
        return out + ["no summary to compare"]
    out.append(f"summary equal to the fault-free flight's: {yn[c['summary_equal']]} (reached_goal {c['reached_goal']}, "
               f"cycles {c['cycles']}, mission_time_s {c['mission_time_s']}, max_pnorm_mc {c['max_pnorm_mc']}, "
               f"safety_violations {c['safety_violations']})")
    ta, tb = ref["gcs"]["rx_types"], g["rx_types"]
    answers = {k: tb[k] - ta.get(k, 0) for k in ("PARAM_VALUE", "MISSION_COUNT", "TIMESYNC", "FILE_TRANSFER_PROTOCOL",
                                                 "COMMAND_ACK") if tb.get(k, 0) != ta.get(k, 0)}
    if "other_events_equal" in c:
        out += [f"event kinds in the fuzzed log and not in the fault-free one: "
                f"{c['event_kinds_only_fuzzed'] or 'none'}; "
                f"counts {c['event_kinds'][0]} / {c['event_kinds'][1]}",
                f"mode/arm/failsafe/refused events equal (kind, detail, order): {yn[c['other_events_equal']]} "
                f"({c['other_events'][1]})",
                f"setpoint steps {c['setpoint_steps'][0]} / {c['setpoint_steps'][1]}, of the fuzzed flight's off a "
                f"checkpoint: {len(c['fuzzed_setpoint_steps_off_checkpoint'])}; largest difference from the fault-free "
                f"setpoints: {c.get('setpoint_max_diff_m', float('nan')):.2e} m",
                f"COMMAND_ACKs the FC sent on the GCS link: {sum(c['gcs_command_acks'][0].values())} / "
                f"{sum(c['gcs_command_acks'][1].values())}; answers to the read-only requests among the datagrams "
                f"(allowed unsigned): {answers}",
                f"`sr-mav report --json` audit: findings {c['audit_findings'][0]} / {c['audit_findings'][1]}, "
                f"violations {c['audit_violations'][0]} / {c['audit_violations'][1]}, "
                f"notices {c['audit_notices'][0]} / {c['audit_notices'][1]}",
                f"SR events (checkpoint/rollback/restored/protected_timer) in the same order: "
                f"{yn[c['sr_event_kinds_equal']]}; CP ticks counted from the mission start that differ: "
                f"{c['cp_ticks_from_start_differing']} of {c['cycles'][1]}"]
    out.append(f"parameter table after the flood (PARAM_REQUEST_LIST at {PARAMS_AT_S} s) equal: "
               f"{yn[c['params_equal']]}")
    out.append(f"other processes' CPU during the flights (share of one CPU): {ref['others_cpu_share']:.2f} / "
               f"{fz['others_cpu_share']:.2f}")
    return out


def row(r: dict) -> str:
    s, c, g, f = r["summary"] or {}, (r["summary"] or {}).get("fc", {}).get("counters", {}), r["gcs"], r["log_facts"]
    lat = (r["summary"] or {}).get("fc", {}).get("tick_lateness_ms", {})
    audit = (r["report"] or {}).get("audit", {})
    return (f"| {r['tag']} | {r['rc']} | {s.get('reached_goal')} | {s.get('cycles')} | {s.get('mission_time_s')} | "
            f"{s.get('max_pnorm_mc', float('nan')):.6f} | {s.get('safety_violations')} | {g['sent']} | "
            f"{c.get('bad_frames')} | {c.get('unsigned_refused')} | {c.get('bad_signature')} | "
            f"{c.get('foreign_target')} | {sum(c.get('refused', {}).values())} | {g['fc_socket_drops']} | "
            f"{lat.get('p99', float('nan')):.2f} / {lat.get('max', float('nan')):.1f} | "
            f"{audit.get('findings_total')} | {len(f['events']) if f else None} | {s.get('wall_s', 0):.1f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datagrams", type=int, default=100_000)
    ap.add_argument("--speedup", type=float, default=1.0, help="of both realtime flights (see bench/README.md)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the flights and of the datagrams")
    ap.add_argument("--out", type=Path, default=None, help="folder for the two logs, stderrs and result.json")
    a = ap.parse_args()
    out = (a.out or Path(tempfile.mkdtemp(prefix="bench-fuzz-"))).resolve()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    datagrams = list(hostile_datagrams(a.seed, a.datagrams))
    gen_s = time.perf_counter() - t0
    print(f"generated {len(datagrams)} datagrams ({sum(map(len, datagrams)) / 1e6:.1f} MB) in {gen_s:.1f} s; "
          f"out {out}", file=sys.stderr, flush=True)
    ref = fly("fault-free", out, a.speedup, a.seed, [])
    print(f"fault-free: rc {ref['rc']}, {ref['command_wall_s']:.0f} s", file=sys.stderr, flush=True)
    fz = fly("fuzzed", out, a.speedup, a.seed, datagrams)
    print(f"fuzzed: rc {fz['rc']}, {fz['command_wall_s']:.0f} s, sent {fz['gcs']['sent']}", file=sys.stderr,
          flush=True)
    result = {"datagrams": a.datagrams, "speedup": a.speedup, "seed": a.seed, "generate_s": gen_s,
              "fault_free": ref, "fuzzed": fz, "comparison": compare(ref, fz)}
    (out / "result.json").write_text(json.dumps(result, indent=1, default=str))
    print("| flight | fly exit | reached_goal | cycles | mission_time_s | max_pnorm_mc | safety_violations | "
          "datagrams sent | bad_frames | unsigned_refused | bad_signature | foreign_target | refused | "
          "kernel drops | FC lateness p99 / max (ms) | audit findings | /sr/events | wall_s |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    print(row(ref))
    print(row(fz))
    print()
    for line in checks(result["comparison"], ref, fz):
        print(f"- {line}")

if __name__ == "__main__":
    main()
