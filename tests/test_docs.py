"""The docs' runnable snippets (``python - <<'EOF' ... EOF`` blocks) run against this tree."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parent.parent / "docs"
SNIPPET = re.compile(r"python - <<'EOF'\n(.*?)\nEOF", re.S)
SNIPPETS = [(f"{path.name}#{i}", code) for path in sorted(DOCS.glob("*.md"))
            for i, code in enumerate(SNIPPET.findall(path.read_text()))]


def test_the_docs_have_snippets():
    assert len(SNIPPETS) >= 2


@pytest.mark.parametrize(("where", "code"), SNIPPETS, ids=[w for w, _ in SNIPPETS])
def test_snippet_runs(where, code):
    result = subprocess.run([sys.executable, "-"], input=code, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, f"{where}:\n{result.stderr[-2000:]}"
    assert result.stdout.strip(), f"{where} printed nothing"


VOCABULARY = "sr.md#safety-vocabulary"


def _section(text: str, title: str) -> str:
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end > 0 else None]


def test_the_safety_vocabulary_is_defined_once_and_linked():
    sr = (DOCS / "sr.md").read_text()
    assert sr.count("\n## Safety vocabulary\n") == 1
    section = " ".join(_section(sr, "Safety vocabulary").replace("**", "").split())
    for term in ("E(r)", "The safe set E(1)", "rho_s", "rho_m", "An MC window", "above rho_m", "left E(1)",
                 "without an attack the criterion is rho_m", "under an attack", "the criterion is E(1)",
                 "`safety_violations`", "`left_safe_set`", "counted in windows", "counted in missions",
                 "Protocol violations", "What `sr-mav design` certifies, and against which attacker"):
        assert term in section, term
    assert section.index("In plain words") < section.index("The formulas")  # plain words first
    for name in ("campaign.md", "rl.md", "identify.md", "autopilots.md"):
        assert VOCABULARY in (DOCS / name).read_text(), name


def test_the_docs_name_their_units_and_the_attacker():
    """No bare 'viol.', 'violations=N', 'left E1', 'windows > rho_m' or 'NOT safe' in the user docs."""
    bad = ("viol.", "violations=", "left E1", "windows > rho_m", "MC > rho_m", "NOT safe")
    found = [(path.name, word) for path in sorted(DOCS.glob("*.md")) for word in bad if word in path.read_text()]
    assert not found, found


def test_the_vocabulary_says_what_design_prints(design):
    from sr_mav.control.design_report import design_report, t_mc_lines

    first = t_mc_lines(design_report(design, reference_check=False))[0]
    certified, full = first.split("; ")  # "T_MC = 200 ms keeps ... (the attack model of --attack)"; "... <= 8.0 ms"
    section = " ".join(_section((DOCS / "sr.md").read_text(), "Safety vocabulary").replace("**", "").split())
    assert certified.split(" (")[0] in section
    assert f"the longest such T_MC is {full.rsplit('<= ', 1)[1]}" in section
