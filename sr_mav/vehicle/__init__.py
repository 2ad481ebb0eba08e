"""The vehicle: what flies, with no controller in it.

Airframes as data (``airframes/*.json``: mass, inertia, rotors) and their rotor mixer (``airframe``), the
state layout and the hover linearization (``state``), the nonlinear 6-DOF equations (``dynamics``, numba
kernels), the plant that integrates them with rotor saturation (``plant``), the noisy measurements ``y = Cx +
n`` (``sensors``), and the paper's altitude-up frame against local NED (``frames``).

May import: ``sr_mav.config``, ``sr_mav.errors``. Nothing else of sr-mav.
"""
