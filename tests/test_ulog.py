"""PX4 ULog import (harness/experiment/ulog.py): conventions, rates, bad input.

The logs here are written in PX4's conventions as its message definitions
state them, not with the importer's own conversions: body FRD, world NED,
`pixel_flow` "positive for a RH rotation of the sensor about the body axis"
(msg/SensorOpticalFlow.msg), so that a translation along +X gives a positive
flow about Y and one along +Y a negative flow about X (the PX4Flow/MAVLink
OPTICAL_FLOW_RAD wording), at a rate of v / h; `SENS_FLOW_ROT` rotating the
sensor's frame into the body's by yaw 45 deg x value (VehicleOpticalFlow.cpp);
accelerometer at rest level [0, 0, -g] FRD.  Each convention's test fails
with that convention flipped in the importer.  The round trip through a
harness recording (export, import, replay) is in tests/test_flightlog.py,
which has the recording.
"""
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from harness import api
from harness.errors import LogError
from harness.experiment import ulog

ROOT = Path(__file__).resolve().parent.parent
G = 9.81
DURATION_S = 20.0
H_CAM_M = 1.2                       # the flow sensor's and the range finder's height above the floor
V_BODY_FRD = np.array([0.4, 0.25])  # m/s: forward and to the right, level, constant


def _ts(rate_hz, duration=DURATION_S, t0_us=5_000_000):
    return (t0_us + np.arange(int(round(duration * rate_hz))) * round(1e6 / rate_hz)).astype(np.uint64)


def px4_log(path: Path, flow_hz=50, range_hz=20, imu_hz=250, rot=0, flow_topic="sensor_optical_flow",
            gyro_in_flow=True, imu=True, range_orientation=25, params=None, mag=True) -> Path:
    """A hover at constant body velocity V_BODY_FRD, yaw 0 (facing north), as PX4 logs it;
    the magnetometer (vehicle_magnetometer, FRD) reads the field of 60 deg inclination."""
    rng = np.random.default_rng(0)
    topics = []
    if mag:
        t = _ts(50)
        incl = math.radians(60.0)
        topics.append(("vehicle_magnetometer", {"timestamp": t, "timestamp_sample": t, "magnetometer_ga":
                       np.tile([0.5 * math.cos(incl), 0.0, 0.5 * math.sin(incl)], (len(t), 1))}))
    if imu:
        t = _ts(imu_hz)
        topics.append(("sensor_combined", {
            "timestamp": t, "gyro_rad": 0.002 * rng.standard_normal((len(t), 3)),
            "accelerometer_m_s2": np.array([0.0, 0.0, -G]) + 0.02 * rng.standard_normal((len(t), 3)),
            "gyro_integral_dt": np.full(len(t), 1e6 / imu_hz), "accelerometer_integral_dt": np.full(len(t), 1e6 / imu_hz)}))
    t = _ts(flow_hz)
    dt = 1.0 / flow_hz
    # body frame: flow about X is -v_y / h, about Y is +v_x / h (rad/s), integrated over dt
    body = np.array([-V_BODY_FRD[1] / H_CAM_M, V_BODY_FRD[0] / H_CAM_M]) * dt
    yaw = math.radians(45.0 * rot)             # body = R_z(yaw) sensor, so sensor = R_z(-yaw) body
    sensor = np.array([math.cos(yaw) * body[0] + math.sin(yaw) * body[1],
                       -math.sin(yaw) * body[0] + math.cos(yaw) * body[1]])
    pf = (sensor if flow_topic == "sensor_optical_flow" else body) + 0.0005 * rng.standard_normal((len(t), 2))
    topics.append((flow_topic, {
        "timestamp": t, "timestamp_sample": t, "pixel_flow": pf, "delta_angle": np.zeros((len(t), 3)),
        "delta_angle_available": np.full(len(t), gyro_in_flow), "distance_m": np.full(len(t), H_CAM_M),
        "integration_timespan_us": np.full(len(t), round(dt * 1e6)), "quality": np.full(len(t), 255)}))
    t = _ts(range_hz)
    topics.append(("distance_sensor", {
        "timestamp": t, "current_distance": H_CAM_M + 0.003 * rng.standard_normal(len(t)),
        "min_distance": np.full(len(t), 0.05), "max_distance": np.full(len(t), 4.0),
        "signal_quality": np.full(len(t), -1), "orientation": np.full(len(t), range_orientation)}))
    ulog.write_ulog(path, topics, {"SENS_FLOW_ROT": rot, **(params or {})}, {"sys_name": "PX4"}, start_us=0)
    return path


@pytest.mark.parametrize("rot", [0, 2, 5])
def test_a_px4_log_replays_to_its_velocity(tmp_path, rot):
    """Forward 0.4 m/s and right 0.25 m/s in PX4's flow convention, the sensor
    yawed by SENS_FLOW_ROT: the replayed heading-frame velocity is (0.4, -0.25) m/s
    FLU within 0.03 m/s.  With the flow's sign, axis order or rotation flipped in
    the importer it comes out mirrored or turned."""
    path = px4_log(tmp_path / f"rot{rot}.ulg", rot=rot)
    res = api.replay(path, estimator="paper", sets=["sonar.mount_offset_m=0"], csv=tmp_path / "out.csv")[0]
    assert res.error is None
    notes = " ".join(res.scores["notes"])
    assert "from sensor_optical_flow" in notes and ("SENS_FLOW_ROT = %d" % rot in notes) == (rot != 0), notes
    import csv
    rows = list(csv.DictReader(open(tmp_path / "out.csv")))
    t = np.array([float(r["t_s"]) for r in rows])
    vb = np.array([[float(r["vel_body_x_mps"]), float(r["vel_body_y_mps"])] for r in rows])[t > 8.0]
    got = vb.mean(0)
    print(f"SENS_FLOW_ROT {rot}: heading-frame velocity {got}")
    np.testing.assert_allclose(got, [0.4, -0.25], atol=0.03)
    assert res.scores["metrics"] is None            # no truth and no PX4 estimate in this log


def test_vehicle_optical_flow_is_taken_in_the_body_frame(tmp_path):
    """vehicle_optical_flow is published after PX4's rotation: SENS_FLOW_ROT is not applied again."""
    path = px4_log(tmp_path / "vof.ulg", rot=2, flow_topic="vehicle_optical_flow")
    mc = tmp_path / "vof.mcap"
    res = api.import_log(path, mc)
    assert res["topics"]["/flow"][1] == "vehicle_optical_flow"
    from harness.experiment import flightlog
    log = flightlog.read(mc)
    fx = flightlog.camera_metadata(log)["fx"]
    d = np.mean([m["flow_px"] for m in log.messages["/flow"]], 0)
    dt = log.messages["/flow"][0]["dt"]
    # forward -> the floor slides to -u; right (body -y FLU) -> image -v (tests/test_replay_handmade.py)
    np.testing.assert_allclose(d, [-fx * 0.4 * dt / H_CAM_M, -fx * 0.25 * dt / H_CAM_M], rtol=0.02)


def test_pure_rotation_gives_flow_equal_to_gyro_for_every_sens_flow_rot():
    """A rotation of the sensor alone: PX4's body-frame flow equals the gyro's
    integral in each axis (msg/SensorOpticalFlow.msg), for each SENS_FLOW_ROT, and
    in the harness's image axes it is the camera's own rotation: rolling right
    (+x) moves the floor to +v by f x angle, pitching up (+y FRD) to -u."""
    rng = np.random.default_rng(1)
    f = 300.0
    for rot in range(8):
        da_body = rng.normal(0, 0.01, 2)                    # rad about body x, y (FRD)
        yaw = math.radians(45 * rot)
        sensor = np.array([math.cos(yaw) * da_body[0] + math.sin(yaw) * da_body[1],
                           -math.sin(yaw) * da_body[0] + math.cos(yaw) * da_body[1]])
        np.testing.assert_allclose(ulog.rotate_sens_flow(sensor, rot), da_body, atol=1e-12)
    np.testing.assert_allclose(ulog.flow_px_of_pixel_flow([0.01, 0.0], f), [0.0, 3.0])
    np.testing.assert_allclose(ulog.flow_px_of_pixel_flow([0.0, 0.01], f), [-3.0, 0.0])
    np.testing.assert_allclose(ulog.pixel_flow_of_flow_px(ulog.flow_px_of_pixel_flow([0.3, -0.2], f), f), [0.3, -0.2])


def test_frames_and_attitude():
    """FRD/NED against FLU/ENU: a body vector rotated to the world agrees both
    ways; PX4's level attitude at yaw 0 (facing north) is the harness's yaw
    +90 deg (facing +y, north in ENU); a pitch up is a negative FLU pitch."""
    from estimators import frames
    rng = np.random.default_rng(2)
    for _ in range(20):
        q = rng.standard_normal(4)
        q /= np.linalg.norm(q)
        v = rng.standard_normal(3)
        R_ned_frd = np.asarray(frames.quat_wxyz_to_rotmat(np.asarray(q, np.float32)), np.float64)
        q_enu = ulog.quat_wxyz_enu_flu(q)
        R_enu_flu = np.asarray(frames.quat_wxyz_to_rotmat(np.asarray(q_enu, np.float32)), np.float64)
        np.testing.assert_allclose(R_enu_flu @ ulog.body_flu_of_frd(v), ulog.world_enu_of_ned(R_ned_frd @ v), atol=1e-5)
        np.testing.assert_allclose(np.abs(ulog.quat_wxyz_ned_frd(q_enu)), np.abs(q), atol=1e-12)
    rpy = np.asarray(frames.quat_wxyz_to_euler(np.asarray(ulog.quat_wxyz_enu_flu([1.0, 0, 0, 0]), np.float32)))
    np.testing.assert_allclose(rpy, [0, 0, math.pi / 2], atol=1e-6)
    th = 0.1                                      # PX4 pitch up by 0.1 rad, facing north
    q_up = [math.cos(th / 2), 0.0, math.sin(th / 2), 0.0]
    rpy = np.asarray(frames.quat_wxyz_to_euler(np.asarray(ulog.quat_wxyz_enu_flu(q_up), np.float32)))
    np.testing.assert_allclose(rpy, [0, -th, math.pi / 2], atol=1e-6)
    np.testing.assert_allclose(ulog.body_flu_of_frd([0, 0, -G]), [0, 0, G])      # accelerometer at rest


def test_the_rate_check_refuses_a_default_profile_log_and_accepts_a_high_rate_one(tmp_path):
    """PX4's default profile logs sensor_optical_flow and distance_sensor at 1 Hz
    (logged_topics.cpp): refused in one line naming each topic, its rate and the
    SDLOG_PROFILE bit that logs it at full rate, and what can still be shown."""
    sparse = px4_log(tmp_path / "default.ulg", flow_hz=1, range_hz=1)
    with pytest.raises(LogError) as e:
        api.import_log(sparse, tmp_path / "default.mcap")
    msg = str(e.value)
    print(msg)
    assert "\n" not in msg and "too sparse to replay" in msg
    assert "sensor_optical_flow logged at 1 Hz (replay needs >= 10 Hz" in msg and "bit 11 (high-rate sensors)" in msg
    assert "distance_sensor logged at 1 Hz (replay needs >= 5 Hz" in msg
    assert not (tmp_path / "default.mcap").exists()
    ok = api.import_log(sparse, tmp_path / "viewing.mcap", allow_sparse=True)     # for viewing only, said so
    assert (tmp_path / "viewing.mcap").exists() and any("too sparse" in n for n in ok["notes"])
    dense = api.import_log(px4_log(tmp_path / "dense.ulg"), tmp_path / "dense.mcap")
    assert dense["topics"]["/flow"][0] == 1000 and dense["topics"]["/range"][0] == 400


def test_bad_logs_are_one_line_errors(tmp_path):
    good = px4_log(tmp_path / "good.ulg")
    data = good.read_bytes()
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(data[:len(data) - 7])
    cases = {
        "truncated ULog: the message at byte": cut,
        "no downward distance sensor (distance_sensor with orientation 25); topics found: distance_sensor, "
        "sensor_combined, sensor_optical_flow, vehicle_magnetometer": px4_log(tmp_path / "up.ulg", range_orientation=24),
        "parameter SENS_FLOW_ROT = 9 is not a flow rotation PX4 defines": px4_log(tmp_path / "rot9.ulg", rot=0,
                                                                                 params={"SENS_FLOW_ROT": 9}),
        "no IMU topic (sensor_combined or vehicle_imu); its flow has no gyro (delta_angle_available false)":
            px4_log(tmp_path / "nogyro.ulg", imu=False, gyro_in_flow=False),
    }
    garbage = tmp_path / "garbage.ulg"
    garbage.write_bytes(b"not a ulog at all")
    cases["not a ULog file (no ULog header at byte 0)"] = garbage
    for want, path in cases.items():
        with pytest.raises(LogError) as e:
            api.import_log(path, tmp_path / "x.mcap")
        assert want in str(e.value) and "\n" not in str(e.value), (want, str(e.value))
    # a byte offset in the truncation's line
    with pytest.raises(LogError, match=r"at byte \d+ \(\d+ bytes\) runs past the end \(\d+ bytes\)"):
        ulog.check_file(cut)
    # through the console script: one line, exit 2, no traceback, nothing written
    r = subprocess.run([sys.executable, "-m", "harness", "import", str(cut), "--out", str(tmp_path / "cut.mcap")],
                       capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "cut.mcap").exists()
    r = subprocess.run([sys.executable, "-m", "harness", "replay", str(cut)], capture_output=True, text=True,
                       cwd=ROOT, timeout=300)
    assert r.returncode == 2 and "truncated ULog" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_no_flow_topic(tmp_path):
    path = tmp_path / "noflow.ulg"
    t = _ts(250)
    ulog.write_ulog(path, [("sensor_combined", {"timestamp": t, "gyro_rad": np.zeros((len(t), 3)),
                                                 "accelerometer_m_s2": np.tile([0, 0, -G], (len(t), 1))})],
                    {}, {"sys_name": "PX4"})
    with pytest.raises(LogError, match=r"no flow topic \(sensor_optical_flow, vehicle_optical_flow or optical_flow\); "
                                       r"topics found: sensor_combined"):
        api.import_log(path, tmp_path / "x.mcap")


def test_a_px4_estimate_is_the_reference_when_there_is_no_truth(tmp_path):
    """vehicle_local_position becomes /reference/*, with its xy reset taken back
    off; replay scores against it and names it."""
    path = tmp_path / "ref.ulg"
    px4_log(path)
    from pyulog import ULog
    base = ULog(str(path))
    topics = []
    for d in base.data_list:
        fields = {}
        for typ, size, name in ulog.FORMATS[d.name]:
            fields[name] = (np.stack([d.data[f"{name}[{i}]"] for i in range(size)], -1) if size else d.data[name])
        fields["timestamp"] = d.data["timestamp"]
        topics.append((d.name, fields))
    t = _ts(10)
    tt = (t - t[0]).astype(np.float64) / 1e6
    north, east = V_BODY_FRD[0] * tt, V_BODY_FRD[1] * tt        # yaw 0: body x north, body y east
    jump = np.where(tt >= 10.0, 5.0, 0.0)                      # a reset at 10 s moved x by +5 m
    topics.append(("vehicle_local_position", {
        "timestamp": t, "x": north + jump, "y": east, "z": np.full(len(t), -H_CAM_M),
        "vx": np.full(len(t), V_BODY_FRD[0]), "vy": np.full(len(t), V_BODY_FRD[1]), "vz": np.zeros(len(t)),
        "delta_xy": np.column_stack([jump, np.zeros(len(t))]), "xy_reset_counter": (tt >= 10.0).astype(int),
        "dist_bottom": np.full(len(t), H_CAM_M), "dist_bottom_valid": np.ones(len(t), bool)}))
    topics.append(("vehicle_attitude", {"timestamp": t, "q": np.tile([1.0, 0, 0, 0], (len(t), 1))}))
    ulog.write_ulog(path, topics, {"SENS_FLOW_ROT": 0}, {"sys_name": "PX4"})
    mc = tmp_path / "ref.mcap"
    res = api.import_log(path, mc)
    assert res["reference"] == "PX4's estimate (vehicle_local_position, vehicle_attitude)"
    from harness.experiment import flightlog
    import jsonschema
    from mcap.reader import make_reader
    with open(mc, "rb") as f:                   # every imported message meets its topic's schema
        seen = {}
        for schema, channel, message in make_reader(f, validate_crcs=True).iter_messages():
            assert json.loads(schema.data) == flightlog.schema_of(flightlog.TOPICS[channel.topic])
            if seen.get(channel.topic, 0) < 3:
                jsonschema.validate(json.loads(message.data), json.loads(schema.data))
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
    assert {"/imu", "/flow", "/range", "/mag", "/reference/pose", "/reference/velocity"} <= set(seen), seen
    log = flightlog.read(mc)
    pos = np.array([[m["pose"]["position"][k] for k in "xyz"] for m in log.messages["/reference/pose"]])
    np.testing.assert_allclose(pos[:, 1], north, atol=1e-5)        # ENU y = north, the reset taken off
    np.testing.assert_allclose(pos[:, 0], east, atol=1e-5)
    rep = api.replay(path, estimator="paper", sets=["sonar.mount_offset_m=0"])[0]
    m = rep.scores["metrics"]
    from reports import summary
    assert res["reference"] in summary.replay_text([rep.scores])          # the table names it
    assert m["reference"] == res["reference"]
    print({k: round(v["rmse"], 4) for k, v in m.items() if isinstance(v, dict)})
    # the heading from the magnetometer puts both in one world frame: the flow's velocity is PX4's
    assert m["vel_err_mps"]["median"] < 0.03 and m["alt_err_m"]["rmse"] < 0.02
    assert m["pos_err_m"]["max"] < 0.3


# ------------------------------------------------------------------ the flow diagnosis (harness diagnose)

def rocking_log(path: Path, swap=False, invert_x=False, scale=1.0, lag_s=0.0, amp_rps=1.0, rot=0) -> Path:
    """A hover rocking in roll and pitch (body rates 1 rad/s at 0.7 and 1.1 Hz) over
    a floor at H_CAM_M with a slow drift, logged in PX4's convention: the flow
    sensor reads the rotation's integral (plus the drift's v / h), with a fault:
    its x and y swapped, x inverted, a scale, or its stamps late by lag_s."""
    rng = np.random.default_rng(3)
    ti = _ts(250)
    t = (ti.astype(np.float64) - ti[0]) / 1e6
    w = lambda tt: np.stack([amp_rps * np.sin(2 * math.pi * 0.7 * tt), amp_rps * np.sin(2 * math.pi * 1.1 * tt + 1.0)], -1)
    W = lambda tt: np.stack([-amp_rps * np.cos(2 * math.pi * 0.7 * tt) / (2 * math.pi * 0.7),
                             -amp_rps * np.cos(2 * math.pi * 1.1 * tt + 1.0) / (2 * math.pi * 1.1)], -1)
    gyro = np.column_stack([w(t), np.zeros(len(t))]) + 0.003 * rng.standard_normal((len(t), 3))
    topics = [("sensor_combined", {"timestamp": ti, "gyro_rad": gyro,
                                   "accelerometer_m_s2": np.tile([0.0, 0.0, -G], (len(t), 1))})]
    tf = _ts(50)
    tt = (tf.astype(np.float64) - ti[0]) / 1e6
    dt = 0.02
    body = W(tt) - W(tt - dt)                                           # the rotation over each frame
    body += np.column_stack([-0.1 * np.sin(0.2 * tt), 0.15 * np.cos(0.13 * tt)]) / H_CAM_M * dt   # slow drift
    f = body[:, ::-1] if swap else body.copy()
    if invert_x:
        f[:, 0] = -f[:, 0]
    f = f * scale + 0.0003 * rng.standard_normal(f.shape)
    stamp = tf + np.uint64(round(lag_s * 1e6))
    topics.append(("sensor_optical_flow", {
        "timestamp": stamp, "timestamp_sample": stamp, "pixel_flow": ulog.rotate_sens_flow(f, (8 - rot) % 8),
        "delta_angle": np.zeros((len(tf), 3)), "delta_angle_available": np.zeros(len(tf), bool),
        "distance_m": np.full(len(tf), H_CAM_M), "integration_timespan_us": np.full(len(tf), 20000),
        "quality": np.full(len(tf), 255)}))
    tr = _ts(20)
    topics.append(("distance_sensor", {"timestamp": tr, "current_distance": np.full(len(tr), H_CAM_M),
                                       "min_distance": np.full(len(tr), 0.05), "max_distance": np.full(len(tr), 4.0),
                                       "signal_quality": np.full(len(tr), 100), "orientation": np.full(len(tr), 25)}))
    ulog.write_ulog(path, topics, {"SENS_FLOW_ROT": 0}, {"sys_name": "PX4"})
    return path


@pytest.mark.parametrize("fault", ["none", "swap", "invert_x", "scale", "lag", "rot90"])
def test_the_diagnosis_finds_the_fault(tmp_path, fault):
    """A swapped axis, an inverted axis, a 20 % scale error, a 30 ms time offset and a
    sensor turned by 90 deg that SENS_FLOW_ROT does not say, each found; and a
    clean log said clean.  Scale within 3 %, offset within 3 ms.  The sensor turned by
    90 deg (sensor = R_z(-90 deg) body, SENS_FLOW_ROT 0 in the log) is SENS_FLOW_ROT 2
    missing."""
    kw = {"none": {}, "swap": {"swap": True}, "invert_x": {"invert_x": True}, "scale": {"scale": 1.2},
          "lag": {"lag_s": 0.030}, "rot90": {"rot": 2}}[fault]
    r = api.diagnose(rocking_log(tmp_path / f"{fault}.ulg", **kw))
    print(fault, r["mapping"], r["kind"], round(r["psi_deg"], 1), round(r["scale"], 4), round(r["tau_s"] * 1e3, 2),
          round(r["r2"], 4))
    assert r["r2"] > 0.95 and r["n_rotating"] > 500
    want_map = {"swap": "flow x = +gyro y, flow y = +gyro x", "invert_x": "flow x = -gyro x, flow y = +gyro y",
                "rot90": "flow x = +gyro y, flow y = -gyro x"}.get(fault, "flow x = +gyro x, flow y = +gyro y")
    assert r["mapping"] == want_map
    assert r["kind"] == ("reflection" if fault in ("swap", "invert_x") else "rotation")
    assert r["scale"] == pytest.approx(1.2 if fault == "scale" else 1.0, rel=0.03)
    assert r["tau_s"] == pytest.approx(0.030 if fault == "lag" else 0.0, abs=0.003)
    text = " ".join(r["verdict"])
    if fault == "none":
        assert "as the parameters say" in text
    if fault in ("swap", "invert_x"):
        assert "a mirrored axis" in text
    if fault == "rot90":
        assert r["sens_flow_rot_change"] == 2 and "SENS_FLOW_ROT should be 2 step(s) of 45 deg more" in text


def test_the_diagnosis_says_when_there_is_too_little_rotation(tmp_path):
    r = api.diagnose(rocking_log(tmp_path / "still.ulg", amp_rps=0.05))
    assert "too_few" in r and r["verdict"][0].startswith("not enough rotation to diagnose")


def _with(path: Path, extra: list) -> Path:
    """The ULog at path rewritten with extra (name, fields) topics added (pyulog's reader, then the writer)."""
    from pyulog import ULog
    base = ULog(str(path))
    topics = []
    for d in base.data_list:
        fields = {name: (np.stack([d.data[f"{name}[{i}]"] for i in range(size)], -1) if size else d.data[name])
                  for typ, size, name in ulog.FORMATS[d.name]}
        fields["timestamp"] = d.data["timestamp"]
        topics.append((d.name, fields))
    ulog.write_ulog(path, topics + extra, base.initial_parameters, {"sys_name": "PX4"})
    return path


def test_ekf2_flow_fields_are_read_with_their_sign_reversed(tmp_path):
    """estimator_optical_flow_vel in EKF2's own sign (flow_rate = -pixel_flow / dt,
    gyro_rate = -delta_angle / dt): imported as /reference/flow, its flow is the
    sensor's pixel_flow rate again, equal to the IMU's rate under the rocking, and
    its gyro the IMU's body FLU rate."""
    path = rocking_log(tmp_path / "ekf2.ulg")
    from pyulog import ULog
    ul = ULog(str(path))
    imu = ul.get_dataset("sensor_combined").data
    ti = imu["timestamp"]
    w_frd = np.stack([imu[f"gyro_rad[{i}]"] for i in range(3)], -1).astype(np.float64)
    fl = ul.get_dataset("sensor_optical_flow").data
    tf = fl["timestamp"]
    pf_rate = np.stack([fl["pixel_flow[0]"], fl["pixel_flow[1]"]], -1).astype(np.float64) / 0.02
    j = np.searchsorted(ti, tf)
    ekf = {"timestamp": tf, "flow_rate_uncompensated": -pf_rate, "gyro_rate": -w_frd[j],
           "vel_body": np.zeros((len(tf), 2))}
    _with(path, [("estimator_optical_flow_vel", ekf)])
    mc = tmp_path / "ekf2.mcap"
    res = api.import_log(path, mc)
    assert res["topics"]["/reference/flow"][1] == "estimator_optical_flow_vel"
    from harness.experiment import flightlog
    log = flightlog.read(mc, ("/reference/flow",))
    fr = np.array([m["flow_rate"] for m in log.messages["/reference/flow"]])
    gr = np.array([m["gyro_rate"] for m in log.messages["/reference/flow"]])
    np.testing.assert_allclose(fr, pf_rate, atol=1e-6)
    np.testing.assert_allclose(gr, ulog.body_flu_of_frd(w_frd[j]), atol=1e-6)
    # under the rocking the sensor-sign flow follows the gyro (corr > 0.95 per axis), as PX4 states
    for a in range(2):
        assert np.corrcoef(fr[:, a], w_frd[j, a])[0, 1] > 0.95


def test_motion_capture_and_gnss_references_come_before_px4s_estimate(tmp_path):
    """vehicle_visual_odometry (NED) is the reference over vehicle_local_position; a
    GNSS fix track (vehicle_gps_position) becomes a local ENU track from its first fix."""
    t = _ts(10)
    tt = (t - t[0]).astype(np.float64) / 1e6
    north, east = V_BODY_FRD[0] * tt, V_BODY_FRD[1] * tt
    lpos = {"timestamp": t, "x": north + 1.0, "y": east, "z": np.full(len(t), -H_CAM_M), "vx": np.zeros(len(t)),
            "vy": np.zeros(len(t)), "vz": np.zeros(len(t))}
    mocap = {"timestamp": t, "timestamp_sample": t, "pose_frame": np.ones(len(t)),
             "position": np.column_stack([north, east, np.full(len(t), -H_CAM_M)]), "q": np.tile([1.0, 0, 0, 0], (len(t), 1)),
             "velocity_frame": np.ones(len(t)), "velocity": np.tile([V_BODY_FRD[0], V_BODY_FRD[1], 0.0], (len(t), 1))}
    p1 = _with(px4_log(tmp_path / "mocap.ulg"), [("vehicle_local_position", lpos), ("vehicle_visual_odometry", mocap)])
    r1 = api.import_log(p1, tmp_path / "mocap.mcap")
    assert r1["reference"] == "motion capture (vehicle_visual_odometry)"
    from harness.experiment import flightlog
    log = flightlog.read(tmp_path / "mocap.mcap")
    v = np.array([m["v"] for m in log.messages["/reference/velocity"]])
    np.testing.assert_allclose(v[0], [V_BODY_FRD[1], V_BODY_FRD[0], 0.0], atol=1e-6)     # ENU: (east, north, up)
    lat0, lon0 = 47.397742, 8.545594
    gps = {"timestamp": t, "latitude_deg": lat0 + np.degrees(north / ulog.EARTH_RADIUS_M),
           "longitude_deg": lon0 + np.degrees(east / (ulog.EARTH_RADIUS_M * math.cos(math.radians(lat0)))),
           "altitude_msl_m": np.full(len(t), 488.0), "vel_n_m_s": np.full(len(t), V_BODY_FRD[0]),
           "vel_e_m_s": np.full(len(t), V_BODY_FRD[1]), "vel_d_m_s": np.zeros(len(t)), "fix_type": np.full(len(t), 3)}
    p2 = _with(px4_log(tmp_path / "gps.ulg"), [("vehicle_local_position", lpos), ("vehicle_gps_position", gps)])
    r2 = api.import_log(p2, tmp_path / "gps.mcap")
    assert r2["reference"].startswith("GNSS (vehicle_gps_position")
    log = flightlog.read(tmp_path / "gps.mcap")
    pos = np.array([[m["pose"]["position"][k] for k in "xyz"] for m in log.messages["/reference/pose"]])
    np.testing.assert_allclose(pos[:, 0], east, atol=2e-3)
    np.testing.assert_allclose(pos[:, 1], north, atol=2e-3)
