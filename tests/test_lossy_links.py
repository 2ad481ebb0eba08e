"""Lossy, slow links (issue 11, point 4): ``--link-loss``/``--link-delay``, lockstep healing, the hold on an
unacknowledged checkpoint in real time, and ``fly``'s give-up limit on simulated progress."""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from sitl import WORKDIR, mission_summary, run_sr_mav, short_mission, start_mission  # noqa: E402

from sr_mav.cli.launch import Flight, FlyOptions  # noqa: E402
from sr_mav.cli.parser import build_parser  # noqa: E402
from sr_mav.errors import UsageError  # noqa: E402
from sr_mav.mavlink.faults import LinkFaults, make_faults  # noqa: E402


# --- the flags -------------------------------------------------------------------------------------
@pytest.mark.parametrize("command", ["fly", "sim", "companion"])
def test_the_fault_flags_parse(command):
    args = build_parser().parse_args([command, "--link-loss", "0.05", "--link-delay", "10:5", "--link-seed", "7"])
    assert (args.link_loss, args.link_delay, args.link_seed) == (0.05, (10.0, 5.0), 7)
    args = build_parser().parse_args([command, "--link-delay", "3"])
    assert (args.link_loss, args.link_delay) == (0.0, (3.0, 0.0))


@pytest.mark.parametrize("flag, value, message", [
    ("--link-loss", "1", "link loss must be a probability in [0, 1), got 1"),
    ("--link-loss", "-0.1", "link loss must be a probability in [0, 1), got -0.1"),
    ("--link-loss", "nan", "link loss must be a probability in [0, 1), got nan"),
    ("--link-loss", "lots", "link loss must be a probability in [0, 1), got 'lots'"),
    ("--link-delay", "-5", "link delay and jitter must be >= 0 milliseconds, got -5"),
    ("--link-delay", "5:-1", "link delay and jitter must be >= 0 milliseconds, got 5:-1"),
    ("--link-delay", "5:x", "link delay must be MS or MS:JITTER (milliseconds), got '5:x'"),
    ("--link-delay", "1:2:3", "link delay must be MS or MS:JITTER (milliseconds), got '1:2:3'"),
])
def test_bad_fault_values_are_one_line_errors(flag, value, message):
    with pytest.raises(UsageError) as err:
        build_parser().parse_args(["fly", f"{flag}={value}"])
    assert message in str(err.value) and "\n" not in str(err.value)


def test_a_bad_fault_value_stops_fly_before_anything_starts():
    out = run_sr_mav("fly", "--link-loss", "1.5", timeout=60)
    assert out.returncode != 0 and "link loss must be a probability in [0, 1)" in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


# --- the fault layer -------------------------------------------------------------------------------
def test_loss_drops_the_seeded_fraction_and_the_seed_repeats_it():
    fates = []
    for _ in range(2):
        faults = LinkFaults(loss=0.2, seed=3)
        fates.append([faults.outgoing(b"x", now=0.0) is None for _ in range(20_000)])
        assert faults.dropped == sum(fates[-1]) and faults.sent == 20_000
    assert fates[0] == fates[1]
    assert sum(fates[0]) / 20_000 == pytest.approx(0.2, abs=0.01)
    other = LinkFaults(loss=0.2, seed=4)
    assert [other.outgoing(b"x", now=0.0) is None for _ in range(20_000)] != fates[0]


def test_delay_and_jitter_hold_datagrams_until_their_time():
    faults = LinkFaults(delay_ms=10.0, jitter_ms=5.0, seed=1)
    for i in range(1000):
        assert faults.outgoing(bytes([i % 256]), now=0.0) is None
    assert faults.delayed == 1000 and faults.due(now=0.0099) == []
    assert faults.next_release_in(now=0.0) == pytest.approx(0.010, abs=1e-4)
    early = faults.due(now=0.0125)
    assert 300 < len(early) < 700  # jitter uniform in 0-5 ms
    assert len(faults.due(now=0.015)) == 1000 - len(early) and faults.next_release_in() is None


def test_no_faults_means_no_layer_and_the_directions_differ():
    assert make_faults(0.0, None, 0, "fc") is None and make_faults(0.0, (0.0, 0.0), 0, "fc") is None
    fc, companion = make_faults(0.5, None, 0, "fc"), make_faults(0.5, None, 0, "companion")
    assert [fc.outgoing(b"x", 0.0) for _ in range(64)] != [companion.outgoing(b"x", 0.0) for _ in range(64)]


# --- the give-up limit -----------------------------------------------------------------------------
def test_fly_gives_up_only_when_the_simulation_stops_advancing():
    flight = Flight(FlyOptions(timeout_s=0.3), 300.0)
    try:
        for tick in range(1, 6):  # slow but advancing: never stalled, however long it takes
            (flight.tmp / "fc.progress").write_text(str(tick))  # the FC's tick (the companion hears it later)
            assert not flight._stalled()
            time.sleep(0.1)
        time.sleep(0.35)
        assert flight._stalled() == ["fc", "companion"]  # stuck at tick 5 for longer than the limit
    finally:
        flight._close_sockets()
        shutil.rmtree(flight.tmp)


# --- flights ---------------------------------------------------------------------------------------
def _json(*args: str) -> dict:
    out = run_sr_mav(*args, "--json")
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


def test_lockstep_under_5_percent_loss_equals_the_in_process_mission():
    start_mission("--governor", "baseline", "--seed", "0")  # beside the flight
    fly = _json("fly", "--seed", "0", "--link-loss", "0.05", "--log", "none")
    mission = mission_summary("--governor", "baseline", "--seed", "0")
    assert fly["reached_goal"] and fly["fc"]["counters"]["lockstep_fallbacks"] == 0
    # with quiet grants the FC sends its companion about 2,000 datagrams a flight and the companion answers
    # about 500 times (docs/protocol.md): 5 % of each
    faults = fly["fc"]["counters"]["link_faults"]
    assert faults["sent"] > 1000 and faults["dropped"] > 0.02 * faults["sent"]
    answers = fly["companion"]["link_faults"]
    assert answers["sent"] > 300 and answers["dropped"] > 0.02 * answers["sent"] and fly["companion"]["answer_repeats"]
    assert fly["cycles"] == mission["cycles"]
    assert fly["mission_time_s"] == pytest.approx(mission["mission_time_s"], abs=0.01 + 1e-9)
    assert fly["max_pnorm_mc"] == pytest.approx(mission["max_pnorm_mc"], rel=1e-3)
    print(f"lockstep, 5 % loss: real-time factor {fly['mission_time_s'] / fly['wall_s']:.1f}, FC datagrams {faults}")


def test_realtime_under_30_percent_loss_stays_safe_and_never_moves_past_a_lost_checkpoint():
    log = Path(WORKDIR) / f"lossy-{time.time_ns()}.mcap"
    # half the reference path: 27 SR cycles, not 54 (a flight without one rollback lost: 0.7^27, 1 in 10^4)
    fly = _json("fly", "--clock", "realtime", "--speedup", "10", "--link-loss", "0.3", "--log", str(log),
                "--config", short_mission(3.0))
    assert fly["reached_goal"] and fly["safety_violations"] == 0
    assert fly["companion"]["ack_retries"] > 0 and fly["fc"]["counters"]["link_faults"]["dropped"] > 100
    report = _json("report", str(log))
    audit = report["audit"]
    # no violation of any kind: no setpoint move without a checkpoint, no SC test failed where it was made
    assert audit["ok"] and audit["violations"] == {} and report["safety_violations"] == 0, audit["violations"]
    # the FC owns the MC window: exactly T_MC, whether the rollback came early, on time, late or never
    assert {row["mc_ticks"] for row in audit["rows"]} == {20}
    assert audit["protected_timer_firings"] > 0  # lost rollbacks happened and the timer covered them
