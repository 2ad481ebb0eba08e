"""What each process of ``sr-mav fly`` imports before its work starts: the main job's start-up is its imports.

The launcher spawns the FC before it imports numpy or pymavlink (its own checks run while the children
start); the companion never loads numba (the plant's kernels, 0.6 s at start) nor scipy (the design comes
from the solver cache); the FC loads neither the log's writers nor the learning stack.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

HEAVY = ("numpy", "numba", "scipy", "pymavlink", "mcap", "foxglove", "torch", "gymnasium")


def _imported(code: str) -> set[str]:
    probe = f"import sys\n{code}\nprint(','.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    return set(filter(None, out.stdout.strip().split(",")))


@pytest.mark.parametrize("what, code, allowed", [
    ("the launcher up to spawning its children",
     "import sr_mav.cli, sr_mav.cli.commands, sr_mav.cli.launch, sr_mav.mavlink.signing_keys\n"
     "sr_mav.cli.parser.build_parser()", set()),
    ("the companion", "import companion.process", {"numpy", "pymavlink"}),
    ("the FC (numba imports scipy's root)", "import sim.fc_process", {"numpy", "numba", "scipy", "pymavlink"}),
])
def test_each_process_of_fly_imports_only_what_it_needs_to_start(what, code, allowed):
    assert _imported(code) <= allowed, what
