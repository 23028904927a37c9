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
    kept), after :func:`check_file`; the parameters (PARM, last value) under "PARM"
    as {name: value}."""
    check_file(path)
    from pymavlink import DFReader
    rd = DFReader.DFReader_binary(str(path), zero_time_base=False)
    rows: dict[str, list[dict]] = {}
    params: dict[str, float] = {}
    while True:
        m = rd.recv_msg()
        if m is None:
            break
        t = m.get_type()
        if t == "PARM":
            params[str(m.Name)] = float(m.Value)
            continue
        if t in ("FMT", "FMTU", "UNIT", "MULT", "MSG"):
            continue
        rows.setdefault(t, []).append(m.to_dict())
    out = {}
    for t, ms in rows.items():
        keys = [k for k in ms[0] if k != "mavpackettype"]
        out[t] = {k: np.asarray([r.get(k) for r in ms]) for k in keys}
    out["PARM"] = params
    return out


def _rate_hz(t_us: np.ndarray) -> float:
    d = np.diff(np.asarray(t_us, np.float64))
    return 1e6 / float(np.median(d)) if len(d) and np.median(d) > 0 else 0.0


def to_mcap(path: Path, out: Path, allow_sparse: bool = False) -> dict[str, Any]:
    """Write the DataFlash log at `path` as an MCAP of the replay contract at `out`:
    {"topics": {topic: (messages, source)}, "notes", "reference"}; LogError (one
    line) when it cannot be imported (as harness.experiment.ulog.to_mcap)."""
    d = read(path)
    params = d.pop("PARM")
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
    f_px = float(params.get("HRN_CAM_FX", ulog._default_camera()["fx"]))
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
    cam = ulog.camera_record(f_px, [0.0, 0.0, 0.0])
    if "HRN_CAM_FX" in params:          # a harness export's camera (from_mcap)
        cam.update({"fx": json.dumps(params["HRN_CAM_FX"]), "fy": json.dumps(params["HRN_CAM_FX"]),
                    "width": json.dumps(int(params["HRN_CAM_W"])), "height": json.dumps(int(params["HRN_CAM_H"])),
                    "cx": json.dumps((params["HRN_CAM_W"] - 1) / 2.0), "cy": json.dumps((params["HRN_CAM_H"] - 1) / 2.0),
                    "offset_xyz": json.dumps([params[f"HRN_CAM_O{a}"] for a in "XYZ"])})
        f_px = params["HRN_CAM_FX"]
    records = {"camera": cam,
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


# ------------------------------------------------------------------ export: a harness recording -> DataFlash

EXPORT_FMTS = {  # type id: (name, DataFlash format (also the struct format, N as 16s), columns)
    129: ("IMU", "QBffffff", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ"),
    130: ("OF", "QBffff", "TimeUS,Qual,flowX,flowY,bodyX,bodyY"),
    131: ("RFND", "QBfBB", "TimeUS,Instance,Dist,Stat,Orient"),
    132: ("MAG", "QBfff", "TimeUS,I,MagX,MagY,MagZ"),
    133: ("BARO", "QBf", "TimeUS,I,Alt"),
    134: ("XKF1", "QBffffffffff", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD"),
    135: ("PARM", "QNf", "TimeUS,Name,Value"),
}
_SIZES = {"Q": 8, "B": 1, "f": 4, "N": 16}


def from_mcap(path: Path, out: Path) -> dict[str, int]:
    """A harness recording (or any log of the contract) as an ArduPilot DataFlash
    log at `out`, in ArduPilot's messages and conventions (IMU, OF, RFND, MAG,
    BARO; the closed loop's estimate as XKF1), each declared by its FMT (floats
    where ArduPilot stores scaled integers: the format describes itself).  The
    camera travels as parameters HRN_CAM_FX, _W, _H, _OX, _OY, _OZ; the
    scenario does not (replay takes it with --scenario).  Returns messages per type."""
    import struct

    from harness.experiment import flightlog
    log = flightlog.read(path, flightlog.INPUT_TOPICS + ("/estimate/position", "/estimate/velocity",
                                                         "/estimate/altitude", "/estimate/attitude"))
    for t in ("/imu", "/range", "/flow"):
        if t not in log.times:
            raise LogError(f"{path}: {t} missing: a DataFlash export needs /imu, /range and /flow")
    cam = flightlog.camera_metadata(log)
    f = float(cam["fx"])
    arr = lambda topic, key, n=None: np.asarray([m[key] for m in log.messages[topic]], np.float64).reshape(
        len(log.messages[topic]), *(() if n is None else (n,)))
    us = lambda topic: (log.times[topic] // 1000).astype(np.int64)
    ev: list[tuple[int, int, int, tuple]] = []
    g, a = ulog.body_flu_of_frd(arr("/imu", "gyro", 3)), ulog.body_flu_of_frd(arr("/imu", "accel", 3))
    ev += [(t, 1, 129, (t, 0, *gg, *aa)) for t, gg, aa in zip(us("/imu"), g, a)]
    invalid = np.asarray([flightlog.is_invalid_flow(m) for m in log.messages["/flow"]])
    dt = np.where(invalid, 1.0, arr("/flow", "dt"))
    rate = np.where(invalid[:, None], 0.0, ulog.pixel_flow_of_flow_px(arr("/flow", "flow_px", 2), f) / dt[:, None])
    q = np.where(invalid, 0, np.clip(np.floor(arr("/flow", "quality") + 0.5), 0, 255)).astype(int)
    ev += [(t, 0, 130, (t, int(qq), *r, 0.0, 0.0)) for t, qq, r in zip(us("/flow"), q, rate)]
    rv = [bool(m.get("valid", True)) for m in log.messages["/range"]]
    ev += [(t, 0, 131, (t, 0, d, RANGE_GOOD if v else 1, DOWNWARD)) for t, d, v in zip(us("/range"), arr("/range", "distance"), rv)]
    if "/mag" in log.times:
        ev += [(t, 0, 132, (t, 0, *(m * 1e3))) for t, m in zip(us("/mag"), ulog.body_flu_of_frd(arr("/mag", "field", 3)))]
    if "/baro" in log.times:
        ev += [(t, 0, 133, (t, 0, b)) for t, b in zip(us("/baro"), arr("/baro", "altitude"))]
    if all(t in log.times for t in ("/estimate/position", "/estimate/velocity", "/estimate/altitude", "/estimate/attitude")):
        pn = ulog.world_ned_of_enu(np.column_stack([arr("/estimate/position", "p", 2), arr("/estimate/altitude", "h")]))
        vn = ulog.world_ned_of_enu(np.column_stack([arr("/estimate/velocity", "v", 2), arr("/estimate/altitude", "hdot")]))
        rpy = arr("/estimate/attitude", "rpy", 3)                  # FLU/ENU ZYX -> FRD/NED: roll, -pitch, 90 deg - yaw
        att = np.degrees(np.column_stack([rpy[:, 0], -rpy[:, 1], np.pi / 2 - rpy[:, 2]]))
        ev += [(t, 2, 134, (t, 0, *aa, *v, 0.0, *p)) for t, aa, v, p in zip(us("/estimate/attitude"), att, vn, pn)]
    t0 = int(us("/imu")[0])
    params = {"HRN_CAM_FX": f, "HRN_CAM_W": float(cam["width"]), "HRN_CAM_H": float(cam["height"]),
              **{f"HRN_CAM_O{x}": float(v) for x, v in zip("XYZ", cam["offset_xyz"])}}
    ev += [(t0, -1, 135, (t0, name.encode(), value)) for name, value in params.items()]
    buf = bytearray()
    for tid, (name, fmt, cols) in EXPORT_FMTS.items():
        length = 3 + sum(_SIZES[c] for c in fmt)
        buf += b"\xa3\x95\x80" + struct.pack("<BB4s16s64s", tid, length, name.encode(), fmt.encode(), cols.encode())
    counts: dict[str, int] = {}
    packers = {tid: struct.Struct("<" + fmt.replace("N", "16s")) for tid, (_, fmt, _) in EXPORT_FMTS.items()}
    for _, _, tid, vals in sorted(ev, key=lambda e: (e[0], e[1])):
        buf += b"\xa3\x95" + bytes([tid]) + packers[tid].pack(*vals)
        counts[EXPORT_FMTS[tid][0]] = counts.get(EXPORT_FMTS[tid][0], 0) + 1
    tmp = Path(out).with_name(Path(out).name + ".tmp")
    tmp.write_bytes(bytes(buf))
    tmp.replace(out)
    return counts
