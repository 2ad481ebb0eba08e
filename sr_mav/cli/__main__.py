"""``python -m sr_mav.cli`` is ``sr-mav`` (``fly`` starts its children as :mod:`sr_mav.cli.child`)."""

import sys

from sr_mav.cli import main

sys.exit(main())
