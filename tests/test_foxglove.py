"""Foxglove 3D-view messages: schema-valid, the E(rho_m) shadow right, the frames right side up."""

from __future__ import annotations

import hashlib
import io
import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from scipy.spatial.transform import Rotation

from sr_mav.logs import foxglove as fg
from sr_mav.logs.foxglove_schemas import SOURCES, TEXTS

# --- a small JSON Schema checker (jsonschema is not a dependency) -----------------------------------------
# It knows every keyword the Foxglove texts use (checked below, so none is silently ignored) and is stricter
# than JSON Schema in one way: a property the schema does not name is an error, so no field is invented.
_ANNOTATIONS = {"title", "description", "$comment", "contentEncoding"}
_CHECKED = {"type", "properties", "required", "items", "minimum", "maximum", "oneOf", "const"}
_TYPES = {"object": dict, "array": list, "string": str, "boolean": bool}


def _errors(value, sch: dict, path: str = "$") -> list[str]:
    out: list[str] = []
    kind = sch.get("type")
    if kind in ("integer", "number"):
        ok = not isinstance(value, bool) and (isinstance(value, int) if kind == "integer" else
                                              isinstance(value, (int, float)) and math.isfinite(value))
        if not ok:
            return [f"{path}: {value!r} is not {kind}"]
    elif kind is not None and not isinstance(value, _TYPES[kind]):
        return [f"{path}: {type(value).__name__} is not {kind}"]
    if "minimum" in sch and value < sch["minimum"]:
        out.append(f"{path}: {value} < {sch['minimum']}")
    if "maximum" in sch and value > sch["maximum"]:
        out.append(f"{path}: {value} > {sch['maximum']}")
    if "const" in sch and (value != sch["const"] or isinstance(value, bool)):
        out.append(f"{path}: {value!r} != {sch['const']!r}")
    if "oneOf" in sch and sum(not _errors(value, s, path) for s in sch["oneOf"]) != 1:
        out.append(f"{path}: {value!r} matches not exactly one of oneOf")
    if isinstance(value, dict) and "properties" in sch:
        props = sch["properties"]
        out += [f"{path}: missing {k!r}" for k in sch.get("required", []) if k not in value]
        out += [f"{path}: {k!r} not in the schema" for k in value if k not in props]
        for k, v in value.items():
            if k in props:
                out += _errors(v, props[k], f"{path}.{k}")
    if isinstance(value, list) and "items" in sch:
        for i, v in enumerate(value):
            out += _errors(v, sch["items"], f"{path}[{i}]")
    return out


def assert_valid(message: dict, name: str) -> None:
    assert _errors(json.loads(json.dumps(message, allow_nan=False)), fg.schema(name)) == []


def _keywords(sch) -> set[str]:
    if isinstance(sch, list):
        return set().union(*map(_keywords, sch)) if sch else set()
    if not isinstance(sch, dict):
        return set()
    found = set(sch)
    for k, v in sch.items():
        if k == "properties":
            found |= set().union(*map(_keywords, v.values()))
        elif k in ("items", "oneOf"):
            found |= _keywords(v)
    return found


@pytest.mark.parametrize("name", [fg.POSE_IN_FRAME, fg.SCENE_UPDATE, fg.FRAME_TRANSFORM])
def test_schema_texts_are_the_recorded_upstream_files(name):
    text = TEXTS[name]
    assert len(text) == SOURCES[name]["chars"]
    assert hashlib.sha256(text.encode()).hexdigest() == SOURCES[name]["sha256"]
    assert json.dumps(json.loads(text), indent=2) + "\n" == text  # the upstream generator's layout
    assert fg.schema(name)["title"] == name and fg.schema_data(name) == text.encode()
    assert _keywords(fg.schema(name)) <= _ANNOTATIONS | _CHECKED


def test_the_checker_catches_what_it_must():
    good = fg.pose_in_frame(5, fg.NED_FRAME, (1, 2, 3), (0, 0, 0))
    assert_valid(good, fg.POSE_IN_FRAME)
    sch = fg.schema(fg.POSE_IN_FRAME)
    assert _errors({**good, "extra": 1}, sch)
    assert _errors({k: v for k, v in good.items() if k != "pose"}, sch)
    assert _errors({**good, "timestamp": {"sec": 0, "nsec": 10**9}}, sch)
    assert _errors({**good, "timestamp": {"sec": 0.5, "nsec": 0}}, sch)
    assert _errors({**good, "frame_id": True}, sch)
    scene = fg.schema(fg.SCENE_UPDATE)
    assert _errors({"deletions": [{"timestamp": {"sec": 0, "nsec": 0}, "type": 2, "id": "a"}], "entities": []}, scene)
    assert not _errors({"deletions": [{"timestamp": {"sec": 0, "nsec": 0}, "type": 1, "id": ""}], "entities": []},
                       scene)


# --- time --------------------------------------------------------------------------------------------------
def test_time_and_duration_encoding():
    assert fg.timestamp(1_700_000_000_123_456_789) == {"sec": 1_700_000_000, "nsec": 123_456_789}
    assert fg.timestamp(0) == {"sec": 0, "nsec": 0}
    with pytest.raises(ValueError):
        fg.timestamp(-1)
    assert fg.duration(0) == {"sec": 0, "nsec": 0}
    assert fg.duration(2_500_000_000) == {"sec": 2, "nsec": 500_000_000}
    assert fg.duration(-1) == {"sec": -1, "nsec": 999_999_999}  # nsec counts in the positive direction


# --- the ellipsoid -----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ell(design):  # design: the session fixture of conftest.py, build_design() of the default configuration
    return fg.ellipsoid_axes(design.p, design.config.sr.rho_m)


def test_ellipsoid_surface_points_along_each_axis(design, ell):
    rho = design.config.sr.rho_m
    assert ell.rho == rho and np.all(ell.semi_axes_m > 0)
    np.testing.assert_allclose(ell.axes.T @ ell.axes, np.eye(3), atol=1e-12)
    assert np.linalg.det(ell.axes) == pytest.approx(1.0, abs=1e-12)
    for a, v in zip(ell.semi_axes_m, ell.axes.T):
        for sign in (1, -1):
            pnt = sign * a * v
            assert pnt @ ell.shape @ pnt == pytest.approx(rho, rel=1e-9, abs=1e-12)


def test_ellipsoid_is_the_projection_of_E_rho(design, ell):
    """``p' M p`` equals the minimum of ``dx' P dx`` over every state with position offset ``p`` (Schur)."""
    p = design.p
    pos, oth = [0, 1, 2], list(range(3, 12))
    schur = p[np.ix_(pos, pos)] - p[np.ix_(pos, oth)] @ np.linalg.solve(p[np.ix_(oth, oth)], p[np.ix_(oth, pos)])
    np.testing.assert_allclose(ell.shape, schur, rtol=1e-9, atol=1e-9 * np.abs(schur).max())
    rng = np.random.default_rng(0)
    scale = ell.semi_axes_m.max()
    inside = outside = 0
    for _ in range(200):
        pnt = rng.normal(size=3) * scale
        best = -np.linalg.solve(p[np.ix_(oth, oth)], p[np.ix_(oth, pos)] @ pnt)
        dx = np.concatenate([pnt, best])
        minimum = dx @ p @ dx
        assert minimum == pytest.approx(pnt @ ell.shape @ pnt, rel=1e-9)
        for _ in range(3):  # it is the minimum: moving the other coordinates only adds
            other = dx.copy()
            other[3:] += rng.normal(size=9) * 0.1
            assert other @ p @ other >= minimum
        is_in = minimum <= ell.rho
        inside += is_in
        outside += not is_in
        u = ell.axes.T @ pnt  # the same point in the primitive's own axes
        assert (np.sum((u / ell.semi_axes_m) ** 2) <= 1) == is_in
    assert inside > 10 and outside > 10


def test_ellipsoid_of_a_diagonal_P_and_bad_inputs():
    p = np.diag([4.0, 1.0, 0.25, 7.0])
    e = fg.ellipsoid_axes(p, 1.0, (0, 1, 2))
    np.testing.assert_allclose(sorted(e.semi_axes_m), [0.5, 1.0, 2.0], rtol=1e-12)
    with pytest.raises(ValueError):
        fg.ellipsoid_axes(p, 0.0)
    with pytest.raises(ValueError):
        fg.ellipsoid_axes(p, 1.0, (0, 1))
    with pytest.raises(ValueError):
        fg.ellipsoid_axes(-np.eye(4), 1.0)


def _matrix(q: dict) -> np.ndarray:
    return Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]]).as_matrix()


def test_scene_update_is_valid_and_its_ellipsoid_is_E_rho_m(design, ell):
    sp, goal = design.start_ned + [0.5, 0.5, -0.5], design.goal_ned
    scene = fg.setpoint_scene(1_700_000_000_010_000_000, sp, goal, ell, path_ned=[design.start_ned, sp])
    assert_valid(scene, fg.SCENE_UPDATE)
    by_id = {e["id"]: e for e in scene["entities"]}
    assert set(by_id) == {fg.SETPOINT_ID, fg.GOAL_ID, fg.ELLIPSOID_ID, fg.PATH_ID}
    for e in by_id.values():
        assert e["frame_id"] == fg.NED_FRAME and e["lifetime"] == {"sec": 0, "nsec": 0}
    sphere = by_id[fg.ELLIPSOID_ID]["spheres"][0]
    q = sphere["pose"]["orientation"]
    assert math.hypot(q["x"], q["y"], q["z"], q["w"]) == pytest.approx(1.0, abs=1e-12)
    rot = _matrix(q)
    np.testing.assert_allclose(rot, ell.axes, atol=1e-9)  # local x, y, z are the principal axes
    half = np.array([sphere["size"][k] for k in "xyz"]) / 2
    centre = np.array([sphere["pose"]["position"][k] for k in "xyz"])
    np.testing.assert_allclose(centre, sp)
    for i in range(3):  # the message alone: each local axis end lies on the boundary of E(rho_m) around sp
        end = centre + rot[:, i] * half[i]
        assert (end - sp) @ ell.shape @ (end - sp) == pytest.approx(design.config.sr.rho_m, rel=1e-9)
    assert by_id[fg.ELLIPSOID_ID]["metadata"] == [{"key": "rho", "value": repr(design.config.sr.rho_m)}]
    cube = by_id[fg.GOAL_ID]["cubes"][0]
    assert [cube["pose"]["position"][k] for k in "xyz"] == list(goal)
    assert_valid(fg.setpoint_scene(0, sp, goal, ell), fg.SCENE_UPDATE)  # no path
    assert len(fg.setpoint_scene(0, sp, goal, ell)["entities"]) == 3


def test_quaternion_from_matrix_agrees_with_scipy_everywhere():
    mats = list(Rotation.random(200, random_state=2).as_matrix())
    mats += [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]), np.eye(3)]
    for r in mats:
        q = np.array(fg.quaternion_from_matrix(r))
        assert q[3] >= 0 and np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), r, atol=1e-12)
    with pytest.raises(ValueError):
        fg.quaternion_from_matrix(np.diag([1.0, 1.0, -1.0]))


# --- poses and frames --------------------------------------------------------------------------------------
def _rotate(q: dict, v) -> np.ndarray:
    return _matrix(q) @ np.asarray(v, dtype=float)


def test_pose_in_ned_matches_the_plant_attitude():
    rng = np.random.default_rng(3)
    for _ in range(50):
        roll, pitch, yaw = rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2), rng.uniform(-math.pi, math.pi)
        msg = fg.pose_in_frame(7, fg.NED_FRAME, (1.0, -2.0, -3.0), (roll, pitch, yaw))
        assert_valid(msg, fg.POSE_IN_FRAME)
        q = msg["pose"]["orientation"]
        ref = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix()
        np.testing.assert_allclose(_matrix(q), ref, atol=1e-12)
        # the body z (down) axis in NED is the R e3 of the plant's equations (docs/model.md)
        cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                                  math.cos(yaw), math.sin(yaw))
        r_e3 = [cr * sp * cy + sr * sy, cr * sp * sy - sr * cy, cr * cp]
        np.testing.assert_allclose(_rotate(q, [0, 0, 1]), r_e3, atol=1e-12)
    msg = fg.pose_in_frame(7, fg.NED_FRAME, (1.0, -2.0, -3.0), (0, 0, 0))
    assert msg["pose"]["position"] == {"x": 1.0, "y": -2.0, "z": -3.0}
    assert msg["timestamp"] == {"sec": 0, "nsec": 7} and msg["frame_id"] == "ned"


def test_known_attitudes_in_world_are_right_side_up():
    # yaw 90 deg: the nose points east; roll 90 deg (right wing down): body y (right) points down
    east = fg.pose_in_frame(0, fg.WORLD_FRAME, (1.0, 2.0, -3.0), (0, 0, math.pi / 2))
    assert_valid(east, fg.POSE_IN_FRAME)
    assert east["pose"]["position"] == {"x": 2.0, "y": 1.0, "z": 3.0}  # ENU: 3 m up
    np.testing.assert_allclose(_rotate(east["pose"]["orientation"], [1, 0, 0]), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(_rotate(east["pose"]["orientation"], [0, 0, 1]), [0, 0, -1], atol=1e-12)
    level = fg.pose_in_frame(0, fg.WORLD_FRAME, (0, 0, 0), (0, 0, 0))  # nose north, body down is world down
    np.testing.assert_allclose(_rotate(level["pose"]["orientation"], [1, 0, 0]), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(_rotate(level["pose"]["orientation"], [0, 0, 1]), [0, 0, -1], atol=1e-12)
    rolled = fg.pose_in_frame(0, fg.NED_FRAME, (0, 0, 0), (math.pi / 2, 0, 0))
    np.testing.assert_allclose(_rotate(rolled["pose"]["orientation"], [0, 1, 0]), [0, 0, 1], atol=1e-12)
    with pytest.raises(ValueError):
        fg.pose_in_frame(0, "map", (0, 0, 0), (0, 0, 0))
    with pytest.raises(ValueError):
        fg.pose_in_frame(0, fg.NED_FRAME, (math.nan, 0, 0), (0, 0, 0))


def test_world_to_ned_transform_and_the_world_pose_agree():
    tf = fg.world_to_ned(10)
    assert_valid(tf, fg.FRAME_TRANSFORM)
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "ned")
    rot = _matrix(tf["rotation"])
    np.testing.assert_allclose(rot, [[0, 1, 0], [1, 0, 0], [0, 0, -1]], atol=1e-12)  # (n, e, d) -> (e, n, -d)
    rng = np.random.default_rng(4)
    for _ in range(20):
        pos, eul = rng.normal(size=3), rng.uniform(-1, 1, size=3)
        ned = fg.pose_in_frame(0, fg.NED_FRAME, pos, eul)["pose"]
        world = fg.pose_in_frame(0, fg.WORLD_FRAME, pos, eul)["pose"]
        p_ned = np.array([ned["position"][k] for k in "xyz"])
        np.testing.assert_allclose(rot @ p_ned, [world["position"][k] for k in "xyz"], atol=1e-12)
        np.testing.assert_allclose(rot @ _matrix(ned["orientation"]), _matrix(world["orientation"]), atol=1e-12)
    body = fg.body_transform(10, (1, 2, -3), (0.1, 0.2, 0.3))
    assert_valid(body, fg.FRAME_TRANSFORM)
    assert (body["parent_frame_id"], body["child_frame_id"]) == ("ned", "base_link")


def test_messages_go_through_mcap_as_foxglove_expects(tmp_path, design, ell):
    """The suggested recorder pattern: one jsonschema schema per well-known name, json channels."""
    buf = io.BytesIO()
    w = Writer(buf)
    w.start()
    chans = {}
    for topic, name in (("/tf", fg.FRAME_TRANSFORM), ("/viz/pose", fg.POSE_IN_FRAME), ("/viz/scene", fg.SCENE_UPDATE)):
        sid = w.register_schema(name, "jsonschema", fg.schema_data(name))
        chans[topic] = w.register_channel(topic, "json", sid)
    t0 = 1_700_000_000_000_000_000
    w.add_message(chans["/tf"], t0, json.dumps(fg.world_to_ned(t0)).encode(), t0)
    w.add_message(chans["/viz/scene"], t0, json.dumps(fg.setpoint_scene(t0, design.start_ned, design.goal_ned,
                                                                        ell)).encode(), t0)
    for k in range(3):
        t = t0 + k * 10_000_000
        msg = fg.pose_in_frame(t, fg.NED_FRAME, design.start_ned, (0.0, 0.0, 0.1 * k))
        w.add_message(chans["/viz/pose"], t, json.dumps(msg).encode(), t)
    w.finish()
    buf.seek(0)
    seen = {}
    for sch, channel, message in make_reader(buf).iter_messages():
        assert sch.encoding == "jsonschema" and channel.message_encoding == "json"
        assert json.loads(sch.data)["title"] == sch.name
        assert_valid(json.loads(message.data), sch.name)
        seen[channel.topic] = seen.get(channel.topic, 0) + 1
    assert seen == {"/tf": 1, "/viz/scene": 1, "/viz/pose": 3}
