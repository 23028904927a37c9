"""ArduPilot DataFlash logs (.bin) onto the replay contract (docs/flight-logs.md, "ArduPilot DataFlash").

    to_mcap(bin, out)      an ArduPilot .bin as a replayable MCAP (`harness import LOG.bin`)

Read with pymavlink's DFReader.  ArduPilot's frames are PX4's (body FRD,
earth NED) and so are the conversions (harness.experiment.ulog, the one place):

* **IMU** (instance 0): `GyrX..Z` rad/s, `AccX..Z` m/s^2 FRD (at rest level
  [0, 0, -g]).
* **OF**: `flowX`, `flowY` rad/s and `bodyX`, `bodyY` (the sensor's gyro),
  "a RH rotation about a sensor axis produces a positive rate"
  (AP_OpticalFlow), logged after the backend applied FLOW_ORIENT_YAW (body
  frame); one message per flow sample, so its interval is the time since
  the previous one.  `Qual` 0..255; 0 is the contract's "no flow measured".
* **RFND** with `Orient` 25 (ROTATION_PITCH_270, downward): `Dist` m, valid
  when `Stat` is 4 (RangeFinder::Status::Good).
* **MAG** (milligauss, FRD), **BARO** `Alt` (m, relative to the ground
  calibration).
* The reference: EKF3's **XKF1** (core 0: `PN PE PD`, `VN VE VD`), else EKF2's
  **NKF1**, with **ATT** (`Roll Pitch Yaw`, deg).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from harness.errors import LogError
from harness.experiment import ulog

DOWNWARD = 25                 # Rotation::ROTATION_PITCH_270
RANGE_GOOD = 4                # RangeFinder::Status::Good
FULL_RATE_HINT = {"OF": "ArduPilot logs OF at the sensor's rate when LOG_BITMASK selects optical flow",
                  "RFND": "ArduPilot logs RFND at the sensor's rate when LOG_BITMASK selects it",
                  "IMU": "ArduPilot logs IMU at the loop rate when LOG_BITMASK selects IMU"}


def check_file(path: Path) -> bytes:
    """The file's bytes, its messages walked to the end by their FMT lengths: LogError
    names the byte offset of a message without the 0xA3 0x95 header, of an undeclared
    type, or one that runs past the end (a truncated log)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise LogError(f"{path}: cannot read ({e.strerror or e})") from None
    if len(data) < 3 or data[:2] != b"\xa3\x95":
        raise LogError(f"{path}: not a DataFlash log (no message header 0xA3 0x95 at byte 0)")
    lengths = {0x80: 89}
    off = 0
    while off < len(data):
        if off + 3 > len(data):
            raise LogError(f"{path}: truncated DataFlash log: a message header at byte {off} of {len(data)} is cut off")
        if data[off:off + 2] != b"\xa3\x95":
            raise LogError(f"{path}: corrupt DataFlash log: no message header at byte {off} of {len(data)}")
        kind = data[off + 2]
        if kind not in lengths:
            raise LogError(f"{path}: corrupt DataFlash log: message type {kind} at byte {off} has no FMT before it")
        n = lengths[kind]
        if off + n > len(data):
            raise LogError(f"{path}: truncated DataFlash log: the message at byte {off} ({n} bytes) runs past the end "
                           f"({len(data)} bytes)")
        if kind == 0x80:
            lengths[data[off + 3]] = data[off + 4]
        off += n
    return data


def read(path: Path) -> dict[str, dict[str, np.ndarray]]:
    """Every message type of the log as {type: {field: (n,) array}} (instance fields
    kept), after :func:`check_file`."""
    check_file(path)
    from pymavlink import DFReader
    rd = DFReader.DFReader_binary(str(path), zero_time_base=False)
    rows: dict[str, list[dict]] = {}
    while True:
        m = rd.recv_msg()
        if m is None:
            break
        t = m.get_type()
        if t in ("FMT", "FMTU", "UNIT", "MULT", "PARM", "MSG"):
            continue
        rows.setdefault(t, []).append(m.to_dict())
    out = {}
    for t, ms in rows.items():
        keys = [k for k in ms[0] if k != "mavpackettype"]
        out[t] = {k: np.asarray([r.get(k) for r in ms]) for k in keys}
    return out


def _rate_hz(t_us: np.ndarray) -> float:
    d = np.diff(np.asarray(t_us, np.float64))
    return 1e6 / float(np.median(d)) if len(d) and np.median(d) > 0 else 0.0


def to_mcap(path: Path, out: Path, allow_sparse: bool = False) -> dict[str, Any]:
    """Write the DataFlash log at `path` as an MCAP of the replay contract at `out`:
    {"topics": {topic: (messages, source)}, "notes", "reference"}; LogError (one
    line) when it cannot be imported (as harness.experiment.ulog.to_mcap)."""
    d = read(path)
    found = ", ".join(sorted(d)) or "none"
    if "OF" not in d:
        raise LogError(f"{path}: no optical-flow messages (OF); message types found: {found}")
    rf = d.get("RFND")
    down = None if rf is None else (rf["Orient"].astype(int) == DOWNWARD)
    if rf is None or not down.any():
        raise LogError(f"{path}: no downward rangefinder (RFND with Orient {DOWNWARD}); message types found: {found}")
    if "IMU" not in d:
        raise LogError(f"{path}: no IMU messages; OF's bodyX/Y are only the flow sensor's gyro, and replay needs the "
                       f"vehicle's IMU; message types found: {found}")
    imu = d["IMU"]
    sel = imu["I"].astype(int) == 0 if "I" in imu else np.ones(len(imu["TimeUS"]), bool)
    it = imu["TimeUS"].astype(np.int64)[sel]
    gyro = ulog.body_flu_of_frd(np.stack([imu[f"Gyr{a}"][sel] for a in "XYZ"], -1).astype(np.float64))
    acc = ulog.body_flu_of_frd(np.stack([imu[f"Acc{a}"][sel] for a in "XYZ"], -1).astype(np.float64))
    of = d["OF"]
    ft = of["TimeUS"].astype(np.int64)
    dt = np.diff(ft, prepend=ft[0] - (int(np.median(np.diff(ft))) if len(ft) > 1 else 0)) * 1e-6
    rate = np.stack([of["flowX"], of["flowY"]], -1).astype(np.float64)
    q = of["Qual"].astype(np.float64)
    f_px = float(ulog._default_camera()["fx"])
    invalid = (q == 0) | ~np.all(np.isfinite(rate), axis=1) | (dt <= 0)
    fpx = np.where(invalid[:, None], 0.0, ulog.flow_px_of_pixel_flow(np.nan_to_num(rate) * dt[:, None], f_px))
    rt = rf["TimeUS"].astype(np.int64)[down]
    dist = rf["Dist"].astype(np.float64)[down]
    valid = (rf["Stat"].astype(int)[down] == RANGE_GOOD) & np.isfinite(dist)
    sparse = []
    for name, t, need in (("IMU", it, ulog.MIN_RATE_HZ["imu"]), ("OF", ft, ulog.MIN_RATE_HZ["flow"]),
                          ("RFND", rt, ulog.MIN_RATE_HZ["range"])):
        r = _rate_hz(t)
        if r < need:
            sparse.append(f"{name} logged at {r:.3g} Hz (replay needs >= {need:g} Hz; {FULL_RATE_HINT[name]})")
    sparse = "; ".join(sparse) or None
    if sparse and not allow_sparse:
        raise LogError(f"{path}: too sparse to replay: {sparse}; still shown with --allow-sparse, for viewing")
    streams = (ulog.imu_stream(it, gyro, acc) + ulog.range_stream(rt, np.nan_to_num(dist), valid)
               + ulog.flow_stream(ft, fpx, np.where(invalid, 0.0, dt), np.where(invalid, 0.0, q)))
    srcs = {"/imu": "IMU[0]", "/range": "RFND (Orient 25)", "/flow": "OF"}
    notes = []
    if "MAG" in d:
        m = d["MAG"]
        sm = m["I"].astype(int) == 0 if "I" in m else np.ones(len(m["TimeUS"]), bool)
        field = ulog.body_flu_of_frd(np.stack([m[f"Mag{a}"][sm] for a in "XYZ"], -1).astype(np.float64) * 1e-3)
        streams += [(int(a), 0, "/mag", {"field": b.tolist()}) for a, b in zip(m["TimeUS"].astype(np.int64)[sm], field)]
        srcs["/mag"] = "MAG[0]"
    if "BARO" in d:
        b = d["BARO"]
        sb = b["I"].astype(int) == 0 if "I" in b else np.ones(len(b["TimeUS"]), bool)
        streams += [(int(a), 0, "/baro", {"altitude": float(v)}) for a, v in
                    zip(b["TimeUS"].astype(np.int64)[sb], b["Alt"].astype(np.float64)[sb])]
        srcs["/baro"] = "BARO[0]"
    reference = None
    for name in ("XKF1", "NKF1"):
        if name in d:
            k = d[name]
            sk = k["C"].astype(int) == 0 if "C" in k else np.ones(len(k["TimeUS"]), bool)
            lt = k["TimeUS"].astype(np.int64)[sk]
            pos = ulog.world_enu_of_ned(np.stack([k["PN"][sk], k["PE"][sk], k["PD"][sk]], -1).astype(np.float64))
            vel = ulog.world_enu_of_ned(np.stack([k["VN"][sk], k["VE"][sk], k["VD"][sk]], -1).astype(np.float64))
            rpy = np.radians(np.stack([k["Roll"][sk], k["Pitch"][sk], k["Yaw"][sk]], -1).astype(np.float64))
            streams += ulog.pose_stream("/reference", lt, pos, vel, ulog.quat_wxyz_enu_flu(_quat_wxyz_of_euler(rpy)))
            reference = f"ArduPilot's estimate ({'EKF3' if name == 'XKF1' else 'EKF2'} {name}, core 0)"
            srcs["/reference/pose"] = srcs["/reference/velocity"] = name
            break
    records = {"camera": ulog.camera_record(f_px, [0.0, 0.0, 0.0]),
               "px4": {"source": str(path), "reference": reference or "none", "topics": json.dumps(srcs),
                       "sys_name": "ArduPilot", "ver_sw": "", "sparse": sparse or ""}}
    notes.append(f"camera: focal length {f_px:g} px assumed (OF is in rad/s; any focal length gives the same velocity)")
    counts = ulog.write_contract(out, streams, records)
    if sparse:
        notes.append(f"imported although too sparse to replay: {sparse}")
    return {"topics": {k: (n, srcs.get(k, "")) for k, n in counts.items()}, "notes": notes, "reference": reference}


def _quat_wxyz_of_euler(rpy: np.ndarray) -> np.ndarray:
    """ZYX Euler (roll, pitch, yaw) rad (n, 3), FRD -> NED, as quat_wxyz (n, 4)."""
    cr, sr = np.cos(rpy[:, 0] / 2), np.sin(rpy[:, 0] / 2)
    cp, sp = np.cos(rpy[:, 1] / 2), np.sin(rpy[:, 1] / 2)
    cy, sy = np.cos(rpy[:, 2] / 2), np.sin(rpy[:, 2] / 2)
    return np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], -1)
