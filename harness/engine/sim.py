"""The closed loop: one rollout's step, composed once, batched by vmap, run by scan.

    step(state, k, params) -> state          (one physics tick, one rollout)

Per tick, in order: sensors (IMU every tick; mag, sonar, barometer and
oracle velocity on their step counters), estimator step, control (rate loop
every tick, attitude and position loops on counters), wind, external wrench,
MJX step, failure check, metric accumulation.  Rates use ``lax.cond`` or
masks on the scalar step counter ``k``; ``k`` is not batched, so under
``vmap`` the conditionals stay real branches and the body is the same every
tick.  The camera runs between scans of one frame period's ticks
(``camera_update``): render, flow, and a held measurement that the
estimator takes on the next tick.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from estimators import flow as est_flow
from estimators import frames, horizontal
from estimators import pipeline as est_pipeline
from estimators.struct import pytree, tree_where
from harness.world import camera, control, metrics, sensors, vehicle, wind
from harness.world.vehicle import mjx


def threefry_straight_line_on_cpu(straight: bool = True) -> bool:
    """Lower jax.random's threefry hash on the CPU as straight-line code, as JAX does on GPUs.

    JAX's CPU lowering rolls the hash's five rounds into a ``while`` loop, so every draw of a
    tick (about 25: one fold-in per sensor stream, then the draws) is a loop of five iterations
    of 16 small kernels, each iteration a round trip through XLA's CPU runtime.  The same bits
    either way (tests/test_camera.py; the rollouts' checksum identical).  Measured side by side on
    the paper table's indoor program at batch 8 x 2 s, 50 Hz camera, a fresh cache each, six
    alternations on the 2-core AMD EPYC, 2026-12-21 (the last three `benchmarks/compile_time.py
    --batch 8 --duration 2 --camera-hz 50 --threefry rolled|straight`): compile 28.3 s against
    31.7 s on average, lower in 5 of 6 pairs; the best of three runs 12.9 to 16.8 against 10.9 to
    13.9 flight-s/s, faster in 5 of 6.  A modest gain, inside this machine's spread for a single
    pair.  ``straight=False`` puts JAX's own rolled rule back (benchmarks/compile_time.py's
    side-by-side).  Returns whether it was applied (a JAX without these private rules keeps its own).
    """
    try:
        from jax._src.random import threefry2x32 as tf
        from jax.interpreters import mlir
        rule = (mlir.lower_fun(functools.partial(tf._threefry2x32_lowering, use_rolled_loops=False),
                               multiple_results=True) if straight else tf._threefry2x32_cpu_lowering_rule)
        mlir.register_lowering(tf.threefry2x32_p, rule, platform="cpu")
        return True
    except (ImportError, AttributeError, TypeError):
        return False


THREEFRY_STRAIGHT_LINE = threefry_straight_line_on_cpu()

# XLA options of every compiled closed-loop program (the engine's, the reference engine's loop code,
# replay's, the report's example frame pair).  ``xla_cpu_use_fusion_emitters=False``: XLA's CPU
# backend emits its fusions with the elemental IR emitter instead of the MLIR fusion emitters.  The
# paper table's indoor program (batch 8 x 2 s, 50 Hz camera, `benchmarks/compile_time.py`, three
# alternations on the 2-core Intel Xeon, 2026-12-21) compiled in 11.4 to 14.5 s against 18.3 to
# 23.4 s and flew as fast (12 to 19 flight-s/s either way); at the bench's 32 x 4 s, 100 Hz, it
# compiled in 10.9 to 13.4 s against 16.7 to 18.7 s and flew about 7% slower (four alternations,
# 0.86 to 1.01 per pair; BENCHMARKS.md).  The rollouts are not bit-identical to the other
# emitters': transcendental functions round differently in the last place (at 8 x 2 s, 90 of 218
# output leaves differ, by at most 1.3e-7 relative in the metrics).  The CPU's option only: other
# backends refuse it ("No such compile option"), so programs take it through :func:`jit`.
COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


@functools.lru_cache(maxsize=None)
def _cpu_takes_options() -> bool:
    """Whether this JAX's CPU backend knows COMPILER_OPTIONS (XLA has dropped such flags between
    releases: JAX 0.11.2's refuses ``xla_cpu_use_fusion_emitters``); asked once, on a scalar program."""
    try:
        jax.jit(lambda x: x + 1, compiler_options=COMPILER_OPTIONS).lower(jnp.float32(0)).compile()
        return True
    except Exception:   # XLA's INVALID_ARGUMENT "No such compile option": compile without them
        return False


class _BackendJit:
    """``jax.jit(fun, **kw)``, compiled with COMPILER_OPTIONS where the default backend is the CPU and
    its XLA knows them, and without them elsewhere (a GPU's XLA refuses the CPU's options, and a
    newer CPU XLA may have dropped them); the backend is read at each call,
    so the choice follows ``jax_platforms``.  ``lower``, ``__wrapped__`` and method binding as
    ``jax.jit``'s own (``Engine.run.lower(engine, ...)``)."""

    def __init__(self, fun, **kw):
        functools.update_wrapper(self, fun)
        self._cpu = jax.jit(fun, compiler_options=COMPILER_OPTIONS, **kw)
        self._other = jax.jit(fun, **kw)

    def _pick(self):
        return self._cpu if jax.default_backend() == "cpu" and _cpu_takes_options() else self._other

    def __call__(self, *args, **kwargs):
        return self._pick()(*args, **kwargs)

    def lower(self, *args, **kwargs):
        return self._pick().lower(*args, **kwargs)

    def __get__(self, obj, objtype=None):
        return self if obj is None else functools.partial(self, obj)


def jit(fun=None, **kw):
    """:class:`_BackendJit`: the closed-loop programs' ``jax.jit``, with the CPU's COMPILER_OPTIONS on
    the CPU only; as a decorator ``@jit`` or ``@functools.partial(jit, static_argnums=...)``."""
    if fun is None:
        return functools.partial(jit, **kw)
    return _BackendJit(fun, **kw)


@dataclasses.dataclass(frozen=True)
class Static:
    """Compile-time configuration (a change recompiles)."""
    physics_hz: int
    n_steps: int
    every_mag: int
    every_sonar: int
    every_oracle: int
    every_att: int
    every_pos: int
    every_trace: int
    every_cam: int
    every_baro: int
    cam_shape: tuple[int, int]   # (H, W) binned image
    camera: bool                 # render and compute flow (the flow variants)
    frame_u8: bool = False       # frames carried as uint8 (an 8-bit ADC's whole DN: exact), else float32 DN

    @property
    def dt_s(self) -> float:
        return 1.0 / self.physics_hz


@pytree
class FlightParams:
    h_set_m: jnp.ndarray
    takeoff_at_s: jnp.ndarray
    climb_rate_mps: jnp.ndarray
    hold_start_s: jnp.ndarray
    yaw0_rad: jnp.ndarray
    pos_xy_sp_m: jnp.ndarray  # (2,)
    excitation: control.ExcitationParams
    failsafe_mode: jnp.ndarray     # () int32, metrics.FAILSAFE_MODES index
    failsafe_loss_s: jnp.ndarray   # () unaided time that triggers it
    failsafe_from_gate: jnp.ndarray  # () bool, a position never had counts from entering the flow gate (count_from)
    land_rate_mps: jnp.ndarray     # () the failsafe landing's descent rate


@pytree
class Params:
    """Everything one rollout needs; leaves get a leading batch axis."""
    keys: jax.Array              # (n_streams,) one key per sensor/disturbance stream (STREAMS)
    flight: FlightParams
    vehicle: vehicle.VehicleParams
    wind: wind.WindParams
    imu: sensors.ImuParams
    sonar: sensors.SonarParams
    boxes: vehicle.Boxes
    pulses: jnp.ndarray          # (n_pulses, 8)
    oracle_noise_mps: jnp.ndarray
    baro: sensors.BaroParams
    camera: camera.CameraParams
    flow: est_flow.FlowParams
    est: est_pipeline.EstimatorParams
    ctrl: control.ControlParams


@pytree
class Held:
    """Latest sample of the slower sensors (what a driver would hold)."""
    mag: jnp.ndarray           # (3,)
    sonar_range_m: jnp.ndarray
    sonar_valid: jnp.ndarray   # () bool, the last sample had an echo
    vel_mps: jnp.ndarray       # (3,) oracle velocity sample
    accel_w: jnp.ndarray       # (3,) kinematic acceleration over the last tick
    flow_px: jnp.ndarray       # (2,) the flow sensor's last output, px/frame
    flow_quality: jnp.ndarray  # ()
    flow_new: jnp.ndarray      # () bool, until the estimator has taken it
    baro_alt_m: jnp.ndarray    # () last barometric altitude
    baro_drift_m: jnp.ndarray  # () the barometer's slow drift (its state)


@pytree
class Status:
    failed: jnp.ndarray   # () bool
    cause: jnp.ndarray    # () int32
    t_fail_s: jnp.ndarray
    airborne: jnp.ndarray  # () bool, latched once the gear has cleared the ground
    # the loss-of-position failsafe (flight.failsafe): not a failure, the rollout flies on
    ever_aided: jnp.ndarray    # () bool, airborne, a measurement has updated the horizontal estimate
    unaided_s: jnp.ndarray     # () time since one last did (counted once ever_aided, or in the hold phase,
                               #   or with flight.failsafe.count_from = "gate" once ever_in_gate)
    ever_in_gate: jnp.ndarray  # () bool, airborne inside the flow's altitude gate (its scaling height) at least once
    failsafe: jnp.ndarray      # () bool, latched when unaided_s reached the trigger
    t_failsafe_s: jnp.ndarray  # () when
    h_failsafe_m: jnp.ndarray  # () the height estimate then (where a failsafe landing starts)
    landed: jnp.ndarray        # () bool, a failsafe landing touched down (motors off after)


@pytree
class SimState:
    data: mjx.Data
    wind_x: jnp.ndarray
    wind_w: jnp.ndarray      # (3,) air velocity, world
    imu: sensors.ImuState
    held: Held
    est: est_pipeline.EstimatorState
    estimate: est_pipeline.Estimate
    ctrl: control.ControlState
    sp: control.Setpoint
    status: Status
    metrics: metrics.Metrics
    n_sonar_valid: jnp.ndarray  # () int32
    n_sonar: jnp.ndarray        # () int32
    flow_quality_sum: jnp.ndarray  # () over frames
    n_frames: jnp.ndarray          # () frames taken
    n_camera_on: jnp.ndarray       # () frames with the flow-scaling height estimate inside the flow gate
    flow_nis_sum: jnp.ndarray      # () the flow gate's statistic (Estimate.flow_nis) summed over offered frames
    n_flow_offered: jnp.ndarray    # () frames offered to the horizontal estimator (in its gate, quality enough)
    rp_last_frame_rad: jnp.ndarray  # (2,) true roll, pitch at the last frame
    dframe_rp: metrics.Welford      # (2,) true roll, pitch change between frames in the hold, rad
    axis_pt_w: jnp.ndarray          # (3,) m world, the floor point under the optical axis at the last frame
    axis_ok: jnp.ndarray            # () bool, that frame looked down at the floor
    flow_track: jnp.ndarray         # (3, metrics.FLOW_BINS) frames in the gate, used, tracked, by true flow
    thrust_gain: jnp.ndarray        # () thrust delivered per thrust commanded at t = 0, this rollout's vehicle
                                    #   (1 + vehicle.thrust_spread x a standard normal; vehicle.thrust_delivered)


# Per-sensor streams: one key each, split once from the rollout key
# (params.batch_params); each use folds in the tick or frame index.
FAILSAFE_LAND = metrics.FAILSAFE_MODES.index("land")
STREAMS = ("init", "imu", "mag", "sonar", "wind", "oracle", "camera", "baro")


GRAVITY_MPS2 = 9.81
THRUST_DRAW = 1001   # fold-in index of the thrust gain's draw in the init stream (apart from its six splits)
NO_ALT_LOOP = est_pipeline.HEIGHT_SOURCES.index("none")


def rest_height_m(gear_z_m, mass_kg):
    """CG height of the vehicle standing on its landing gear (the take-off
    point): the gear's depth below the CG less the springs' static deflection.
    gear_z_m: the gear sites' body z (m, negative).  The one formula: numpy
    floats in params (the barometer's offset), traced float32 in the engine."""
    return -gear_z_m - mass_kg * GRAVITY_MPS2 / (4 * vehicle.GEAR_K_N_PER_M)


def stream_keys(key):
    """(n_streams,) keys of one rollout, in STREAMS order."""
    return jax.random.split(key, len(STREAMS))


def _keys(p: "Params"):
    return dict(zip(STREAMS, p.keys))


class Engine:
    """The MJX closed loop for one static configuration."""

    # Backend choices that change how, not what, run computes (tests/test_closed_loop.py; not bit
    # for bit under COMPILER_OPTIONS: the two programs fuse the render differently and a pixel on a
    # DN's rounding edge now and then reads 1 DN apart, 78 of 3.4 million in the test's flight, the
    # states then within float32 noise); None = the backend's default.
    # Draw each frame's pixel noise a period ahead (see run): on the CPU by default.
    noise_ahead: bool | None = None
    # Carry frames as uint8 where exact (Static.frame_u8): on a GPU by default, for the flow's window
    # reads (on the 2026-12-12 H100 bench the flow ran at 37% of its HBM-bytes roofline; the gain is
    # not yet measured); on the CPU the uint8 windows' conversions made the loop slower (7.0 against
    # 13.3 flight-s/s at batch 32).
    frames_u8: bool | None = None

    def draws_noise_ahead(self) -> bool:
        auto = jax.default_backend() == "cpu"
        return self.static.camera and (auto if self.noise_ahead is None else self.noise_ahead)

    def carries_u8(self) -> bool:
        auto = jax.default_backend() != "cpu"
        return self.static.frame_u8 and (auto if self.frames_u8 is None else self.frames_u8)

    def __init__(self, static: Static):
        self.static = static
        self.mj = vehicle.load_mjmodel(static.physics_hz)
        self.geo = vehicle.geometry(self.mj)
        self.mx = mjx.put_model(self.mj)
        self.data0 = mjx.make_data(self.mx)

    # ------------------------------------------------------------ one rollout
    def _z0(self, p: Params):
        """CG height at rest on the landing gear (the take-off point)."""
        return rest_height_m(self.geo.gear_pos_b[0, 2], p.vehicle.mass_kg)

    def initial_measurements(self, p: Params):
        """The samples the estimator is initialised from, on the ground before
        tick 0: (qpos (7,), IMU state, Measurements, wind key, barometer drift key)."""
        st, geo = self.static, self.geo
        ks = _keys(p)
        q0 = frames.euler_to_quat_wxyz(jnp.stack([0.0, 0.0, p.flight.yaw0_rad]))
        qpos = jnp.concatenate([jnp.stack([0.0, 0.0, self._z0(p)]), q0])
        k_imu, k_mag, k_son, k_w, k_b, k_b2 = jax.random.split(ks["init"], 6)
        imu = sensors.imu_init(k_b, p.imu)
        imu, gyro, acc = sensors.imu_sample(imu, k_imu, jnp.zeros(3), jnp.zeros(3), q0, st.dt_s, p.imu)
        mag = sensors.mag_sample(k_mag, q0, p.imu)
        rng, valid, _ = sensors.sonar_sample(k_son, qpos, p.boxes, p.sonar)
        m0 = est_pipeline.Measurements(gyro_rps=gyro, accel_mps2=acc, mag=mag, mag_valid=jnp.array(True),
                                       sonar_range_m=rng, sonar_valid=valid,
                                       baro_alt_m=jnp.zeros(()), baro_valid=jnp.array(False),
                                       vel_mps=jnp.zeros(3), vel_valid=jnp.array(False),
                                       flow_px=jnp.zeros(2), flow_quality=jnp.zeros(()), flow_valid=jnp.array(False))
        return qpos, imu, m0, k_w, k_b2

    def init(self, p: Params) -> SimState:
        qpos, imu, m0, k_w, k_b2 = self.initial_measurements(p)
        data = self.data0.replace(qpos=qpos, qvel=jnp.zeros(6), act=jnp.zeros(4), ctrl=jnp.zeros(4))
        mag, rng, valid = m0.mag, m0.sonar_range_m, m0.sonar_valid
        est = est_pipeline.init(m0, est_pipeline.initial_height(m0, p.est), p.flight.pos_xy_sp_m * 0.0, p.est)
        estimate = est_pipeline.initial_estimate(est, p.est)
        wx = wind.init_state(k_w, p.wind)
        z = jnp.zeros((), jnp.float32)
        return SimState(
            data=data, wind_x=wx, wind_w=wind.velocity(wx, p.wind), imu=imu,
            held=Held(mag=mag, sonar_range_m=rng, sonar_valid=valid, vel_mps=jnp.zeros(3), accel_w=jnp.zeros(3),
                      flow_px=jnp.zeros(2), flow_quality=jnp.zeros(()), flow_new=jnp.array(False),
                      baro_alt_m=jnp.zeros(()), baro_drift_m=p.baro.drift_sigma_m * jax.random.normal(k_b2, ())),
            est=est, estimate=estimate, ctrl=control.init(p.ctrl),
            sp=control.Setpoint(h_m=z, vz_ff_mps=z, pos_xy_m=p.flight.pos_xy_sp_m, yaw_rad=p.flight.yaw0_rad,
                                excite_mps2=jnp.zeros(3), excite_tilt_rad=z, level=jnp.array(False)),
            status=Status(failed=jnp.array(False), cause=jnp.array(0, jnp.int32), t_fail_s=z, airborne=jnp.array(False),
                          ever_aided=jnp.array(False), unaided_s=z, ever_in_gate=jnp.array(False), failsafe=jnp.array(False), t_failsafe_s=z, h_failsafe_m=z,
                          landed=jnp.array(False)),
            metrics=metrics.init(), n_sonar_valid=jnp.array(0, jnp.int32), n_sonar=jnp.array(0, jnp.int32),
            flow_quality_sum=z, n_frames=z, n_camera_on=z, flow_nis_sum=z, n_flow_offered=z,
            rp_last_frame_rad=jnp.zeros(2), dframe_rp=metrics.welford0((2,)),
            axis_pt_w=jnp.zeros(3), axis_ok=jnp.array(False), flow_track=jnp.zeros((3, metrics.FLOW_BINS), jnp.float32),
            thrust_gain=1.0 + p.vehicle.thrust_spread * jax.random.normal(jax.random.fold_in(_keys(p)["init"], THRUST_DRAW)),
        )

    def frame_key(self, frame_idx, p: Params):
        """The pixel noise key of camera frame number frame_idx."""
        return jax.random.fold_in(p.keys[STREAMS.index("camera")], frame_idx)

    def frame_normals(self, frame_idx, p: Params):
        """Camera frame number frame_idx's pixel noise, (H, W) standard normals."""
        return camera.pixel_normals(self.frame_key(frame_idx, p), self.static.cam_shape)

    def frame(self, s: SimState, frame_idx, p: Params, bank, normals=None):
        """Camera frame number frame_idx (rendered at the end of its period), (H, W) DN,
        uint8 where :meth:`carries_u8` (a quarter of the bytes for the flow to read), else
        float32; normals: its :meth:`frame_normals` where drawn already."""
        st = self.static
        t = (frame_idx + 1).astype(jnp.float32) * (st.every_cam * st.dt_s)
        img = camera.render(s.data.qpos, t, self.frame_key(frame_idx, p), p.camera, bank, p.boxes, st.cam_shape,
                            normals)
        return _dn_u8(img) if self.carries_u8() else img

    def camera_update(self, s: SimState, prev, frame_idx, p: Params, bank, normals=None):
        """Render frame number frame_idx, run the flow sensor against the previous frame and
        hand its output to the estimator.  Returns (state, frame, the flow sensor's
        internals: region_d_px (n, 2) and region_valid (n,) before the Liang-Barsky
        filter, region_vec_px (n, 2) and region_kept (n,) after it, lb_box_px (4,),
        frame_flow_px (2,) and frame_quality (), as the flight log records them)."""
        cur = self.frame(s, frame_idx, p, bank, normals)
        d, valid = est_flow.region_flow(prev, cur, p.flow)
        flow_px, quality, _, vec, kept = est_flow.sensor_output(d, valid, p.flow)
        details = {"region_d_px": d, "region_valid": valid, "region_vec_px": vec, "region_kept": kept,
                   "lb_box_px": est_flow.lb_box(d, valid, p.flow), "frame_flow_px": flow_px,
                   "frame_quality": quality}
        return self.take_flow(s, flow_px, quality, frame_idx, p), cur, details

    def take_flow(self, s: SimState, flow_px, quality, frame_idx, p: Params) -> SimState:
        """Hold the flow sensor output of frame number frame_idx (flow_px (2,) px/frame, quality
        ()) for the estimator's next tick, and count the frame."""
        held = s.held.replace(flow_px=flow_px, flow_quality=quality, flow_new=jnp.array(True))
        nav = p.est.flow
        # the flow chain's gate: on the height that scales the flow, not the one the altitude loop holds
        on = horizontal.in_gate(s.estimate.scale_h_m, nav)
        # Attitude change between frames (the variance law's sigma_dphi,dtheta), hold phase only.
        rp = frames.quat_wxyz_to_euler(s.data.qpos[3:7])[:2]
        t = (frame_idx + 1).astype(jnp.float32) * (self.static.every_cam * self.static.dt_s)
        in_hold = (t >= p.flight.hold_start_s) & (s.n_frames > 0)
        # The true image motion at the principal point since the last frame: where last frame's
        # axis point on the floor is now (the flow ceiling's histogram, metrics.flow_track_add).
        q = s.data.qpos
        true_px, ahead = camera.image_offset_px(q, p.camera.pos_b_m, p.camera.f_px, s.axis_pt_w)
        axis_pt, looks_down = camera.axis_floor_point(q, p.camera.pos_b_m)
        track_on = s.status.airborne & on & (s.n_frames > 0) & ahead & looks_down & s.axis_ok   # frames the flow chain uses
        new = s.replace(held=held, flow_quality_sum=s.flow_quality_sum + quality, n_frames=s.n_frames + 1.0,
                        n_camera_on=s.n_camera_on + on.astype(jnp.float32), rp_last_frame_rad=rp,
                        dframe_rp=metrics.welford_add(s.dframe_rp, rp - s.rp_last_frame_rad, in_hold),
                        axis_pt_w=axis_pt, axis_ok=looks_down,
                        flow_track=metrics.flow_track_add(s.flow_track, true_px, flow_px, quality, nav.quality_min, track_on))
        return _freeze(s.status.failed, s, new)

    def step(self, s: SimState, k, p: Params, ekf_on=True) -> SimState:
        """One physics tick of one rollout; k is the (unbatched) tick index; ekf_on ((), bool, unbatched):
        False promises that no rollout of the batch flies the EKF (its work is then skipped,
        :func:`estimators.pipeline.step`)."""
        return self.step_measured(s, k, p, ekf_on)[0]

    def step_measured(self, s: SimState, k, p: Params, ekf_on=True):
        """:meth:`step`, also returning the tick's ``Measurements`` (what the
        estimator was given: the flight log's sensor topics)."""
        mid, motor_cmd_n, xfrc, meas = self._before_physics(s, k, p, ekf_on)
        d = s.data
        model = vehicle.model_with(self.mx, p.vehicle, self.geo.body_id)
        with jax.numpy_dtype_promotion("standard"):  # MJX itself is not strict-promotion clean
            d_new = mjx.step(model, d.replace(ctrl=motor_cmd_n, xfrc_applied=xfrc))
        return self.after_physics(s, mid, d_new, k, p), meas

    def before_physics(self, s: SimState, k, p: Params, ekf_on=True):
        """Sensors, estimation, control, wind and the external wrench of tick k.
        Returns (state with everything but the body updated, motor commands
        (4,) N, xfrc_applied (nbody, 6) world).  The MJX step and the
        reference engine's mujoco.mj_step both run between this and
        :meth:`after_physics`."""
        return self._before_physics(s, k, p, ekf_on)[:3]

    def _before_physics(self, s: SimState, k, p: Params, ekf_on=True):
        st, geo = self.static, self.geo
        dt = st.dt_s
        t = k.astype(jnp.float32) * dt
        ks = {n: jax.random.fold_in(v, k) for n, v in _keys(p).items()}
        d = s.data
        qpos, qvel = d.qpos, d.qvel
        quat = qpos[3:7]

        # ---- sensors
        imu, gyro, acc = sensors.imu_sample(s.imu, ks["imu"], qvel[3:6], s.held.accel_w, quat, dt, p.imu)
        do_mag = k % st.every_mag == 0
        mag = jnp.where(do_mag, sensors.mag_sample(ks["mag"], quat, p.imu), s.held.mag)
        do_son = k % st.every_sonar == 0
        rng, son_ok = jax.lax.cond(
            do_son, lambda: sensors.sonar_sample(ks["sonar"], qpos, p.boxes, p.sonar, t)[:2],
            lambda: (s.held.sonar_range_m, jnp.array(False)))
        do_baro = k % st.every_baro == 0
        baro_new, drift_new = sensors.baro_sample(s.held.baro_drift_m, ks["baro"], qpos[2] - self._z0(p), p.baro)
        baro_alt = jnp.where(do_baro, baro_new, s.held.baro_alt_m)
        baro_drift = jnp.where(do_baro, drift_new, s.held.baro_drift_m)
        do_vel = k % st.every_oracle == 0
        vel_meas = jnp.where(do_vel, qvel[:3] + p.oracle_noise_mps * jax.random.normal(ks["oracle"], (3,)), s.held.vel_mps)
        meas = est_pipeline.Measurements(gyro_rps=gyro, accel_mps2=acc, mag=mag, mag_valid=do_mag,
                                         sonar_range_m=rng, sonar_valid=son_ok & do_son,
                                         baro_alt_m=baro_alt, baro_valid=do_baro,
                                         vel_mps=vel_meas, vel_valid=do_vel,
                                         flow_px=s.held.flow_px, flow_quality=s.held.flow_quality,
                                         flow_valid=s.held.flow_new)

        # ---- estimation
        # a frame's flow is taken on the first tick of the camera period after it (take_flow, then
        # flow_new until this tick): on the period's other ticks the flow updates are skipped
        frame_tick = (k % st.every_cam == 0) if st.camera else False
        est_state, e = est_pipeline.step(s.est, meas, p.est, frame_tick=frame_tick, ekf_on=ekf_on)
        offered = horizontal.flow_used(e.scale_h_m, meas.flow_quality, meas.flow_valid, p.est.flow)

        # ---- loss-of-position failsafe (flight.failsafe): time with no measurement updating the
        # horizontal estimate, counted once the estimate has been aided in the air (a position that
        # was had and is lost) or from the hold's start (one never had); at the trigger it latches,
        # levels, and (land) descends.
        f = p.flight
        fs = s.status
        ever = fs.ever_aided | (e.aided_xy & fs.airborne)
        ever_gate = fs.ever_in_gate | (fs.airborne & horizontal.in_gate(e.scale_h_m, p.est.flow))
        counting = ever | (t >= f.hold_start_s) | (f.failsafe_from_gate & ever_gate)
        unaided = jnp.where(e.aided_xy | ~counting, 0.0, fs.unaided_s + dt)
        trigger = (f.failsafe_mode > 0) & ~fs.failsafe & fs.airborne & (unaided >= f.failsafe_loss_s)
        fs = fs.replace(ever_aided=ever, unaided_s=unaided, ever_in_gate=ever_gate, failsafe=fs.failsafe | trigger,
                        t_failsafe_s=jnp.where(trigger, t, fs.t_failsafe_s),
                        h_failsafe_m=jnp.where(trigger, e.h_m, fs.h_failsafe_m))
        landing = fs.failsafe & (f.failsafe_mode == FAILSAFE_LAND)

        # ---- setpoint and control
        armed = (t >= f.takeoff_at_s) & ~fs.landed
        ramp = f.climb_rate_mps * (t - f.takeoff_at_s)
        climbing = armed & (ramp < f.h_set_m)
        sig = control.excitation(t, f.excitation)
        h_land = fs.h_failsafe_m - f.land_rate_mps * (t - fs.t_failsafe_s)   # on down through the floor: touchdown
        sp = s.sp.replace(h_m=jnp.where(landing, h_land, jnp.where(armed, jnp.minimum(ramp, f.h_set_m), 0.0)),
                          vz_ff_mps=jnp.where(landing, -f.land_rate_mps, jnp.where(climbing, f.climb_rate_mps, 0.0)),
                          excite_mps2=sig * f.excitation.amp_mps2, excite_tilt_rad=sig * f.excitation.amp_tilt_rad,
                          level=fs.failsafe)
        integrate = armed & (e.h_m > 0.25)
        c = s.ctrl
        c = jax.lax.cond(k % st.every_pos == 0, lambda c: control.position_loop(c, e, sp, integrate, p.ctrl), lambda c: c, c)
        # no altitude loop (the variant's hold_source "none"): from the hold's start the pilot's fixed hover
        # throttle, the nominal vehicle's weight (not tilt-compensated, as a manual throttle is not); a
        # failsafe landing flies on the altitude loop
        fixed = (p.est.variant.hold_source == NO_ALT_LOOP) & (t >= f.hold_start_s) & ~fs.failsafe
        c = c.replace(thrust_n=jnp.where(fixed, p.ctrl.mass_kg * p.ctrl.gravity_mps2, c.thrust_n))
        c = jax.lax.cond(k % st.every_att == 0, lambda c: control.attitude_loop(c, e, sp, p.ctrl), lambda c: c, c)
        c = control.rate_loop(c, e, integrate, armed, p.ctrl)

        # ---- environment and physics
        wind_x, wind_w = wind.step(s.wind_x, ks["wind"], p.wind)
        force, torque, _ = vehicle.external_wrench(qpos, qvel, d.act, wind_w, t, p.vehicle, geo, p.boxes, p.pulses)
        xfrc = jnp.zeros_like(d.xfrc_applied).at[geo.body_id].set(jnp.concatenate([force, torque]))
        mid = s.replace(wind_x=wind_x, wind_w=wind_w, imu=imu, est=est_state, estimate=e, ctrl=c, sp=sp, status=fs,
                        held=s.held.replace(mag=mag, sonar_range_m=rng, sonar_valid=jnp.where(do_son, son_ok, s.held.sonar_valid),
                                            vel_mps=vel_meas, flow_new=jnp.array(False),
                                            baro_alt_m=baro_alt, baro_drift_m=baro_drift),
                        n_sonar_valid=s.n_sonar_valid + (son_ok & do_son).astype(jnp.int32),
                        n_sonar=s.n_sonar + do_son.astype(jnp.int32),
                        flow_nis_sum=s.flow_nis_sum + jnp.where(offered, e.flow_nis, 0.0),
                        n_flow_offered=s.n_flow_offered + offered.astype(jnp.float32))
        return mid, vehicle.thrust_delivered(c.motor_cmd_n, s.thrust_gain, t, p.vehicle), xfrc, meas

    def after_physics(self, s: SimState, mid: SimState, d_new, k, p: Params) -> SimState:
        """Failure check and metrics after the body moved to d_new (qpos,
        qvel, act); s is the state before tick k, mid what before_physics made."""
        geo, dt = self.geo, self.static.dt_s
        t = k.astype(jnp.float32) * dt
        f = p.flight
        e = mid.estimate
        qvel = s.data.qvel
        accel_w = (d_new.qvel[:3] - qvel[:3]) / dt

        # ---- failure
        q_new, v_new = d_new.qpos, d_new.qvel
        finite = jnp.all(jnp.isfinite(q_new)) & jnp.all(jnp.isfinite(v_new))
        p_gear, _, _ = vehicle.gear_points(q_new, v_new, geo)
        clearance = jnp.min(p_gear[:, 2] - vehicle.ground_height(p.boxes, p_gear[:, :2]))
        fs = mid.status
        airborne = s.status.airborne | (clearance > 0.05)
        tilt_cos = frames.tilt_cos(q_new[3:7])
        touch = s.status.airborne & (clearance < 0.0)
        # a failsafe landing's touchdown, slow and upright, is a landing; after it the motors are off
        soft = (fs.failsafe & (f.failsafe_mode == FAILSAFE_LAND) & (jnp.abs(v_new[2]) < metrics.TOUCHDOWN_VZ_MAX_MPS)
                & (tilt_cos > metrics.TOUCHDOWN_TILT_COS))
        landed = fs.landed | (touch & soft)
        hit = touch & ~soft & ~fs.landed
        tilt = s.status.airborne & ~landed & (tilt_cos < metrics.TILT_LIMIT_COS)
        # a failsafe rollout drifts by design (level) or lands where the air takes it: no flyaway
        away = ((jnp.linalg.norm(q_new[:2] - f.pos_xy_sp_m) > metrics.FLYAWAY_M) & ~fs.failsafe) | (q_new[2] > 20.0)
        cause = jnp.where(~finite, metrics.FAIL_NAN, jnp.where(hit, metrics.FAIL_HIT_FLOOR,
                          jnp.where(tilt, metrics.FAIL_TILT, jnp.where(away, metrics.FAIL_FLYAWAY, 0))))
        new_fail = (cause > 0) & ~s.status.failed
        status = fs.replace(failed=s.status.failed | (cause > 0),
                            cause=jnp.where(new_fail, cause, s.status.cause).astype(jnp.int32),
                            t_fail_s=jnp.where(new_fail, t + dt, s.status.t_fail_s), airborne=airborne, landed=landed)

        # ---- metrics over the hold phase (true state after the step), until a failure or the failsafe
        on = (t + dt >= f.hold_start_s) & ~status.failed & ~status.failsafe
        rpy = frames.quat_wxyz_to_euler(q_new[3:7])
        h_true = q_new[2] - vehicle.ground_height(p.boxes, q_new[None, :2])[0]
        dyaw = e.rpy_rad[2] - rpy[2]
        yaw_err = jnp.arctan2(jnp.sin(dyaw), jnp.cos(dyaw))
        mets = metrics.accumulate(
            s.metrics, on,
            pos_err=jnp.linalg.norm(q_new[:2] - f.pos_xy_sp_m), z=q_new[2], rp=rpy[:2],
            vel_err=jnp.linalg.norm(e.vel_xy_mps - v_new[:2]),
            pos_est_err=jnp.linalg.norm(e.pos_xy_m - q_new[:2]),
            alt_est_err=e.h_m - h_true, att_err=jnp.sum((e.rpy_rad[:2] - rpy[:2]) ** 2), yaw_err=yaw_err)

        new = mid.replace(data=d_new, held=mid.held.replace(accel_w=accel_w), status=status, metrics=mets)
        # A failed rollout's body is frozen where it failed and so are its
        # counts (its metrics stop too: `on` above); a step that produced
        # non-finite numbers is not taken at all, so the frozen state stays finite.
        return _freeze(s.status.failed | ~finite, s, new).replace(status=tree_where(s.status.failed, s.status, status))

    # ------------------------------------------------------------ the batch
    @functools.partial(jit, static_argnums=(0,))
    def run(self, params: Params, bank, trace_idx, record_idx=None):
        """Fly a batch. params leaves have a leading axis B; bank is the flat
        texture atlas bank shared by all rollouts (not batched); trace_idx:
        (n,) int32 batch positions whose time series are kept; record_idx:
        (m,) int32 batch positions recorded for a flight log (n and m may be
        0; only n and m are compiled in, not the positions).

        Scans: trace samples > camera frames > physics ticks.  Returns
        (final SimState (B, ...), traces, records): traces is a dict of
        (T, n, ...) arrays, or None when n is 0; records (None when m is 0)
        is {"init": the initial Measurements (m, ...); "tick": every tick's Measurements and failure flag, (n_steps, m,
        ...); "frame": per camera period, the state as :func:`_trace` samples
        it and the flow sensor's internals, (n_frames, m, ...); "image":
        frames as uint8 DN, (n_frames + 1, m, H, W), the first the one before
        take-off, frame -1}.

        A top-level program, compiled with COMPILER_OPTIONS on the CPU (JAX refuses compiler options on a
        jit nested in another): inside a program of one's own, call ``Engine.run.__wrapped__(engine,
        ...)``, the same function, traced into the caller's program and compiled with its options."""
        st = self.static
        state = jax.vmap(self.init)(params)
        # once per run, not per frame; the CPU's C++ taps read the flat bank (a quarter of the bytes)
        if st.camera and not camera.native_floor(params.camera, params.boxes):
            bank = camera.quad_bank(bank)
        # the EKF's work only where a rollout of the batch flies it (an unbatched flag: a branch, not a mask)
        ekf_on = jnp.any(params.est.variant.horizontal == est_pipeline.HORIZONTAL.index("ekf"))
        vstep = jax.vmap(self.step_measured, in_axes=(0, None, 0, None))
        vcam = jax.vmap(self.camera_update, in_axes=(0, 0, None, 0, None, 0))
        # On the CPU each frame's pixel noise is drawn one period ahead and
        # carried: drawn inside the render, XLA fuses the generator into the
        # texture gather's loop, which its CPU backend runs one pixel at a time
        # (not vectorised), and the noise costs as much as the rest of the frame.
        # On a GPU it stays fused and is never written to memory.  The same
        # numbers either way (tests/test_closed_loop.py).
        ahead = self.draws_noise_ahead()
        vnoise = jax.vmap(self.frame_normals, in_axes=(None, 0))
        B = state.n_sonar.shape[0]
        z0 = vnoise(jnp.int32(0), params) if ahead else jnp.zeros((B, 0), jnp.float32)
        idx = jnp.asarray(trace_idx, jnp.int32)
        traced = idx.shape[0] > 0
        ridx = jnp.zeros(0, jnp.int32) if record_idx is None else jnp.asarray(record_idx, jnp.int32)
        rec = ridx.shape[0] > 0
        if st.camera:
            frame0 = jax.vmap(self.frame, in_axes=(0, None, 0, None))(state, jnp.int32(-1), params, bank)
        else:
            frame0 = jnp.zeros((state.n_sonar.shape[0], 0), jnp.float32)
        pick = lambda tree: jax.tree_util.tree_map(lambda x: x[ridx], tree)

        def tick(s, k):
            s, meas = vstep(s, k, params, ekf_on)
            return s, (pick({"meas": meas, "failed": s.status.failed}) if rec else None)

        def period(carry, frame_idx):  # one camera period of ticks, then the frame
            s, fr, z = carry
            s, ticks = jax.lax.scan(tick, s, frame_idx * st.every_cam + jnp.arange(st.every_cam))
            out = None
            if st.camera:
                s, fr, det = vcam(s, fr, frame_idx, params, bank, z if ahead else None)
                if ahead:
                    z = vnoise(frame_idx + 1, params)
            if rec:
                t = (frame_idx + 1).astype(jnp.float32) * (st.every_cam * st.dt_s)
                frame = {**_trace(s, ridx, t), **(pick(det) if st.camera else {})}
                out = {"tick": ticks, "frame": frame, "image": _dn_u8(fr[ridx]) if st.camera else None}
            return (s, fr, z), out

        frames_per_trace = st.every_trace // st.every_cam
        n_frames, rem_ticks = divmod(st.n_steps, st.every_cam)
        n_outer, rem_frames = divmod(n_frames, frames_per_trace)

        def outer(carry, kt):
            carry, per = jax.lax.scan(period, carry, kt * frames_per_trace + jnp.arange(frames_per_trace))
            t = (kt + 1).astype(jnp.float32) * (st.every_trace * st.dt_s)
            return carry, ((_trace(carry[0], idx, t) if traced else None), per)

        carry, (traces, per) = jax.lax.scan(outer, (state, frame0, z0), jnp.arange(n_outer))
        parts = [jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), per)] if rec else []
        if rem_frames:
            carry, per2 = jax.lax.scan(period, carry, n_outer * frames_per_trace + jnp.arange(rem_frames))
            parts.append(per2)
        state = carry[0]
        if rem_ticks:
            state, ticks2 = jax.lax.scan(tick, state, n_frames * st.every_cam + jnp.arange(rem_ticks))
        if not rec:
            return state, traces, None
        cat = lambda *xs: jnp.concatenate(xs, 0)
        per = jax.tree_util.tree_map(cat, *parts) if len(parts) > 1 else parts[0]
        ticks = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), per["tick"])
        if rem_ticks:
            ticks = jax.tree_util.tree_map(cat, ticks, ticks2)
        image = None
        if st.camera:
            image = jnp.concatenate([_dn_u8(frame0[ridx])[None], per["image"]], 0)
        init = pick(jax.vmap(self.initial_measurements)(params)[2])
        return state, traces, {"init": init, "tick": ticks, "frame": per["frame"], "image": image}


# MJX's integrated state (everything else in mjx.Data is recomputed from it by
# the next step).
_MJX_STATE = ("time", "qpos", "qvel", "act", "history", "qacc_warmstart", "plugin_state")


def _freeze(cond, old: SimState, new: SimState) -> SimState:
    """new, with what a failed rollout must keep from old where cond (one
    rollout, () bool): the body's integrated state and every count that a
    result row reads.  The rest of the state (estimator, controller, held
    samples, wind) runs on from the frozen body: it is finite, no row reads
    it, and selecting only these leaves instead of the whole state every tick
    is the cheaper frozen-rollout path (BENCHMARKS.md).  The body is what keeps
    one rollout's NaN from its batch-mates: a non-finite step is never kept,
    so MJX never steps a NaN state (tests/test_closed_loop.py injects one; with
    this select disabled the other rollouts' numbers change)."""
    w = lambda a, b: tree_where(cond, a, b)
    data = new.data.replace(**{f: w(getattr(old.data, f), getattr(new.data, f)) for f in _MJX_STATE
                               if hasattr(new.data, f)})   # (the reference engine's Body has qpos, qvel, act)
    est = new.est.replace(altitude=new.est.altitude.replace(
        n_rejected_total=w(old.est.altitude.n_rejected_total, new.est.altitude.n_rejected_total)),
        flow=new.est.flow.replace(n_gated=w(old.est.flow.n_gated, new.est.flow.n_gated)),
        ekf=new.est.ekf.replace(n_flow_gated=w(old.est.ekf.n_flow_gated, new.est.ekf.n_flow_gated)))
    keep = ("metrics", "n_sonar_valid", "n_sonar", "flow_quality_sum", "n_frames", "n_camera_on",
            "flow_nis_sum", "n_flow_offered",
            "rp_last_frame_rad", "dframe_rp", "axis_pt_w", "axis_ok", "flow_track")
    return new.replace(data=data, est=est, **{f: w(getattr(old, f), getattr(new, f)) for f in keep})


def _dn_u8(frames):
    """Frames in DN as uint8: an 8-bit ADC's output is whole DN in 0..255 (exact)."""
    return jnp.clip(jnp.round(frames), 0, 255).astype(jnp.uint8)


def _trace(s: SimState, idx, t):
    g = lambda x: x[idx]
    q = g(s.data.qpos)
    return {
        "t_s": jnp.broadcast_to(t, idx.shape),
        "pos_m": q[:, :3], "vel_mps": g(s.data.qvel)[:, :3],
        "rpy_rad": frames.quat_wxyz_to_euler(q[:, 3:7]),
        "est_rpy_rad": g(s.estimate.rpy_rad), "est_h_m": g(s.estimate.h_m),
        "est_vel_xy_mps": g(s.estimate.vel_xy_mps), "est_pos_xy_m": g(s.estimate.pos_xy_m),
        "h_sp_m": g(s.sp.h_m), "thrust_n": g(s.data.act), "sonar_range_m": g(s.held.sonar_range_m),
        "wind_mps": g(s.wind_w), "failed": g(s.status.failed), "failsafe": g(s.status.failsafe),
        "flow_px": g(s.held.flow_px), "flow_quality": g(s.held.flow_quality), "flow_nis": g(s.estimate.flow_nis),
        # the loops' own signals, for identification (harness/apps/tune.py)
        "sonar_valid": g(s.held.sonar_valid), "est_h_dot_mps": g(s.estimate.h_dot_mps),
        "thrust_cmd_n": g(s.ctrl.thrust_n), "tilt_sp_rad": g(s.ctrl.tilt_sp), "motor_cmd_n": g(s.ctrl.motor_cmd_n),
        "excite_mps2": g(s.sp.excite_mps2), "excite_tilt_rad": g(s.sp.excite_tilt_rad),
        # for the flight log (harness/experiment/flightlog.py)
        "quat_wxyz": q[:, 3:7], "est_quat_wxyz": g(s.estimate.quat_wxyz), "est_rate_rps": g(s.estimate.rate_rps),
        "flow_filtered_px": g(s.est.flow.flow_x), "alt_kf_x": g(s.est.altitude.x),
        "alt_kf_rejected": g(s.est.altitude.n_rejected_total), "fail_cause": g(s.status.cause),
        "t_fail_s": g(s.status.t_fail_s), "rate_sp_rps": g(s.ctrl.rate_sp), "rate_int": g(s.ctrl.rate_int),
        "alt_int": g(s.ctrl.alt_int), "hor_int": g(s.ctrl.hor_int),
    }
