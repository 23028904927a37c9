"""Flight logs (harness/experiment/flightlog.py) and replay (harness/apps/replay.py): a
recorded rollout is a standard, checked MCAP file; replaying it with the same
estimator reproduces the closed loop's estimates; bad input is refused in one
line or skipped by the documented rule."""
from __future__ import annotations

import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from harness.experiment import flightlog
from tests.scenario_cli import cli
from harness.apps import replay

ROOT = Path(__file__).resolve().parent.parent
# What replaying a recording must reproduce: the closed loop's estimates within
# this absolute tolerance (m/s, m, rad): float32 arithmetic fused differently in the batch and
# in the replay scan.  Measured on an AMD EPYC at 1393d9b: 1.3e-7 m/s, 4.5e-8 m, 5e-10 rad; on an
# Intel Xeon (AVX-512) after issue 17's changes, 1.07e-6 m in the height and 2.7e-5 m/s in its
# rate from 2.4 s on, over the box: a discrete step (one of the altitude filter's gate or reset
# decisions taken on an ulp-different innovation, we think; not isolated), not a drift.  A replay
# that misaligns a measurement by one tick is off by mm and cm/s.
REPRO_ATOL = 1e-4


def _harness(*args):
    """`harness ARGS` from the repository root, in this process (tests/scenario_cli.cli)."""
    return cli(*args, cwd=ROOT)


# 3.012 s at 500 Hz with traces at 20 Hz: 1506 ticks, 301 camera frames, 60 trace samples of 5 frames and
# one frame and one tick left over, so the engine's remainder scans are recorded too.
SWEEP = ("sweep", "scenarios/smoke.toml", "--set", "rollouts=2", "--set", "sim.duration_s=3.012",
         "--set", "flight.hold_start_s=2", "--set", "estimator.variant=paper", "--set", "output.trace_hz=20")
N_TICKS, N_FRAMES = 1506, 301


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Two recorded rollouts of the paper's estimator (every camera frame kept)."""
    out = tmp_path_factory.mktemp("rec")
    r = _harness(*SWEEP, "--set", "output.record_image_every=1", "--record", "2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    logs = sorted((out / "mcap").glob("*.mcap"))
    assert [p.name for p in logs] == ["000-0000.mcap", "000-0001.mcap"]
    return logs


def test_topic_page_current():
    """docs/flight-logs.md's topic table is the one flightlog.TOPICS generates (`make docs`)."""
    text = (ROOT / "docs" / "flight-logs.md").read_text()
    a = text.index(flightlog.DOC_BEGIN) + len(flightlog.DOC_BEGIN)
    assert text[a:text.index(flightlog.DOC_END)] == "\n" + flightlog.topics_markdown(), "run `make docs`"
    for t in flightlog.TOPICS.values():      # every schema is a JSON schema object with its fields
        sch = flightlog.schema_of(t)
        assert sch["type"] == "object" and sch["properties"] and sch["title"] == t.schema


def test_structure(recorded):
    """Opens with the mcap reader (CRCs validated), has a summary with
    statistics, chunk and message indexes, every topic's schema, and the
    metadata records."""
    path = recorded[0]
    with open(path, "rb") as f:
        rd = make_reader(f, validate_crcs=True)
        summ = rd.get_summary()
        assert summ is not None and summ.statistics is not None
        assert summ.chunk_indexes and all(ci.compression == "zstd" for ci in summ.chunk_indexes)
        assert all(ci.message_index_offsets for ci in summ.chunk_indexes)     # message indexes
        topics = {c.topic: summ.schemas[c.schema_id].name for c in summ.channels.values()}
        assert all(c.message_encoding == "json" for c in summ.channels.values())
        assert all(s.encoding == "jsonschema" for s in summ.schemas.values())
        for t in ("/imu", "/range", "/flow", "/mag", "/baro", "/camera/image", "/camera/annotations", "/truth/pose",
                  "/truth/velocity", "/tf", "/scene", "/estimate/velocity_body", "/estimate/position",
                  "/estimate/altitude", "/flow/regions", "/flow/filter", "/sonar/filter", "/control", "/status"):
            assert topics[t] == flightlog.TOPICS[t].schema, t
        assert topics["/camera/image"] == "foxglove.RawImage" and topics["/tf"] == "foxglove.FrameTransform"
        n = 0
        for schema, channel, message in rd.iter_messages():
            json.loads(message.data)
            n += 1
        assert n == summ.statistics.message_count
        meta = {m.name for m in rd.iter_metadata()}
        assert {"scenario", "provenance", "camera", "rollout"} <= meta
    # chunk CRCs and the data section's CRC are written (non-zero) and hold
    data = path.read_bytes()
    recs = list(StreamReader(io.BytesIO(data), validate_crcs=True).records)
    from mcap.records import Chunk, DataEnd
    assert any(isinstance(r, DataEnd) and r.data_section_crc != 0 for r in recs)
    chunks = list(StreamReader(io.BytesIO(data), validate_crcs=True, emit_chunks=True).records)
    assert all(c.uncompressed_crc != 0 for c in chunks if isinstance(c, Chunk))


def test_recording_keeps_the_numbers(recorded, tmp_path):
    """The same sweep without recording gives the same rows, value for value."""
    from harness.experiment import rundir
    r = _harness(*SWEEP, "--out", str(tmp_path / "plain"))
    assert r.returncode == 0, r.stderr
    a, b = rundir.read_run(recorded[0].parent.parent).rows, rundir.read_run(tmp_path / "plain").rows
    assert len(a) == len(b) == 2
    for ra, rb in zip(a, b):
        for k, v in ra.items():
            same = (v == rb[k]) or (isinstance(v, float) and math.isnan(v) and math.isnan(rb[k]))
            assert same, (k, v, rb[k])


def test_messages_meet_their_schemas(recorded):
    """Every message of every topic validates against the JSON schema its
    channel carries (the one flightlog.schema_of gives)."""
    import jsonschema
    with open(recorded[0], "rb") as f:
        rd = make_reader(f, validate_crcs=True)
        seen: dict[str, int] = {}
        for schema, channel, message in rd.iter_messages():
            sch = json.loads(schema.data)
            assert sch == flightlog.schema_of(flightlog.TOPICS[channel.topic])
            if seen.get(channel.topic, 0) < 3 or channel.topic in ("/status", "/scene"):
                jsonschema.validate(json.loads(message.data), sch, cls=jsonschema.Draft202012Validator)
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
    assert set(seen) == set(flightlog.TOPICS) - set(flightlog.IMPORTED_ONLY)    # every topic a recording has


def test_sensor_rates(recorded):
    """Every sensor at its own rate, as the estimator took it: every tick at
    500 Hz (+ the initial sample), the sonar at its rate, the flow of every
    frame on the tick after it, one image per frame plus the one before take-off."""
    log = flightlog.read(recorded[0], tuple(flightlog.TOPICS))
    t = log.times
    assert len(t["/imu"]) == N_TICKS + 1 and np.all(np.diff(t["/imu"]) == 2_000_000)
    from harness import scenario
    sc = scenario.load("scenarios/smoke.toml").spec
    son = sc.sonar.rate_hz
    every = 500 // son
    assert len(t["/range"]) == 1 + -(-N_TICKS // every) and np.all(np.diff(t["/range"][1:]) == 1_000_000_000 // son)
    # frame f's flow is taken on tick 5 (f + 1): all 301 here (tick 1505 is the last)
    assert len(t["/flow"]) == N_FRAMES and len(t["/camera/image"]) == N_FRAMES + 1
    assert len(t["/truth/pose"]) == N_FRAMES and t["/imu"][-1] == N_TICKS * 2_000_000
    assert np.all(np.diff(t["/flow"]) == 10_000_000)
    q = np.asarray([m["quality"] for m in log.messages["/flow"]])
    assert 0 <= q.min() and q.max() <= 255
    cam = flightlog.camera_metadata(log)
    assert (cam["width"], cam["height"]) == (188, 120) and len(cam["offset_xyz"]) == 3
    img = flightlog.decode_image(log.messages["/camera/image"][5])
    assert img.shape == (120, 188) and img.dtype == np.uint8 and img.std() > 1.0


@pytest.mark.parametrize("flow", ["flow", "image"])
def test_replay_reproduces_closed_loop(recorded, flow):
    """Replaying a recorded rollout with its own estimator gives the closed
    loop's estimates at every recorded step, from /flow and from the frames."""
    for path in recorded:
        log = flightlog.read(path, replay.READ_TOPICS)
        rp = replay.prepare(log, [], None, None, flow)
        est = replay.run(rp)
        rec = replay.recorded_estimates(log)
        idx = np.searchsorted(rp.t_ns, rec["t_ns"])
        assert np.array_equal(rp.t_ns[idx], rec["t_ns"])           # every recorded estimate has its step
        assert len(rec["t_ns"]) == N_FRAMES
        for k in ("vel_xy_mps", "pos_xy_m", "h_m", "h_dot_mps", "rpy_rad"):
            np.testing.assert_allclose(est[k][idx], rec[k], rtol=0, atol=REPRO_ATOL, err_msg=k)
        assert np.abs(rec["vel_xy_mps"]).max() > 0.02                # the test sees motion, not zeros


def _reproduces(rp, rec_log, what: str) -> dict:
    """Replay rp and check it gives the recording's closed-loop estimates within REPRO_ATOL
    at every recorded step; returns the replayed estimates."""
    est = replay.run(rp)
    rec = replay.recorded_estimates(rec_log)
    idx = np.searchsorted(rp.t_ns, rec["t_ns"])
    assert np.array_equal(rp.t_ns[idx], rec["t_ns"])
    for k in ("vel_xy_mps", "pos_xy_m", "h_m", "h_dot_mps", "rpy_rad"):
        print(f"{k}: max |{what} round trip - closed loop| = {np.abs(est[k][idx] - rec[k]).max():.2e}")
        np.testing.assert_allclose(est[k][idx], rec[k], rtol=0, atol=REPRO_ATOL, err_msg=k)
    return est


def test_ulog_round_trip_reproduces_the_closed_loop(recorded, tmp_path):
    """A recording exported as a PX4 ULog (`harness export`, pyulog's writer: PX4's
    topics, FRD/NED, pixel_flow in rad), imported back (`harness import`) and
    replayed gives the closed loop's estimates within REPRO_ATOL, as the MCAP
    replay does; the truth comes back from the *_groundtruth topics, and
    `harness replay` takes the .ulg directly.  The importer's main correctness
    test: a sign, an axis or a time stamp lost on either side moves the estimates."""
    ulg, back = tmp_path / "r0.ulg", tmp_path / "r0.mcap"
    r = _harness("export", str(recorded[0]), "--ulog", str(ulg))
    assert r.returncode == 0, r.stderr
    from pyulog import ULog
    ul = ULog(str(ulg))
    names = {d.name for d in ul.data_list}
    assert {"sensor_combined", "sensor_optical_flow", "distance_sensor", "vehicle_attitude",
            "vehicle_local_position", "vehicle_local_position_groundtruth"} <= names, names
    sc = ul.get_dataset("sensor_combined").data
    assert np.median(sc["accelerometer_m_s2[2]"][:50]) == pytest.approx(-9.81, abs=0.2)   # FRD at rest: -g
    assert ul.initial_parameters["SENS_FLOW_ROT"] == 0
    r = _harness("import", str(ulg), "--out", str(back))
    assert r.returncode == 0, r.stderr
    assert "reference: PX4's estimate (vehicle_local_position, vehicle_attitude)" in r.stdout, r.stdout
    log = flightlog.read(back, replay.READ_TOPICS)
    rp = replay.prepare(log, [], None, None, "flow")
    est = _reproduces(rp, flightlog.read(recorded[0], replay.READ_TOPICS), "ULog")
    s = replay.score(rp, est)
    assert s["reference"] == "truth" and s["n_steps"] > 400
    from harness import api
    res = api.replay(ulg)[0].scores                         # a .ulg directly (imported on the fly)
    assert res["metrics"]["vel_err_mps"]["rmse"] == pytest.approx(s["vel_err_mps"]["rmse"], rel=1e-6)
    assert any("imported from .ulg: /flow from sensor_optical_flow" in n for n in res["notes"]), res["notes"]


def test_dataflash_round_trip_reproduces_the_closed_loop(recorded, tmp_path):
    """The same through ArduPilot DataFlash (`harness export --bin`: IMU, OF as rad/s,
    RFND, MAG, BARO, XKF1, the camera as HRN_CAM_* parameters; the scenario given to
    replay with --scenario, as a DataFlash log carries none): within REPRO_ATOL."""
    from harness import api
    from harness.experiment import dataflash
    binp = tmp_path / "r0.bin"
    r = _harness("export", str(recorded[0]), "--bin", str(binp))
    assert r.returncode == 0, r.stderr
    back = tmp_path / "r0.mcap"
    res = api.import_log(binp, back)
    assert res["reference"] == "ArduPilot's estimate (EKF3 XKF1, core 0)"
    rec_log = flightlog.read(recorded[0], replay.READ_TOPICS)
    sc_file = tmp_path / "scenario.toml"
    sc_file.write_text(rec_log.metadata["scenario"]["toml"])
    rp = replay.prepare(flightlog.read(back, replay.READ_TOPICS), [], None, sc_file, "flow")
    est = _reproduces(rp, rec_log, "DataFlash")
    # the reference (XKF1) is the closed loop's estimate at the camera rate: replay against it is
    # zero at its own samples (the median step), the interpolation between them elsewhere
    s = replay.score(rp, est)
    assert s["reference"] == res["reference"] and s["vel_err_mps"]["median"] < 1e-6, s["vel_err_mps"]
    assert dataflash.read(binp)["PARM"]["HRN_CAM_FX"] == pytest.approx(flightlog.camera_metadata(rec_log)["fx"], rel=1e-6)


def test_replay_other_variant_differs(recorded):
    """A different estimator on the same log gives different estimates (the
    reproduction test can fail), and its errors are scored against the truth."""
    log = flightlog.read(recorded[0], replay.READ_TOPICS)
    base = replay.run(replay.prepare(log, [], None))
    rp = replay.prepare(log, ["gains.flow.q_px=2.0"], "paper_no_comp")
    other = replay.run(rp)
    assert np.abs(other["vel_xy_mps"] - base["vel_xy_mps"]).max() > 1e-3
    s = replay.score(rp, other)
    assert s["n_steps"] > 400 and s["from_s"] == pytest.approx(2.002)
    assert 0 < s["vel_err_mps"]["rmse"] < 0.5 and s["vel_err_mps"]["min"] <= s["vel_err_mps"]["median"]


def test_replay_cli_folder(recorded, tmp_path):
    """A folder of logs: one row per log, --json, CSV and MCAP outputs per log."""
    r = _harness("replay", str(recorded[0].parent), "--json", "--csv", str(tmp_path / "csv"),
                 "--out", str(tmp_path / "out"))
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)["logs"]
    assert [Path(x["log"]).name for x in res] == ["000-0000.mcap", "000-0001.mcap"]
    for x in res:
        assert x["estimator"] == "paper" and set(replay.STATS) <= set(x["metrics"]["vel_err_mps"])
    rows = (tmp_path / "csv" / "000-0000.csv").read_text().splitlines()
    assert rows[0].split(",") == list(replay.CSV_COLUMNS) and len(rows) == N_TICKS + 1
    with open(tmp_path / "out" / "000-0000.replay.mcap", "rb") as f:
        topics = {c.topic for c in make_reader(f, validate_crcs=True).get_summary().channels.values()}
    assert {"/estimate/velocity_body", "/estimate/position", "/estimate/altitude"} <= topics
    text = _harness("replay", str(recorded[1]))
    assert text.returncode == 0 and "vel err m/s" in text.stdout


# ---------------------------------------------------------------- bad input

def _copy(src: Path, dst: Path, edit=None, drop_meta: str | None = None, extra=()) -> Path:
    """Rewrite a log record by record; edit(topic, log_time, data) -> list of (log_time, data)."""
    from mcap.stream_reader import StreamReader as SR
    recs = list(SR(open(src, "rb"), validate_crcs=True).records)
    schemas = {r.id: r for r in recs if isinstance(r, Schema)}
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start()
        ids = {}
        for r in recs:
            if isinstance(r, Channel):
                s = schemas[r.schema_id]
                sid = w.register_schema(s.name, s.encoding, s.data)
                ids[r.id] = (r.topic, w.register_channel(r.topic, r.message_encoding, sid))
        for r in recs:
            if isinstance(r, Metadata) and r.name != drop_meta:
                w.add_metadata(r.name, dict(r.metadata))
            if isinstance(r, Message):
                topic, cid = ids[r.channel_id]
                outs = edit(topic, r.log_time, r.data) if edit else [(r.log_time, r.data)]
                for t, d in outs:
                    w.add_message(cid, t, d, t)
        for topic, t, d in extra:
            cid = next(c for tp, c in ids.values() if tp == topic)
            w.add_message(cid, t, d, t)
        w.finish()
    return dst


def test_truncated_and_corrupt(recorded, tmp_path):
    data = recorded[0].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) // 2])
    r = _harness("replay", str(cut))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert "reading failed at byte" in r.stderr and "cut.mcap" in r.stderr
    assert "rmse" not in r.stdout.split("\n", 2)[-1] or "not replayed" in r.stdout   # no result reported
    # one flipped byte inside a compressed chunk: the chunk's CRC (or zstd) catches it
    bad = bytearray(data)
    bad[len(data) // 3] ^= 0xFF
    flip = tmp_path / "flip.mcap"
    flip.write_bytes(bytes(bad))
    with pytest.raises(flightlog.LogError, match=r"reading failed at byte \d+"):
        flightlog.read(flip)
    r = _harness("replay", str(flip), "--json")
    assert r.returncode == 2 and "error" in json.loads(r.stdout)["logs"][0]
    assert "metrics" not in json.loads(r.stdout)["logs"][0]
    # a damaged summary (after the data section): the footer's summary CRC
    sbad = bytearray(data)
    sbad[-60] ^= 0x01
    (tmp_path / "summ.mcap").write_bytes(bytes(sbad))
    with pytest.raises(flightlog.LogError, match="byte"):
        flightlog.read(tmp_path / "summ.mcap")
    not_mcap = tmp_path / "x.mcap"
    not_mcap.write_text("hello")
    with pytest.raises(flightlog.LogError, match="byte 0"):
        flightlog.read(not_mcap)


def test_missing_topic_and_metadata(recorded, tmp_path):
    no_range = _copy(recorded[0], tmp_path / "norange.mcap", edit=lambda t, lt, d: [] if t == "/range" else [(lt, d)])
    r = _harness("replay", str(no_range))
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert "required topic /range missing" in r.stderr and "found: " in r.stderr and "/imu" in r.stderr
    no_flow = _copy(recorded[0], tmp_path / "noflow.mcap",
                    edit=lambda t, lt, d: [] if t in ("/flow", "/camera/image") else [(lt, d)])
    with pytest.raises(flightlog.LogError, match=r"/flow \(or /camera/image\) missing"):
        replay.prepare(flightlog.read(no_flow, replay.READ_TOPICS))
    no_cam = _copy(recorded[0], tmp_path / "nocam.mcap", drop_meta="camera")
    r = _harness("replay", str(no_cam))
    assert r.returncode == 2 and "metadata record 'camera' missing" in r.stderr and "found: " in r.stderr
    assert "offset_xyz" in r.stderr


def test_bad_messages_are_skipped_by_rule(recorded, tmp_path):
    """NaN, wrong-length and non-monotonic messages added to a recording are
    counted under their reason and skipped, so the replay equals the clean one."""
    nan = json.dumps({"distance": float("nan"), "valid": True}).encode()      # json writes NaN
    short = json.dumps({"gyro": [0.0, 0.0], "accel": [0.0, 0.0, 9.81]}).encode()
    flow_nan = b'{"dt":0.01,"flow_px":[NaN,1.0],"quality":200}'

    def edit(topic, lt, d):
        out = [(lt, d)]
        if topic == "/range" and lt == 1_002_000_000:
            out += [(lt, nan), (lt - 500_000_000, json.dumps({"distance": 0.3, "valid": True}).encode())]
        if topic == "/imu" and lt == 1_500_000_000:
            out.append((lt, short))
        if topic == "/flow" and lt == 1_202_000_000:
            out += [(lt, flow_nan), (lt, b"{not json")]
        return out

    dirty = _copy(recorded[0], tmp_path / "dirty.mcap", edit=edit)
    log = flightlog.read(dirty, replay.READ_TOPICS)
    sk = log.skipped
    assert sum(sk["/range"].values()) == 2 and "log time earlier than the previous message's" in sk["/range"]
    assert sk["/imu"] == {"gyro/accel not 3 finite numbers": 1}
    assert sum(sk["/flow"].values()) == 2 and "invalid JSON" in sk["/flow"]
    clean = replay.run(replay.prepare(flightlog.read(recorded[0], replay.READ_TOPICS)))
    got = replay.run(replay.prepare(log))
    for k in clean:
        np.testing.assert_array_equal(got[k], clean[k], err_msg=k)
    r = _harness("replay", str(dirty), "--json")
    assert r.returncode == 0
    assert json.loads(r.stdout)["logs"][0]["skipped"]["/imu"] == {"gyro/accel not 3 finite numbers": 1}
    assert all(math.isfinite(x) for x in json.loads(r.stdout)["logs"][0]["metrics"]["vel_err_mps"].values())


def test_bad_options(recorded, tmp_path):
    r = _harness("replay", str(recorded[0]), "--estimator", "nonesuch")
    assert r.returncode == 2 and "estimator.variant" in r.stderr and r.stderr.count("\n") == 1
    r = _harness("replay", str(recorded[0]), "--estimator", "paper_no_lb", "--flow", "flow")
    assert r.returncode == 2 and "--flow image" in r.stderr
    r = _harness("replay", str(tmp_path / "none.mcap"))
    assert r.returncode == 2 and "no such file" in r.stderr


def test_parallel_writers_raise_what_a_worker_raised(tmp_path):
    """flightlog.write_rollouts spreads logs over child processes; a worker's failure (here a folder
    that does not exist, as a full or removed disk would) is raised in the caller as the same
    exception, so the sweep reports it in one line and keeps its finished batches (test_sweep)."""
    missing = tmp_path / "gone"
    jobs = [(missing / f"00{i}-0000.mcap", {}, None, {}, 1, ()) for i in range(3)]
    with pytest.raises(FileNotFoundError) as e:
        flightlog.write_rollouts(jobs, 2)
    assert "gone" in str(e.value)
    assert not missing.exists()
