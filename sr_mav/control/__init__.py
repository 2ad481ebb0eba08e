"""Control design and the flight software that runs it.

The textbook operations (``lqr``: LQR, c2d, Kalman gain), P-norms and the invariant-ellipsoid SDP
(``sets``), one configuration's matrices and the bounds that follow (``design``, ``design_report``, the
authors' own design to compare with in ``reference/``), the software image that is checkpointed and
restored (``image``), and the observer + LQR flight software with its rollback (``flight_software``).

May import: ``sr_mav.vehicle``, ``sr_mav.config``, ``sr_mav.errors``.
"""
