"""Safety campaigns: grids of in-process missions (``spec``), run on a backend and streamed to a results file
(``run``), reported per cell (``report``) and in figures (``plots``).

May import: ``sr_mav.backends``, ``sr_mav.logs``, ``sr_mav.rl``, ``sr_mav.sr``, ``sr_mav.control``, ``sr_mav.vehicle``,
``sr_mav.config``, ``sr_mav.errors``.
"""
