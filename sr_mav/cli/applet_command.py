"""``sr-mav ardupilot-applet DIR``: write the onboard SR applet for ArduCopter and its parameter file."""

from __future__ import annotations

import argparse
import json


def cmd_ardupilot_applet(args: argparse.Namespace) -> int:
    """The two files, and how to boot SITL or a board with them; options not given keep the applet's defaults."""
    from sr_mav.autopilots.applet import AppletSettings, applet_parameters, applet_version, write_applet
    from sr_mav.config import load_config

    given = {"hijack_pwm_us": args.hijack_pwm, "spoof_offset_m": args.spoof_m, "attack_length_s": args.attack_length}
    settings = AppletSettings(args.attack, **{name: value for name, value in given.items() if value is not None})
    config = load_config(args.config)
    script, parm = write_applet(args.directory, config, settings)
    if args.json:
        print(json.dumps({"script": str(script), "parameters": str(parm), "version": applet_version(),
                          "values": applet_parameters(config, settings)}))
        return 0
    print(f"wrote {script} (sr_fc {applet_version()}) and {parm}\n"
          f"ArduCopter SITL: cd {args.directory} && EXTRA_DEFAULTS={parm.name} run-arducopter PORT -w\n"
          f"a real board: {script.name} into APM/scripts/ on its SD card, {parm.name}'s values from a ground "
          "station, then reboot (docs/autopilots.md)")
    return 0
