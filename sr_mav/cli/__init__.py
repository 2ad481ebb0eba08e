"""``sr-mav``: one entry point, one sub-command per job.

A user mistake (bad value, unknown governor, a config that cannot fly) prints one line on stderr and
exits with code 2; ``--json`` prints exactly one JSON object on stdout.

:mod:`sr_mav.cli.parser` defines the sub-commands and their options, :mod:`sr_mav.cli.commands` what each does,
:mod:`sr_mav.cli.launch` how ``fly`` starts and stops its two processes.
"""

from __future__ import annotations

import os
import re
import sys
from collections.abc import Sequence

from sr_mav.cli.parser import build_parser
from sr_mav.errors import SRMavError

EXIT_USAGE = 2
#: Options whose value may start with "-" (a negative coordinate, a mistyped range): argparse takes ``-3-2`` or
#: ``-1,0,0`` for an unknown option ("expected one argument"); given as ``--seeds=-3-2`` the value reaches its
#: own check, which says what is wrong with it.
SIGNED_VALUE_OPTIONS = frozenset({"--seeds", "--origin", "--at"})
_NEGATIVE = re.compile(r"-[\d.]")


def join_signed_values(argv: Sequence[str]) -> list[str]:
    """``[..., "--seeds", "-3-2", ...]`` as ``[..., "--seeds=-3-2", ...]`` for :data:`SIGNED_VALUE_OPTIONS`."""
    out: list[str] = []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg in SIGNED_VALUE_OPTIONS and i + 1 < len(argv) and _NEGATIVE.match(argv[i + 1]):
            out.append(f"{arg}={argv[i + 1]}")
            i += 2
            continue
        out.append(arg)
        i += 1
    return out


def main(argv: Sequence[str] | None = None) -> int:
    try:
        parser = build_parser()
        args = parser.parse_args(join_signed_values(sys.argv[1:] if argv is None else argv))
        return args.func(args)
    except SRMavError as exc:
        print(f"sr-mav: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("sr-mav: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `sr-mav design | head`: the reader left, nothing to report
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
