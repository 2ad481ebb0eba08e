"""Onboard parts for foreign autopilots: what sr-mav ships to run on them.

``applet`` writes the ArduPilot Lua applet (``ardupilot/sr_fc.lua``, package data) that gives a stock ArduCopter
the flight-controller half of SR, with the parameter file that enables it (``sr-mav ardupilot-applet``).

May import: ``sr_mav.mavlink``, ``sr_mav.config``, ``sr_mav.errors``.
"""
