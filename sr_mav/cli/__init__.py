"""``sr-mav``: one entry point, one sub-command per job.

A user mistake (bad value, unknown governor, a config that cannot fly) prints one line on stderr and
exits with code 2; ``--json`` prints exactly one JSON object on stdout.

:mod:`sr_mav.cli.parser` defines the sub-commands and their options, :mod:`sr_mav.cli.commands` what each does,
:mod:`sr_mav.cli.launch` how ``fly`` starts and stops its two processes.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence

from sr_mav.cli.parser import build_parser
from sr_mav.errors import SRMavError

EXIT_USAGE = 2


def main(argv: Sequence[str] | None = None) -> int:
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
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
