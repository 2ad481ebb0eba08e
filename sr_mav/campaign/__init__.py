"""Safety campaigns: grids of in-process missions (``spec``), run and streamed to a results file (``run``).

May import: ``sr_mav.logs``, ``sr_mav.rl``, ``sr_mav.sr``, ``sr_mav.control``, ``sr_mav.vehicle``,
``sr_mav.config``, ``sr_mav.errors``.
"""
