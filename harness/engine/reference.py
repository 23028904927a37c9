"""The per-rollout reference engine (``--engine reference``): on the CPU, a
Python loop around MuJoCo's C engine and OpenCV, each rollout with its own
MjData, frames and flow (a batch's rollouts in lockstep, so the jitted loop
code below is one call per tick for all of them):

* physics: the same MJCF stepped by ``mujoco.mj_step`` (float64), with this
  rollout's mass, inertia, motor lag and thrust limit set on its MjModel;
* frames: the floor texture warped by the camera-to-floor homography with
  ``cv2.warpPerspective`` (wrapping borders tile the floor), at the mip level
  of the nadir footprint (two levels blended), then the same photometry as
  harness/world/camera.py (illumination, shot and read noise, ADC) drawn with numpy;
* flow: ``cv2.calcOpticalFlowPyrLK`` at the region centres (window = region,
  ``levels - 1`` pyramid levels, ``iters`` iterations); a region is textured
  when its structure tensor's smaller eigenvalue per pixel (central
  differences, as in estimators/flow.py) exceeds ``flow.min_eig``;
* everything else is the MJX engine's own code for one rollout, jitted:
  sensors, estimators, controller, wind and wrench
  (:meth:`harness.engine.sim.Engine.before_physics`), failure and metrics
  (:meth:`~harness.engine.sim.Engine.after_physics`), the Liang-Barsky filter and
  averaging (:func:`estimators.flow.sensor_output`) and the frame hand-over
  (:meth:`~harness.engine.sim.Engine.take_flow`).

It is the cross-check of the vectorised engine (tests/test_reference.py) and
the baseline of every throughput figure (benchmarks/bench.py).  Not
supported (a one-line error): box obstacles, people walking and
flow.method "sad".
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
from harness.world import camera, textures, vehicle
from harness import scenario
from harness.engine import sim


class ReferenceError(scenario.ScenarioError):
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


def check_supported(sc: scenario.Spec) -> None:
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


class Packer:
    """A pytree as one 1-D array per dtype, and back inside jit: the per-tick
    jitted call then passes a handful of arrays instead of a few hundred
    leaves (JAX's dispatch cost grows with the leaf count).  PRNG key leaves
    travel as their uint32 key data."""

    def __init__(self, tree):
        leaves, self.treedef = jax.tree_util.tree_flatten(tree)
        self.groups: list[str] = []
        self.meta = []   # (group, offset, shape, key_impl or None)
        sizes: dict[str, int] = {}
        for x in leaves:
            impl = None
            if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
                impl = jax.random.key_impl(x)
                x = jax.random.key_data(x)
            g = str(x.dtype)
            if g not in sizes:
                sizes[g] = 0
                self.groups.append(g)
            self.meta.append((g, sizes[g], tuple(x.shape), impl))
            sizes[g] += int(np.prod(x.shape, dtype=np.int64))

    def pack(self, tree) -> tuple:
        parts: dict[str, list] = {g: [] for g in self.groups}
        for x, (g, _, _, impl) in zip(jax.tree_util.tree_leaves(tree), self.meta):
            if impl is not None:
                x = jax.random.key_data(x)
            parts[g].append(jnp.ravel(x))
        return tuple(jnp.concatenate(parts[g]) if parts[g] else jnp.zeros(0) for g in self.groups)

    def unpack(self, arrays: tuple):
        flat = dict(zip(self.groups, arrays))
        leaves = []
        for g, off, shape, impl in self.meta:
            n = int(np.prod(shape, dtype=np.int64))
            x = flat[g][off:off + n].reshape(shape)
            leaves.append(jax.random.wrap_key_data(x, impl=impl) if impl is not None else x)
        return jax.tree_util.tree_unflatten(self.treedef, leaves)


class ReferenceEngine:
    """The reference closed loop for one static configuration."""

    def __init__(self, static: sim.Static):
        self.static = static
        self.eng = sim.Engine(static)
        self.mj0 = vehicle.load_mjmodel(static.physics_hz)
        self.geo = self.eng.geo
        self.n_regions = 0
        self._packers: tuple[Packer, Packer] | None = None
        self._start = self._tick = None
        self._compiled_for = None   # the Params structure (treedef, leaf shapes) _compile was built for

    def _init_fn(self, p: sim.Params) -> sim.SimState:
        s = self.eng.init(p)
        d = s.data
        return s.replace(data=Body(qpos=d.qpos, qvel=d.qvel, act=d.act, ctrl=d.ctrl, xfrc_applied=d.xfrc_applied))

    def _compile(self, p: sim.Params) -> None:
        """Build the two jitted calls for this Params structure, each over a batch of
        rollouts flown in lockstep (a leading axis on every argument but k, frame and first):
        start(P) -> C: the initial state;
        tick(C, P, qpos, qvel, act, cmd, xfrc, k, d, valid, frame, first) -> (C, cmd, xfrc, failed):
        unless `first`, tick k's failure check and metrics on the C engine's body and frame
        k // every_cam's flow when `frame`; then tick k+1's sensors/estimation/control (tick 0's
        when `first`, with k = -1).  C packs (state, mid-tick state), P the Params.  The
        initial state's layout comes from its shapes alone (jax.eval_shape: no compile), and
        tick 0's sensors, estimation and control are the tick's own program, so a batch
        compiles the initial state and the tick, nothing else."""
        eng, st = self.eng, self.static
        pp = Packer(p)
        s0 = jax.eval_shape(self._init_fn, p)
        ps = Packer((s0, s0))      # the mid-tick state is a SimState of the same structure

        def start(P):
            s = self._init_fn(pp.unpack(P))
            return ps.pack((s, s))

        def tick(C, P, qpos, qvel, act, cmd, xfrc, k, d, valid, frame, first):
            p = pp.unpack(P)
            s, mid = ps.unpack(C)

            def advance(s):
                body = Body(qpos=qpos, qvel=qvel, act=act, ctrl=cmd, xfrc_applied=xfrc)
                s = eng.after_physics(s, mid, body, k, p)
                kf = (k + 1) // st.every_cam - 1
                return jax.lax.cond(frame, lambda s: eng.take_flow(s, *est_flow.sensor_output(d, valid, p.flow)[:2], kf, p),
                                    lambda s: s, s)

            s = jax.lax.cond(first, lambda s: s, advance, s)
            mid, cmd, xfrc = eng.before_physics(s, k + 1, p)
            return ps.pack((s, mid)), cmd, xfrc, s.status.failed

        self._packers = (pp, ps)
        self._start = sim.jit(jax.vmap(start))
        self._tick = sim.jit(jax.vmap(tick, in_axes=(0, 0, 0, 0, 0, 0, 0, None, 0, 0, None, None)))
        if st.camera:
            self.n_regions = len(est_flow.region_centres(*st.cam_shape, p.flow.region_px))

    def warm(self, p: sim.Params, batch: int = 1) -> float:
        """Compile for this Params structure (p: one rollout's) and a batch of `batch`
        rollouts (one call of each piece; nothing to do when the last warm was for the same
        structure and batch); returns the seconds it took."""
        t0 = time.perf_counter()
        key = (jax.tree_util.tree_structure(p), tuple(np.shape(x) for x in jax.tree_util.tree_leaves(p)), batch)
        if key == self._compiled_for:
            return 0.0
        self._compile(p)
        self._compiled_for = key
        P = self._stack([self._packers[0].pack(p)] * batch)
        jax.block_until_ready(self._first(self._start(P), P))    # the tick's one program, whatever k, frame, first
        return time.perf_counter() - t0

    @staticmethod
    def _stack(packed: list[tuple]) -> tuple:
        """Per-rollout packed arrays stacked into one (B, n) array per dtype group."""
        return tuple(np.stack([np.asarray(a[g]) for a in packed]) for g in range(len(packed[0])))

    def _first(self, C, P):
        """Tick 0's sensors, estimation and control from the initial state: (C, cmd, xfrc, failed)."""
        B = P[0].shape[0]
        n = max(self.n_regions, 1)
        z = lambda *shape: np.zeros((B, *shape), np.float32)
        return self._tick(C, P, z(7), z(6), z(4), z(4), z(*self.eng.data0.xfrc_applied.shape), np.int32(-1),
                          z(n, 2), np.zeros((B, n), bool), np.bool_(False), np.bool_(True))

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
        Hm = camera.homography_floor_to_image(qpos, cp.pos_b_m, f_px, W, H)
        # One level of detail per frame, from the optical axis' footprint, as camera.render does.
        R, c_w = camera.camera_pose_world(qpos, cp.pos_b_m)
        lod = float(camera.frame_lod(np.float64(c_w[2]), R[2, 2], f_px, texel))   # axis = body -z: down = R[2, 2]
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
        # shot plus read noise: one Gaussian of the summed variance, as camera.render draws it
        noisy = e + np.sqrt(np.maximum(e, 0.0) + float(cp.read_noise_e) ** 2) * rng.standard_normal(e.shape)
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
        if fp.guard == "fb":      # OpenCV's own forward-backward check: track back from where it was found
            back, st_b, _ = cv2.calcOpticalFlowPyrLK(
                b8, a8, nxt, None, winSize=(r, r), maxLevel=fp.levels - 1,
                criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, fp.iters, 1e-3))
            fb = np.linalg.norm(back.reshape(-1, 2) - centres, axis=-1)
            valid &= (st_b.ravel() == 1) & (fb <= float(fp.guard_fb_max_px))
        elif fp.guard == "ncc":   # the match score, with OpenCV's sub-pixel window read
            valid &= _ncc(prev, cur, centres, d, r) >= float(fp.guard_ncc_min)
        return d, valid

    # ------------------------------------------------------------ rollouts
    def fly(self, p: sim.Params, levels: list[np.ndarray] | None, camera_seed: int) -> Rollout:
        """Fly one rollout (p: unbatched Params, after :meth:`warm` on one of the same
        structure; levels: the floor's mip levels, float32 (n, n) each, or None without a
        camera)."""
        return self.fly_batch([p], [levels], [camera_seed])[0]

    def fly_batch(self, ps: list[sim.Params], levels: list[list[np.ndarray] | None],
                  camera_seeds: list[int]) -> list[Rollout]:
        """Fly rollouts in lockstep (ps: unbatched Params of one structure, after
        :meth:`warm` on it with batch=len(ps)): each has its own MjData stepped by
        ``mujoco.mj_step``, its own frames and OpenCV flow, and its own numpy camera noise
        (seeded by camera_seeds); the jitted loop code runs once per tick for all of them.  A
        rollout that fails is left where it failed (neither stepped nor updated again), as the
        MJX engine freezes it.  Each Rollout's wall_s and stage_s are the batch's, divided
        equally among its rollouts."""
        import mujoco
        st = self.static
        B = len(ps)
        t_start = time.perf_counter()
        stage = {"physics": 0.0, "render": 0.0, "flow": 0.0, "loop": 0.0}
        models = [self.model(p) for p in ps]
        datas = [mujoco.MjData(m) for m in models]
        P = self._stack([self._packers[0].pack(p) for p in ps])
        C = self._start(P)
        C0 = [np.asarray(c) for c in C]
        for i, d in enumerate(datas):
            d.qpos[:] = np.asarray(self._packers[1].unpack(tuple(c[i] for c in C0))[0].data.qpos, np.float64)
        C, cmd, xfrc, _ = self._first(C, P)
        rngs = [np.random.default_rng(sd) for sd in camera_seeds]
        n = max(self.n_regions, 1)
        no_d, no_valid = np.zeros((B, n, 2), np.float32), np.zeros((B, n), bool)
        prev = [self.render(np.asarray(d.qpos), 0.0, rng, p, lv) for d, rng, p, lv in zip(datas, rngs, ps, levels)] \
            if st.camera else None
        done = np.zeros(B, bool)
        n_frames = st.n_steps // st.every_cam
        for k in range(st.n_steps):
            t0 = time.perf_counter()
            cmd, xfrc = np.asarray(cmd), np.asarray(xfrc)
            for i, (m, d) in enumerate(zip(models, datas)):
                if not done[i]:
                    d.ctrl[:] = cmd[i]
                    d.xfrc_applied[:] = xfrc[i]
                    mujoco.mj_step(m, d)
            t1 = time.perf_counter()
            stage["physics"] += t1 - t0
            frame = st.camera and (k + 1) % st.every_cam == 0 and (k + 1) // st.every_cam <= n_frames
            dvec, valid = no_d, no_valid
            if frame:
                kf = (k + 1) // st.every_cam - 1
                dvec, valid = no_d.copy(), no_valid.copy()
                for i in range(B):
                    if done[i]:
                        continue
                    ta = time.perf_counter()
                    cur = self.render(np.asarray(datas[i].qpos), (kf + 1) * st.every_cam * st.dt_s, rngs[i], ps[i], levels[i])
                    tb = time.perf_counter()
                    dvec[i], valid[i] = self.region_flow(prev[i], cur, ps[i])
                    prev[i] = cur
                    stage["render"] += tb - ta
                    stage["flow"] += time.perf_counter() - tb
                t1 = time.perf_counter()
            qpos = np.stack([d.qpos for d in datas]).astype(np.float32)
            qvel = np.stack([d.qvel for d in datas]).astype(np.float32)
            act = np.stack([d.act for d in datas]).astype(np.float32)
            C_new, cmd, xfrc, failed = self._tick(C, P, qpos, qvel, act, cmd, xfrc, np.int32(k), dvec, valid,
                                                  np.bool_(frame), np.bool_(False))
            # a rollout done before this tick keeps its state: frozen where it failed
            C = tuple(np.where(done[:, None], np.asarray(c), np.asarray(cn)) for c, cn in zip(C, C_new)) \
                if done.any() else C_new
            done |= np.asarray(failed)
            t4 = time.perf_counter()
            stage["loop"] += t4 - t1
            if done.all():
                break
        C = [np.asarray(c) for c in C]
        wall = time.perf_counter() - t_start
        share = {k: v / B for k, v in stage.items()}
        return [Rollout(state=jax.block_until_ready(self._packers[1].unpack(tuple(c[i] for c in C))[0]),
                        wall_s=wall / B, stage_s=dict(share)) for i in range(B)]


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


def _ncc(prev: np.ndarray, cur: np.ndarray, centres: np.ndarray, d: np.ndarray, region: int) -> np.ndarray:
    """Each region's match score (n,): the normalised cross-correlation of prev's window at its
    centre with cur's at centre + d, both read by OpenCV's getRectSubPix (bilinear;
    estimators/flow.match_ncc computes the same score in JAX)."""
    import cv2
    a, b = np.asarray(prev, np.float32), np.asarray(cur, np.float32)
    out = np.zeros(len(centres))
    for i, (c, v) in enumerate(zip(centres, d)):
        t = cv2.getRectSubPix(a, (region, region), (float(c[0]), float(c[1]))).astype(np.float64)
        j = cv2.getRectSubPix(b, (region, region), (float(c[0] + v[0]), float(c[1] + v[1]))).astype(np.float64)
        t, j = t - t.mean(), j - j.mean()
        den = np.sqrt((t * t).sum() * (j * j).sum())
        out[i] = (t * j).sum() / den if den > 1e-6 else 0.0
    return out
