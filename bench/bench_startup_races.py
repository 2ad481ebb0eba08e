"""Start-up races of ``sr-mav fly`` (issue 25, part 5): flights with a reflecting ``--gcs``, and a second flight
on a port in use, against this checkout and optionally an older revision.

    .venv/bin/python bench/bench_startup_races.py [--flights 12] [--parallel 6] [--before REV]

Each flight is a short lockstep mission (goal (1.5, 1.5, 1.5): 7 SR cycles) whose ``--gcs`` is a reflector that
sends the FC's first 20 GCS datagrams on to the companion's ``--port`` (the FC's own frames: signed with the
flight's key on the even flights, unsigned on the odd ones, ``--insecure``). ``--parallel`` flights run at once.
Then ``--pairs`` times two flights on one ``--port``, the second started 0.5 s after the first: is the second
refused ("in use", exit 2), and how fast; does the first complete with its own summary. ``--before REV`` runs the
same against ``git archive REV`` in a scratch folder (its ``sr_mav``, ``sim`` and ``companion`` first on the path).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SHORT = "[mission]\ngoal = [1.5, 1.5, 1.5]\n"
REFLECTED = 20


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Reflector(threading.Thread):
    """Sends the first :data:`REFLECTED` datagrams it gets on to ``target_port`` (from its own socket)."""

    def __init__(self, target_port: int):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port, self.target, self.forwarded, self.done = self.sock.getsockname()[1], target_port, 0, False
        self.start()

    def run(self) -> None:
        while not self.done and self.forwarded < REFLECTED:
            try:
                data, _ = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            self.sock.sendto(data, ("127.0.0.1", self.target))
            self.forwarded += 1


def fly(env: dict, config: str, *args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "sr_mav.cli", "fly", "--log", "none", "--json", "--config",
                             config, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            cwd=tempfile.gettempdir())


def last_line(text: str) -> str:
    lines = text.strip().splitlines()
    return lines[-1][:160] if lines else ""


def reflector_flights(env: dict, config: str, flights: int, parallel: int) -> dict:
    ok, failures, walls = {"signed": 0, "insecure": 0}, [], []
    for start in range(0, flights, parallel):
        batch = []
        for i in range(start, min(start + parallel, flights)):
            port = free_port()
            reflector = Reflector(port)
            signing = [] if i % 2 == 0 else ["--insecure"]
            batch.append((i, reflector, time.monotonic(), fly(env, config, "--seed", str(i), "--port", str(port),
                                                              "--gcs", f"udpout:127.0.0.1:{reflector.port}", *signing)))
        for i, reflector, t0, proc in batch:
            out, err = proc.communicate(timeout=600)
            walls.append(time.monotonic() - t0)
            reflector.done = True
            kind = "signed" if i % 2 == 0 else "insecure"
            if proc.returncode == 0 and json.loads(out).get("reached_goal"):
                ok[kind] += 1
            else:
                failures.append(f"{kind} seed {i}: exit {proc.returncode}: {last_line(err)}")
    return {"completed": ok, "of": {"signed": (flights + 1) // 2, "insecure": flights // 2}, "failures": failures,
            "wall_s_max": max(walls), "wall_s_mean": sum(walls) / len(walls)}


def same_port_pairs(env: dict, config: str, pairs: int) -> dict:
    refused, first_ok, second_s, outcomes = 0, 0, [], []
    for _ in range(pairs):
        port = free_port()
        first = fly(env, config, "--insecure", "--port", str(port))
        time.sleep(0.5)
        t0 = time.monotonic()
        second = fly(env, config, "--insecure", "--port", str(port))
        _, err2 = second.communicate(timeout=600)
        second_s.append(time.monotonic() - t0)
        out1, err1 = first.communicate(timeout=600)
        if second.returncode == 2 and "in use" in err2:
            refused += 1
        if first.returncode == 0 and json.loads(out1).get("reached_goal"):
            first_ok += 1
        outcomes.append(f"first exit {first.returncode} ({last_line(err1) or 'ok'}); second exit {second.returncode} "
                        f"after {second_s[-1]:.1f} s ({last_line(err2) or 'ok'})")
    return {"second_refused": refused, "first_completed": first_ok, "of": pairs, "second_s_max": max(second_s),
            "outcomes": outcomes}


def run(src: Path, args) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src))
    config = str(Path(tempfile.mkdtemp(prefix="races-")) / "short.toml")
    Path(config).write_text(SHORT)
    return {"reflector": reflector_flights(env, config, args.flights, args.parallel),
            "same_port": same_port_pairs(env, config, args.pairs)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flights", type=int, default=12)
    parser.add_argument("--parallel", type=int, default=6)
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--before", default=None, metavar="REV", help="also run an older revision (git archive)")
    args = parser.parse_args()
    results = {}
    if args.before:
        tree = Path(tempfile.mkdtemp(prefix="races-before-"))
        archive = subprocess.run(["git", "archive", args.before], cwd=ROOT, capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
        results[f"before ({args.before})"] = run(tree, args)
    results["after (this checkout)"] = run(ROOT, args)
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
