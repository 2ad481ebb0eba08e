"""``python -m sr_mav.cli.child``: ``sr-mav`` as ``fly`` starts its children, which end with :func:`os._exit`.

A child's work is done when its command returns: its summary and log are written and closed, its links shut.
What the interpreter would still do is tear down every module, which takes 0.06-0.25 s once numba's compiler
is loaded, on the flight's critical path (the launcher waits for both children to exit). So the child
flushes its standard streams and exits at once, with the command's exit code.
"""

import os
import sys
import traceback

from sr_mav.cli import main


def run() -> int:
    try:
        return main()
    except SystemExit as exc:  # argparse's --help, a sys.exit deeper down
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:  # noqa: BLE001 - a bug: its traceback is the child's last words for the launcher
        traceback.print_exc()
        return 1


if __name__ == "__main__":
    code = run()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)
