"""`harness replay` against a flight log written by hand.

The log is built here with the `mcap` package's writer alone (no import from
harness, estimators or tuning), from the replay input contract and nothing
else: level flight at yaw 0, centre of gravity 1.5 m above the floor, a
constant world velocity of (0.4, -0.25, 0) m/s for 30 s.  The flow pixels are
derived here from the pinhole model and the frame convention (body FLU, camera
along body -z, image u along body +x, image v along body -y).  The replayed
estimate must recover that velocity within 0.05 m/s once converged.
"""
import csv
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.writer import CompressionType, Writer

from tests.scenario_cli import cli

ROOT = Path(__file__).resolve().parent.parent

# ---- the trajectory
DURATION_S = 30.0
HEIGHT_M = 1.5                       # centre of gravity above the floor
V_WORLD = np.array([0.4, -0.25, 0.0])  # m/s, world ENU; yaw 0 so body FLU = world
P0 = np.array([0.0, 0.0, HEIGHT_M])
G = 9.81

# ---- the sensors
IMU_HZ, RANGE_HZ, FLOW_HZ, TRUTH_HZ = 500, 20, 100, 100
FLOW_DT_S = 0.01
GYRO_NOISE, ACCEL_NOISE, RANGE_NOISE, FLOW_NOISE_PX = 0.003, 0.03, 0.002, 0.05
CAMERA = {"width": 188, "height": 120, "fx": 667.0, "fy": 667.0, "cx": 93.5, "cy": 59.5,
          "offset_xyz": [0.0, 0.0, -0.04]}

T0_NS = 1_700_000_000 * 10**9         # an epoch-like start: the replay must not assume t = 0
CONVERGED_S = 10.0
TOL_MPS = 0.05


def expected_flow_px():
    """Raw pixel displacement of the floor over FLOW_DT_S (no rotation, so raw =
    translational).  Camera frame: x_c = body +x (image u), y_c = body -y (image v),
    z_c = body -z (optical axis, down).  A floor point at body (X, Y, -h) is at
    camera (X, -Y, h): u = cx + fx X / h, v = cy - fy Y / h.  The floor moves by
    -v_body dt relative to the camera."""
    h_cam = HEIGHT_M + CAMERA["offset_xyz"][2]
    vx, vy = V_WORLD[0], V_WORLD[1]    # yaw 0, level: body = world
    du = CAMERA["fx"] * (-vx * FLOW_DT_S) / h_cam
    dv = -CAMERA["fy"] * (-vy * FLOW_DT_S) / h_cam
    return du, dv


def _schema(props):
    return json.dumps({"type": "object", "properties": props, "required": list(props)}).encode()


_VEC3 = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
_VEC2 = {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2}
_XYZ = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_XYZW = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}


def write_log(path: Path, seed: int = 0, flow_invalid: bool = False) -> None:
    """flow_invalid: every /flow message says no flow was measured (quality 0, dt 0,
    flow_px 0), as a flow sensor over a featureless floor or with its lens covered."""
    rng = np.random.default_rng(seed)
    du, dv = expected_flow_px()
    n_imu = int(round(DURATION_S * IMU_HZ)) + 1
    every_range, every_flow, every_truth = IMU_HZ // RANGE_HZ, IMU_HZ // FLOW_HZ, IMU_HZ // TRUTH_HZ
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="handmade-test")
        sid = {
            "imu": w.register_schema("harness.Imu", "jsonschema", _schema({"gyro": _VEC3, "accel": _VEC3})),
            "range": w.register_schema("harness.Range", "jsonschema",
                                       _schema({"distance": {"type": "number"}, "valid": {"type": "boolean"}})),
            "flow": w.register_schema("harness.Flow", "jsonschema",
                                      _schema({"dt": {"type": "number"}, "flow_px": _VEC2, "quality": {"type": "integer"}})),
            "pose": w.register_schema("foxglove.PoseInFrame", "jsonschema", _schema({
                "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
                "frame_id": {"type": "string"},
                "pose": {"type": "object", "properties": {"position": _XYZ, "orientation": _XYZW}}})),
            "vel": w.register_schema("harness.TruthVelocity", "jsonschema", _schema({"v": _VEC3})),
        }
        ch = {
            "imu": w.register_channel("/imu", "json", sid["imu"]),
            "range": w.register_channel("/range", "json", sid["range"]),
            "flow": w.register_channel("/flow", "json", sid["flow"]),
            "pose": w.register_channel("/truth/pose", "json", sid["pose"]),
            "vel": w.register_channel("/truth/velocity", "json", sid["vel"]),
        }
        w.add_metadata(name="camera", data={k: json.dumps(v) for k, v in CAMERA.items()})
        seq = {k: 0 for k in ch}

        def put(key, t_ns, msg):
            w.add_message(ch[key], log_time=t_ns, publish_time=t_ns, sequence=seq[key],
                          data=json.dumps(msg).encode())
            seq[key] += 1

        for i in range(n_imu):
            t_ns = T0_NS + i * (10**9 // IMU_HZ)
            t = i / IMU_HZ
            # the other sensors first: one stamped at an /imu tick is consumed on that tick
            if i % every_truth == 0:
                p = P0 + V_WORLD * t
                put("pose", t_ns, {"timestamp": {"sec": t_ns // 10**9, "nsec": t_ns % 10**9}, "frame_id": "world",
                                   "pose": {"position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
                                            "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}})
                put("vel", t_ns, {"v": [float(x) for x in V_WORLD]})
            if i % every_range == 0:
                put("range", t_ns, {"distance": float(HEIGHT_M + RANGE_NOISE * rng.standard_normal()), "valid": True})
            if i % every_flow == 0 and i > 0:
                n = FLOW_NOISE_PX * rng.standard_normal(2)
                put("flow", t_ns, {"dt": 0.0, "flow_px": [0.0, 0.0], "quality": 0} if flow_invalid else
                    {"dt": FLOW_DT_S, "flow_px": [float(du + n[0]), float(dv + n[1])], "quality": 255})
            gyro = GYRO_NOISE * rng.standard_normal(3)
            accel = np.array([0.0, 0.0, G]) + ACCEL_NOISE * rng.standard_normal(3)
            put("imu", t_ns, {"gyro": [float(x) for x in gyro], "accel": [float(x) for x in accel]})
        w.finish()


def test_expected_flow_sign():
    """The hand derivation itself.  Flying forward (+x) the floor slides back
    (body -x), i.e. to -u.  Flying right (body -y, as here) the floor slides to
    body +y, which is image -v.  Magnitude f |v| dt / h_cam, h_cam = 1.5 - 0.04."""
    du, dv = expected_flow_px()
    assert du == pytest.approx(-667 * 0.4 * 0.01 / 1.46)
    assert dv == pytest.approx(-667 * 0.25 * 0.01 / 1.46)


@pytest.fixture(scope="module")
def handmade_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("handmade") / "cv_1p5m.mcap"
    write_log(path)
    return path


def _read_csv(path: Path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows, "empty CSV"
    for col in ("t_s", "vel_x_mps", "vel_y_mps", "pos_x_m", "pos_y_m", "h_m"):
        assert col in rows[0], f"CSV lacks column {col!r}: {list(rows[0])}"
    return {c: np.array([float(r[c]) for r in rows]) for c in ("t_s", "vel_x_mps", "vel_y_mps", "h_m")}


@pytest.mark.parametrize("variant", ["paper", "ekf"])
def test_replay_recovers_constant_velocity(handmade_log, tmp_path, variant):
    out_csv = tmp_path / f"{variant}.csv"
    r = cli("replay", str(handmade_log), "--estimator", variant, "--set", "sonar.mount_offset_m=0",
            "--csv", str(out_csv), "--json", cwd=ROOT)
    assert r.returncode == 0, f"exit {r.returncode}\nstdout:\n{r.stdout[-3000:]}\nstderr:\n{r.stderr[-3000:]}"

    # ---- the JSON summary
    doc = json.loads(r.stdout)
    assert isinstance(doc.get("logs"), list) and doc["logs"], doc
    entry = doc["logs"][0]
    assert entry["estimator"] == variant
    for metric in ("vel_err_mps", "pos_err_m", "alt_err_m"):
        assert metric in entry["metrics"], f"missing {metric}: {list(entry['metrics'])}"
        for stat in ("rmse", "mean", "median", "std", "min", "max"):
            assert stat in entry["metrics"][metric], f"{metric} lacks {stat}"

    # ---- the CSV: one row per /imu step, world ENU velocity
    d = _read_csv(out_csv)
    t = d["t_s"] - d["t_s"][0]
    assert t[-1] == pytest.approx(DURATION_S, abs=0.05), f"CSV spans {t[-1]:.3f} s"
    assert len(t) == pytest.approx(DURATION_S * IMU_HZ, abs=2), f"{len(t)} rows"
    late = t > CONVERGED_S
    vx, vy = d["vel_x_mps"][late], d["vel_y_mps"][late]
    err_mean = (vx.mean() - V_WORLD[0], vy.mean() - V_WORLD[1])
    win = int(round(1.0 / np.median(np.diff(t))))
    kern = np.ones(win) / win
    ma_err = (np.abs(np.convolve(vx, kern, "valid") - V_WORLD[0]).max(),
              np.abs(np.convolve(vy, kern, "valid") - V_WORLD[1]).max())
    print(f"{variant}: mean err x {err_mean[0]:+.4f} y {err_mean[1]:+.4f} m/s; "
          f"1 s moving-average max |err| x {ma_err[0]:.4f} y {ma_err[1]:.4f} m/s; "
          f"h mean {d['h_m'][late].mean():.4f} m; vel_err_mps {entry['metrics']['vel_err_mps']}")
    assert abs(err_mean[0]) < TOL_MPS and abs(err_mean[1]) < TOL_MPS, f"mean velocity error {err_mean}"
    assert ma_err[0] < TOL_MPS and ma_err[1] < TOL_MPS, f"1 s moving-average max error {ma_err}"


def test_a_log_whose_flow_is_invalid_throughout_replays(tmp_path):
    """Every /flow message invalid (quality 0, dt 0): a loss-of-flow flight, not a
    log missing its topic.  Replay runs, says how many flow messages were invalid,
    and the estimator, which never had a usable frame, holds its velocity at the
    initial 0 while the vehicle moves at 0.47 m/s (the error is the whole velocity)."""
    path = tmp_path / "no_flow.mcap"
    write_log(path, flow_invalid=True)
    out_csv = tmp_path / "no_flow.csv"
    r = cli("replay", str(path), "--estimator", "paper", "--set", "sonar.mount_offset_m=0",
            "--csv", str(out_csv), "--json", cwd=ROOT)
    assert r.returncode == 0, f"exit {r.returncode}\nstdout:\n{r.stdout[-3000:]}\nstderr:\n{r.stderr[-3000:]}"
    entry = json.loads(r.stdout)["logs"][0]
    n_flow = int(round(DURATION_S * FLOW_HZ))
    assert entry["messages"]["/flow"] == n_flow and entry["messages"]["/flow invalid"] == n_flow, entry["messages"]
    assert "/flow" not in entry["skipped"], entry["skipped"]
    assert any(f"{n_flow} of {n_flow} message(s) invalid" in n for n in entry["notes"]), entry["notes"]
    d = _read_csv(out_csv)
    assert np.max(np.abs(d["vel_x_mps"])) < 1e-3 and np.max(np.abs(d["vel_y_mps"])) < 1e-3
    assert entry["metrics"]["vel_err_mps"]["mean"] == pytest.approx(np.linalg.norm(V_WORLD[:2]), abs=2e-3)
    # the text printout names the invalid messages too
    from reports import summary
    assert f"{n_flow} of {n_flow} message(s) invalid" in summary.replay_text([entry])


def test_a_flow_message_with_dt_0_but_a_quality_is_still_malformed():
    from harness.experiment import flightlog
    assert flightlog.check_message("/flow", {"dt": 0.0, "flow_px": [0.0, 0.0], "quality": 0}) is None
    assert "dt not positive" in flightlog.check_message("/flow", {"dt": 0.0, "flow_px": [1.0, 0.0], "quality": 40})
    assert "dt not positive" in flightlog.check_message("/flow", {"dt": -0.01, "flow_px": [0.0, 0.0], "quality": 0})
    assert "quality outside" in flightlog.check_message("/flow", {"dt": 0.01, "flow_px": [0.0, 0.0], "quality": 300})
