"""``python -m sr_mav.cli`` is ``sr-mav``: the form the ``fly`` launcher starts its children with."""

import sys

from sr_mav.cli import main

sys.exit(main())
