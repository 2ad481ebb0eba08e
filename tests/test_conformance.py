"""Differential conformance against the real ArduCopter SITL: every difference is a documented one.

Runs ``bench/conformance_arducopter.py --both --json --parallel`` (one `sr-mav sim` and one ArduCopter at
speed-up 10, side by side: about 20 s instead of 35 s one after the other; the answers are the same)
and checks each item it reports as DIFFERENT against the table of docs/protocol.md, "Differences from
ArduCopter". Skipped when the ArduCopter SITL is not on this machine.
"""

from __future__ import annotations

import fnmatch
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "bench" / "conformance_arducopter.py"
CANDIDATES = [Path("/work/shared/ardupilot/run-arducopter"), ROOT / "../shared/ardupilot/run-arducopter"]
ARDUPILOT = next((p for p in CANDIDATES if p.exists()), None)


def documented_differences() -> list[str]:
    """The item patterns (backticked, first column) of the "Differences from ArduCopter" table."""
    text = (ROOT / "docs" / "protocol.md").read_text()
    section = text.split("## Differences from ArduCopter", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in section.splitlines() if line.startswith("| `")]
    return [p for row in rows for p in re.findall(r"`([^`]+)`", row.split(" | ")[0])]


def test_the_documented_list_is_read():
    patterns = documented_differences()
    assert "SET_MESSAGE_INTERVAL ODOMETRY" in patterns and len(patterns) >= 8


@pytest.mark.skipif(ARDUPILOT is None, reason="no ArduCopter SITL: neither /work/shared/ardupilot/run-arducopter "
                    "nor ../shared/ardupilot/run-arducopter (from the repository root) exists")
def test_every_difference_from_arducopter_is_documented():
    out = subprocess.run([sys.executable, str(SCRIPT), "--both", "--json", "--parallel", "--ardupilot", str(ARDUPILOT)],
                         capture_output=True, text=True, timeout=150, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(out.stdout)
    for target in ("sim", "arducopter"):
        answers = report["targets"][target]["answers"]
        assert "error" not in report["targets"][target], report["targets"][target]
        assert answers["arm: eventually"] == "ACCEPTED", (target, answers)
        assert answers["SET_POSITION_TARGET mask 3576 (0x0df8) frame 1"] == "moves", (target, answers)
    patterns = documented_differences()
    undocumented = [row for row in report["diff"] if not row["same"]
                    and not any(fnmatch.fnmatchcase(row["item"], p) for p in patterns)]
    assert not undocumented, "differences not in docs/protocol.md:\n" + "\n".join(
        f"{r['item']}: sim {r['sim']!r}, ArduCopter {r['arducopter']!r}" for r in undocumented)
    # the type_mask fix: position with the force bit set (accelerations ignored) is followed by both
    same = {row["item"] for row in report["diff"] if row["same"]}
    assert {f"SET_POSITION_TARGET mask {m} ({m:#06x}) frame {f}" for m in (4088, 3064) for f in (1, 7, 8, 9)} <= same
