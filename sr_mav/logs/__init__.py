"""Flight logs and what is read from them: MCAP recording, report, audit, replay, figures.

Writing: the recorder (``recorder``: what a flight records and when; ``mcap_records``: how a record is
encoded and written; ``mcap_foxglove``: foxglove-sdk's compiled writer, the default), the FC's and the
companion's channels and metadata (``fc_log``, ``companion_log``), and the record stream that keeps
writing off the lockstep path (``feed``); the Foxglove 3D view and its schemas (``foxglove``,
``foxglove_schemas``). Reading: a log as a stream (``log_reader``), some topics of it on two cores
(``split_read``), the summary recomputed from it (``report``) and its outputs (``report_output``), the
per-cycle SR audit (``audit``, its data model in ``audit_rows``), the companion log's governor-only audit
on its estimate (``companion_report``, ``companion_audit``, ``companion_report_output``), replay over UDP
(``replay``), the governor what-if (``what_if``), the ``.tlog`` export (``tlog``), and the paper's
figures (``plots``, on ``plot_traces``, ``plot_pnorm``, ``plot_style``; ``plot_eval`` for ``eval --plots``).

May import: ``sr_mav.mavlink``, ``sr_mav.sr``, ``sr_mav.control``, ``sr_mav.vehicle``, ``sr_mav.config``,
``sr_mav.errors``. Not ``sr_mav.rl``: a trained governor is made through the governor registry.
"""
