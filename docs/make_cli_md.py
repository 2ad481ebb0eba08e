"""The command reference ``docs/cli.md``, written from the parser itself: ``python docs/make_cli_md.py``.

Generated rather than written so that it cannot drift from ``sr-mav COMMAND --help``: every option of every
sub-command, its argument and its help text, exactly as argparse has them (``tests/test_cli_doc.py`` fails when
the file is stale). The order is the order a newcomer meets the commands in the README.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sr_mav.cli.parser import build_parser

OUT = Path(__file__).resolve().parent / "cli.md"
ORDER = ("fly", "report", "eval", "mission", "design", "sim", "companion", "ardupilot-applet", "identify",
         "keygen", "train", "campaign", "replay", "export-tlog")

HEADER = """# Command reference

Every sub-command of `sr-mav` and every option it takes, as `sr-mav COMMAND --help` prints them (this file is
generated from the parser by `python docs/make_cli_md.py`). The words (SC, MC, rho_s, rho_m, E(1), the P-norm)
are defined in the README and in [docs/sr.md](sr.md#safety-vocabulary). A user mistake (an unknown name, a value
out of range, a file that cannot be read) is one line on stderr and exit code 2.
"""


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, tuple[str, argparse.ArgumentParser]]:
    """Each sub-command's one-line help and its parser, from the parser's sub-parsers action."""
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    helps = {choice.dest: choice.help or "" for choice in action._choices_actions}
    return {name: (helps.get(name, ""), sub) for name, sub in action.choices.items()}


def _cell(text: str) -> str:
    """Text that a Markdown table cell shows as written."""
    return " ".join(text.split()).replace("|", "\\|")


def _option_rows(sub: argparse.ArgumentParser) -> list[str]:
    formatter = sub._get_formatter()
    rows = []
    for action in sub._actions:
        if action.help == argparse.SUPPRESS or isinstance(action, argparse._HelpAction):
            continue
        if action.option_strings:
            names = ", ".join(f"`{s}`" for s in action.option_strings)
            takes = formatter._format_args(action, action.dest.upper()) if action.nargs != 0 else ""
        else:
            names, takes = f"`{action.metavar or action.dest}`", "(positional)"
        help_text = formatter._expand_help(action) if action.help else ""
        rows.append(f"| {names} | {_cell(f'`{takes}`' if takes and takes != '(positional)' else takes)} "
                    f"| {_cell(help_text)} |")
    return rows


def render() -> str:
    """The whole of docs/cli.md as a string."""
    subs = _subcommands(build_parser())
    names = [n for n in ORDER if n in subs] + sorted(set(subs) - set(ORDER))
    parts = [HEADER, "| command | does |", "| --- | --- |"]
    parts += [f"| [`{n}`](#sr-mav-{n}) | {_cell(subs[n][0])} |" for n in names]
    for name in names:
        summary, sub = subs[name]
        usage = " ".join(sub.format_usage().split())
        parts += ["", f"## sr-mav {name}", "", _cell(sub.description or summary), "", "```text",
                  usage.removeprefix("usage: "), "```", "", "| option | argument | what it does |",
                  "| --- | --- | --- |", *_option_rows(sub)]
    return "\n".join(parts) + "\n"


def main() -> Path:
    OUT.write_text(render(), encoding="utf-8")
    return OUT


if __name__ == "__main__":
    sys.exit(print(main()))
