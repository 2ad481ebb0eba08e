"""Property-based: every (link, message class, SR mission or not, signature) gets the documented answer.

The expected decisions are written here from the table of ``docs/security.md#policy-table`` (and the
overrides under it), not taken from :mod:`sr_mav.mavlink.link_policy`, so the test fails when the code and
the docs drift apart. Each example builds two identical FC endpoints (real core, in-memory links, with or
without a signing key): the message goes through :func:`~sr_mav.mavlink.fc_messages.handle` on one; the
documented effect, if any, is applied straight to the other's core. The whole flight state of the two must
then be equal, so a refused message changes nothing and an accepted one does exactly what it says.
"""

from __future__ import annotations

import hashlib
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hostile import PackingLink, snapshot
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sr_mav.mavlink.fc_endpoint import FlightControllerEndpoint
from sr_mav.mavlink.fc_messages import handle
from sr_mav.mavlink.fc_params import make_params
from sr_mav.mavlink.protocol import (
    CMD_SR_CHECKPOINT,
    CMD_SR_ROLLBACK,
    FC_SYSTEM_ID,
    SR_PROTOCOL_TAG,
    SR_PROTOCOL_VERSION,
    mavlink,
    setpoint_state,
)
from sr_mav.mavlink.signing import signing_timestamp
from sr_mav.sr.fc_core import FlightControllerCore
from sr_mav.sr.wire import COPTER_MODES, GUIDED

ACCEPTED, DENIED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED
ARM, SET_MODE, TAKEOFF = (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE,
                          mavlink.MAV_CMD_NAV_TAKEOFF)
KEY, WRONG_KEY = hashlib.sha256(b"the flight's key").digest(), hashlib.sha256(b"a stranger's key").digest()
SECURITY_MD = Path(__file__).resolve().parent.parent / "docs" / "security.md"

#: docs/security.md, "Policy table": (class, link) -> the decision in an SR mission. Before a mission every
#: row is "accept". "override": refused unless the documented override, signed with the flight's key;
#: "checkpointed": only a setpoint equal to the checkpointed one; "disarmed": the SR-safety parameters are
#: read-only while armed (SR_PROT_MARGIN always), bounded always.
DOC_MISSION = {
    ("arm", "gcs"): "accept", ("arm", "companion"): "accept",
    ("disarm", "gcs"): "override", ("disarm", "companion"): "refuse",
    ("mode", "gcs"): "override", ("mode", "companion"): "refuse",
    ("takeoff", "gcs"): "refuse", ("takeoff", "companion"): "refuse",
    ("sr", "gcs"): "refuse", ("sr", "companion"): "accept",
    ("setpoint", "gcs"): "refuse", ("setpoint", "companion"): "checkpointed",
    ("param_set", "gcs"): "disarmed", ("param_set", "companion"): "disarmed",
}
CP_CYCLE, CP_POSITION = 5, (1.5, 1.0, -1.25)  # exact in float32, as the wire carries them
NOW = 23
"""The tick every state is set up to (T_MC + 3 ticks); the checkpoints of the cases are decided on it."""
STATES = ("boot", "armed", "mc", "sc")  # boot: disarmed STABILIZE; armed: GUIDED, no SR mission yet; mc, sc: in one
FAST = settings(max_examples=70, derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def test_the_expected_table_is_the_one_in_the_docs():
    """The rows of docs/security.md's table, read as words, are :data:`DOC_MISSION`."""
    words = {"accept": "accept", "refuse": "refuse", "refuse, unless the override": "override",
             "accept only if equal to the checkpointed setpoint": "checkpointed",
             "SR-safety parameters read-only while armed, bounded always": "disarmed", "same": "disarmed",
             "accept (cycle ids strictly increase": "accept"}
    classes = {"arm": "arm", "disarm": "disarm", "mode": "mode", "takeoff": "takeoff", "SR checkpoint": "sr",
               "setpoint": "setpoint", "PARAM_SET": "param_set"}
    section = SECURITY_MD.read_text().split("## Policy table", 1)[1].split("\n## ", 1)[0]
    found = {}
    for row in re.findall(r"^\| (.+?) \| (.+?) \| (.+?) \|$", section, re.M):
        kind = next((k for prefix, k in classes.items() if row[0].startswith(prefix)), None)
        if kind is not None:
            for link, cell in zip(("gcs", "companion"), row[1:], strict=True):
                found[(kind, link)] = words[max((t for t in words if cell.startswith(t)), key=len)]
    assert found == DOC_MISSION


# --- two identical endpoints ----------------------------------------------------------------------------
def _endpoint(design, keyed: bool, state: str) -> FlightControllerEndpoint:
    core = FlightControllerCore(design, 0)
    ep = FlightControllerEndpoint(core, design, make_params(design.config, core, 0, None, 1.0),
                                  PackingLink("gcs"), PackingLink("companion"), signed=keyed)
    if state != "boot":
        assert core.set_mode(GUIDED) == ACCEPTED and core.arm(True) == ACCEPTED
    n_mc = design.ticks.n_mc
    if state == "sc":  # a whole cycle: checkpoint, MC to its last tick, the rollback on time, RB
        assert core.sr_checkpoint(CP_CYCLE, setpoint_state(CP_POSITION), core.tick) == ACCEPTED
    for _ in range(n_mc):
        core.step()
    if state == "sc":
        assert core.sr_rollback(CP_CYCLE) == ACCEPTED
    if state == "mc":
        assert core.sr_checkpoint(CP_CYCLE, setpoint_state(CP_POSITION), core.tick) == ACCEPTED
    for _ in range(NOW - n_mc):  # T_RB is one tick: sc is back in SC by now; mc is 3 ticks into its window
        core.step()
    assert core.tick == NOW
    assert core.sr_mission == (state in ("mc", "sc")) and core.sr_mode == {"mc": "MC"}.get(state, "SC")
    return ep


def _state(ep: FlightControllerEndpoint) -> dict:
    """The flight state a message may change: hostile.snapshot's, plus the SR mission, the saved image and
    the core's stale-id count."""
    core = ep.core
    out = snapshot(ep)
    out.update(sr_mission=core.sr_mission, in_rollback=core.fsw.in_rollback, stale=core.stale_cycle_ids,
               image=core.fsw.store.load().setpoint.tolist() if core.fsw.store.has_image else None)
    return out


def _frame(msg, signature: str, keyed: bool):
    """``msg`` packed by a ground station (unsigned, with the flight's key or a wrong one) and decoded by the
    FC's link: with a key, a bad or missing signature is handed on marked unsigned, as ``LinkSigning`` does."""
    packer = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    if signature != "none":
        packer.signing.secret_key = KEY if signature == "good" else WRONG_KEY
        packer.signing.sign_outgoing, packer.signing.link_id = True, 1
        packer.signing.timestamp = signing_timestamp()
    decoder = mavlink.MAVLink(None)
    if keyed:
        decoder.signing.secret_key, decoder.signing.timestamp = KEY, signing_timestamp()
        decoder.signing.allow_unsigned_callback = lambda mav, msg_id: True
    return decoder.decode(bytearray(msg.pack(packer)))


# --- the messages -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    kind: str  # a class of the table
    name: str  # arm, disarm, do_set_mode, set_mode, takeoff, checkpoint, rollback, setpoint, param_set
    values: tuple
    command_int: bool = False


F32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
POSITION = st.one_of(st.just(CP_POSITION), st.tuples(*[st.floats(-1500, 1500, width=32)] * 3))
CYCLE = st.one_of(st.sampled_from([-1, 0, CP_CYCLE - 1, CP_CYCLE, CP_CYCLE + 1, 2**24, 2**24 + 2]),
                  st.integers(0, 2**24))
MODES = st.sampled_from([*COPTER_MODES.values(), 3, 99])
CASES = st.one_of(
    st.builds(lambda p2, i: Case("arm", "arm", (1.0, p2), i), st.sampled_from([0.0, 21196.0]), st.booleans()),
    st.builds(lambda p2, i: Case("disarm", "disarm", (0.0, p2), i), st.sampled_from([0.0, 1.0, 21196.0]),
              st.booleans()),
    st.builds(lambda m, i: Case("mode", "do_set_mode", (m,), i), MODES, st.booleans()),
    st.builds(lambda m: Case("mode", "set_mode", (m,)), MODES),
    st.builds(lambda h, i: Case("takeoff", "takeoff", (h,), i), st.floats(-10, 150, width=32), st.booleans()),
    st.builds(lambda c, pos: Case("sr", "checkpoint", (c, *pos)), CYCLE, POSITION),
    st.builds(lambda c: Case("sr", "rollback", (c,)), CYCLE),
    st.builds(lambda pos: Case("setpoint", "setpoint", pos), POSITION),
    st.builds(lambda n, v: Case("param_set", "param_set", (n, v)), st.sampled_from(["SR_PROT_MARGIN", "SR_COMP_TMO"]),
              st.one_of(F32, st.floats(width=32), st.floats(0, 600, width=32))),
)
COMMAND_IDS = {"arm": ARM, "disarm": ARM, "do_set_mode": SET_MODE, "takeoff": TAKEOFF,
               "checkpoint": CMD_SR_CHECKPOINT, "rollback": CMD_SR_ROLLBACK}


def _params(case: Case) -> list[float]:
    v = case.values
    return {"arm": [*v], "disarm": [*v], "do_set_mode": [1.0, v[0]], "takeoff": [0, 0, 0, 0, 0, 0, v[0]],
            "checkpoint": [SR_PROTOCOL_TAG, v[0], NOW, 0.0, *v[1:]],  # decided on this tick's estimate
            "rollback": [SR_PROTOCOL_TAG, v[0], SR_PROTOCOL_VERSION]}[case.name]


def _message(case: Case):
    if case.name in COMMAND_IDS:
        p = _params(case) + [0.0] * (7 - len(_params(case)))
        cmd = COMMAND_IDS[case.name]
        if case.command_int:  # x, y are int32: only the arm, mode and take-off cases use it (p5, p6 = 0)
            return mavlink.MAVLink_command_int_message(FC_SYSTEM_ID, 1, 0, cmd, 0, 0, *p[:4], 0, 0, p[6])
        return mavlink.MAVLink_command_long_message(FC_SYSTEM_ID, 1, cmd, 0, *p)
    if case.name == "set_mode":
        return mavlink.MAVLink_set_mode_message(FC_SYSTEM_ID, 1, case.values[0])
    if case.name == "setpoint":
        return mavlink.MAVLink_set_position_target_local_ned_message(
            0, FC_SYSTEM_ID, 1, mavlink.MAV_FRAME_LOCAL_NED, 3576, *case.values, 0, 0, 0, 0, 0, 0, 0, 0)
    name, value = case.values
    return mavlink.MAVLink_param_set_message(FC_SYSTEM_ID, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_INT32)


# --- what the docs say ------------------------------------------------------------------------------------
def _in_range(position) -> bool:
    """protocol.md, Position targets: finite and at most 1000 m from home."""
    p = np.array(position, dtype=float)
    return bool(np.all(np.isfinite(p)) and np.max(np.abs(p)) <= 1000 and np.linalg.norm(p) <= 1000)


def _valid_cycle(c: float) -> bool:
    """protocol.md, Software rejuvenation: a cycle id is a number in 0..2^24 (it travels as a float32)."""
    return 0 <= float(np.float32(c)) <= 2**24


def _policy_refuses(case: Case, link: str, in_mission: bool, signed: bool) -> bool:
    """The table's decision for this message: True when the link's role refuses it (counted)."""
    if not in_mission:
        return False
    rule = DOC_MISSION[(case.kind, link)]
    if rule == "override":  # a signed COMMAND_LONG/INT from the GCS: forced disarm, or a mode other than GUIDED
        if case.name == "disarm":
            return not (signed and case.values[1] == 21196.0)
        return not (signed and case.name == "do_set_mode" and case.values[0] != GUIDED)
    return rule == "refuse"


def _expected(case: Case, link: str, twin: FlightControllerEndpoint, signed: bool) -> tuple[int, int | None]:
    """Apply the documented effect to ``twin``; (policy refusals counted, the COMMAND_ACK result or None)."""
    core, v = twin.core, case.values
    if case.name in ("checkpoint", "rollback") and not _valid_cycle(v[0]):
        return 0, DENIED  # validation comes before the policy: not a policy refusal
    if case.name == "setpoint" and (not _in_range(v) or core.mode != GUIDED):
        return 0, None  # refused as a target before the link's role is asked
    if case.name == "param_set":
        name, value = v
        if name == "SR_PROT_MARGIN":
            return 0, None  # read-only
        if core.armed:
            return 1, None  # read-only while armed: counted as a policy refusal
        if math.isfinite(value) and 10 <= value <= 500:
            twin.params[name].value = int(value)
            core.companion_timeout_ticks = int(value)
        return 0, None
    if _policy_refuses(case, link, core.sr_mission, signed):
        return 1, None if case.name in ("set_mode", "setpoint") else DENIED
    if case.name in ("arm", "disarm"):
        return 0, core.arm(case.name == "arm", force=v[1] == 21196.0)
    if case.name in ("do_set_mode", "set_mode"):
        result = core.set_mode(v[0])
        return 0, None if case.name == "set_mode" else result
    if case.name == "takeoff":
        if not (core.armed and core.mode == GUIDED and 0 < v[0] <= 100):
            return 0, DENIED
        core.position_target(setpoint_state([*core.legit_setpoint[:2], -v[0]], core.legit_setpoint[8]))
        return 0, ACCEPTED
    cycle = int(np.float32(v[0]))
    if case.name == "rollback":
        return 0, core.sr_rollback(cycle)
    if case.name == "checkpoint":
        return 0, core.sr_checkpoint(cycle, setpoint_state(v[1:]), NOW) if _in_range(v[1:]) else DENIED
    target = setpoint_state(v, core.legit_setpoint[8])  # the setpoint class: yaw kept (type_mask 3576)
    checkpointed = core.fsw.store.load().setpoint if core.fsw.store.has_image else None
    if core.sr_mission and checkpointed is not None and not np.array_equal(target, checkpointed):
        return 0, None  # the companion's: only the checkpointed setpoint
    core.position_target(target)
    return 0, None


# --- the property -----------------------------------------------------------------------------------------
#: How the endpoint and the sender sign: (FC has the key, signatures drawn). Without a key a signature is
#: not checked, so it is never an override; with one, a missing or wrong signature stops at the gate.
SIGNING = {"insecure": (False, ["none", "good"]), "signed": (True, ["good"]), "unsigned": (True, ["none", "wrong"])}


@pytest.mark.parametrize("signing", SIGNING)
@pytest.mark.parametrize("state", STATES)
@pytest.mark.parametrize("link", ["gcs", "companion"])
def test_every_message_gets_the_documented_answer_and_a_refusal_changes_nothing(design, signing, state, link):
    keyed, signatures = SIGNING[signing]

    @FAST
    @given(CASES, st.sampled_from(signatures))
    def check(case, signature):
        ep, twin = _endpoint(design, keyed, state), _endpoint(design, keyed, state)
        assert _state(ep) == _state(twin)
        before = dict(ep.counters)
        conn = getattr(ep, link)
        handle(ep, conn, _frame(_message(case), signature, keyed))
        acks = [m.result for m in conn.only("COMMAND_ACK")]
        if keyed and signature != "good":  # the signing gate: dropped unanswered, counted, nothing changed
            gate = "bad_signature" if signature == "wrong" else "unsigned_refused"
            assert ep.counters[gate] == before[gate] + 1 and acks == [] and conn.only("PARAM_VALUE") == []
            assert ep.counters["policy_refused"] == before["policy_refused"]
        else:
            refused, ack = _expected(case, link, twin, signed=keyed and signature == "good")
            assert ep.counters["policy_refused"] - before["policy_refused"] == refused, case
            assert acks == ([] if ack is None else [ack]), case
            if refused and case.name == "set_mode":
                assert any(m.text.startswith("policy: SET_MODE") for m in conn.only("STATUSTEXT"))
            if case.name == "param_set":  # always echoed: the value the FC holds now
                echo = conn.only("PARAM_VALUE")
                assert len(echo) == 1 and echo[0].param_value == twin.params[case.values[0]].value
        assert _state(ep) == _state(twin), case

    check()
