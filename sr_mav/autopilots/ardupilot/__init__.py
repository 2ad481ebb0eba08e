"""Package data: ``sr_fc.lua``, the ArduPilot applet (see :mod:`sr_mav.autopilots.applet`)."""
