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
