"""``python -m companion`` is ``sr-mav companion``."""

import sys

from sr_mav.cli import main

sys.exit(main(["companion", *sys.argv[1:]]))
