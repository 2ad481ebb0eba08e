"""Link roles: which link may send what, with or without an SR mission running (issue 11, point 3).

The table is data: :data:`POLICY` maps (message class, link) to the decision while no SR mission runs
(``idle``) and while one runs (``mission``). :func:`decide` is asked by the FC's handlers
(:mod:`.fc_messages`, :mod:`.fc_commands`) after validation and the signing gate, before anything changes.
``docs/security.md#policy-table`` shows the same table.

An SR mission runs from the first accepted checkpoint until the vehicle is disarmed
(:attr:`sr_mav.sr.fc_core.FlightControllerCore.sr_mission`).
"""

from __future__ import annotations

from sr_mav.mavlink.protocol import mavlink

ACCEPT = "accept"
REFUSE = "refuse"
OVERRIDE = "override"
"""Refused unless the message is an explicit override and signed with the flight's key (:data:`OVERRIDES`)."""

#: (message class, link) -> {SR mode: decision}. Classes: ``arm``, ``disarm`` (forced or not), ``mode``
#: (DO_SET_MODE and SET_MODE), ``takeoff``, ``sr`` (checkpoint, rollback), ``setpoint``
#: (SET_POSITION_TARGET_LOCAL_NED), ``param_set``, ``request`` (reads, REQUEST_MESSAGE, intervals).
POLICY: dict[tuple[str, str], dict[str, str]] = {
    ("arm", "gcs"): {"idle": ACCEPT, "mission": ACCEPT},  # already armed during a mission: a no-op
    ("arm", "companion"): {"idle": ACCEPT, "mission": ACCEPT},
    ("disarm", "gcs"): {"idle": ACCEPT, "mission": OVERRIDE},
    ("disarm", "companion"): {"idle": ACCEPT, "mission": REFUSE},
    ("mode", "gcs"): {"idle": ACCEPT, "mission": OVERRIDE},
    ("mode", "companion"): {"idle": ACCEPT, "mission": REFUSE},
    ("takeoff", "gcs"): {"idle": ACCEPT, "mission": REFUSE},
    ("takeoff", "companion"): {"idle": ACCEPT, "mission": REFUSE},
    ("sr", "gcs"): {"idle": ACCEPT, "mission": REFUSE},
    ("sr", "companion"): {"idle": ACCEPT, "mission": ACCEPT},
    ("setpoint", "gcs"): {"idle": ACCEPT, "mission": REFUSE},
    ("setpoint", "companion"): {"idle": ACCEPT, "mission": ACCEPT},  # only the checkpointed one: fc_core
    ("param_set", "gcs"): {"idle": ACCEPT, "mission": ACCEPT},  # SR-safety ones: bounded, read-only armed
    ("param_set", "companion"): {"idle": ACCEPT, "mission": ACCEPT},
    ("request", "gcs"): {"idle": ACCEPT, "mission": ACCEPT},
    ("request", "companion"): {"idle": ACCEPT, "mission": ACCEPT},
}

#: The overrides a ground station has during an SR mission: signed COMMAND_LONG / COMMAND_INT only (no
#: SET_MODE: it has no ACK). ``disarm``: COMPONENT_ARM_DISARM p1 0 with p2 = 21196 (forced);
#: ``mode``: DO_SET_MODE to a mode other than GUIDED (the vehicle holds; no checkpoint is taken after it).
OVERRIDES = {
    "disarm": "COMPONENT_ARM_DISARM p1 0, p2 21196 (forced), signed",
    "mode": "DO_SET_MODE p2 = a mode other than GUIDED, as COMMAND_LONG/COMMAND_INT, signed",
}


def decide(kind: str, link_name: str, sr_mission: bool, override: bool = False) -> bool:
    """True: the message may be followed. ``override``: it is one of :data:`OVERRIDES` and signed."""
    rule = POLICY.get((kind, link_name))
    if rule is None:
        return True  # a link the table does not name (a test's), or a class without a rule
    decision = rule["mission" if sr_mission else "idle"]
    return decision == ACCEPT or (decision == OVERRIDE and override)


def refuse(ep, kind: str, link_name: str) -> None:
    """Count a policy refusal (summary ``counters.policy_refused``) and tell it, rate-capped."""
    ep.counters["policy_refused"] += 1
    ep.statustext(f"policy: {kind} from {link_name} refused in SR mission", mavlink.MAV_SEVERITY_WARNING,
                  kind="policy")


def signed(ep, msg) -> bool:
    """The message carries a good signature of the flight's key (the gate has checked it)."""
    return ep.signing is not None and bool(msg.get_signed())
