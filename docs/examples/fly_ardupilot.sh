#!/usr/bin/env bash
# One flight of sr-mav's companion against ArduPilot's own ArduCopter SITL with full SR onboard (the sr_fc Lua
# applet), then `sr-mav report` on the companion's log.
#
# usage: docs/examples/fly_ardupilot.sh [GOVERNOR [RUN_ARDUCOPTER [COMPANION_OPTION...]]]
#   GOVERNOR          conservative, baseline, analytic (the default) or rl
#   RUN_ARDUCOPTER    ArduPilot's SITL start script (default: ../shared/ardupilot/run-arducopter, seen from the
#                     repository root)
#   COMPANION_OPTION  more options for `sr-mav companion`, e.g. --config FILE (which the applet gets too)
#
# Everything goes into a fresh folder (mktemp -d), printed first: the applet and SITL's own files (eeprom.bin,
# its dataflash logs/), the companion's log companion.mcap, the report's figures and audit in report/. SITL
# sends to a free UDP port, runs in its own process group on a free SITL instance, and is stopped on every
# way out (the end, an error, Ctrl-C), checked gone. Exit code: the companion's (0: goal reached, 1: not
# reached in time, 2: a mistake, 130: interrupted).
set -euo pipefail

me=fly_ardupilot.sh
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
root=$(cd "$here/../.." && pwd)
governor=${1:-analytic}
ardupilot=${2:-$root/../shared/ardupilot/run-arducopter}
shift $(($# < 2 ? $# : 2))
if [[ -n ${SR_MAV:-} ]]; then
  sr_mav=$SR_MAV
elif [[ -x $root/.venv/bin/sr-mav ]]; then
  sr_mav=$root/.venv/bin/sr-mav
else
  sr_mav=sr-mav
fi
if [[ ! -x $ardupilot ]]; then
  echo "$me: no ArduCopter SITL at $ardupilot (give its run-arducopter as the second argument)" >&2
  exit 2
fi
applet_options=()  # a --config for the companion is the applet's too: one SR timing on both sides
for ((i = 1; i <= $#; i++)); do
  case ${!i} in
    --config) j=$((i + 1)); applet_options=(--config "${!j}") ;;
    --config=*) applet_options=("${!i}") ;;
  esac
done

work=$(mktemp -d "${TMPDIR:-/tmp}/sr-mav-ardupilot.XXXXXX")
log=$work/companion.mcap
echo "$me: ArduCopter SITL with the sr_fc applet, the $governor governor; everything in $work"

sitl=""
port=""
stop_sitl() {  # TERM to SITL's process group, KILL after 10 s; then no process of it may be left
  local pid=$sitl state
  sitl=""
  [[ -n $pid ]] || return 0
  kill -TERM -- "-$pid" 2>/dev/null || true
  for _ in $(seq 100); do
    state=$(ps -o stat= -p "$pid" 2>/dev/null | tr -d ' ') || true
    [[ $state == [^Z]* ]] || break  # gone, or a zombie waiting for our wait
    sleep 0.1
  done
  kill -KILL -- "-$pid" 2>/dev/null || true
  wait "$pid" 2>/dev/null || true
  if kill -0 -- "-$pid" 2>/dev/null || pgrep -f -- "udpclient:127.0.0.1:$port( |$)" >/dev/null; then
    echo "$me: ArduCopter SITL (process group $pid) is still running" >&2
    return 1
  fi
}
companion=""
interrupted() {  # Ctrl-C or a kill: the companion stops first (it lands nothing: SITL goes next)
  if [[ -n $companion ]]; then
    kill -TERM "$companion" 2>/dev/null || true
    wait "$companion" 2>/dev/null || true
  fi
  stop_sitl || exit 1
  echo "$me: interrupted; ArduCopter SITL stopped (the log so far: $work)" >&2
  exit "$1"
}
trap 'stop_sitl || exit 1' EXIT
trap 'interrupted 130' INT
trap 'interrupted 143' TERM

"$sr_mav" ardupilot-applet "$work" "${applet_options[@]}" >"$work/applet.out"
# a free UDP port for SITL's MAVLink, and a free SITL instance (instance I binds UDP 5501 + 10 I for RC input)
read -r port instance < <(python3 -c '
import socket
def free(port, host):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return None
        return s.getsockname()[1]
print(free(0, "127.0.0.1"), next(i for i in range(10) if free(5501 + 10 * i, "0.0.0.0")))')
# setsid: SITL leads a process group of its own, which the traps stop whichever signal reaches this script
(cd "$work" && SPEEDUP=10 INSTANCE=$instance EXTRA_DEFAULTS=$work/sr_fc.parm exec setsid "$ardupilot" "$port" -w) \
  >"$work/arducopter.out" 2>&1 </dev/null &
sitl=$!

# in the background, so that a signal to this script is handled at once (`wait` returns for a trap)
"$sr_mav" companion --connect "udpin:127.0.0.1:$port" --profile ardupilot --governor "$governor" --land \
  --log "$log" "$@" &
companion=$!
rc=0
wait "$companion" || rc=$?
companion=""
stop_sitl || exit 1
if ((rc > 1)); then
  echo "$me: the companion failed (exit $rc); ArduCopter's last words ($work/arducopter.out):" >&2
  tail -n 5 "$work/arducopter.out" >&2
  exit "$rc"
fi
echo
"$sr_mav" report "$log" --out "$work/report"
exit "$rc"
