"""sr-mav: software rejuvenation for quadrotors, as a MAVLink SITL bridge.

The subpackages are the architecture, each depending only on those before it: ``vehicle`` (airframe,
dynamics, plant, sensors) <- ``control`` (LQR, observer, sets, design, flight software) <- ``sr`` (SR
state machine, supervisor, governors, FC core, in-process mission) <- ``mavlink`` / ``logs`` / ``rl``
<- ``campaign`` <- ``cli``; ``backends`` (a process pool or Ray, for many missions or trainings) stands
apart, used by ``rl``, ``campaign`` and ``cli``. ``sim/`` and ``companion/`` wrap the core in processes.
"""

__version__ = "0.1.0"

