"""sr-mav: software rejuvenation for quadrotors, as a MAVLink SITL bridge.

The pure core (plant, control, SR state machine, governors) lives here; ``sim/`` and ``companion/``
wrap it in processes.
"""

__version__ = "0.1.0"
