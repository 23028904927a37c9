"""PX4 ULog flight logs onto the replay contract (docs/flight-logs.md), and back.

    to_mcap(ulg, out)      a PX4 .ulg as a replayable MCAP (`harness import`)
    from_mcap(mcap, out)   a harness recording as a PX4 .ulg (`harness export --ulog`)

Read and written with pyulog (its `ULog` reader and `write_ulog`).  The
conventions, each with its source in PX4's code (docs/flight-logs.md, "PX4
ULog"):

* **Frames.**  PX4's body frame is FRD and its world frame NED; the harness's
  are FLU and ENU.  A body vector maps as (x, -y, -z); a world vector as
  (y, x, -z) (ENU = (E, N, U)); attitudes as q_ENU_FLU = q_ENU_NED q_NED_FRD
  q_FRD_FLU (:func:`quat_wxyz_enu_flu`).
* **Flow.**  `pixel_flow` (rad, integrated over `integration_timespan_us`) is
  "positive for a RH rotation of the sensor about the body axis"
  (msg/SensorOpticalFlow.msg): under a pure rotation it equals the gyro's
  integral.  With the harness's image axes (u along body +x, v along body -y)
  and a focal length f in px, the image content moves by
  u = -f pixel_flow[1], v = +f pixel_flow[0] (:func:`flow_px_of_pixel_flow`):
  rolling right moves the floor to +v, pitching up moves it to -u, flying
  forward gives a positive pixel_flow[1].  EKF2 reverses this sign when it
  takes the sample (EKF2::UpdateFlowSample: flow_rate = -pixel_flow / dt) and
  every flow and gyro field of `estimator_optical_flow_vel` carries the
  reversed sign.
* **SENS_FLOW_ROT** (0 to 7: yaw 0, 45, ..., 315 deg) and **SENS_FLOW_SCALE**
  are applied by PX4's VehicleOpticalFlow to `sensor_optical_flow` (sensor
  frame) when it publishes `vehicle_optical_flow` (body frame):
  body = R_z(yaw) [pixel_flow, 0] x scale.  The importer applies the same to
  `sensor_optical_flow` and takes `vehicle_optical_flow` as it is.  The
  pre-v1.13 `optical_flow` was rotated by its driver (body frame).
* **No flow measured**: quality 0 or no integration time is written as the
  contract's invalid flow message (quality 0, dt 0).
* **Range**: `distance_sensor` with orientation 25 (ROTATION_DOWNWARD_FACING);
  valid when signal_quality is not 0 (-1: unknown) and the distance lies in
  [min_distance, max_distance].

What replay does not feed the estimator is kept as a reference: motion
capture (`vehicle_visual_odometry`), else GNSS, else PX4's own estimate
(`vehicle_local_position`, resets unwrapped, and `vehicle_attitude`) becomes
`/reference/pose` and `/reference/velocity`, which replay scores against when
the log has no truth (and names); EKF2's flow samples
(`estimator_optical_flow_vel`) become `/reference/flow` in the sensor's sign.
"""
from __future__ import annotations

import dataclasses
import json
import math
import struct
from pathlib import Path
from typing import Any

import numpy as np

from harness.errors import LogError

ULOG_MAGIC = b"ULog\x01\x12\x35"
FLOW_ROT_YAW_DEG = {i: 45.0 * i for i in range(8)}        # SENS_FLOW_ROT values (src/lib/conversion/rotation.h)
DOWNWARD_FACING = 25                                      # distance_sensor.orientation, ROTATION_DOWNWARD_FACING

# The rates replay needs, and the logging profile (SDLOG_PROFILE bit) that records each topic at
# full rate (src/modules/logger/logged_topics.cpp; the default profile logs sensor_optical_flow and
# distance_sensor at 1 Hz, vehicle_optical_flow at 2 Hz).
MIN_RATE_HZ = {"imu": 50.0, "flow": 10.0, "range": 5.0}
FULL_RATE_PROFILE = {
    "sensor_optical_flow": "bit 11 (high-rate sensors)",
    "vehicle_optical_flow": "bit 1 (estimator replay)",
    "optical_flow": "bit 1 (estimator replay)",
    "distance_sensor": "bit 1 (estimator replay) or bit 11 (high-rate sensors)",
    "sensor_combined": "bit 1 (estimator replay), bit 3 (system identification) or bit 4 (high rate)",
    "vehicle_imu": "bit 1 (estimator replay)",
}
INFO_PREFIX = "harness_meta_"      # a harness recording's metadata records, carried through a ULog as info messages


# ------------------------------------------------------------------ conventions (the one place)

def body_flu_of_frd(v):
    """Body vectors (..., 3) FRD -> FLU (and back: the map is its own inverse)."""
    v = np.asarray(v, np.float64)
    return v * np.array([1.0, -1.0, -1.0])


def world_enu_of_ned(v):
    """World vectors (..., 3) NED -> ENU."""
    v = np.asarray(v, np.float64)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], -1)


world_ned_of_enu = world_enu_of_ned      # the swap is its own inverse


def _qmul(a, b):
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


_Q_ENU_NED = np.array([0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0])   # half turn about (1, 1, 0) / sqrt 2
_Q_FRD_FLU = np.array([0.0, 1.0, 0.0, 0.0])                        # half turn about x


def quat_wxyz_enu_flu(q_ned_frd_wxyz):
    """PX4's attitude q (..., 4) (w, x, y, z; body FRD -> world NED,
    msg/VehicleAttitude.msg) as the harness's quat_wxyz (body FLU -> world ENU)."""
    q = np.asarray(q_ned_frd_wxyz, np.float64)
    out = _qmul(_qmul(np.broadcast_to(_Q_ENU_NED, q.shape), q), np.broadcast_to(_Q_FRD_FLU, q.shape))
    return out * np.where(out[..., :1] < 0, -1.0, 1.0)


def quat_wxyz_ned_frd(q_enu_flu_wxyz):
    """The inverse of :func:`quat_wxyz_enu_flu`."""
    q = np.asarray(q_enu_flu_wxyz, np.float64)
    conj = np.array([1.0, -1.0, -1.0, -1.0])
    out = _qmul(_qmul(np.broadcast_to(_Q_ENU_NED * conj, q.shape), q), np.broadcast_to(_Q_FRD_FLU * conj, q.shape))
    return out * np.where(out[..., :1] < 0, -1.0, 1.0)


def flow_px_of_pixel_flow(pixel_flow_rad, f_px: float):
    """PX4 body-frame pixel_flow (..., 2) rad (x, y: RH rotation about body x, y
    FRD) -> the contract's image displacement (u, v) px: u = -f pf_y, v = +f pf_x."""
    pf = np.asarray(pixel_flow_rad, np.float64)
    return np.stack([-f_px * pf[..., 1], f_px * pf[..., 0]], -1)


def pixel_flow_of_flow_px(flow_px, f_px: float):
    """The inverse of :func:`flow_px_of_pixel_flow`."""
    d = np.asarray(flow_px, np.float64)
    return np.stack([d[..., 1] / f_px, -d[..., 0] / f_px], -1)


def rotate_sens_flow(pixel_flow_rad, rot: int, scale: float = 1.0):
    """VehicleOpticalFlow's sensor -> body map: R_z(45 deg x SENS_FLOW_ROT) [pf, 0] x SENS_FLOW_SCALE."""
    yaw = math.radians(FLOW_ROT_YAW_DEG[int(rot)])
    c, s = math.cos(yaw), math.sin(yaw)
    pf = np.asarray(pixel_flow_rad, np.float64) * scale
    return np.stack([c * pf[..., 0] - s * pf[..., 1], s * pf[..., 0] + c * pf[..., 1]], -1)


# ------------------------------------------------------------------ reading

def check_file(path: Path) -> bytes:
    """The file's bytes, with its message stream walked to the end: LogError
    names the byte offset of a bad header or of a message that runs past the
    end (a truncated log)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise LogError(f"{path}: cannot read ({e.strerror or e})") from None
    if len(data) < 16 or data[:7] != ULOG_MAGIC:
        raise LogError(f"{path}: not a ULog file (no ULog header at byte 0)")
    off = 16
    known = set(b"BFIMPQADLCSOR")
    while off < len(data):
        if off + 3 > len(data):
            raise LogError(f"{path}: truncated ULog: a message header at byte {off} of {len(data)} is cut off")
        size, kind = struct.unpack_from("<HB", data, off)
        if kind not in known:
            raise LogError(f"{path}: corrupt ULog: unknown message type {kind:#04x} at byte {off} of {len(data)}")
        if off + 3 + size > len(data):
            raise LogError(f"{path}: truncated ULog: the message at byte {off} ({size} bytes) runs past the end "
                           f"({len(data)} bytes)")
        off += 3 + size
    return data


@dataclasses.dataclass
class Px4Log:
    """A ULog's topics as numpy (topic -> field -> array; multi-instance topics
    as name.N beyond instance 0), its parameters and info messages."""
    path: Path
    topics: dict[str, dict[str, np.ndarray]]
    params: dict[str, Any]
    info: dict[str, Any]

    def has(self, name: str) -> bool:
        return name in self.topics and len(self.topics[name]["timestamp"]) > 0

    def rate_hz(self, name: str) -> float:
        t = self.topics[name]["timestamp"].astype(np.float64)
        if len(t) < 2:
            return 0.0
        return 1e6 / float(np.median(np.diff(t))) if np.median(np.diff(t)) > 0 else 0.0


def read(path: Path) -> Px4Log:
    """A ULog read with pyulog, after :func:`check_file`."""
    import io

    from pyulog import ULog
    data = check_file(path)
    try:
        ul = ULog(io.BytesIO(data))
    except Exception as e:  # pyulog raises its own and struct/index errors on a damaged definition section
        raise LogError(f"{path}: corrupt ULog ({type(e).__name__}: {str(e).splitlines()[0][:120] if str(e) else ''})") from None
    topics: dict[str, dict[str, np.ndarray]] = {}
    for d in ul.data_list:
        name = d.name if d.multi_id == 0 else f"{d.name}.{d.multi_id}"
        topics[name] = {k: np.asarray(v) for k, v in d.data.items()}
    return Px4Log(path=Path(path), topics=topics, params=dict(ul.initial_parameters), info=dict(ul.msg_info_dict))


def _vec(t: dict[str, np.ndarray], field: str, n: int) -> np.ndarray:
    return np.stack([t[f"{field}[{i}]"].astype(np.float64) for i in range(n)], -1)


def _instances(px: Px4Log, name: str) -> list[str]:
    return [k for k in px.topics if k == name or k.startswith(name + ".")]


# ------------------------------------------------------------------ import: ULog -> the replay contract

def _imu(px: Px4Log):
    """(t_us, gyro FLU rad/s, accel FLU m/s^2, source topic)."""
    if px.has("sensor_combined"):
        t = px.topics["sensor_combined"]
        return (t["timestamp"].astype(np.int64), body_flu_of_frd(_vec(t, "gyro_rad", 3)),
                body_flu_of_frd(_vec(t, "accelerometer_m_s2", 3)), "sensor_combined")
    if px.has("vehicle_imu"):
        t = px.topics["vehicle_imu"]
        ts = t.get("timestamp_sample", t["timestamp"]).astype(np.int64)
        da_dt = np.maximum(t["delta_angle_dt"].astype(np.float64), 1.0)[:, None] * 1e-6
        dv_dt = np.maximum(t["delta_velocity_dt"].astype(np.float64), 1.0)[:, None] * 1e-6
        return (ts, body_flu_of_frd(_vec(t, "delta_angle", 3) / da_dt),
                body_flu_of_frd(_vec(t, "delta_velocity", 3) / dv_dt), "vehicle_imu")
    return None


def _flow_topic(px: Px4Log) -> str | None:
    """The flow topic to import: of those logged, the one at the highest rate
    (vehicle_optical_flow, already in the body frame, on a tie)."""
    have = [n for n in ("vehicle_optical_flow", "sensor_optical_flow", "optical_flow") if px.has(n)]
    if not have:
        return None
    return max(have, key=lambda n: (round(px.rate_hz(n), 1), n == "vehicle_optical_flow"))


def _flow(px: Px4Log, name: str, f_px: float):
    """(t_us, flow_px (n, 2) over dt, dt s (n,), quality 0..255 (n,), delta_angle FLU (n, 3) or None, notes)."""
    t = px.topics[name]
    notes = []
    if name == "optical_flow":                               # pre-v1.13: the driver rotated it (body frame)
        pf = np.stack([t["pixel_flow_x_integral"], t["pixel_flow_y_integral"]], -1).astype(np.float64)
        span = t["integration_timespan"].astype(np.float64)
        da = np.stack([t["gyro_x_rate_integral"], t["gyro_y_rate_integral"], t["gyro_z_rate_integral"]], -1)
        ts = t["timestamp"].astype(np.int64)
        has_da = np.ones(len(ts), bool)
    else:
        pf = _vec(t, "pixel_flow", 2)
        span = t["integration_timespan_us"].astype(np.float64)
        da = _vec(t, "delta_angle", 3)
        ts = t.get("timestamp_sample", t["timestamp"]).astype(np.int64)
        has_da = t["delta_angle_available"].astype(bool) if "delta_angle_available" in t else np.isfinite(da[:, 0])
        if name == "sensor_optical_flow":
            rot = int(px.params.get("SENS_FLOW_ROT", 0))
            if rot not in FLOW_ROT_YAW_DEG:
                raise LogError(f"{px.path}: parameter SENS_FLOW_ROT = {rot} is not a flow rotation PX4 defines "
                               f"(0..7: yaw 0, 45, ..., 315 deg)")
            scale = float(px.params.get("SENS_FLOW_SCALE", 1.0))
            pf = rotate_sens_flow(pf, rot, scale)
            if rot or scale != 1.0:
                notes.append(f"sensor_optical_flow rotated by SENS_FLOW_ROT = {rot} (yaw {FLOW_ROT_YAW_DEG[rot]:g} deg) "
                             f"and scaled by SENS_FLOW_SCALE = {scale:g}, as PX4's VehicleOpticalFlow does")
            da3 = np.column_stack([rotate_sens_flow(da[:, :2], rot), da[:, 2]])
            da = da3
    quality = t["quality"].astype(np.float64)
    dt = span * 1e-6
    invalid = (quality == 0) | (span <= 0) | ~np.all(np.isfinite(pf), axis=1)
    flow_px = np.where(invalid[:, None], 0.0, flow_px_of_pixel_flow(np.nan_to_num(pf), f_px))
    dt = np.where(invalid, 0.0, dt)
    quality = np.where(invalid, 0.0, quality)
    da_flu = np.where(has_da[:, None], body_flu_of_frd(np.nan_to_num(da)), np.nan)
    return ts, flow_px, dt, quality, (da_flu if has_da.any() else None), notes


def _range(px: Px4Log):
    """(t_us, distance m, valid) of the downward distance sensor (the first instance facing down)."""
    for name in _instances(px, "distance_sensor"):
        t = px.topics[name]
        down = t["orientation"].astype(int) == DOWNWARD_FACING
        if not down.any():
            continue
        d = t["current_distance"].astype(np.float64)[down]
        q = t["signal_quality"].astype(np.int64)[down] if "signal_quality" in t else np.full(int(down.sum()), -1)
        lo = t["min_distance"].astype(np.float64)[down]
        hi = t["max_distance"].astype(np.float64)[down]
        valid = (q != 0) & (d >= lo) & (d <= hi) & np.isfinite(d)
        return t["timestamp"].astype(np.int64)[down], np.nan_to_num(d), valid, name
    return None


def _unwrap_resets(t: dict[str, np.ndarray], field: str, counter: str, delta: str, n: int) -> np.ndarray:
    """A vehicle_local_position state with its resets removed: at each change of
    `counter` the estimator moved the state by `delta` (msg/VehicleLocalPosition.msg);
    the sum of the deltas so far is taken back off."""
    x = np.stack([t[f] for f in field], -1).astype(np.float64) if isinstance(field, tuple) else t[field].astype(np.float64)
    if counter not in t:
        return x
    c = t[counter].astype(np.int64)
    d = (np.stack([t[f"{delta}[{i}]"] for i in range(n)], -1) if n > 1 else t[delta]).astype(np.float64)
    jump = np.concatenate([[False], np.diff(c) != 0])
    cum = np.cumsum(np.where(jump[:, None] if n > 1 else jump, d, 0.0), axis=0)
    return x - cum


def _attitude_at(px: Px4Log, topic: str, lt: np.ndarray) -> np.ndarray:
    """quat_wxyz (FLU -> ENU) of `topic`'s q at or before each time lt (us); identity without it."""
    if not px.has(topic):
        return np.tile([1.0, 0.0, 0.0, 0.0], (len(lt), 1))
    ta = px.topics[topic]
    qa = quat_wxyz_enu_flu(_vec(ta, "q", 4))
    return qa[np.clip(np.searchsorted(ta["timestamp"].astype(np.int64), lt, side="right") - 1, 0, len(qa) - 1)]


EARTH_RADIUS_M = 6_371_000.0


def _reference(px: Px4Log):
    """The log's best reference for replay to score against, of those logged: motion
    capture (vehicle_visual_odometry), else GNSS (vehicle_gps_position or sensor_gps),
    else PX4's own estimate (vehicle_local_position, its resets unwrapped, with
    vehicle_attitude).  (t_us, pos ENU (n, 3), vel ENU (n, 3), quat_wxyz FLU -> ENU
    (n, 4), its name in words, its topic), or None."""
    if px.has("vehicle_visual_odometry"):
        t = px.topics["vehicle_visual_odometry"]
        lt = t.get("timestamp_sample", t["timestamp"]).astype(np.int64)
        pos = _vec(t, "position", 3) if "position[0]" in t else np.stack([t["x"], t["y"], t["z"]], -1).astype(np.float64)
        vel = _vec(t, "velocity", 3) if "velocity[0]" in t else np.stack([t["vx"], t["vy"], t["vz"]], -1).astype(np.float64)
        q_ned = _vec(t, "q", 4)
        if "velocity_frame" in t and (t["velocity_frame"] == 3).any():    # VELOCITY_FRAME_BODY_FRD: to the world
            from estimators import frames
            R = np.asarray([np.asarray(frames.quat_wxyz_to_rotmat(np.asarray(qq, np.float32)), np.float64) for qq in q_ned])
            body = (t["velocity_frame"] == 3)[:, None]
            vel = np.where(body, np.einsum("kij,kj->ki", R, vel), vel)
        return (lt, world_enu_of_ned(pos), world_enu_of_ned(np.nan_to_num(vel)), quat_wxyz_enu_flu(q_ned),
                "motion capture (vehicle_visual_odometry)", "vehicle_visual_odometry")
    for name in ("vehicle_gps_position", "sensor_gps"):
        if not px.has(name):
            continue
        t = px.topics[name]
        fix = t["fix_type"].astype(int) >= 3 if "fix_type" in t else np.ones(len(t["timestamp"]), bool)
        if not fix.any():
            continue
        if "latitude_deg" in t:
            lat, lon, alt = t["latitude_deg"].astype(np.float64), t["longitude_deg"].astype(np.float64), \
                t["altitude_msl_m"].astype(np.float64)
        else:                                         # before v1.14: 1e-7 deg and mm
            lat, lon, alt = t["lat"] * 1e-7, t["lon"] * 1e-7, t["alt"] * 1e-3
        lat, lon, alt = lat[fix], lon[fix], alt[fix]
        lt = t["timestamp"].astype(np.int64)[fix]
        lat0 = math.radians(lat[0])
        east = np.radians(lon - lon[0]) * EARTH_RADIUS_M * math.cos(lat0)
        north = np.radians(lat - lat[0]) * EARTH_RADIUS_M
        vel = np.stack([t["vel_e_m_s"][fix], t["vel_n_m_s"][fix], -t["vel_d_m_s"][fix]], -1).astype(np.float64)
        return (lt, np.stack([east, north, alt - alt[0]], -1), vel, _attitude_at(px, "vehicle_attitude", lt),
                f"GNSS ({name}, local tangent plane at its first fix)", name)
    if px.has("vehicle_local_position"):
        t = px.topics["vehicle_local_position"]
        pos = np.stack([t["x"], t["y"], t["z"]], -1).astype(np.float64)
        pos[:, :2] = _unwrap_resets(t, ("x", "y"), "xy_reset_counter", "delta_xy", 2)
        pos[:, 2] = _unwrap_resets(t, "z", "z_reset_counter", "delta_z", 1)
        vel = np.stack([t["vx"], t["vy"], t["vz"]], -1).astype(np.float64)
        vel[:, :2] = _unwrap_resets(t, ("vx", "vy"), "vxy_reset_counter", "delta_vxy", 2)
        lt = t["timestamp"].astype(np.int64)
        p_enu = world_enu_of_ned(pos)
        if "dist_bottom" in t:     # the height above the ground where EKF2 had one (range-aided), as the harness's h
            okb = t["dist_bottom_valid"].astype(bool) if "dist_bottom_valid" in t else np.ones(len(lt), bool)
            p_enu[:, 2] = np.where(okb, t["dist_bottom"].astype(np.float64), p_enu[:, 2])
        name = "PX4's estimate (vehicle_local_position" + (", vehicle_attitude)" if px.has("vehicle_attitude") else ")")
        return lt, p_enu, world_enu_of_ned(vel), _attitude_at(px, "vehicle_attitude", lt), name, "vehicle_local_position"
    return None


def ekf2_flow(t: dict[str, np.ndarray]):
    """estimator_optical_flow_vel's samples in the sensor's sign and the harness's
    frames: EKF2 stores the flow and gyro with the sign reversed (EKF2::UpdateFlowSample:
    flow_rate = -pixel_flow / dt, gyro_rate = -delta_angle / dt), so they are negated
    back: (flow_rate (n, 2) rad/s about body x, y FRD, PX4's pixel_flow sign; gyro_rate
    (n, 3) rad/s body FLU; vel_body (n, 2) m/s body FLU).  v1.13's *_integral fields
    are integrals without their interval: not read.  Needs flow_rate_uncompensated,
    gyro_rate and vel_body (v1.14 on)."""
    fr = -_vec(t, "flow_rate_uncompensated", 2)
    gr = body_flu_of_frd(-_vec(t, "gyro_rate", 3))
    vb = _vec(t, "vel_body", 2) * np.array([1.0, -1.0])
    return fr, gr, vb


def rates_problem(px: Px4Log) -> str | None:
    """Why the log is too sparse to replay (one clause per topic), or None."""
    imu = _imu(px)
    out = []
    checks = [("imu", imu[3] if imu else None), ("flow", _flow_topic(px)),
              ("range", (_range(px) or (None, None, None, None))[3])]
    for kind, name in checks:
        if name is None:
            continue
        r = px.rate_hz(name)
        if r < MIN_RATE_HZ[kind]:
            base = name.split(".")[0]
            out.append(f"{name} logged at {r:.3g} Hz (replay needs >= {MIN_RATE_HZ[kind]:g} Hz; PX4 records it at "
                       f"full rate with SDLOG_PROFILE {FULL_RATE_PROFILE.get(base, '?')})")
    return "; ".join(out) or None


# ------------------------------------------------------------------ the contract's streams (ULog and DataFlash imports)

def imu_stream(t_us, gyro_flu, accel_flu) -> list:
    return [(int(t), 1, "/imu", {"gyro": g.tolist(), "accel": a.tolist()}) for t, g, a in zip(t_us, gyro_flu, accel_flu)]


def range_stream(t_us, dist_m, valid) -> list:
    return [(int(t), 0, "/range", {"distance": float(d), "valid": bool(v)}) for t, d, v in zip(t_us, dist_m, valid)]


def flow_stream(t_us, flow_px, dt_s, quality) -> list:
    return [(int(t), 0, "/flow", {"dt": float(dt), "flow_px": [float(p[0]), float(p[1])], "quality": float(q)})
            for t, p, dt, q in zip(t_us, flow_px, dt_s, quality)]


def pose_stream(prefix: str, t_us, pos_enu, vel_enu, quat_wxyz) -> list:
    """{prefix}/pose and {prefix}/velocity ("/reference" or "/truth"), world ENU."""
    from harness.experiment import flightlog
    return ([(int(a), 2, f"{prefix}/pose", flightlog.pose_msg(int(a) * 1000, p, q)) for a, p, q in zip(t_us, pos_enu, quat_wxyz)]
            + [(int(a), 2, f"{prefix}/velocity", {"v": v.tolist()}) for a, v in zip(t_us, vel_enu)])


def camera_record(f_px: float, offset_flu) -> dict[str, str]:
    """The contract's `camera` record for a flow given in rad: the default camera's
    size with focal length f_px (any gives the same velocity) at offset_flu (m)."""
    c = _default_camera()
    c["fx"] = c["fy"] = float(f_px)
    c["offset_xyz"] = [float(v) for v in offset_flu]
    return {k: json.dumps(v) for k, v in c.items()}


def write_contract(out: Path, streams: list, metadata: dict[str, dict[str, str]]) -> dict[str, int]:
    """An MCAP of the replay contract at `out` (through a temporary name): streams of
    (t_us, order at one time, topic, message), written in time order (at one time
    the sensors, /imu, then the rest, as a recording has them), and metadata records.
    Returns the messages per topic."""
    from harness.experiment import flightlog
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp")
    w = flightlog.Writer(tmp)
    counts: dict[str, int] = {}
    for t_us, _, topic, msg in sorted(streams, key=lambda s: (s[0], s[1])):
        w.write(topic, int(t_us) * 1000, msg)
        counts[topic] = counts.get(topic, 0) + 1
    for name, rec in metadata.items():
        w.metadata(name, rec)
    w.close()
    tmp.replace(out)
    return counts


def to_mcap(path: Path, out: Path, allow_sparse: bool = False, f_px: float | None = None) -> dict[str, Any]:
    """Write the ULog at `path` as an MCAP of the replay contract at `out`.
    Returns {"topics": {contract topic: (messages, source topic)}, "notes": [...]}.
    LogError (one line) on a log that cannot be imported: damaged, a required
    topic missing (naming those found), an unknown SENS_FLOW_ROT, a flow
    without gyro and no IMU, or (unless allow_sparse) too sparse to replay."""
    px = read(path)
    found = ", ".join(sorted(k for k in px.topics if px.has(k))) or "none"
    imu = _imu(px)
    flow_name = _flow_topic(px)
    rng = _range(px)
    if flow_name is None:
        raise LogError(f"{path}: no flow topic (sensor_optical_flow, vehicle_optical_flow or optical_flow); "
                       f"topics found: {found}")
    if rng is None:
        raise LogError(f"{path}: no downward distance sensor (distance_sensor with orientation {DOWNWARD_FACING}); "
                       f"topics found: {found}")
    meta = {k[len(INFO_PREFIX):]: v for k, v in px.info.items() if k.startswith(INFO_PREFIX)}
    cam = {k: json.loads(v) for k, v in json.loads(meta["camera"]).items()} if "camera" in meta else None
    if f_px is None:
        f_px = float(cam["fx"]) if cam else _default_camera()["fx"]
    ft, fpx, fdt, fq, fda, notes = _flow(px, flow_name, f_px)
    if imu is None:
        why = "its flow has no gyro (delta_angle_available false)" if fda is None else \
            "replay needs the vehicle's IMU for the estimator"
        raise LogError(f"{path}: no IMU topic (sensor_combined or vehicle_imu); {why}; topics found: {found}")
    sparse = rates_problem(px)
    if sparse and not allow_sparse:
        what = [n for n in ("vehicle_local_position", "vehicle_attitude") if px.has(n)]
        still = (f"; still shown with --allow-sparse: PX4's own estimate ({', '.join(f'{n} at {px.rate_hz(n):.3g} Hz' for n in what)}) "
                 "for viewing, not for replay") if what else ""
        raise LogError(f"{path}: too sparse to replay: {sparse}{still}")
    it, gyro, acc, imu_src = imu
    rt, rd, rv, rng_src = rng
    streams = imu_stream(it, gyro, acc) + range_stream(rt, rd, rv) + flow_stream(ft, fpx, fdt, fq)
    srcs = {"/imu": imu_src, "/range": rng_src, "/flow": flow_name}
    if px.has("vehicle_magnetometer"):
        t = px.topics["vehicle_magnetometer"]
        m = body_flu_of_frd(_vec(t, "magnetometer_ga", 3))
        streams += [(int(a), 0, "/mag", {"field": b.tolist()}) for a, b in zip(t["timestamp"].astype(np.int64), m)]
        srcs["/mag"] = "vehicle_magnetometer"
    if px.has("vehicle_air_data"):
        t = px.topics["vehicle_air_data"]
        alt = t["baro_alt_meter"].astype(np.float64)
        zero = float(alt[0])
        streams += [(int(a), 0, "/baro", {"altitude": float(b - zero)}) for a, b in zip(t["timestamp"].astype(np.int64), alt)]
        srcs["/baro"] = "vehicle_air_data"
        notes.append(f"/baro: vehicle_air_data.baro_alt_meter less {zero:.3f} m (its first sample: the take-off point)")
    reference = None
    ref = _reference(px)
    if ref is not None:
        lt, p_enu, v_enu, q, reference, src = ref
        streams += pose_stream("/reference", lt, p_enu, v_enu, q)
        srcs["/reference/pose"] = srcs["/reference/velocity"] = src
    if px.has("estimator_optical_flow_vel") and "flow_rate_uncompensated[0]" not in px.topics["estimator_optical_flow_vel"]:
        notes.append("estimator_optical_flow_vel: a pre-v1.14 layout (integrals without their interval), not read")
    elif px.has("estimator_optical_flow_vel"):         # EKF2's flow samples, its sign taken back (ekf2_flow)
        t = px.topics["estimator_optical_flow_vel"]
        ok = np.all(np.isfinite(np.column_stack(ekf2_flow(t))), axis=1)
        for a, fr, gr, vb in zip(t["timestamp"].astype(np.int64)[ok], *(x[ok] for x in ekf2_flow(t))):
            streams.append((int(a), 2, "/reference/flow", {"flow_rate": fr.tolist(), "gyro_rate": gr.tolist(),
                                                           "vel_body": vb.tolist()}))
        srcs["/reference/flow"] = "estimator_optical_flow_vel"
    if px.has("vehicle_local_position_groundtruth"):      # PX4 SITL's truth (and a harness export's)
        t = px.topics["vehicle_local_position_groundtruth"]
        lt = t["timestamp"].astype(np.int64)
        streams += pose_stream("/truth", lt, world_enu_of_ned(np.stack([t["x"], t["y"], t["z"]], -1).astype(np.float64)),
                               world_enu_of_ned(np.stack([t["vx"], t["vy"], t["vz"]], -1).astype(np.float64)),
                               _attitude_at(px, "vehicle_attitude_groundtruth", lt))
        srcs["/truth/pose"] = srcs["/truth/velocity"] = "vehicle_local_position_groundtruth"
    records = {name: json.loads(rec) for name, rec in meta.items()}
    if "camera" not in records:
        off = body_flu_of_frd([float(px.params.get(f"EKF2_OF_POS_{a}", 0.0)) for a in "XYZ"])
        records["camera"] = camera_record(f_px, off)
        notes.append(f"camera: focal length {f_px:g} px assumed (the flow is in rad; any focal length gives the same "
                     f"velocity), offset from EKF2_OF_POS_X/Y/Z {off.tolist()} m body FLU")
    records["px4"] = {"source": str(path), "reference": reference or "none", "topics": json.dumps(srcs),
                      "sys_name": str(px.info.get("sys_name", "")), "ver_sw": str(px.info.get("ver_sw", "")),
                      "sparse": sparse or ""}
    counts = write_contract(out, streams, records)
    if sparse:
        notes.append(f"imported although too sparse to replay: {sparse}")
    return {"topics": {k: (n, srcs.get(k, "")) for k, n in counts.items()}, "notes": notes, "reference": reference}


def _default_camera() -> dict[str, Any]:
    """The default scenario's flow camera as the contract's `camera` record (values, not JSON text)."""
    from harness import scenario
    from harness.engine import params
    sc = scenario.load(scenario.SCENARIO_DIR / "hover.toml", []).spec
    H, W = params.image_shape(sc)
    f = float(params.focal_px(sc))
    return {"width": W, "height": H, "fx": f, "fy": f, "cx": (W - 1) / 2.0, "cy": (H - 1) / 2.0,
            "offset_xyz": [0.0, 0.0, 0.0]}


# ------------------------------------------------------------------ export: a harness recording -> ULog

_F3 = lambda n: ("float", 3, n)
_F2 = lambda n: ("float", 2, n)
_F = lambda n: ("float", 0, n)
FORMATS: dict[str, list[tuple[str, int, str]]] = {
    # field lists of PX4's messages (msg/*.msg), those the importer reads and a few that tools show
    "sensor_combined": [_F3("gyro_rad"), ("uint32_t", 0, "gyro_integral_dt"), ("int32_t", 0, "accelerometer_timestamp_relative"),
                        _F3("accelerometer_m_s2"), ("uint32_t", 0, "accelerometer_integral_dt")],
    "sensor_optical_flow": [("uint64_t", 0, "timestamp_sample"), ("uint32_t", 0, "device_id"), _F2("pixel_flow"),
                            _F3("delta_angle"), ("bool", 0, "delta_angle_available"), _F("distance_m"),
                            ("bool", 0, "distance_available"), ("uint32_t", 0, "integration_timespan_us"),
                            ("uint8_t", 0, "quality"), ("uint32_t", 0, "error_count"), _F("max_flow_rate"),
                            _F("min_ground_distance"), _F("max_ground_distance"), ("uint8_t", 0, "mode")],
    "distance_sensor": [("uint32_t", 0, "device_id"), _F("min_distance"), _F("max_distance"), _F("current_distance"),
                        _F("variance"), ("int8_t", 0, "signal_quality"), ("uint8_t", 0, "type"), _F("h_fov"),
                        _F("v_fov"), ("uint8_t", 0, "orientation")],
    "vehicle_magnetometer": [("uint64_t", 0, "timestamp_sample"), ("uint32_t", 0, "device_id"), _F3("magnetometer_ga")],
    "vehicle_air_data": [("uint64_t", 0, "timestamp_sample"), ("uint32_t", 0, "baro_device_id"), _F("baro_alt_meter"),
                         _F("baro_temp_celcius"), _F("baro_pressure_pa"), _F("rho")],
    "vehicle_attitude": [("uint64_t", 0, "timestamp_sample"), ("float", 4, "q"), ("float", 4, "delta_q_reset"),
                         ("uint8_t", 0, "quat_reset_counter")],
    "vehicle_local_position": [("uint64_t", 0, "timestamp_sample"), ("bool", 0, "xy_valid"), ("bool", 0, "z_valid"),
                               ("bool", 0, "v_xy_valid"), ("bool", 0, "v_z_valid"), _F("x"), _F("y"), _F("z"),
                               _F2("delta_xy"), ("uint8_t", 0, "xy_reset_counter"), _F("delta_z"),
                               ("uint8_t", 0, "z_reset_counter"), _F("vx"), _F("vy"), _F("vz"), _F2("delta_vxy"),
                               ("uint8_t", 0, "vxy_reset_counter"), _F("dist_bottom"), ("bool", 0, "dist_bottom_valid")],
}
FORMATS["estimator_optical_flow_vel"] = [("uint64_t", 0, "timestamp_sample"), _F2("vel_body"), _F2("vel_ne"),
                                         _F2("vel_body_filtered"), _F2("vel_ne_filtered"),
                                         _F2("flow_rate_uncompensated"), _F2("flow_rate_compensated"), _F3("gyro_rate"),
                                         _F3("gyro_bias"), _F3("ref_gyro")]
FORMATS["vehicle_visual_odometry"] = [("uint64_t", 0, "timestamp_sample"), ("uint8_t", 0, "pose_frame"), _F3("position"),
                                      ("float", 4, "q"), ("uint8_t", 0, "velocity_frame"), _F3("velocity")]
FORMATS["vehicle_gps_position"] = [("uint64_t", 0, "timestamp_sample"), ("double", 0, "latitude_deg"),
                                   ("double", 0, "longitude_deg"), ("double", 0, "altitude_msl_m"), _F("vel_n_m_s"),
                                   _F("vel_e_m_s"), _F("vel_d_m_s"), ("uint8_t", 0, "fix_type")]
FORMATS["vehicle_optical_flow"] = [f for f in FORMATS["sensor_optical_flow"]
                                   if f[2] not in ("delta_angle_available", "distance_available", "error_count", "mode")]
FORMATS["vehicle_attitude_groundtruth"] = FORMATS["vehicle_attitude"]
FORMATS["vehicle_local_position_groundtruth"] = FORMATS["vehicle_local_position"]


def write_ulog(path: Path, topics: list[tuple[str, dict[str, np.ndarray]]], params: dict[str, int | float],
               info: dict[str, str], start_us: int = 0) -> None:
    """A ULog at `path` with pyulog's writer (ULog.write_ulog): `topics` a list of
    (PX4 message name in FORMATS, {field: (n,) or (n, size) values, 'timestamp': (n,) us}),
    parameters (int or float) and string info messages."""
    from pyulog import ULog
    ul = ULog(None)
    ul._file_version = 1
    ul._start_timestamp = int(start_us)
    for msg_id, (name, data) in enumerate(topics):
        fields = [("uint64_t", 0, "timestamp")] + FORMATS[name]
        fmt = object.__new__(ULog.MessageFormat)
        fmt.name, fmt.fields = name, fields
        ul._message_formats[name] = fmt
        d = object.__new__(ULog.Data)
        d.multi_id, d.msg_id, d.name, d.timestamp_idx = 0, msg_id, name, 0
        d.field_data, d.data = [], {}
        n = len(data["timestamp"])
        for typ, size, fname in fields:
            np_t = ULog._UNPACK_TYPES[typ][2]
            v = np.asarray(data.get(fname, np.zeros((n, size) if size else n)))
            for i, flat in ([(None, fname)] if not size else [(i, f"{fname}[{i}]") for i in range(size)]):
                d.field_data.append(ULog._FieldData(flat, typ))
                col = v if i is None else v[:, i]
                d.data[flat] = col.astype(np.int8) if typ == "bool" else col.astype(np_t)
        ul._data_list.append(d)
    ul._initial_parameters = dict(params)
    ul._msg_info_dict = dict(info)
    ul._msg_info_dict_types = {k: f"char[{len(v.encode())}]" for k, v in info.items()}
    tmp = Path(path).with_name(Path(path).name + ".tmp")
    ul.write_ulog(str(tmp))
    tmp.replace(path)


def from_mcap(path: Path, out: Path) -> dict[str, int]:
    """A harness recording (or any log of the replay contract) as a PX4 ULog at
    `out`, in PX4's topics and conventions: the sensors as sensor_combined,
    sensor_optical_flow (SENS_FLOW_ROT 0, the flow sensor's gyro integrated
    from /imu), distance_sensor (downward), vehicle_magnetometer and
    vehicle_air_data; the closed loop's estimate as vehicle_attitude and
    vehicle_local_position; the truth as PX4 SITL's *_groundtruth topics.
    The recording's metadata records travel as info messages
    (harness_meta_<name>), so an import gives back the same camera and scenario.
    Returns the samples written per ULog topic."""
    from harness.experiment import flightlog
    from estimators import frames
    topics_in = flightlog.INPUT_TOPICS + ("/estimate/velocity", "/estimate/position", "/estimate/altitude",
                                          "/estimate/attitude")
    log = flightlog.read(path, topics_in)
    for t in ("/imu", "/range", "/flow"):
        if t not in log.times:
            raise LogError(f"{path}: {t} missing: a ULog export needs /imu, /range and /flow")
    cam = flightlog.camera_metadata(log)
    f_px = float(cam["fx"])
    us = lambda t_ns: (np.asarray(t_ns, np.int64) // 1000).astype(np.uint64)
    arr = lambda topic, key, n=None: np.asarray([m[key] for m in log.messages[topic]], np.float64).reshape(
        len(log.messages[topic]), *(() if n is None else (n,)))
    out_topics = []
    ti = log.times["/imu"]
    gyro_frd = body_flu_of_frd(arr("/imu", "gyro", 3))
    dt_us = np.diff(ti, prepend=ti[0] - (ti[1] - ti[0] if len(ti) > 1 else 2_000_000)) // 1000
    out_topics.append(("sensor_combined", {"timestamp": us(ti), "gyro_rad": gyro_frd, "gyro_integral_dt": dt_us,
                                           "accelerometer_m_s2": body_flu_of_frd(arr("/imu", "accel", 3)),
                                           "accelerometer_integral_dt": dt_us}))
    tf = log.times["/flow"]
    fmsgs = log.messages["/flow"]
    invalid = np.asarray([flightlog.is_invalid_flow(m) for m in fmsgs])
    q = arr("/flow", "quality")
    dt = arr("/flow", "dt")
    # the flow sensor's gyro: /imu's rate integrated over each flow interval (sample k covers k-1 -> k)
    cum = np.concatenate([[np.zeros(3)], np.cumsum(gyro_frd[1:] * (np.diff(ti) / 1e9)[:, None], 0)])
    at = lambda t: np.stack([np.interp(t, ti, cum[:, i]) for i in range(3)], -1)
    da = at(tf.astype(np.float64)) - at((tf - np.round(dt * 1e9).astype(np.int64)).astype(np.float64))
    rt, rd = log.times["/range"], arr("/range", "distance")
    rv = np.asarray([bool(m.get("valid", True)) for m in log.messages["/range"]])
    j = np.clip(np.searchsorted(rt, tf, side="right") - 1, 0, len(rt) - 1)
    sc_raw = log.metadata.get("scenario", {}).get("toml")
    lo, hi = _sonar_limits(sc_raw)
    out_topics.append(("sensor_optical_flow", {
        "timestamp": us(tf), "timestamp_sample": us(tf), "pixel_flow": pixel_flow_of_flow_px(arr("/flow", "flow_px", 2), f_px),
        "delta_angle": np.where(invalid[:, None], 0.0, da), "delta_angle_available": ~invalid,
        "distance_m": rd[j], "distance_available": rv[j],
        "integration_timespan_us": np.where(invalid, 0, np.round(dt * 1e6)).astype(np.int64),
        "quality": np.clip(np.floor(q + 0.5), 0, 255), "max_flow_rate": np.full(len(tf), np.nan),
        "min_ground_distance": np.full(len(tf), lo), "max_ground_distance": np.full(len(tf), hi)}))
    out_topics.append(("distance_sensor", {
        "timestamp": us(rt), "current_distance": rd, "min_distance": np.full(len(rt), lo), "max_distance": np.full(len(rt), hi),
        "signal_quality": np.where(rv, 100, 0), "orientation": np.full(len(rt), DOWNWARD_FACING), "type": np.ones(len(rt))}))
    if "/mag" in log.times:
        out_topics.append(("vehicle_magnetometer", {"timestamp": us(log.times["/mag"]), "timestamp_sample": us(log.times["/mag"]),
                                                    "magnetometer_ga": body_flu_of_frd(arr("/mag", "field", 3))}))
    if "/baro" in log.times:
        out_topics.append(("vehicle_air_data", {"timestamp": us(log.times["/baro"]), "timestamp_sample": us(log.times["/baro"]),
                                                "baro_alt_meter": arr("/baro", "altitude")}))
    if "/estimate/attitude" in log.times:
        te = log.times["/estimate/attitude"]
        q_enu = np.asarray([np.asarray(frames.euler_to_quat_wxyz(np.asarray(r, np.float32)), np.float64)
                            for r in arr("/estimate/attitude", "rpy", 3)])
        out_topics.append(("vehicle_attitude", {"timestamp": us(te), "timestamp_sample": us(te), "q": quat_wxyz_ned_frd(q_enu)}))
        if all(t in log.times for t in ("/estimate/position", "/estimate/velocity", "/estimate/altitude")):
            p = np.column_stack([arr("/estimate/position", "p", 2), arr("/estimate/altitude", "h")])
            v = np.column_stack([arr("/estimate/velocity", "v", 2), arr("/estimate/altitude", "hdot")])
            pn, vn = world_ned_of_enu(p), world_ned_of_enu(v)
            ok = np.ones(len(te), bool)
            out_topics.append(("vehicle_local_position", {
                "timestamp": us(te), "timestamp_sample": us(te), "xy_valid": ok, "z_valid": ok, "v_xy_valid": ok,
                "v_z_valid": ok, "x": pn[:, 0], "y": pn[:, 1], "z": pn[:, 2], "vx": vn[:, 0], "vy": vn[:, 1], "vz": vn[:, 2],
                "dist_bottom": p[:, 2], "dist_bottom_valid": ok}))
    if "/truth/pose" in log.times:
        tt = log.times["/truth/pose"]
        pos = np.asarray([[m["pose"]["position"][k] for k in "xyz"] for m in log.messages["/truth/pose"]])
        qt = np.stack([flightlog.quat_wxyz_of_pose(m) for m in log.messages["/truth/pose"]])
        out_topics.append(("vehicle_attitude_groundtruth", {"timestamp": us(tt), "timestamp_sample": us(tt),
                                                            "q": quat_wxyz_ned_frd(qt)}))
        vel = np.zeros_like(pos)
        if "/truth/velocity" in log.times and len(log.times["/truth/velocity"]) == len(tt):
            vel = arr("/truth/velocity", "v", 3)
        pn, vn = world_ned_of_enu(pos), world_ned_of_enu(vel)
        ok = np.ones(len(tt), bool)
        out_topics.append(("vehicle_local_position_groundtruth", {
            "timestamp": us(tt), "timestamp_sample": us(tt), "xy_valid": ok, "z_valid": ok, "v_xy_valid": ok,
            "v_z_valid": ok, "x": pn[:, 0], "y": pn[:, 1], "z": pn[:, 2], "vx": vn[:, 0], "vy": vn[:, 1], "vz": vn[:, 2]}))
    info = {"sys_name": "hover-harness", "ver_sw": "harness export", "sys_toolchain": "pyulog"}
    info.update({INFO_PREFIX + name: json.dumps(rec) for name, rec in log.metadata.items()})
    off = body_flu_of_frd(cam["offset_xyz"])
    params = {"SENS_FLOW_ROT": 0, "SENS_FLOW_SCALE": 1.0, "SDLOG_PROFILE": (1 << 1) | (1 << 11),
              "EKF2_OF_POS_X": float(off[0]), "EKF2_OF_POS_Y": float(off[1]), "EKF2_OF_POS_Z": float(off[2])}
    write_ulog(out, out_topics, params, info, start_us=int(ti[0] // 1000))
    return {name: len(d["timestamp"]) for name, d in out_topics}


def _sonar_limits(scenario_toml: str | None) -> tuple[float, float]:
    """The downward range sensor's driver limits (m): the recording's scenario's, else the default's."""
    import tomllib

    from harness import scenario
    try:
        sc = (scenario.load_tree(tomllib.loads(scenario_toml), "(recording)", []).spec if scenario_toml
              else scenario.load(scenario.SCENARIO_DIR / "hover.toml", []).spec)
    except (scenario.ScenarioError, tomllib.TOMLDecodeError):   # one that no longer loads: the default's limits
        sc = scenario.load(scenario.SCENARIO_DIR / "hover.toml", []).spec
    return float(sc.sonar.min_range_m), float(sc.sonar.max_range_m)
