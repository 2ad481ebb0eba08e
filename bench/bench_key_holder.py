"""A ground station holding the flight's key, used against the companion: before and after signing per link.

    PYTHONPATH=$PWD .venv/bin/python bench/bench_key_holder.py [--before 406d1d1] [--seed 3]

Flies ``sr-mav fly --key K --gcs udpout:... --governor baseline`` (lockstep) with the probe of
``tests/key_holder.py`` on the GCS port (a claim on the companion's stream and a frame on its own stream, both
signed and stamped a day ahead, then a new correctly signed stream at the true time), once with the code of
``--before`` (a git worktree) and once with this checkout, and prints each flight's result next to
``sr-mav mission`` with the same seed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from key_holder import KeyHolder  # noqa: E402

from sr_mav.mavlink.signing import load_key_file  # noqa: E402


def run(code: Path, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(code)}
    return subprocess.run([sys.executable, "-m", "sr_mav.cli", *args], capture_output=True, text=True, env=env,
                          cwd=code)


def flight(code: Path, seed: int, tmp: Path) -> dict:
    key = tmp / f"{code.name}.key"
    run(code, "keygen", str(key))
    station = KeyHolder(load_key_file(key))
    station.start()
    out = run(code, "fly", "--governor", "baseline", "--seed", str(seed), "--key", str(key), "--gcs",
              f"udpout:127.0.0.1:{station.port}", "--log", "none", "--json", "--timeout", "60")
    station.stop()
    if out.returncode != 0:
        return {"exit": out.returncode, "error": out.stderr.strip().splitlines()[-1:]}
    s = json.loads(out.stdout)
    counters = s["fc"]["counters"]
    return {"reached_goal": s["reached_goal"], "cycles": s["cycles"], "mission_time_s": s["mission_time_s"],
            "foreign_stream": counters.get("foreign_stream"), "lockstep_fallbacks": counters["lockstep_fallbacks"],
            "new_stream_acks": station.acks}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default="406d1d1", help="the revision to compare against (a git worktree of it)")
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="sr-mav-kh-") as tmp:
        before = Path(tmp) / "before"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(before), args.before],
                       check=True)
        try:
            for name, code in (("before", before), ("after", ROOT)):
                print(f"{name:8s} {json.dumps(flight(code, args.seed, Path(tmp)))}", flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(before)], check=False)
    mission = json.loads(run(ROOT, "mission", "--governor", "baseline", "--seed", str(args.seed), "--json").stdout)
    print(f"{'mission':8s} {json.dumps({k: mission[k] for k in ('reached_goal', 'cycles', 'mission_time_s')})}")


if __name__ == "__main__":
    main()
