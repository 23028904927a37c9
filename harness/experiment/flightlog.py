"""Flight logs in MCAP: the one home of the format (topics, schemas, frames,
time stamps), its writer for recorded rollouts and its checked reader.

Files only: nothing here runs the simulator or an estimator.  The replay
input contract (``docs/flight-logs.md``) is the subset of :data:`TOPICS`
marked ``replay``; :func:`read` checks a file against it.

Encoding: every channel is JSON (``message_encoding = "json"``, schemas
``jsonschema``); Foxglove's well-known types keep their names
(``foxglove.RawImage``, ``foxglove.PoseInFrame``, ``foxglove.FrameTransform``,
``foxglove.ImageAnnotations``, ``foxglove.SceneUpdate``) so Foxglove and
Lichtblick draw them.  ``log_time`` is in nanoseconds.

Time stamps of a recording: tick k's sensor samples (taken at simulation
time k dt) have ``log_time = (k + 1) dt``; log time 0 carries the samples the
estimator is initialised from (:meth:`harness.engine.sim.Engine.init`).  So a
recording's log time is simulation time plus one physics period, and every
message is stamped at the tick on which the estimator took it (the flow of
camera frame f is taken on the tick after the frame).
"""
from __future__ import annotations

import base64
import dataclasses
import io
import json
import math
import struct
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from estimators import flow as est_flow
from harness.errors import LogError

PROFILE = ""                # MCAP header profile: none of the ROS ones (JSON messages)
LIBRARY = "gnss-denied-hover-harness"
WORLD, BODY, CAMERA, BODY_EST = "world", "base_link", "camera", "base_link_est"
# The optical frame of the camera in body FLU: x along image u (body +x), y along image v (body -y), z along the
# view (body -z): a half turn about body x.  Foxglove's camera frame convention (+x right, +y down, +z forward).
CAMERA_IN_BODY_QUAT_WXYZ = (0.0, 1.0, 0.0, 0.0)


# ----------------------------------------------------------------- schemas

def _num(desc: str = "", **kw) -> dict:
    return {"type": "number", **({"description": desc} if desc else {}), **kw}


def _vec(n: int, desc: str) -> dict:
    return {"type": "array", "items": {"type": "number"}, "minItems": n, "maxItems": n, "description": desc}


def _obj(props: dict, required: list[str] | None = None, title: str | None = None, desc: str = "") -> dict:
    out = {"type": "object", "properties": props, "required": list(props) if required is None else required}
    if title:
        out["title"] = title
    if desc:
        out["description"] = desc
    return out


_TIME = _obj({"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}})
_XYZ = _obj({"x": _num(), "y": _num(), "z": _num()})
_QUAT = _obj({"x": _num(), "y": _num(), "z": _num(), "w": _num()})
_POSE = _obj({"position": _XYZ, "orientation": _QUAT})
_COLOR = _obj({"r": _num(), "g": _num(), "b": _num(), "a": _num()})
_POINT2 = _obj({"x": _num(), "y": _num()})

# Foxglove's well-known types, written out from their published definitions (docs.foxglove.dev, "Message schemas").
FOXGLOVE = {
    "foxglove.RawImage": _obj({"timestamp": _TIME, "frame_id": {"type": "string"}, "width": {"type": "integer"},
                               "height": {"type": "integer"}, "encoding": {"type": "string"},
                               "step": {"type": "integer"},
                               "data": {"type": "string", "contentEncoding": "base64"}}, title="foxglove.RawImage"),
    "foxglove.PoseInFrame": _obj({"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE},
                                 title="foxglove.PoseInFrame"),
    "foxglove.FrameTransform": _obj({"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                                     "child_frame_id": {"type": "string"}, "translation": _XYZ, "rotation": _QUAT},
                                    title="foxglove.FrameTransform"),
    "foxglove.ImageAnnotations": _obj({
        "circles": {"type": "array", "items": {"type": "object"}},
        "points": {"type": "array", "items": _obj({
            "timestamp": _TIME, "type": {"type": "integer", "description": "1 POINTS, 2 LINE_LOOP, 3 LINE_STRIP, 4 LINE_LIST"},
            "points": {"type": "array", "items": _POINT2}, "outline_color": _COLOR,
            "outline_colors": {"type": "array", "items": _COLOR}, "fill_color": _COLOR, "thickness": _num()})},
        "texts": {"type": "array", "items": {"type": "object"}}}, title="foxglove.ImageAnnotations"),
    "foxglove.SceneUpdate": _obj({
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": _obj({
            "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"},
            "lifetime": _obj({"sec": {"type": "integer"}, "nsec": {"type": "integer"}}),
            "frame_locked": {"type": "boolean"},
            "cubes": {"type": "array", "items": _obj({"pose": _POSE, "size": _XYZ, "color": _COLOR})}},
            required=["timestamp", "frame_id", "id", "lifetime", "frame_locked"])}}, title="foxglove.SceneUpdate"),
}


@dataclasses.dataclass(frozen=True)
class Topic:
    name: str
    schema: str          # schema name (a Foxglove type, or harness.* described by `fields`)
    rate: str            # in words: "physics", "camera", "sonar", ...
    frame: str
    unit: str
    doc: str
    fields: dict | None = None   # JSON schema properties of a harness.* message
    replay: str = ""             # "required", "optional", "alternative" (the replay input contract) or ""
    optional_fields: tuple[str, ...] = ()


_B = {"type": "boolean"}
TOPICS: dict[str, Topic] = {t.name: t for t in [
    # ---- sensors, exactly as the estimator took them (the replay input)
    Topic("/imu", "harness.Imu", "physics (sim.physics_hz)", "body FLU", "rad/s; m/s^2",
          "gyro rate and specific force (level and at rest about [0, 0, 9.81])",
          {"gyro": _vec(3, "rad/s"), "accel": _vec(3, "m/s^2 specific force")}, replay="required"),
    Topic("/range", "harness.Range", "sonar.rate_hz", "body -z (down)", "m",
          "downward range as the driver reports it; valid false: no echo, or out of the driver's range",
          {"distance": _num("m"), "valid": _B}, replay="required"),
    Topic("/flow", "harness.Flow", "camera.rate_hz", "image (u along body +x, v along body -y)", "px over dt; quality 0..255",
          "the flow sensor's output: raw pixel displacement of the image content over dt (not gyro-compensated), "
          "mean of the regions the Liang-Barsky filter kept; quality = 255 x fraction of regions kept",
          {"dt": _num("s"), "flow_px": _vec(2, "px over dt (u, v)"), "quality": _num("0..255", minimum=0, maximum=255)},
          replay="required"),
    Topic("/camera/image", "foxglove.RawImage", "camera.rate_hz / output.record_image_every", CAMERA, "DN (mono8)",
          "the flow camera's frames (binned, after the 8-bit ADC); an alternative to /flow for replay",
          replay="alternative"),
    Topic("/mag", "harness.Mag", "imu.mag_rate_hz", "body FLU", "arbitrary (normalised by the filter)",
          "magnetometer", {"field": _vec(3, "body FLU")}, replay="optional"),
    Topic("/baro", "harness.Baro", "baro.rate_hz", "world up", "m", "barometric altitude above the take-off point",
          {"altitude": _num("m")}, replay="optional"),
    Topic("/oracle/velocity", "harness.Velocity", "oracle.rate_hz", "world ENU", "m/s",
          "the oracle velocity sensor (truth + noise; the `oracle` variants' input, and the divergence ablation's)",
          {"v": _vec(3, "m/s world ENU")}, replay="optional"),
    # ---- truth
    Topic("/truth/pose", "foxglove.PoseInFrame", "camera.rate_hz", WORLD, "m; quaternion",
          "true pose of the centre of gravity, world ENU", replay="optional"),
    Topic("/truth/velocity", "harness.Velocity", "camera.rate_hz", "world ENU", "m/s", "true velocity",
          {"v": _vec(3, "m/s world ENU")}, replay="optional"),
    # ---- a reference estimate a real log carries (an imported PX4 log: EKF2's), scored against without truth
    Topic("/reference/pose", "foxglove.PoseInFrame", "as logged", WORLD, "m; quaternion",
          "a reference estimate of the pose, world ENU (an imported PX4 log: vehicle_local_position, its resets "
          "unwrapped, with vehicle_attitude); replay scores against it when the log has no truth", replay="optional"),
    Topic("/reference/velocity", "harness.Velocity", "as logged", "world ENU", "m/s",
          "a reference estimate of the velocity (an imported PX4 log: vehicle_local_position)",
          {"v": _vec(3, "m/s world ENU")}, replay="optional"),
    Topic("/reference/flow", "harness.Ekf2Flow", "as logged", "body (flow about x, y FRD; gyro and velocity FLU)",
          "rad/s; m/s", "an imported PX4 log's EKF2 flow samples (estimator_optical_flow_vel), EKF2's reversed sign "
          "taken back: the uncompensated flow in the sensor's sign (equal to the gyro under a pure rotation), the "
          "gyro rate and EKF2's flow velocity",
          {"flow_rate": _vec(2, "rad/s about body x, y FRD (PX4's pixel_flow sign)"), "gyro_rate": _vec(3, "rad/s body FLU"),
           "vel_body": _vec(2, "m/s body FLU")}),
    Topic("/tf", "foxglove.FrameTransform", "camera.rate_hz", "world -> base_link, base_link_est; base_link -> camera",
          "m; quaternion", "true and estimated body frames, and the camera's optical frame"),
    Topic("/scene", "foxglove.SceneUpdate", "once", WORLD, "m", "the floor tile and the boxes on it"),
    # ---- the closed loop's estimates (what replay writes, too)
    Topic("/estimate/velocity_body", "harness.VelocityBody", "camera.rate_hz (replay: every /imu)", "heading frame (body x, y levelled)",
          "m/s", "estimated horizontal velocity in the estimated heading frame", {"v": _vec(2, "m/s (x forward, y left)")}),
    Topic("/estimate/velocity", "harness.VelocityXY", "camera.rate_hz (replay: every /imu)", "world ENU", "m/s",
          "estimated horizontal velocity", {"v": _vec(2, "m/s world ENU")}),
    Topic("/estimate/position", "harness.Position", "camera.rate_hz (replay: every /imu)", "world ENU", "m",
          "estimated horizontal position (dead reckoning)", {"p": _vec(2, "m world ENU")}),
    Topic("/estimate/altitude", "harness.Altitude", "camera.rate_hz (replay: every /imu)", "world up", "m; m/s",
          "estimated height of the centre of gravity above the ground, and its rate", {"h": _num("m"), "hdot": _num("m/s")}),
    Topic("/estimate/attitude", "harness.Attitude", "camera.rate_hz (replay: every /imu)", "body -> world", "rad",
          "estimated roll, pitch, yaw (ZYX) and the true ones", {"rpy": _vec(3, "rad"), "rpy_true": _vec(3, "rad")},
          optional_fields=("rpy_true",)),
    Topic("/estimate/pose", "foxglove.PoseInFrame", "camera.rate_hz", WORLD, "m; quaternion", "estimated pose"),
    # ---- internals
    Topic("/flow/regions", "harness.FlowRegions", "camera.rate_hz", "image", "px/frame",
          "every region's vector before the filter, its usability (textured, finite, within max_flow_px), whether "
          "the Liang-Barsky filter kept it, the vector after the filter, and the filter's box",
          {"centres": {"type": "array"}, "d": {"type": "array"}, "usable": {"type": "array"},
           "kept": {"type": "array"}, "vec": {"type": "array"}, "box": _vec(4, "u_min, u_max, v_min, v_max px/frame")}),
    Topic("/camera/annotations", "foxglove.ImageAnnotations", "as /camera/image", "image", "px",
          "region vectors drawn on the frame (x4): kept green, rejected by Liang-Barsky red, unusable grey"),
    Topic("/flow/filter", "harness.FlowFilter", "camera.rate_hz", "image", "px/frame",
          "the flow chain: raw sensor output, the flow Kalman filter's state, whether the altitude gate has the "
          "camera on, and the flow gate's statistic: the last frame's normalised innovation squared in the horizontal "
          "estimator (2 dof; the paper_guarded variant's KF and the EKF reject frames above their gate)",
          {"raw_px": _vec(2, "px/frame"), "filtered_px": _vec(2, "px/frame"), "quality": _num("0..1"),
           "gate_on": _B, "nis": _num("-")}),
    Topic("/sonar/filter", "harness.SonarFilter", "camera.rate_hz", "world up", "m; m/s",
          "last range, its validity, the altitude Kalman filter's state and its count of rejected ranges",
          {"range": _num("m"), "valid": _B, "h": _num("m"), "hdot": _num("m/s"), "rejected": {"type": "integer"}}),
    Topic("/control", "harness.Control", "camera.rate_hz", "body FLU / world", "N; rad; m",
          "the loops: altitude setpoint, collective thrust command, tilt setpoints, body-rate setpoints, the "
          "integrators (altitude and horizontal velocity loops, m/s^2; rate loop, rad/s^2), motor commands and thrusts, "
          "excitation",
          {"h_sp": _num("m"), "thrust_cmd": _num("N"), "tilt_sp": _vec(2, "rad"), "rate_sp": _vec(3, "rad/s"),
           "alt_int": _num("m/s^2"), "hor_int": _vec(2, "m/s^2"), "rate_int": _vec(3, "rad/s^2"),
           "motor_cmd": _vec(4, "N"), "motor_thrust": _vec(4, "N"), "excite": _vec(3, "m/s^2"),
           "excite_tilt": _num("rad")}),
    Topic("/wind", "harness.Velocity", "camera.rate_hz", "world ENU", "m/s", "air velocity at the vehicle",
          {"v": _vec(3, "m/s world ENU")}),
    Topic("/status", "harness.Status", "at failure and at the end", "", "s",
          "failure flag, cause (metrics.FAIL_NAMES) and time", {"failed": _B, "cause": {"type": "string"},
                                                              "t_fail": _num("s")}),
]}
_by_schema: dict[str, dict] = {}
for _t in TOPICS.values():     # topics that share a type share its fields (the file holds one schema per name)
    if _t.fields is not None and _by_schema.setdefault(_t.schema, _t.fields) != _t.fields:
        raise AssertionError(f"flightlog: {_t.name} gives {_t.schema} other fields than another topic does")
IMPORTED_ONLY = ("/reference/pose", "/reference/velocity", "/reference/flow")   # written by an import (a real log's estimate), not a recording
REQUIRED_METADATA = {"camera": ("width", "height", "fx", "fy", "cx", "cy", "offset_xyz")}


def schema_of(topic: Topic) -> dict:
    if topic.schema in FOXGLOVE:
        return FOXGLOVE[topic.schema]
    req = [k for k in topic.fields if k not in topic.optional_fields]
    return _obj(topic.fields, req, title=topic.schema)      # a type's schema: the topic's own words are in TOPICS


# ----------------------------------------------------------------- writing

def _stamp(t_ns: int) -> dict:
    return {"sec": int(t_ns // 1_000_000_000), "nsec": int(t_ns % 1_000_000_000)}


def _q_xyzw(q_wxyz) -> dict:
    """A quaternion given w, x, y, z as Foxglove's {x, y, z, w} (the one place the order changes)."""
    w, x, y, z = (float(v) for v in q_wxyz)
    return {"x": x, "y": y, "z": z, "w": w}


def _xyz(v) -> dict:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _list(x) -> list:
    return np.asarray(x, np.float64).tolist()


class Writer:
    """An MCAP file of JSON channels: zstd chunks, chunk and data-section CRCs,
    message/chunk/metadata indexes and a summary with its CRC."""

    def __init__(self, path: Path):
        from mcap.writer import CompressionType, Writer as McapWriter
        self.path = Path(path)
        self._f = open(self.path, "wb")
        self._w = McapWriter(self._f, compression=CompressionType.ZSTD, enable_crcs=True, enable_data_crcs=True)
        self._w.start(profile=PROFILE, library=LIBRARY)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}

    def _channel(self, topic: str, schema_name: str | None = None, schema: dict | None = None) -> int:
        if topic not in self._channels:
            t = TOPICS.get(topic)
            name = schema_name or t.schema
            if name not in self._schemas:
                body = schema if schema is not None else schema_of(t)
                self._schemas[name] = self._w.register_schema(name=name, encoding="jsonschema",
                                                              data=json.dumps(body).encode())
            self._channels[topic] = self._w.register_channel(topic=topic, message_encoding="json",
                                                             schema_id=self._schemas[name])
        return self._channels[topic]

    def write(self, topic: str, t_ns: int, msg: dict, schema_name: str | None = None, schema: dict | None = None) -> None:
        ch = self._channel(topic, schema_name, schema)
        t_ns = int(t_ns)
        self._w.add_message(channel_id=ch, log_time=t_ns, publish_time=t_ns,
                            data=json.dumps(msg, separators=(",", ":"), allow_nan=False).encode())

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self._w.add_metadata(name=name, data={k: str(v) for k, v in values.items()})

    def close(self) -> None:
        self._w.finish()
        self._f.close()


def image_msg(t_ns: int, img_u8: np.ndarray, frame_id: str = CAMERA) -> dict:
    h, w = img_u8.shape
    return {"timestamp": _stamp(t_ns), "frame_id": frame_id, "width": int(w), "height": int(h), "encoding": "mono8",
            "step": int(w), "data": base64.b64encode(np.ascontiguousarray(img_u8, np.uint8).tobytes()).decode()}


def pose_msg(t_ns: int, pos, q_wxyz, frame_id: str = WORLD) -> dict:
    return {"timestamp": _stamp(t_ns), "frame_id": frame_id,
            "pose": {"position": _xyz(pos), "orientation": _q_xyzw(q_wxyz)}}


def tf_msg(t_ns: int, parent: str, child: str, pos, q_wxyz) -> dict:
    return {"timestamp": _stamp(t_ns), "parent_frame_id": parent, "child_frame_id": child,
            "translation": _xyz(pos), "rotation": _q_xyzw(q_wxyz)}


_GREEN, _RED, _GREY = ({"r": 0.1, "g": 0.9, "b": 0.2, "a": 1.0}, {"r": 0.95, "g": 0.15, "b": 0.1, "a": 1.0},
                       {"r": 0.6, "g": 0.6, "b": 0.6, "a": 0.8})
ARROW_SCALE = 4.0   # region vectors are drawn this many times their length


def annotations_msg(t_ns: int, centres, d, usable, kept) -> dict:
    pts, cols = [], []
    for c, v, u, k in zip(centres, d, usable, kept):
        pts += [{"x": float(c[0]), "y": float(c[1])},
                {"x": float(c[0] + ARROW_SCALE * v[0]), "y": float(c[1] + ARROW_SCALE * v[1])}]
        cols.append(_GREEN if k else (_RED if u else _GREY))
    none = {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0}
    return {"circles": [], "texts": [], "points": [{
        "timestamp": _stamp(t_ns), "type": 4, "points": pts, "outline_color": _GREEN, "outline_colors": cols,
        "fill_color": none, "thickness": 1.0}]}


def velocity_body(vel_xy_world, yaw_rad):
    """World ENU horizontal velocity (..., 2) in the heading frame of yaw (...): x forward, y left."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    vx, vy = vel_xy_world[..., 0], vel_xy_world[..., 1]
    return np.stack([c * vx + s * vy, -s * vx + c * vy], -1)


def estimate_messages(t_ns: int, vel_xy, pos_xy, h, hdot, rpy, rpy_true=None) -> list[tuple[str, dict]]:
    """The /estimate/* messages of one sample (the closed loop's and replay's)."""
    att = {"rpy": _list(rpy)}
    if rpy_true is not None:
        att["rpy_true"] = _list(rpy_true)
    return [("/estimate/velocity_body", {"v": _list(velocity_body(np.asarray(vel_xy, np.float64), float(rpy[2])))}),
            ("/estimate/velocity", {"v": _list(vel_xy)}), ("/estimate/position", {"p": _list(pos_xy)}),
            ("/estimate/altitude", {"h": float(h), "hdot": float(hdot)}), ("/estimate/attitude", att)]


@dataclasses.dataclass
class Geometry:
    """What the writer needs of the engine and the rollout's parameters."""
    physics_hz: int
    every_cam: int
    every_sonar: int
    image_hw: tuple[int, int]
    f_px: float
    gate_h_m: tuple[float, float]     # the flow chain's altitude gate (min, max)
    cam_pos_b_m: tuple[float, float, float]
    region_px: int
    floor_size_m: float
    boxes: list[tuple[list[float], list[float], float]]   # (centre xy, size xy, height) m
    camera: bool


def tick_ns(k: np.ndarray | int, physics_hz: int):
    """Log time of tick k's samples: (k + 1) physics periods, ns (integer arithmetic)."""
    return (np.asarray(k, np.int64) + 1) * 1_000_000_000 // physics_hz


def write_rollout(path: Path, rec: dict[str, Any], geo: Geometry, metadata: dict[str, dict[str, str]],
                  image_every: int, fail_names: tuple[str, ...]) -> dict[str, int]:
    """One recorded rollout (harness.engine.sim.Engine.run's records for one rollout,
    as harness.experiment.runner.BatchResult.records holds them) as an MCAP file at
    `path` (written to a temporary name and renamed).  Returns the message
    count per topic."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    w = Writer(tmp)
    counts: dict[str, int] = {}

    def put(topic, t, msg, **kw):
        w.write(topic, t, msg, **kw)
        counts[topic] = counts.get(topic, 0) + 1

    for name, values in metadata.items():
        w.metadata(name, values)
    H, W = geo.image_hw
    cx, cy = (W - 1) / 2.0, (H - 1) / 2.0
    w.metadata("camera", {"width": json.dumps(W), "height": json.dumps(H), "fx": json.dumps(geo.f_px),
                          "fy": json.dumps(geo.f_px), "cx": json.dumps(cx), "cy": json.dumps(cy),
                          "offset_xyz": json.dumps([float(v) for v in geo.cam_pos_b_m]),
                          "rate_hz": json.dumps(geo.physics_hz / geo.every_cam)})
    tk, fr = rec["tick"], rec["frame"]
    m = tk["meas"]
    failed = np.asarray(tk["failed"], bool)
    n_ticks = int(failed.shape[0]) if not failed.any() else int(np.argmax(failed)) + 1   # through the failing tick
    t_tick = tick_ns(np.arange(n_ticks), geo.physics_hz)
    init = rec["init"]
    put("/scene", 0, scene_msg(geo))
    # the estimator's initial samples (harness.engine.sim.Engine.init), at log time 0
    put("/imu", 0, {"gyro": _list(init.gyro_rps), "accel": _list(init.accel_mps2)})
    put("/mag", 0, {"field": _list(init.mag)})
    put("/range", 0, {"distance": float(init.sonar_range_m), "valid": bool(init.sonar_valid)})
    gyro, acc = np.asarray(m.gyro_rps, np.float64), np.asarray(m.accel_mps2, np.float64)
    for k in range(n_ticks):
        t = int(t_tick[k])
        put("/imu", t, {"gyro": gyro[k].tolist(), "accel": acc[k].tolist()})
        if m.mag_valid[k]:
            put("/mag", t, {"field": _list(m.mag[k])})
        if k % geo.every_sonar == 0:         # a sonar sample (one without an echo has valid false)
            put("/range", t, {"distance": float(m.sonar_range_m[k]), "valid": bool(m.sonar_valid[k])})
        if m.baro_valid[k]:
            put("/baro", t, {"altitude": float(m.baro_alt_m[k])})
        if m.vel_valid[k]:
            put("/oracle/velocity", t, {"v": _list(m.vel_mps[k])})
        if m.flow_valid[k]:
            put("/flow", t, {"dt": geo.every_cam / geo.physics_hz, "flow_px": _list(m.flow_px[k]),
                             "quality": 255.0 * float(m.flow_quality[k])})
    # per camera period: truth, estimates, internals (the state after frame f's period)
    n_frames = int(np.asarray(fr["t_s"]).shape[0])
    t_end = int(t_tick[-1]) if n_ticks else 0
    centres = est_flow.region_centres(H, W, geo.region_px) if geo.camera else None
    cam_q = CAMERA_IN_BODY_QUAT_WXYZ
    for f in range(n_frames):
        k_next = (f + 1) * geo.every_cam                       # the tick that senses this state
        t = int(tick_ns(k_next, geo.physics_hz))
        if t > t_end + 1_000_000_000 // geo.physics_hz:
            break
        pos, q = fr["pos_m"][f], fr["quat_wxyz"][f]
        put("/truth/pose", t, pose_msg(t, pos, q))
        put("/truth/velocity", t, {"v": _list(fr["vel_mps"][f])})
        put("/tf", t, tf_msg(t, WORLD, BODY, pos, q))
        est_pos = [fr["est_pos_xy_m"][f][0], fr["est_pos_xy_m"][f][1], fr["est_h_m"][f]]
        put("/tf", t, tf_msg(t, WORLD, BODY_EST, est_pos, fr["est_quat_wxyz"][f]))
        if f == 0:
            put("/tf", t, tf_msg(t, BODY, CAMERA, geo.cam_pos_b_m, cam_q))
        te = int(tick_ns(k_next - 1, geo.physics_hz))          # the estimate is the last tick's
        for topic, msg in estimate_messages(te, fr["est_vel_xy_mps"][f], fr["est_pos_xy_m"][f], fr["est_h_m"][f],
                                            fr["est_h_dot_mps"][f], fr["est_rpy_rad"][f], fr["rpy_rad"][f]):
            put(topic, te, msg)
        put("/estimate/pose", te, pose_msg(te, est_pos, fr["est_quat_wxyz"][f]))
        put("/sonar/filter", t, {"range": float(fr["sonar_range_m"][f]), "valid": bool(fr["sonar_valid"][f]),
                                 "h": float(fr["alt_kf_x"][f][0]), "hdot": float(fr["alt_kf_x"][f][1]),
                                 "rejected": int(fr["alt_kf_rejected"][f])})
        put("/control", t, {"h_sp": float(fr["h_sp_m"][f]), "thrust_cmd": float(fr["thrust_cmd_n"][f]),
                            "tilt_sp": _list(fr["tilt_sp_rad"][f]), "rate_sp": _list(fr["rate_sp_rps"][f]),
                            "alt_int": float(fr["alt_int"][f]), "hor_int": _list(fr["hor_int"][f]),
                            "rate_int": _list(fr["rate_int"][f]), "motor_cmd": _list(fr["motor_cmd_n"][f]),
                            "motor_thrust": _list(fr["thrust_n"][f]), "excite": _list(fr["excite_mps2"][f]),
                            "excite_tilt": float(fr["excite_tilt_rad"][f])})
        put("/wind", t, {"v": _list(fr["wind_mps"][f])})
        if geo.camera:
            put("/flow/filter", t, {"raw_px": _list(fr["frame_flow_px"][f]),
                                    "filtered_px": _list(fr["flow_filtered_px"][f]),
                                    "quality": float(fr["frame_quality"][f]),
                                    "gate_on": bool(geo.gate_h_m[0] <= fr["est_h_m"][f] <= geo.gate_h_m[1]),
                                    "nis": float(fr["flow_nis"][f])})
            put("/flow/regions", t, {"centres": _list(centres), "d": _list(fr["region_d_px"][f]),
                                     "usable": np.asarray(fr["region_valid"][f], bool).tolist(),
                                     "kept": np.asarray(fr["region_kept"][f], bool).tolist(),
                                     "vec": _list(fr["region_vec_px"][f]), "box": _list(fr["lb_box_px"][f])})
    if geo.camera and image_every > 0 and rec.get("image") is not None:
        img = rec["image"]                                     # (n_frames + 1, H, W): frame -1, 0, 1, ...
        for j in range(0, img.shape[0], image_every):
            t = int(tick_ns(j * geo.every_cam, geo.physics_hz))   # frame j - 1 is rendered at sim time j E dt
            if t > t_end + 1_000_000_000 // geo.physics_hz:
                break
            put("/camera/image", t, image_msg(t, img[j]))
            if j >= 1:
                f = j - 1
                put("/camera/annotations", t, annotations_msg(t, centres, fr["region_d_px"][f],
                                                              fr["region_valid"][f], fr["region_kept"][f]))
    row = rec["row"]
    fail_t = float(row["t_fail_s"]) if row.get("failed") else float("nan")
    cause = fail_names[int(rec["frame"]["fail_cause"][-1])] if row.get("failed") else "none"
    put("/status", t_end, {"failed": bool(row.get("failed")), "cause": cause,
                           "t_fail": fail_t if math.isfinite(fail_t) else -1.0})
    w.close()
    tmp.replace(path)
    return counts


_WORKER = """
import pickle, sys
from harness.experiment import flightlog
jobs = pickle.load(sys.stdin.buffer)
try:
    for job in jobs:
        flightlog.write_rollout(*job)
    err = None
except BaseException as e:   # handed to the caller, which raises it
    err = e
sys.stdout.buffer.write(pickle.dumps(err))
"""


def write_rollouts(jobs: list[tuple], workers: int) -> None:
    """:func:`write_rollout` over jobs (its argument tuples), spread over up to `workers` child
    processes (a log is some 10^5 JSON messages through the mcap package's Python writer: seconds
    each on one core).  Fresh interpreters (``python -c``), not multiprocessing's spawn, which would
    re-run a caller's unguarded script; a worker's exception (an OSError of a full disk, say) is
    raised here as it was raised there."""
    import os
    import pickle
    import subprocess
    import sys
    import tempfile
    workers = max(1, min(workers, len(jobs)))
    if workers == 1:
        for job in jobs:
            write_rollout(*job)
        return
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in [str(Path(__file__).resolve().parents[2]),
                                                                  os.environ.get("PYTHONPATH", "")] if p),
               JAX_PLATFORMS="cpu")
    procs = []
    for w in range(workers):
        err = tempfile.TemporaryFile()    # a file, not a pipe: a worker's warnings can never fill it and stall it
        p = subprocess.Popen([sys.executable, "-c", _WORKER], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             stderr=err, env=env)
        procs.append((p, err))
        try:        # the next worker starts while this one reads its jobs
            p.stdin.write(pickle.dumps(jobs[w::workers]))
            p.stdin.close()
        except BrokenPipeError:       # it died before reading them: its stderr says why (below)
            pass
    errors = []
    for p, err in procs:
        out = p.stdout.read()
        p.wait()
        try:
            e = pickle.loads(out)
        except Exception:
            err.seek(0)
            e = RuntimeError(f"a flight-log writer exited with status {p.returncode}: "
                             f"{err.read().decode(errors='replace')[-500:]}")
        err.close()
        if e is not None:
            errors.append(e)
    if errors:
        raise errors[0]


def scene_msg(geo: Geometry) -> dict:
    grey = {"r": 0.55, "g": 0.55, "b": 0.5, "a": 1.0}
    half = geo.floor_size_m
    cubes = [{"pose": {"position": {"x": 0.0, "y": 0.0, "z": -0.005}, "orientation": _q_xyzw((1, 0, 0, 0))},
              "size": {"x": 2 * half, "y": 2 * half, "z": 0.01}, "color": grey}]
    for c, size, hgt in geo.boxes:
        cubes.append({"pose": {"position": {"x": float(c[0]), "y": float(c[1]), "z": hgt / 2},
                               "orientation": _q_xyzw((1, 0, 0, 0))},
                      "size": {"x": float(size[0]), "y": float(size[1]), "z": float(hgt)},
                      "color": {"r": 0.7, "g": 0.45, "b": 0.2, "a": 1.0}})
    return {"deletions": [], "entities": [{"timestamp": _stamp(0), "frame_id": WORLD, "id": "floor",
                                           "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
                                           "metadata": [], "arrows": [], "cubes": cubes, "spheres": [],
                                           "cylinders": [], "lines": [], "triangles": [], "texts": [], "models": []}]}


# ----------------------------------------------------------------- reading

@dataclasses.dataclass
class Log:
    """A flight log read and checked: per topic, log times (n,) int64 ns and the
    decoded messages (list of dict) in log-time order (stable for equal times,
    file order otherwise); metadata records by name; what was skipped and why."""
    path: Path
    times: dict[str, np.ndarray]
    messages: dict[str, list[dict]]
    metadata: dict[str, dict[str, str]]
    skipped: dict[str, dict[str, int]]       # topic -> reason -> count
    schemas: dict[str, str]                  # topic -> schema name


def _summary_crc_ok(data: bytes) -> tuple[bool, str]:
    """Check the footer's summary CRC (the mcap reader checks chunks and the data section, not this)."""
    if len(data) < 8 + 29 + 8:
        return False, "file too short for a footer"
    foot = data[-8 - 29:-8]
    opcode, length, summary_start, summary_offset_start, crc = struct.unpack("<BQQQI", foot)
    if opcode != 0x02 or length != 20:
        return False, f"no footer record before the closing magic (byte {len(data) - 37})"
    if crc == 0 or summary_start == 0:
        return True, ""
    got = zlib.crc32(data[summary_start:len(data) - 8 - 4])
    return (got == crc), f"summary CRC mismatch at byte {summary_start} (stored {crc:#010x}, computed {got:#010x})"


def records(path: Path):
    """Every record of the file in order, CRCs checked (chunk, data section,
    summary): a list of mcap records.  LogError names the byte offset where
    reading failed."""
    from mcap.stream_reader import StreamReader
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise LogError(f"{path}: cannot read ({e.strerror or e})") from None
    f = io.BytesIO(data)
    out, last_ok = [], 0
    try:
        for r in StreamReader(f, validate_crcs=True).records:
            out.append(r)
            last_ok = f.tell()
    except Exception as e:    # the reader raises EndOfFile, InvalidMagic, CRC, struct, zstd and decode errors
        what = type(e).__name__ if not str(e) else f"{type(e).__name__}: {str(e).splitlines()[0][:120]}"
        raise LogError(f"{path}: not a complete MCAP file: reading failed at byte {last_ok} of {len(data)} ({what})") from None
    ok, why = _summary_crc_ok(data)
    if not ok:
        raise LogError(f"{path}: {why}")
    return out


def _bad_array(v, n: int) -> bool:
    return not (isinstance(v, list) and len(v) == n and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                             and math.isfinite(x) for x in v))


def _bad_num(v) -> bool:
    return not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v))


def is_invalid_flow(msg: dict) -> bool:
    """A /flow message that says no flow was measured: quality 0 and dt 0, as a flow
    sensor reports over a featureless floor or with its lens covered (PX4's
    sensor_optical_flow with quality 0 and integration_timespan_us 0).  A valid
    message of the log (replay takes it: the estimator sees a frame it cannot
    use), not a malformed one."""
    return msg.get("quality") == 0 and msg.get("dt") == 0


def check_message(topic: str, msg: Any) -> str | None:
    """Why a replay-input message is unusable (None if it is usable): the
    documented skip rule's reasons."""
    if not isinstance(msg, dict):
        return "not a JSON object"
    if topic == "/imu":
        if _bad_array(msg.get("gyro"), 3) or _bad_array(msg.get("accel"), 3):
            return "gyro/accel not 3 finite numbers"
    elif topic == "/range":
        if _bad_num(msg.get("distance")) or not isinstance(msg.get("valid", True), bool):
            return "distance not a finite number"
    elif topic == "/flow":
        if _bad_array(msg.get("flow_px"), 2) or _bad_num(msg.get("dt")) or _bad_num(msg.get("quality")):
            return "flow_px/dt/quality not finite numbers of the right length"
        if not 0 <= msg["quality"] <= 255:
            return "quality outside 0..255"
        if msg["dt"] <= 0 and not is_invalid_flow(msg):
            return "dt not positive (and quality not 0)"
    elif topic == "/mag":
        if _bad_array(msg.get("field"), 3):
            return "field not 3 finite numbers"
    elif topic == "/baro":
        if _bad_num(msg.get("altitude")):
            return "altitude not a finite number"
    elif topic in ("/oracle/velocity", "/truth/velocity", "/reference/velocity"):
        if _bad_array(msg.get("v"), 3):
            return "v not 3 finite numbers"
    elif topic in ("/truth/pose", "/reference/pose"):
        try:
            p, o = msg["pose"]["position"], msg["pose"]["orientation"]
            vals = [p["x"], p["y"], p["z"], o["w"], o["x"], o["y"], o["z"]]
        except (KeyError, TypeError):
            return "pose.position/orientation missing"
        if any(_bad_num(v) for v in vals):
            return "pose not finite numbers"
    elif topic == "/camera/image":
        try:
            n = int(msg["height"]) * int(msg["step"])
            ok = msg["encoding"] in ("mono8", "8UC1") and len(base64.b64decode(msg["data"])) >= n
        except (KeyError, TypeError, ValueError):
            return "not a mono8 RawImage"
        if not ok:
            return "not mono8, or data shorter than height x step"
    return None


INPUT_TOPICS = tuple(n for n, t in TOPICS.items() if t.replay)


def read(path: Path, topics: tuple[str, ...] = INPUT_TOPICS) -> Log:
    """Read a flight log (every record, CRCs checked), decode the JSON messages
    of `topics` and apply the skip rule: a message that is not valid JSON, has
    a NaN, a wrong-length array or a missing field, or whose log time is
    earlier than the previous message's on its topic (non-monotonic) is
    counted under its reason and left out.  Equal times are kept, except on
    /imu (each /imu message is one estimator step: its dt would be 0)."""
    from mcap.records import Channel, Message, Metadata, Schema
    recs = records(path)
    schemas = {r.id: r for r in recs if isinstance(r, Schema)}
    chans = {r.id: r for r in recs if isinstance(r, Channel)}
    meta = {r.name: dict(r.metadata) for r in recs if isinstance(r, Metadata)}
    times: dict[str, list[int]] = {}
    msgs: dict[str, list[dict]] = {}
    skipped: dict[str, dict[str, int]] = {}
    last: dict[str, int] = {}
    names = {}
    for r in recs:
        if not isinstance(r, Message):
            continue
        ch = chans.get(r.channel_id)
        if ch is None:
            raise LogError(f"{path}: a message names channel {r.channel_id}, which the file does not define")
        topic = ch.topic
        if topic not in topics:
            continue
        names[topic] = schemas[ch.schema_id].name if ch.schema_id in schemas else ""
        skip = skipped.setdefault(topic, {})
        if ch.message_encoding != "json":
            skip["not JSON encoded"] = skip.get("not JSON encoded", 0) + 1
            continue
        try:
            msg = json.loads(r.data)
        except (ValueError, UnicodeDecodeError):
            skip["invalid JSON"] = skip.get("invalid JSON", 0) + 1
            continue
        why = check_message(topic, msg)
        if why is None and r.log_time < last.get(topic, -1):
            why = "log time earlier than the previous message's"
        if why is None and topic == "/imu" and r.log_time == last.get(topic, -1):
            why = "log time equal to the previous message's (each /imu message is one step)"
        if why is not None:
            skip[why] = skip.get(why, 0) + 1
            continue
        last[topic] = r.log_time
        times.setdefault(topic, []).append(r.log_time)
        msgs.setdefault(topic, []).append(msg)
    return Log(path=Path(path), times={k: np.asarray(v, np.int64) for k, v in times.items()}, messages=msgs,
               metadata=meta, skipped={k: v for k, v in skipped.items() if v}, schemas=names)


def camera_metadata(log: Log) -> dict[str, Any]:
    """The `camera` metadata record's values, parsed (each is the JSON text of a number or list)."""
    if "camera" not in log.metadata:
        found = ", ".join(sorted(log.metadata)) or "none"
        raise LogError(f"{log.path}: metadata record 'camera' missing (found: {found}); it needs "
                       f"{', '.join(REQUIRED_METADATA['camera'])}")
    cam = log.metadata["camera"]
    missing = [k for k in REQUIRED_METADATA["camera"] if k not in cam]
    if missing:
        raise LogError(f"{log.path}: metadata 'camera': missing {', '.join(missing)} (found: {', '.join(sorted(cam))})")
    out = {}
    for k, v in cam.items():
        try:
            out[k] = json.loads(v)
        except ValueError:
            raise LogError(f"{log.path}: metadata 'camera': {k} = {v!r} is not JSON text of a number or list") from None
    for k in ("width", "height", "fx", "fy", "cx", "cy"):
        if _bad_num(out[k]) or out[k] <= 0 and k not in ("cx", "cy"):
            raise LogError(f"{log.path}: metadata 'camera': {k} must be a positive number (got {cam[k]!r})")
    if _bad_array(out["offset_xyz"], 3):
        raise LogError(f"{log.path}: metadata 'camera': offset_xyz must be a list of 3 numbers, m body FLU "
                       f"(got {cam['offset_xyz']!r})")
    return out


def decode_image(msg: dict) -> np.ndarray:
    """A mono8 foxglove.RawImage as (H, W) uint8."""
    h, w, step = int(msg["height"]), int(msg["width"]), int(msg["step"])
    buf = np.frombuffer(base64.b64decode(msg["data"]), np.uint8)[:h * step]
    return buf.reshape(h, step)[:, :w]


def quat_wxyz_of_pose(msg: dict) -> np.ndarray:
    o = msg["pose"]["orientation"]
    return np.asarray([o["w"], o["x"], o["y"], o["z"]], np.float64)



# ----------------------------------------------------------------- the topic page

DOC_BEGIN, DOC_END = "<!-- topics:begin (make docs) -->", "<!-- topics:end -->"


def topics_markdown() -> str:
    """The topic table of docs/flight-logs.md, from :data:`TOPICS`."""
    head = "| topic | schema | rate | frame | unit | replay | content |\n|---|---|---|---|---|---|---|\n"
    rows = []
    for t in TOPICS.values():
        fields = ""
        if t.fields:
            fields = " Fields: " + ", ".join(f"`{k}`" for k in t.fields) + "."
        rows.append(f"| `{t.name}` | `{t.schema}` | {t.rate} | {t.frame or '-'} | {t.unit or '-'} | "
                    f"{t.replay or '-'} | {t.doc}.{fields} |")
    return head + "\n".join(rows) + "\n"


def update_doc(path: str | Path) -> bool:
    """Rewrite the generated topic table between the markers; True if it changed."""
    path = Path(path)
    text = path.read_text()
    a, b = text.index(DOC_BEGIN) + len(DOC_BEGIN), text.index(DOC_END)
    new = text[:a] + "\n" + topics_markdown() + text[b:]
    if new != text:
        path.write_text(new)
    return new != text
