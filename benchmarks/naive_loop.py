"""The naive per-rollout loop that issue 21's CPU item measures the engine against.

What a user would write without a vectorised engine: for each rollout, a plain
Python loop of MuJoCo's C ``mj_step`` at the physics rate and, at the camera
rate, OpenCV's ``warpPerspective`` render of the floor texture and
``calcOpticalFlowPyrLK`` at the region centres, with the same image size,
texture, photometry and flow settings as the engine's scenario (the reference
engine's own :meth:`~harness.engine.reference.ReferenceEngine.render` and
:meth:`~harness.engine.reference.ReferenceEngine.region_flow`).

It is a floor on such a loop's work, not a model of the system: the vehicle is
held by a numpy PD cascade on the true state (no sensors, no estimators, no
wind or drag, no metrics), so a loop that did the rest would only be slower.
Rollouts are spread over one process per CPU core (OpenCV single-threaded in
each), as the engine spreads its batch over the cores.

    python benchmarks/naive_loop.py --camera-hz 50 --rollouts 8 --duration 4
prints one JSON line: flight-s per wall-s over all workers, and per stage.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "paper_table.toml"


def _setup(camera_hz: int, rollouts: int, duration_s: float):
    sys.path.insert(0, str(ROOT))
    from harness import scenario
    from harness.engine import params, reference
    from harness.experiment import runner
    sets = ["design.cases=[]", "estimator.variant=paper", "output.trace_rollouts=[]", f"rollouts={rollouts}",
            f"sim.duration_s={duration_s}", f"flight.hold_start_s={min(1.0, duration_s / 2)}",
            f"camera.rate_hz={camera_hz}"]
    sc = scenario.load(SCENARIO, sets).spec
    st = params.static_of(sc)
    eng = runner.engine(st)
    p = params.batch_params([(0, sc, 0, rollouts)], rollouts, sc.seed, eng.geo)
    bank, _ = params.texture_bank([sc])
    return sc, st, p, np.asarray(bank), reference


def _worker(args) -> dict:
    """Fly rollouts [i0, i1) one after another; returns wall and stage seconds."""
    camera_hz, rollouts, duration_s, i0, i1 = args
    import cv2
    cv2.setNumThreads(1)
    os.environ["JAX_PLATFORMS"] = "cpu"
    import jax
    import mujoco
    sc, st, p, bank, reference = _setup(camera_hz, rollouts, duration_s)
    from estimators import flow as est_flow
    from harness.world import camera, control, textures
    ref = reference.ReferenceEngine(st)
    geo = ref.geo
    mix_inv = control.mixer_inverse(np.asarray(geo.rotor_pos_b, np.float64), np.asarray(geo.rotor_spin, np.float64),
                                    float(geo.torque_per_thrust_m))
    H, W = st.cam_shape
    h_set, g, dt = float(sc.flight.altitude_setpoint_m), 9.81, st.dt_s
    stage = {"physics": 0.0, "control": 0.0, "render": 0.0, "flow": 0.0}
    wall = 0.0
    for i in range(i0, i1):
        pi = jax.device_get(jax.tree_util.tree_map(lambda x: x[i], p))   # plain numpy, before the clock starts
        levels = reference.mip_levels(bank, int(pi.camera.tex_id))
        cp, fp = pi.camera, pi.flow
        f_px, texel, fw = float(cp.f_px), float(cp.texel_m), float(cp.full_well_e)
        gain, read2 = float(cp.exposure) * fw, float(cp.read_noise_e) ** 2
        cam_b = np.asarray(cp.pos_b_m, np.float64)
        r = int(fp.region_px)
        centres = est_flow.region_centres(H, W, r).reshape(-1, 1, 2)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(fp.iters), 1e-3)
        m = ref.model(pi)
        d = mujoco.MjData(m)
        d.qpos[:] = [0.0, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0]
        mass = float(pi.vehicle.mass_kg)
        jx, jy, jz = (float(v) for v in pi.vehicle.inertia_kgm2)
        t_max = float(pi.vehicle.thrust_max_n)
        rng = np.random.default_rng(i)

        def render(qpos):
            # the floor texture by the floor-to-image homography at the nadir footprint's mip level,
            # then shot and read noise (one Gaussian of their summed variance) and an 8-bit ADC
            Hm = camera.homography_floor_to_image(qpos, cam_b, f_px, W, H)
            R, c_w = camera.camera_pose_world(qpos, cam_b)
            lod = float(camera.frame_lod(np.float64(c_w[2]), R[2, 2], f_px, texel))
            lvl = int(min(round(lod), textures.N_LEVELS - 1))
            sc_m = texel * 2.0 ** lvl
            S = np.array([[sc_m, 0.0, 0.5 * sc_m], [0.0, sc_m, 0.5 * sc_m], [0.0, 0.0, 1.0]])
            grey = cv2.warpPerspective(levels[lvl], Hm @ S, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            e = grey * gain
            noisy = e + np.sqrt(np.maximum(e, 0.0) + read2) * rng.standard_normal(e.shape, np.float32)
            return np.clip(noisy * (255.0 / fw), 0.0, 255.0).round().astype(np.uint8)

        t_start = time.perf_counter()
        prev = render(d.qpos)
        for k in range(st.n_steps):
            t0 = time.perf_counter()
            # PD cascade on the true state: position -> tilt -> body torques -> the mixer
            x, y, z, w, qx, qy, qz = d.qpos
            vx, vy, vz, p_, q_, r_ = d.qvel
            r20, r21, r22 = 2 * (qx * qz - w * qy), 2 * (qy * qz + w * qx), 1 - 2 * (qx * qx + qy * qy)
            h_sp = min(h_set, 0.5 * k * dt + 0.1)
            ax, ay = -2.0 * x - 2.5 * vx, -2.0 * y - 2.5 * vy
            thrust = mass * (4.0 * (h_sp - z) - 3.0 * vz + g) / max(r22, 0.5)
            roll, pitch = np.arctan2(r21, r22), -np.arcsin(min(max(r20, -1.0), 1.0))
            u = (thrust, jx * (60.0 * (-ay / g - roll) - 10.0 * p_), jy * (60.0 * (ax / g - pitch) - 10.0 * q_),
                 -5.0 * jz * r_)
            d.ctrl[:] = np.clip(mix_inv @ u, 0.0, t_max)
            t1 = time.perf_counter()
            mujoco.mj_step(m, d)
            t2 = time.perf_counter()
            stage["control"] += t1 - t0
            stage["physics"] += t2 - t1
            if (k + 1) % st.every_cam == 0:
                cur = render(d.qpos)
                t3 = time.perf_counter()
                cv2.calcOpticalFlowPyrLK(prev, cur, centres, None, winSize=(r, r), maxLevel=int(fp.levels) - 1,
                                         criteria=criteria, flags=cv2.OPTFLOW_LK_GET_MIN_EIGENVALS)
                prev = cur
                stage["render"] += t3 - t2
                stage["flow"] += time.perf_counter() - t3
        wall += time.perf_counter() - t_start
    return {"wall_s": wall, "stage_s": stage, "rollouts": i1 - i0, "final_z_m": float(d.qpos[2])}


def run(camera_hz: int, rollouts: int, duration_s: float, workers: int | None = None) -> dict:
    """Fly `rollouts` x `duration_s` s over `workers` processes (default: one per usable core)."""
    workers = workers or len(os.sched_getaffinity(0))
    bounds = np.linspace(0, rollouts, workers + 1).astype(int)
    jobs = [(camera_hz, rollouts, duration_s, int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
    ctx = mp.get_context("spawn")
    t0 = time.perf_counter()
    with ctx.Pool(len(jobs)) as pool:
        outs = pool.map(_worker, jobs)
    wall = time.perf_counter() - t0
    fly = max(o["wall_s"] for o in outs)     # the slowest worker's flying time (its setup and imports apart)
    stage = {k: sum(o["stage_s"][k] for o in outs) / (rollouts * duration_s) for k in outs[0]["stage_s"]}
    return {"camera_hz": camera_hz, "rollouts": rollouts, "duration_s": duration_s, "workers": len(jobs),
            "fly_s": fly, "wall_s": wall, "flight_s_per_s": rollouts * duration_s / fly,
            "stage_s_per_flight_s": stage, "final_z_m": [o["final_z_m"] for o in outs]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--camera-hz", type=int, default=50)
    ap.add_argument("--rollouts", type=int, default=8)
    ap.add_argument("--duration", type=float, default=4.0)
    ap.add_argument("--workers", type=int, default=None)
    a = ap.parse_args(argv)
    print(json.dumps(run(a.camera_hz, a.rollouts, a.duration, a.workers)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
