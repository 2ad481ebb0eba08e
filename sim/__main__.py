"""``python -m sim`` is ``sr-mav sim``."""

import sys

from sr_mav.cli import main

sys.exit(main(["sim", *sys.argv[1:]]))
