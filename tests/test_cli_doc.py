"""docs/cli.md is the parser's own reference: regenerated, it must equal the committed file."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from sr_mav.cli.parser import build_parser

DOCS = Path(__file__).resolve().parent.parent / "docs"


def _generator():
    spec = importlib.util.spec_from_file_location("make_cli_md", DOCS / "make_cli_md.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_docs_cli_md_is_what_the_parser_generates():
    assert (DOCS / "cli.md").read_text(encoding="utf-8") == _generator().render(), \
        "docs/cli.md is stale: run `python docs/make_cli_md.py`"


def test_every_visible_option_of_every_command_is_in_docs_cli_md():
    text = (DOCS / "cli.md").read_text(encoding="utf-8")
    parser = build_parser()
    subs = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction").choices
    assert len(subs) >= 14
    for name, sub in subs.items():
        section = text.split(f"## sr-mav {name}\n", 1)[1].split("\n## ", 1)[0]
        for action in sub._actions:
            if action.help in (None, "==SUPPRESS==") or "-h" in action.option_strings:
                continue
            for flag in action.option_strings:
                assert f"`{flag}`" in section, f"{name}: {flag} missing from docs/cli.md"
