"""Flight logs and what is read from them: MCAP recording, report, audit, replay, figures.

The MCAP recorder (``recorder``) and the record stream that keeps writing off the lockstep path
(``feed``), the Foxglove 3D view and its schemas (``foxglove``, ``foxglove_schemas``), the summary
recomputed from a log (``report``) with its per-cycle SR audit (``audit``), replay over UDP and the
governor what-if (``replay``, ``what_if``, both reading through ``log_reader``), the ``.tlog`` export
(``tlog``), and the paper's figures (``plots``).

May import: ``sr_mav.mavlink``, ``sr_mav.sr``, ``sr_mav.control``, ``sr_mav.vehicle``, ``sr_mav.config``,
``sr_mav.errors``. Not ``sr_mav.rl``: a trained governor is made through the governor registry.
"""
