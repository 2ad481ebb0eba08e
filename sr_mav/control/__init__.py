"""Control design and the flight software that runs it.

The textbook operations (``lqr``: LQR, c2d, Kalman gain), P-norms and the invariant-ellipsoid SDP
(``sets``), one configuration's matrices and the bounds that follow (``design``, ``design_report``, the
authors' own design to compare with in ``reference/``), the software image that is checkpointed and
restored (``image``), the observer + LQR flight software with its rollback (``flight_software``), and
the identification of a foreign autopilot's closed loop from step responses (``identify``, ``telemetry_grid``)
with the design file that carries its P to the companion (``design_file``).

May import: ``sr_mav.vehicle``, ``sr_mav.config``, ``sr_mav.errors``.
"""
