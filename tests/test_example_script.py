"""docs/examples/fly_with_pymavlink.py, a plain-pymavlink companion, flies a real `sr-mav sim` subprocess."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

from sitl import free_port, process, read_json

SCRIPT = Path(__file__).resolve().parents[1] / "docs" / "examples" / "fly_with_pymavlink.py"


def test_the_example_imports_only_pymavlink_and_the_standard_library():
    tree = ast.parse(SCRIPT.read_text())
    modules = {alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import)
               for alias in node.names}
    modules |= {node.module.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)
                and node.module}
    assert "sr_mav" not in modules and "pymavlink" in modules
    assert modules - {"pymavlink", "__future__"} <= set(sys.stdlib_module_names)


def test_the_example_flies_the_sim_through_one_sr_cycle(tmp_path):
    port = free_port()
    summary, sim_log = tmp_path / "fc.json", tmp_path / "sim.log"
    with process("sim", "--gcs", "none", "--companion", f"udpout:127.0.0.1:{port}", "--summary-out", str(summary),
                 stderr_path=sim_log):
        out = subprocess.run([sys.executable, str(SCRIPT), "--connect", f"udpin:127.0.0.1:{port}", "--leg", "2",
                              "--connect-timeout", "60"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    text = out.stdout
    assert out.returncode == 0, f"{text}\n{out.stderr}\n{sim_log.read_text()}"
    for line in ("ACK DO_SET_MODE: ACCEPTED", "ACK COMPONENT_ARM_DISARM: ACCEPTED",
                 "ACK SR checkpoint (MAV_CMD_USER_1): ACCEPTED", "ACK SR rollback (MAV_CMD_USER_2): ACCEPTED",
                 "SR_MODE = 2 (MC)", "SR_MODE = 0 (SC)",
                 "SR_EVENT = 1 (checkpoint)", "SR_EVENT = 2 (rollback)", "SR_EVENT = 3 (restored)",
                 "param SR_T_MC = 0.200 s"):
        assert line in text, text
    # the events come in protocol order, and the rollback is ours, not the protected timer's
    order = [text.index(s) for s in ("ACK SR checkpoint", "SR_EVENT = 1", "ACK SR rollback", "SR_EVENT = 2",
                                     "SR_EVENT = 3")]
    assert order == sorted(order), text
    assert "SR_EVENT = 4" not in text
    positions = [tuple(map(float, m))
                 for m in re.findall(r"x=\s*(-?[\d.]+) y=\s*(-?[\d.]+) z=\s*(-?[\d.]+) \(NED", text)]
    assert len(positions) >= 5
    first, last = positions[0], positions[-1]
    assert abs(first[0] - 1) < 0.05 and abs(first[1] - 1) < 0.05 and abs(first[2] + 1) < 0.05  # the spawn hover
    assert last[0] > first[0] + 0.3 and last[1] > first[1] + 0.2 and last[2] < first[2] - 0.2, (first, last)
    moved = float(re.search(r"moved ([\d.]+) m", text).group(1))
    assert moved >= 0.3

    fc = read_json(summary)
    assert fc["protected_timer_rollbacks"] == 0
    assert fc["counters"]["refused_setpoints"] == 0 and fc["counters"]["bad_frames"] == 0
    assert not fc["terminated"]
    kinds = [kind for _, kind, _ in fc["fc_events"]]
    assert kinds.count("rollback") == 1 and kinds.count("restored") == 1 and "failsafe" not in kinds


def test_the_example_without_an_autopilot_is_one_error_line_and_exit_1():
    port = free_port()
    out = subprocess.run([sys.executable, str(SCRIPT), "--connect", f"udpin:127.0.0.1:{port}",
                          "--connect-timeout", "1"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 1
    assert out.stderr.strip() == "error: no heartbeat within 1 s"
