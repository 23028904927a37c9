"""ArduPilot DataFlash import (harness/experiment/dataflash.py).

The logs are written here byte by byte from the DataFlash format (a 0xA3 0x95
header, a type byte, the payload its FMT message declares; no harness and no
pymavlink code), in ArduPilot's conventions: body FRD, OF's flowX/flowY in
rad/s with "a RH rotation about a sensor axis produces a positive rate", so a
translation along +X gives a positive rate about Y and one along +Y a negative
rate about X (as PX4's, tests/test_ulog.py), RFND with Orient 25 (down) and
Stat 4 (good), IMU accelerometer at rest [0, 0, -g].
"""
import math
import struct
from pathlib import Path

import numpy as np
import pytest

from harness import api
from harness.errors import LogError

G = 9.81
H_M = 1.2
V_FRD = np.array([0.4, 0.25])          # forward, right (m/s)
DURATION_S = 20.0

FMTS = {  # type id: (name, format, columns)
    129: ("IMU", "QBffffff", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ"),
    130: ("OF", "QBffff", "TimeUS,Qual,flowX,flowY,bodyX,bodyY"),
    131: ("RFND", "QBfBB", "TimeUS,Instance,Dist,Stat,Orient"),
    132: ("XKF1", "QBffffffffff", "TimeUS,C,Roll,Pitch,Yaw,VN,VE,VD,dPD,PN,PE,PD"),
}
SIZES = {"Q": 8, "B": 1, "f": 4}


def _msg(tid, fmt, values):
    return b"\xa3\x95" + bytes([tid]) + struct.pack("<" + fmt, *values)


def write_bin(path: Path, of_hz=50, rfnd_hz=20, imu_hz=400, orient=25, with_of=True, xkf=False) -> Path:
    rng = np.random.default_rng(0)
    out = bytearray()
    for tid, (name, fmt, cols) in FMTS.items():
        length = 3 + sum(SIZES[c] for c in fmt)
        out += _msg(0x80, "BB4s16s64s", (tid, length, name.encode(), fmt.encode(), cols.encode()))
    ev = []
    t0 = 3_000_000
    for k in range(int(DURATION_S * imu_hz)):
        g = 0.002 * rng.standard_normal(3)
        a = np.array([0.0, 0.0, -G]) + 0.02 * rng.standard_normal(3)
        ev.append((t0 + k * 10**6 // imu_hz, 1, _msg(129, "QBffffff", (t0 + k * 10**6 // imu_hz, 0, *g, *a))))
    if with_of:
        for k in range(int(DURATION_S * of_hz)):
            t = t0 + k * 10**6 // of_hz
            fx, fy = -V_FRD[1] / H_M, V_FRD[0] / H_M                   # rad/s about body X, Y
            n = 0.02 * rng.standard_normal(2)
            ev.append((t, 0, _msg(130, "QBffff", (t, 255, fx + n[0], fy + n[1], 0.0, 0.0))))
    for k in range(int(DURATION_S * rfnd_hz)):
        t = t0 + k * 10**6 // rfnd_hz
        ev.append((t, 0, _msg(131, "QBfBB", (t, 0, H_M + 0.003 * rng.standard_normal(), 4, orient))))
    if xkf:
        for k in range(int(DURATION_S * 10)):
            t = t0 + k * 100_000
            tt = k * 0.1
            ev.append((t, 2, _msg(132, "QBffffffffff", (t, 0, 0.0, 0.0, 0.0, V_FRD[0], V_FRD[1], 0.0, 0.0,
                                                         V_FRD[0] * tt, V_FRD[1] * tt, -H_M))))
    for _, _, m in sorted(ev, key=lambda e: (e[0], e[1])):
        out += m
    path.write_bytes(bytes(out))
    return path


def test_a_dataflash_log_replays_to_its_velocity(tmp_path):
    """Forward 0.4 m/s and right 0.25 m/s: the heading-frame velocity comes back as
    (0.4, -0.25) m/s FLU within 0.03 m/s; with ArduPilot's estimate (XKF1) logged,
    replay scores against it and names it."""
    path = write_bin(tmp_path / "hover.bin", xkf=True)
    mc = tmp_path / "hover.mcap"
    res = api.import_log(path, mc)
    assert res["topics"]["/flow"] == (1000, "OF") and res["topics"]["/range"] == (400, "RFND (Orient 25)")
    assert res["reference"] == "ArduPilot's estimate (EKF3 XKF1, core 0)"
    rep = api.replay(path, estimator="paper", sets=["sonar.mount_offset_m=0"], csv=tmp_path / "hover.csv")[0]
    assert rep.error is None
    import csv
    rows = list(csv.DictReader(open(tmp_path / "hover.csv")))
    t = np.array([float(r["t_s"]) for r in rows])
    vb = np.array([[float(r["vel_body_x_mps"]), float(r["vel_body_y_mps"])] for r in rows])[t > 8.0]
    print("DataFlash: heading-frame velocity", vb.mean(0))
    np.testing.assert_allclose(vb.mean(0), [0.4, -0.25], atol=0.03)
    assert rep.scores["metrics"]["reference"] == res["reference"]
    assert rep.scores["metrics"]["alt_err_m"]["rmse"] < 0.02


def test_dataflash_bad_input(tmp_path):
    cases = {
        "no optical-flow messages (OF)": write_bin(tmp_path / "noof.bin", with_of=False),
        "no downward rangefinder (RFND with Orient 25)": write_bin(tmp_path / "up.bin", orient=0),
        "too sparse to replay: OF logged at 1 Hz (replay needs >= 10 Hz": write_bin(tmp_path / "sparse.bin", of_hz=1),
    }
    full = write_bin(tmp_path / "full.bin").read_bytes()
    cut = tmp_path / "cut.bin"
    cut.write_bytes(full[:len(full) // 2 + 1])
    cases["truncated DataFlash log: the message at byte"] = cut
    bad = bytearray(full)
    bad[len(full) // 2:len(full) // 2 + 40] = b"\x00" * 40
    (tmp_path / "bad.bin").write_bytes(bytes(bad))
    cases["corrupt DataFlash log: "] = tmp_path / "bad.bin"           # with the byte offset (checked below)
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"hello")
    cases["not a DataFlash log"] = junk
    for want, path in cases.items():
        with pytest.raises(LogError) as e:
            api.import_log(path, tmp_path / "x.mcap")
        assert want in str(e.value) and "\n" not in str(e.value), (want, str(e.value))
    from harness.experiment import dataflash
    with pytest.raises(LogError, match=r"corrupt DataFlash log: .* at byte \d+"):
        dataflash.check_file(tmp_path / "bad.bin")
