"""The Foxglove 3D view of a flight: vehicle pose, setpoints and the E(rho_m) ellipsoid, as well-known messages.

Pure functions that return JSON-ready dicts matching Foxglove's JSON Schemas (the verbatim texts are in
:mod:`sr_mav.logs.foxglove_schemas`); a log writes them on ``json`` channels whose ``jsonschema`` schema is named
``foxglove.PoseInFrame``, ``foxglove.SceneUpdate`` or ``foxglove.FrameTransform``, the names Foxglove's
3D panel recognises.

**Frames.** Everything is published in frame ``ned`` in the state's own numbers (x north, y east, z down;
body FRD; ZYX Euler roll, pitch, yaw), so nothing is converted per tick. One :func:`world_to_ned` transform
hangs ``ned`` under ``world``, an ENU frame (x east, y north, z up), the right-handed z-up convention of the
3D panel: with display frame ``world`` the scene is right side up and the ground grid is horizontal. The
paper frame (x north, y east, altitude up) is left-handed, so no rotation reaches it; ENU is the z-up frame
nearest to it (x and y swapped). ``ned`` and ``world`` share their origin, the NED origin of the state.

**Time.** A ``timestamp`` is ``{"sec", "nsec"}`` from a record's ``log_time`` in ns; a ``lifetime`` is a
duration ``{"sec", "nsec"}`` with ``0 <= nsec < 1e9``, zero meaning "until replaced or deleted".
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass

import numpy as np

from sr_mav.logs.foxglove_schemas import TEXTS

POSE_IN_FRAME = "foxglove.PoseInFrame"
SCENE_UPDATE = "foxglove.SceneUpdate"
FRAME_TRANSFORM = "foxglove.FrameTransform"

WORLD_FRAME = "world"
"""ENU, z up: the display frame."""
NED_FRAME = "ned"
"""The state's frame: x north, y east, z down."""
BODY_FRAME = "base_link"
"""The vehicle body, FRD, for :func:`body_transform`."""

_S = math.sqrt(0.5)
Q_WORLD_NED = (_S, _S, 0.0, 0.0)
"""``ned`` in ``world`` as (x, y, z, w): 180 deg about (1, 1, 0)/sqrt(2), which maps (n, e, d) to (e, n, -d)."""

SETPOINT_ID, GOAL_ID, ELLIPSOID_ID, PATH_ID = "setpoint", "goal", "E_rho_m", "setpoint_path"
"""Entity ids: each SceneUpdate replaces the previous entities with the same ids (lifetime zero)."""

_SETPOINT_COLOR = {"r": 0.1, "g": 0.8, "b": 0.2, "a": 1.0}
_GOAL_COLOR = {"r": 0.95, "g": 0.75, "b": 0.1, "a": 1.0}
_ELLIPSOID_COLOR = {"r": 1.0, "g": 0.45, "b": 0.1, "a": 0.25}  # translucent: the vehicle stays visible inside
_PATH_COLOR = {"r": 0.1, "g": 0.8, "b": 0.2, "a": 0.6}


# --- schemas and the JSON encoding of time ---------------------------------------------------------------
def schema_data(name: str) -> bytes:
    """The schema record's data for ``register_schema(name, "jsonschema", data)``: the upstream text."""
    return TEXTS[name].encode("utf-8")


@functools.cache
def schema(name: str) -> dict:
    """The parsed JSON Schema of a well-known message (read-only: shared between callers)."""
    return json.loads(TEXTS[name])


def timestamp(t_ns: int) -> dict[str, int]:
    """Foxglove ``time``: ``{"sec", "nsec"}``, both unsigned (a log time is epoch ns)."""
    t_ns = int(t_ns)
    if t_ns < 0:
        raise ValueError(f"a Foxglove timestamp cannot be negative ({t_ns} ns)")
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def duration(d_ns: int) -> dict[str, int]:
    """Foxglove ``duration``: signed ``sec`` and ``nsec`` in [0, 1e9), counted in the positive direction."""
    sec, nsec = divmod(int(d_ns), 1_000_000_000)  # floor division: -1 ns is sec -1, nsec 999999999
    return {"sec": sec, "nsec": nsec}


# --- rotations --------------------------------------------------------------------------------------------
def quaternion_from_euler(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of ``R = Rz(yaw) Ry(pitch) Rx(roll)``, the ZYX Euler rotation of the body in its frame."""
    cr, sr = math.cos(0.5 * roll), math.sin(0.5 * roll)
    cp, sp = math.cos(0.5 * pitch), math.sin(0.5 * pitch)
    cy, sy = math.cos(0.5 * yaw), math.sin(0.5 * yaw)
    return (sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
            cr * cp * cy + sr * sp * sy)


def quaternion_multiply(a, b) -> tuple[float, float, float, float]:
    """Hamilton product ``a b`` of (x, y, z, w) quaternions: rotate by ``b``, then by ``a``."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def quaternion_from_matrix(r: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) with ``w >= 0`` of a proper rotation matrix (Shepperd's method: stable for every angle)."""
    r = np.asarray(r, dtype=float)
    if abs(np.linalg.det(r) - 1.0) > 1e-9 or not np.allclose(r.T @ r, np.eye(3), atol=1e-9):
        raise ValueError("not a proper rotation matrix")
    t = np.trace(r)
    i = int(np.argmax([t, r[0, 0], r[1, 1], r[2, 2]]))
    if i == 0:
        s = 2.0 * math.sqrt(1.0 + t)
        q = ((r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, 0.25 * s)
    elif i == 1:
        s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        q = (0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s, (r[2, 1] - r[1, 2]) / s)
    elif i == 2:
        s = 2.0 * math.sqrt(1.0 - r[0, 0] + r[1, 1] - r[2, 2])
        q = ((r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s, (r[0, 2] - r[2, 0]) / s)
    else:
        s = 2.0 * math.sqrt(1.0 - r[0, 0] - r[1, 1] + r[2, 2])
        q = ((r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s, (r[1, 0] - r[0, 1]) / s)
    q = np.array(q) / np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return tuple(float(v) for v in q)


def ned_to_world(position_ned) -> tuple[float, float, float]:
    """(north, east, down) -> ENU (east, north, up): what :data:`Q_WORLD_NED` does to a point."""
    n, e, d = position_ned
    return (float(e), float(n), -float(d))


# --- message pieces ---------------------------------------------------------------------------------------
def _vec3(v) -> dict[str, float]:
    x, y, z = (float(c) for c in v)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"non-finite vector {v!r}: JSON has no NaN")
    return {"x": x, "y": y, "z": z}


def _quat(q) -> dict[str, float]:
    x, y, z, w = (float(c) for c in q)
    return {"x": x, "y": y, "z": z, "w": w}


def _pose(position, orientation) -> dict:
    return {"position": _vec3(position), "orientation": _quat(orientation)}


_IDENTITY = (0.0, 0.0, 0.0, 1.0)


def _entity(t_ns: int, frame_id: str, entity_id: str, metadata: dict[str, str] | None = None, **primitives) -> dict:
    """A SceneEntity with every field the schema requires; ``primitives`` fills ``spheres``, ``cubes``, ...."""
    entity = {"timestamp": timestamp(t_ns), "frame_id": frame_id, "id": entity_id, "lifetime": duration(0),
              "frame_locked": False, "metadata": [{"key": k, "value": str(v)} for k, v in (metadata or {}).items()],
              "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [], "triangles": [], "texts": [],
              "models": []}
    for kind, items in primitives.items():
        if kind not in entity or not isinstance(entity[kind], list):
            raise ValueError(f"unknown primitive list {kind!r}")
        entity[kind] = items
    return entity


# --- messages ---------------------------------------------------------------------------------------------
def pose_in_frame(t_ns: int, frame_id: str, position_ned, euler_rpy) -> dict:
    """``foxglove.PoseInFrame`` of the vehicle from its NED position and ZYX Euler angles (rad).

    In ``ned`` (the default convention) the numbers are the state's; in ``world`` (ENU) the position is
    ``(e, n, -d)`` and the orientation ``Q_WORLD_NED * q_ned_body``. Either way the pose's +x is the nose.
    """
    q_ned_body = quaternion_from_euler(*euler_rpy)
    if frame_id == NED_FRAME:
        position, orientation = position_ned, q_ned_body
    elif frame_id == WORLD_FRAME:
        position, orientation = ned_to_world(position_ned), quaternion_multiply(Q_WORLD_NED, q_ned_body)
    else:
        raise ValueError(f"frame_id must be {NED_FRAME!r} or {WORLD_FRAME!r}, got {frame_id!r}")
    return {"timestamp": timestamp(t_ns), "frame_id": frame_id, "pose": _pose(position, orientation)}


_POSE_NED_TEMPLATE = ('{"timestamp": {"sec": %d, "nsec": %d}, "frame_id": "ned", "pose": {"position": '
                      '{"x": %.17g, "y": %.17g, "z": %.17g}, "orientation": {"x": %.17g, "y": %.17g, "z": %.17g, '
                      '"w": %.17g}}}')


def pose_in_ned_json(t_ns: int, x: float, y: float, z: float, roll: float, pitch: float, yaw: float) -> bytes:
    """``json.dumps(pose_in_frame(t_ns, "ned", ...))`` by a template, a few times faster: the recorder
    writes one per tick. Non-finite numbers take the dict path (and its error)."""
    q = quaternion_from_euler(roll, pitch, yaw)
    values = (float(x), float(y), float(z), *q)
    if all(math.isfinite(v) for v in values):
        return (_POSE_NED_TEMPLATE % (t_ns // 1_000_000_000, t_ns % 1_000_000_000, *values)).encode()
    return json.dumps(pose_in_frame(t_ns, NED_FRAME, (x, y, z), (roll, pitch, yaw))).encode()


def pose_from_state_row(t_ns: int, values) -> bytes:
    """``/viz/pose`` of one ``sr_mav.State`` row (``t_s``, ``x y z vx vy vz``, ``roll pitch yaw p q r``)."""
    return pose_in_ned_json(t_ns, *values[1:4], *values[7:10])


def frame_transform(t_ns: int, parent_frame_id: str, child_frame_id: str, translation, rotation_xyzw) -> dict:
    """``foxglove.FrameTransform``: the child frame's origin and orientation in the parent frame."""
    return {"timestamp": timestamp(t_ns), "parent_frame_id": parent_frame_id, "child_frame_id": child_frame_id,
            "translation": _vec3(translation), "rotation": _quat(rotation_xyzw)}


def world_to_ned(t_ns: int) -> dict:
    """The one static transform ``world`` (ENU) -> ``ned``: same origin, :data:`Q_WORLD_NED`."""
    return frame_transform(t_ns, WORLD_FRAME, NED_FRAME, (0.0, 0.0, 0.0), Q_WORLD_NED)


def body_transform(t_ns: int, position_ned, euler_rpy) -> dict:
    """``ned`` -> ``base_link`` (FRD body): optional per tick, lets the 3D panel follow the vehicle."""
    return frame_transform(t_ns, NED_FRAME, BODY_FRAME, position_ned, quaternion_from_euler(*euler_rpy))


@dataclass(frozen=True)
class EllipsoidAxes:
    """The position shadow ``{p : p' M p <= rho}`` of ``E(rho) = {dx : dx' P dx <= rho}``, centred at zero.

    ``axes`` holds the principal directions as columns (a proper rotation, in the frame of P's position
    block), ``semi_axes_m`` the half-lengths along them, ``orientation`` the same rotation as (x, y, z, w).
    """

    rho: float
    shape: np.ndarray
    semi_axes_m: np.ndarray
    axes: np.ndarray
    orientation: tuple[float, float, float, float]


def ellipsoid_axes(p: np.ndarray, rho: float, pos_idx=(0, 1, 2)) -> EllipsoidAxes:
    """Semi-axes and orientation of the projection of ``E(rho)`` onto the position coordinates ``pos_idx``.

    A position offset ``p`` is reachable by some state of ``E(rho)`` iff ``min over the other coordinates of
    dx' P dx <= rho``; that minimum is ``p' M p`` with ``M`` the Schur complement of the other block, which is
    ``((P^-1)_pp)^-1``. So the shadow is the ellipsoid of shape ``S = (P^-1)_pp``: with ``S = V diag(l) V'``,
    semi-axes ``sqrt(rho l_i)`` along the columns of ``V``. Depends on the design only: compute it once per
    flight. sr-mav's P is over the NED state (``sr_mav.vehicle.dynamics``), so the result is in frame ``ned``.
    """
    p = np.asarray(p, dtype=float)
    idx = list(pos_idx)
    if len(idx) != 3:
        raise ValueError("pos_idx must name three coordinates")
    if not rho > 0:
        raise ValueError(f"rho must be > 0, got {rho}")
    unit = np.zeros((p.shape[0], 3))
    unit[idx, range(3)] = 1.0
    s = np.linalg.solve(p, unit)[idx]  # (P^-1)_pp without forming P^-1
    s = 0.5 * (s + s.T)
    lam, v = np.linalg.eigh(s)
    if lam[0] <= 0:
        raise ValueError("P is not positive definite")
    if np.linalg.det(v) < 0:
        v[:, 2] = -v[:, 2]  # a reflection is no orientation
    return EllipsoidAxes(rho=float(rho), shape=np.linalg.inv(s), semi_axes_m=np.sqrt(rho * lam), axes=v,
                         orientation=quaternion_from_matrix(v))


def setpoint_scene(t_ns: int, setpoint_ned, goal_ned, ellipsoid: EllipsoidAxes, path_ned=None,
                   setpoint_diameter_m: float = 0.15, goal_size_m: float = 0.3) -> dict:
    """``foxglove.SceneUpdate`` (frame ``ned``): the current setpoint, the goal and E(rho) around the setpoint.

    Entity ids are fixed (:data:`SETPOINT_ID`, ...) and lifetimes zero, so each update replaces the last one
    and the entities stay until the next. ``path_ned``, the setpoints so far, adds a line through them.
    """
    sp = _vec3(setpoint_ned)
    entities = [
        _entity(t_ns, NED_FRAME, SETPOINT_ID, spheres=[{
            "pose": _pose(setpoint_ned, _IDENTITY), "size": _vec3([setpoint_diameter_m] * 3),
            "color": _SETPOINT_COLOR}]),
        _entity(t_ns, NED_FRAME, GOAL_ID, cubes=[{
            "pose": _pose(goal_ned, _IDENTITY), "size": _vec3([goal_size_m] * 3), "color": _GOAL_COLOR}]),
        _entity(t_ns, NED_FRAME, ELLIPSOID_ID, metadata={"rho": repr(ellipsoid.rho)}, spheres=[{
            "pose": {"position": sp, "orientation": _quat(ellipsoid.orientation)},
            "size": _vec3(2.0 * ellipsoid.semi_axes_m), "color": _ELLIPSOID_COLOR}]),
    ]
    if path_ned is not None and len(path_ned) >= 2:
        entities.append(_entity(t_ns, NED_FRAME, PATH_ID, lines=[{
            "type": 0, "pose": _pose((0.0, 0.0, 0.0), _IDENTITY), "thickness": 2.0, "scale_invariant": True,
            "points": [_vec3(q) for q in path_ned], "color": _PATH_COLOR, "colors": [], "indices": []}]))
    return {"deletions": [], "entities": entities}
