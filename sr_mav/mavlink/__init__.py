"""MAVLink: the message surface, the UDP endpoint, and the FC's and companion's message handling.

Ids, masks, SR command numbers and codecs (``protocol``, the code behind ``docs/protocol.md``) and one
pymavlink endpoint with counted errors (``link``), MAVLink 2 signing: key files, signed links and the
FC's accept rule (``signing``). The FC side: its MAVLink state (``fc_endpoint``), one
handler per received message (``fc_messages.MESSAGE_HANDLERS``, the single dispatch point) and per
command (``fc_commands.COMMAND_HANDLERS``), its telemetry (``fc_telemetry``) and parameters
(``fc_params``). The companion side: commands with retries, streams, setpoints and SR commands
(``companion_link``) and its handler tables (``companion_handlers``). Shared by both: every wire field
checked before use, with bounded refusal classes (``validate``), telemetry that saturates instead of
raising (``saturate``), the per-kind STATUSTEXT rate cap (``rate_cap``). The processes in ``sim/`` and
``companion/`` are thin shells around what lives here and in ``sr_mav.sr``.

May import: ``sr_mav.sr``, ``sr_mav.control``, ``sr_mav.vehicle``, ``sr_mav.config``, ``sr_mav.errors``.
A log recorder is handed in by the process, never imported from ``sr_mav.logs``.
"""
