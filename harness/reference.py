"""The per-rollout reference engine (``--engine reference``): one rollout at
a time on the CPU, as a Python loop around MuJoCo's C engine and OpenCV.

* physics: the same MJCF stepped by ``mujoco.mj_step`` (float64), with this
  rollout's mass, inertia, motor lag and thrust limit set on its MjModel;
* frames: the floor texture warped by the camera-to-floor homography with
  ``cv2.warpPerspective`` (wrapping borders tile the floor), at the mip level
  of the nadir footprint (two levels blended), then the same photometry as
  harness/camera.py (illumination, shot and read noise, ADC) drawn with numpy;
* flow: ``cv2.calcOpticalFlowPyrLK`` at the region centres (window = region,
  ``levels - 1`` pyramid levels, ``iters`` iterations); a region is textured
  when its structure tensor's smaller eigenvalue per pixel (central
  differences, as in estimators/flow.py) exceeds ``flow.min_eig``;
* everything else is the MJX engine's own code for one rollout, jitted:
  sensors, estimators, controller, wind and wrench
  (:meth:`harness.sim.Engine.before_physics`), failure and metrics
  (:meth:`~harness.sim.Engine.after_physics`), the Liang-Barsky filter and
  averaging (:func:`estimators.flow.sensor_output`) and the frame hand-over
  (:meth:`~harness.sim.Engine.take_flow`).

It is the cross-check of the vectorised engine (tests/test_reference.py) and
the baseline of every throughput figure (benchmarks/bench.py).  Not
supported (a one-line error): box obstacles, people walking, flow.method
"sad" and flow.levels > 1 with regions that do not halve evenly.
"""
from __future__ import annotations

import copy
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from estimators import flow as est_flow
from estimators.struct import pytree
from harness import config, sim, textures, vehicle


class ReferenceError(config.ScenarioError):
    """A scenario the reference engine does not model (one line, exit 2)."""


@pytree
class Body:
    """What the closed loop reads of mjx.Data, held for the C engine's body."""
    qpos: jnp.ndarray          # (7,) free joint: position m world ENU, quat_wxyz
    qvel: jnp.ndarray          # (6,) linear m/s world, angular rad/s body
    act: jnp.ndarray           # (4,) rotor thrusts N (first-order lag state)
    ctrl: jnp.ndarray          # (4,) N
    xfrc_applied: jnp.ndarray  # (nbody, 6) world


def camera_seed(p: sim.Params) -> int:
    """The numpy seed of a rollout's camera noise, from its camera stream key."""
    return int(np.asarray(jax.random.key_data(p.keys[sim.STREAMS.index("camera")])).ravel()[-1])


def check_supported(sc: config.Scenario) -> None:
    where = f"scenario {sc.name}"
    if sc.world.boxes:
        raise ReferenceError(f"{where}: world.boxes: the reference engine flies over a flat floor only")
    if sc.camera.people:
        raise ReferenceError(f"{where}: camera.people: not rendered by the reference engine")
    if sc.flow.method != "lk":
        raise ReferenceError(f"{where}: flow.method: the reference engine uses OpenCV's LK (\"lk\"), "
                             f"got {sc.flow.method!r}")


@dataclasses.dataclass
class Rollout:
    """One finished rollout: final SimState (Body in place of mjx.Data) and timings."""
    state: sim.SimState
    wall_s: float
    stage_s: dict[str, float]   # physics, render, flow, loop (sensors+estimation+control, jitted)


class ReferenceEngine:
    """The reference closed loop for one static configuration."""

    def __init__(self, static: sim.Static):
        self.static = static
        self.eng = sim.Engine(static)
        self.mj0 = vehicle.load_mjmodel(static.physics_hz)
        self.geo = self.eng.geo
        self._init = jax.jit(self._init_fn)
        self._pre = jax.jit(self.eng.before_physics)
        self._post = jax.jit(self.eng.after_physics)
        self._take = jax.jit(self.eng.take_flow)
        self._sensor = jax.jit(est_flow.sensor_output)

    def _init_fn(self, p: sim.Params) -> sim.SimState:
        s = self.eng.init(p)
        d = s.data
        return s.replace(data=Body(qpos=d.qpos, qvel=d.qvel, act=d.act, ctrl=d.ctrl, xfrc_applied=d.xfrc_applied))

    # ------------------------------------------------------------ pieces
    def model(self, p: sim.Params):
        """This rollout's MjModel (as vehicle.model_with does for MJX)."""
        m = copy.deepcopy(self.mj0)
        b = self.geo.body_id
        m.body_mass[b] = float(p.vehicle.mass_kg)
        m.body_inertia[b] = np.asarray(p.vehicle.inertia_kgm2, np.float64)
        m.actuator_dynprm[:, 0] = float(p.vehicle.motor_tau_s)
        m.actuator_ctrlrange[:, 1] = float(p.vehicle.thrust_max_n)
        return m

    def render(self, qpos: np.ndarray, t_s: float, rng: np.random.Generator, p: sim.Params,
               levels: list[np.ndarray]) -> np.ndarray:
        """One frame (H, W) float32 DN, OpenCV warp of the floor texture."""
        import cv2
        H, W = self.static.cam_shape
        cp = p.camera
        f_px, texel = float(cp.f_px), float(cp.texel_m)
        Hm = _homography(qpos, np.asarray(cp.pos_b_m, np.float64), f_px, W, H)
        # Nadir footprint (m per pixel) -> level of detail, as camera.render does per pixel.
        R = _rotmat(qpos[3:7])
        cam_z = qpos[2] + (R @ np.asarray(cp.pos_b_m, np.float64))[2]
        lod = np.log2(max(cam_z / f_px / texel, 1.0))
        l0 = int(min(np.floor(lod), textures.N_LEVELS - 1))
        l1 = min(l0 + 1, textures.N_LEVELS - 1)
        w1 = float(np.clip(lod - l0, 0.0, 1.0))
        grey = np.zeros((H, W), np.float32)
        for lvl, w in ((l0, 1.0 - w1), (l1, w1)):
            if w == 0.0:
                continue
            sc = texel * 2.0 ** lvl      # texel (i, j) centre at ((i + 0.5) sc, (j + 0.5) sc) m
            S = np.array([[sc, 0.0, 0.5 * sc], [0.0, sc, 0.5 * sc], [0.0, 0.0, 1.0]])
            grey += w * cv2.warpPerspective(levels[lvl], Hm @ S, (W, H), flags=cv2.INTER_LINEAR,
                                            borderMode=cv2.BORDER_WRAP)
        illum = 1.0 + float(cp.flicker_amp) * np.sin(2 * np.pi * float(cp.flicker_hz) * t_s)
        fw = float(cp.full_well_e)
        e = grey.astype(np.float64) * illum * float(cp.exposure) * fw * (1.0 - float(cp.blackout))
        noisy = e + np.sqrt(np.maximum(e, 0.0)) * rng.standard_normal(e.shape) \
            + float(cp.read_noise_e) * rng.standard_normal(e.shape)
        dn = np.clip(noisy / fw, 0.0, 1.0) * 255.0
        adc = float(cp.adc_levels)
        if adc > 0:
            dn = np.round(dn * (adc / 255.0)) * (255.0 / adc)
        return dn.astype(np.float32)

    def region_flow(self, prev: np.ndarray, cur: np.ndarray, p: sim.Params) -> tuple[np.ndarray, np.ndarray]:
        """OpenCV's pyramidal LK at the region centres: (d (n, 2) px/frame, valid (n,))."""
        import cv2
        fp = p.flow
        H, W = prev.shape
        r = fp.region_px
        centres = est_flow.region_centres(H, W, r)
        a8 = np.clip(np.round(prev), 0, 255).astype(np.uint8)
        b8 = np.clip(np.round(cur), 0, 255).astype(np.uint8)
        nxt, status, _ = cv2.calcOpticalFlowPyrLK(
            a8, b8, centres.reshape(-1, 1, 2), None, winSize=(r, r), maxLevel=fp.levels - 1,
            criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, fp.iters, 1e-3))
        d = nxt.reshape(-1, 2) - centres
        finite = np.all(np.isfinite(d), -1)
        d = np.where(finite[:, None], d, 0.0).astype(np.float32)
        valid = (status.ravel() == 1) & finite & (_min_eig(prev, centres, r) > float(fp.min_eig)) \
            & (np.linalg.norm(d, axis=-1) <= float(fp.max_flow_px))
        return d, valid

    def warm(self, p: sim.Params) -> float:
        """Compile the jitted pieces for this Params structure (one call of
        each); returns the seconds it took."""
        t0 = time.perf_counter()
        s = self._init(p)
        mid, _, _ = self._pre(s, jnp.int32(0), p)
        s = self._post(s, mid, s.data, jnp.int32(0), p)
        if self.static.camera:
            n = len(est_flow.region_centres(*self.static.cam_shape, p.flow.region_px))
            fp, q, _, _, _ = self._sensor(jnp.zeros((n, 2), jnp.float32), jnp.zeros(n, bool), p.flow)
            s = self._take(s, fp, q, jnp.int32(0), p)
        jax.block_until_ready(s)
        return time.perf_counter() - t0

    # ------------------------------------------------------------ one rollout
    def fly(self, p: sim.Params, levels: list[np.ndarray] | None, camera_seed: int) -> Rollout:
        """Fly one rollout (p: unbatched Params; levels: the floor's mip
        levels, float32 (n, n) each, or None without a camera)."""
        import mujoco
        st = self.static
        t_start = time.perf_counter()
        stage = {"physics": 0.0, "render": 0.0, "flow": 0.0, "loop": 0.0}
        m = self.model(p)
        d = mujoco.MjData(m)
        s = self._init(p)
        d.qpos[:] = np.asarray(s.data.qpos, np.float64)
        d.qvel[:] = 0.0
        d.act[:] = 0.0
        rng = np.random.default_rng(camera_seed)
        prev = None
        if st.camera:
            prev = self.render(np.asarray(d.qpos), 0.0, rng, p, levels)
        n_frames = st.n_steps // st.every_cam
        for k in range(st.n_steps):
            t0 = time.perf_counter()
            kk = jnp.int32(k)
            mid, cmd, xfrc = self._pre(s, kk, p)
            cmd, xfrc = np.asarray(cmd, np.float64), np.asarray(xfrc, np.float64)
            t1 = time.perf_counter()
            d.ctrl[:] = cmd
            d.xfrc_applied[:] = xfrc
            mujoco.mj_step(m, d)
            body = Body(qpos=jnp.asarray(d.qpos, jnp.float32), qvel=jnp.asarray(d.qvel, jnp.float32),
                        act=jnp.asarray(d.act, jnp.float32), ctrl=jnp.asarray(cmd, jnp.float32),
                        xfrc_applied=jnp.asarray(xfrc, jnp.float32))
            t2 = time.perf_counter()
            s = self._post(s, mid, body, kk, p)
            failed = bool(s.status.failed)
            t3 = time.perf_counter()
            stage["loop"] += (t1 - t0) + (t3 - t2)
            stage["physics"] += t2 - t1
            if failed:
                break      # frozen where it failed, as in the MJX engine
            if st.camera and (k + 1) % st.every_cam == 0 and (k + 1) // st.every_cam <= n_frames:
                kf = (k + 1) // st.every_cam - 1
                t4 = time.perf_counter()
                cur = self.render(np.asarray(d.qpos), (kf + 1) * st.every_cam * st.dt_s, rng, p, levels)
                t5 = time.perf_counter()
                dvec, valid = self.region_flow(prev, cur, p)
                flow_px, quality, _, _, _ = self._sensor(jnp.asarray(dvec), jnp.asarray(valid), p.flow)
                t6 = time.perf_counter()
                s = self._take(s, flow_px, quality, jnp.int32(kf), p)
                t7 = time.perf_counter()
                stage["render"] += t5 - t4
                stage["flow"] += t6 - t5
                stage["loop"] += t7 - t6
                prev = cur
        s = jax.block_until_ready(s)
        return Rollout(state=s, wall_s=time.perf_counter() - t_start, stage_s=stage)


def _rotmat(quat_wxyz) -> np.ndarray:
    import mujoco
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat_wxyz, np.float64))
    return R.reshape(3, 3)


def _homography(qpos, cam_pos_b, f_px, width, height):
    from harness import camera
    return camera.homography_floor_to_image(np.asarray(qpos, np.float64), cam_pos_b, f_px, width, height)


def _min_eig(img: np.ndarray, centres: np.ndarray, region: int) -> np.ndarray:
    """Smaller eigenvalue per pixel of each region's structure tensor (n,),
    central differences at the region's pixels (estimators/flow._lk_level)."""
    img = np.asarray(img, np.float64)
    Ix = np.zeros_like(img)
    Iy = np.zeros_like(img)
    Ix[:, 1:-1] = 0.5 * (img[:, 2:] - img[:, :-2])
    Iy[1:-1, :] = 0.5 * (img[2:, :] - img[:-2, :])
    out = np.empty(len(centres))
    h = (region - 1) / 2.0
    for i, (cx, cy) in enumerate(centres):
        x0, y0 = int(round(cx - h)), int(round(cy - h))
        gx, gy = Ix[y0:y0 + region, x0:x0 + region], Iy[y0:y0 + region, x0:x0 + region]
        a, b, c = (gx * gx).sum(), (gx * gy).sum(), (gy * gy).sum()
        out[i] = 0.5 * (a + c - np.sqrt(max((a - c) ** 2 + 4 * b * b, 0.0))) / (region * region)
    return out


def mip_levels(bank: np.ndarray, tex_id: int) -> list[np.ndarray]:
    """The mip levels of texture tex_id of a flat atlas bank (params.texture_bank)."""
    offsets, sizes = textures.atlas_layout()
    n = int(offsets[-1]) + int(sizes[-1]) ** 2
    atlas = np.asarray(bank[tex_id * n:(tex_id + 1) * n], np.float32)
    return [np.ascontiguousarray(atlas[o:o + s * s].reshape(s, s)) for o, s in zip(offsets, sizes)]
