"""From a validated scenario to the engine's inputs: the static configuration
(one compile each) and the per-rollout parameter pytree (numpy, batch axis
first).  Degrees become radians here; nothing downstream sees degrees."""
from __future__ import annotations

import hashlib
import math
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from harness import paths
from estimators import altitude, attitude, ekf, horizontal
from estimators import flow as est_flow
from estimators import pipeline as est_pipeline
from estimators.variants import VARIANTS
from harness.world import camera, control, metrics, sensors, textures, vehicle, wind
from harness.engine import sim
from harness.scenario import Spec

GRAVITY = sim.GRAVITY_MPS2


def static_of(sc: Spec) -> sim.Static:
    hz = sc.sim.physics_hz
    return sim.Static(
        physics_hz=hz, n_steps=int(round(sc.sim.duration_s * hz)),
        every_mag=hz // sc.imu.mag_rate_hz, every_sonar=hz // sc.sonar.rate_hz,
        every_oracle=hz // sc.oracle.rate_hz, every_att=hz // sc.control.attitude_hz,
        every_pos=hz // sc.control.position_hz, every_trace=hz // sc.output.trace_hz,
        every_cam=hz // sc.camera.rate_hz, every_baro=hz // sc.baro.rate_hz, cam_shape=image_shape(sc),
        camera=VARIANTS[sc.estimator.variant].horizontal != "oracle", frame_u8=sc.camera.adc_bits == 8)


def rest_height_m(geo: vehicle.Geometry, mass_kg: float) -> float:
    """CG height of the vehicle standing on its landing gear (sim.rest_height_m, in float64)."""
    return sim.rest_height_m(float(geo.gear_pos_b[0, 2]), mass_kg)


def image_shape(sc: Spec) -> tuple[int, int]:
    """(H, W) of the binned image."""
    c = sc.camera
    return c.sensor_height_px // c.binning, c.sensor_width_px // c.binning


def focal_px(sc: Spec) -> float:
    c = sc.camera
    return c.focal_mm / (c.pixel_um * 1e-3 * c.binning)


def shape_key(sc: Spec) -> tuple:
    """Conditions with equal keys share a compiled batch (and one Params treedef)."""
    f = sc.flow
    return (static_of(sc), len(sc.world.boxes), len(sc.disturbance.pulses), len(sc.camera.people),
            (f.method, f.region_px, f.iters, f.levels, f.search_px, f.guard))


def lb_mode(sc: Spec) -> str:
    """The flow sensor's Liang-Barsky mode: the scenario's, or off for the ablation."""
    return sc.flow.lb_mode if VARIANTS[sc.estimator.variant].lb_filter else "off"


def texture_key(sc: Spec) -> tuple:
    fl = sc.floor
    return (fl.texture, fl.tile_m, fl.contrast, fl.checker_m, fl.feature_m, fl.texture_seed)


TEXTURE_CACHE = paths.CACHE_DIR / "textures"


def _atlas_cached(k: tuple) -> np.ndarray:
    """A texture's mip atlas, from TEXTURE_CACHE when it holds one made by the
    same texture code from the same inputs (an image file by its bytes), so a
    machine without OpenCV can fly atlases made elsewhere."""
    h = hashlib.sha256(repr(k).encode() + Path(textures.__file__).read_bytes())
    img = Path(k[0])
    if k[0] not in textures.KINDS and img.is_file():
        h.update(img.read_bytes())
    path = TEXTURE_CACHE / f"{h.hexdigest()[:20]}.npy"
    try:
        return np.load(path)
    except (OSError, ValueError):
        pass
    a = textures.atlas(textures.make(k[0], k[1], contrast=k[2], checker_m=k[3], feature_m=k[4], seed=k[5]))
    try:
        TEXTURE_CACHE.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            np.save(f, a)
        os.replace(tmp, path)
    except OSError:
        pass  # a read-only checkout: no cache, same atlas
    return a


def texture_bank(scs: list[Spec]) -> tuple[jnp.ndarray, list[int]]:
    """The flat atlas bank of the distinct floor textures, and each scenario's index."""
    keys: dict[tuple, int] = {}
    ids = []
    for sc in scs:
        ids.append(keys.setdefault(texture_key(sc), len(keys)))
    return jnp.asarray(np.concatenate([_atlas_cached(k) for k in keys])), ids


def _mag_ref(incl_deg: float) -> np.ndarray:
    i = math.radians(incl_deg)
    return np.array([0.0, math.cos(i), -math.sin(i)])  # north = +y in ENU, dipping down


def _altitude_params(kf, offset_m: float) -> altitude.AltitudeParams:
    """The [h, h_dot] filter's parameters from a gains section (sonar or baro)."""
    return kf.params(altitude.AltitudeParams, offset_m=np.asarray(offset_m, np.float32))


def _excitation(e) -> control.ExcitationParams:
    f32 = lambda x: np.asarray(x, np.float32)
    return control.ExcitationParams(
        kind=np.asarray(control.EXCITATION_KINDS.index(e.signal), np.int32), start_s=f32(e.start_s),
        duration_s=f32(e.duration_s), f0_hz=f32(e.f0_hz), f1_hz=f32(e.f1_hz),
        amp_mps2=f32([e.altitude_mps2, e.horizontal_mps2, e.horizontal_mps2]), amp_tilt_rad=f32(math.radians(e.attitude_deg)))


def flow_nav_camera(f_px: float, width: int, height: int, cam_pos_b_m, frame_dt_s: float) -> dict:
    """The flow chain's camera fields of horizontal.FlowNavParams: focal length
    (px), the seed's pixels per radian from the field of view, the camera's
    position from the CG (m, body FLU) and the frame period (s).  The closed
    loop takes them from the scenario, replay from the log's camera metadata."""
    f32 = lambda x: np.asarray(x, np.float32)
    fov_a = 2 * math.atan(width / 2 / f_px)    # horizontal (along u) field of view, rad
    fov_b = 2 * math.atan(height / 2 / f_px)   # vertical (along v)
    return {"f_px": f32(f_px), "ppr_seed": f32([height / fov_a, width / fov_b]),
            "ppr_axis": f32([width / fov_a, height / fov_b]), "cam_pos_b": f32(cam_pos_b_m),
            "frame_dt_s": f32(frame_dt_s)}


def condition_params(sc: Spec, geo: vehicle.Geometry, tex_id: int = 0) -> sim.Params:
    """Numpy leaves of :class:`sim.Params` for one condition (no key, no batch axis)."""
    st = static_of(sc)
    dt = st.dt_s
    v, g = sc.vehicle, sc.gains
    mass = v.mass_kg if v.mass_kg is not None else float(geo.nominal_mass_kg)
    inertia = v.inertia_kgm2 if v.inertia_kgm2 is not None else np.asarray(geo.nominal_inertia_kgm2).tolist()
    tau = v.motor_tau_s if v.motor_tau_s is not None else float(geo.nominal_motor_tau_s)
    t_max = v.thrust_max_n if v.thrust_max_n is not None else float(geo.nominal_thrust_max_n)
    f32 = lambda x: np.asarray(x, np.float32)
    mix_inv = control.mixer_inverse(np.asarray(geo.rotor_pos_b), np.asarray(geo.rotor_spin),
                                    float(geo.torque_per_thrust_m))
    boxes = sc.world.boxes
    mag_ref = _mag_ref(sc.imu.mag_inclination_deg)
    cam, fl = sc.camera, sc.flow
    f_px = focal_px(sc)
    cam_pos = cam.mount_offset_m if cam.mount_offset_m is not None else np.asarray(geo.camera_pos_b).tolist()
    z_rest = float(rest_height_m(geo, mass))
    H_img, W_img = image_shape(sc)
    w = wind.params(sc.wind.mean_speed_mps, math.radians(sc.wind.direction_deg), sc.wind.turbulence == "dryden",
                    sc.wind.w20_mps if sc.wind.w20_mps is not None else sc.wind.mean_speed_mps,
                    sc.flight.altitude_setpoint_m, dt)
    tree = sim.Params(
        keys=None,
        flight=sc.flight.params(
            sim.FlightParams, h_set_m=f32(sc.flight.altitude_setpoint_m),
            yaw0_rad=f32(math.radians(sc.flight.initial_yaw_deg)), pos_xy_sp_m=f32([0.0, 0.0]),
            excitation=_excitation(sc.flight.excitation),
            failsafe_mode=np.int32(metrics.FAILSAFE_MODES.index(sc.flight.failsafe.mode)),
            failsafe_loss_s=f32(sc.flight.failsafe.flow_loss_s), land_rate_mps=f32(sc.flight.failsafe.land_rate_mps),
            failsafe_from_gate=np.bool_(sc.flight.failsafe.count_from == "gate")),
        vehicle=v.params(vehicle.VehicleParams, mass_kg=f32(mass), inertia_kgm2=f32(inertia), motor_tau_s=f32(tau),
                         thrust_max_n=f32(t_max)),
        wind=wind.WindParams(**{k: f32(x) for k, x in w.items()}),
        imu=sc.imu.params(sensors.ImuParams, mag_ref_world=f32(mag_ref)),
        sonar=sc.sonar.params(
            sensors.SonarParams, half_angle_rad=f32(math.radians(sc.sonar.beam_half_angle_deg)),
            floor_absorption=f32(sc.world.floor_absorption),
            outage=f32([sc.sonar.outage_start_s, sc.sonar.outage_duration_s]),
            # sonar.mount_offset_m moves the simulated transducer and the estimators' offset together
            # (as camera.mount_offset_m does); the MJCF's site gives its x and y.
            pos_b_m=f32([*np.asarray(geo.sonar_pos_b)[:2], -sc.sonar.mount_offset_m])),
        boxes=vehicle.Boxes(
            center_xy_m=f32(np.reshape([b.center_m for b in boxes], (-1, 2))),
            half_xy_m=f32(np.reshape([[s / 2 for s in b.size_m] for b in boxes], (-1, 2))),
            top_z_m=f32([b.height_m for b in boxes]), absorption=f32([b.absorption for b in boxes])),
        pulses=f32(np.reshape([[p.start_s, p.duration_s, *p.force_n, *p.torque_nm] for p in sc.disturbance.pulses], (-1, 8))),
        oracle_noise_mps=f32(sc.oracle.velocity_noise_mps),
        baro=sc.baro.params(sensors.BaroParams, drift_a=f32(math.exp(-1.0 / (sc.baro.rate_hz * sc.baro.drift_tau_s)))),
        camera=cam.params(
            camera.CameraParams, f_px=f32(f_px), texel_m=f32(sc.floor.tile_m / textures.TILE_PX),
            tex_id=np.asarray(tex_id, np.int32), pos_b_m=f32(cam_pos),
            adc_levels=f32(2 ** cam.adc_bits - 1 if cam.adc_bits else 0),
            blobs=f32(np.reshape([[*b.start_m, *b.velocity_mps, b.radius_m, b.darkness] for b in cam.people], (-1, 6)))),
        flow=fl.params(est_flow.FlowParams, lb_fixed=f32(fl.lb_fixed_px),
                       **est_flow.lb_codes(lb_mode(sc), fl.lb_bounds, fl.lb_origin)),
        est=est_pipeline.EstimatorParams(
            attitude=g.attitude_filter.params(attitude.AttitudeParams, mag_ref_world=f32(mag_ref),
                                              gravity_mps2=f32(GRAVITY)),
            altitude=_altitude_params(g.altitude_kf, sc.sonar.mount_offset_m),
            flow=g.flow.params(horizontal.FlowNavParams, **flow_nav_camera(f_px, W_img, H_img, cam_pos, 1.0 / cam.rate_hz)),
            ekf=g.ekf.params(ekf.EkfParams, range_offset_m=f32(sc.sonar.mount_offset_m)),
            baro=_altitude_params(g.baro_kf, z_rest),
            dt_s=f32(dt), variant=est_pipeline.variant_code(sc.estimator.variant),
            assumed_h_m=f32(sc.flight.altitude_setpoint_m)),
        ctrl=control.ControlParams(
            rate_kp=f32(g.rate_loop.kp), rate_ki=f32(g.rate_loop.ki), rate_kd=f32(g.rate_loop.kd),
            rate_ilim=f32(g.rate_loop.i_limit), att_kp=f32(g.attitude_loop.kp),
            att_rate_lim=f32(np.deg2rad(g.attitude_loop.rate_limit_dps)),
            alt_kp_pos=f32(g.altitude_loop.kp_pos), alt_kp_vel=f32(g.altitude_loop.kp_vel),
            alt_ki_vel=f32(g.altitude_loop.ki_vel), alt_ilim=f32(g.altitude_loop.i_limit_mps2),
            alt_vup=f32(g.altitude_loop.vel_up_max_mps), alt_vdown=f32(g.altitude_loop.vel_down_max_mps),
            hor_kp_pos=f32(g.horizontal_loop.kp_pos), hor_kp_vel=f32(g.horizontal_loop.kp_vel),
            hor_ki_vel=f32(g.horizontal_loop.ki_vel), hor_ilim=f32(g.horizontal_loop.i_limit_mps2),
            hor_vmax=f32(g.horizontal_loop.vel_max_mps), tilt_max_rad=f32(math.radians(g.horizontal_loop.tilt_max_deg)),
            # The controller's model of the airframe is the nominal (MJCF) one.
            mass_kg=f32(geo.nominal_mass_kg), inertia_kgm2=f32(geo.nominal_inertia_kgm2), mix_inv=f32(mix_inv),
            thrust_max_n=f32(geo.nominal_thrust_max_n), gravity_mps2=f32(GRAVITY), dt_s=f32(dt),
            dt_pos_s=f32(1.0 / sc.control.position_hz)),
    )
    return tree


def noise_groups(conditions: list[dict]) -> list[int]:
    """Common-random-number index of each condition: conditions whose values
    differ only in the flight software (``estimator.*``, ``gains.*``,
    ``flight.failsafe.*``, the flow sensor's processing ``flow.*``, the case
    name) fly the same world, so their rollout
    r draws the same wind, IMU biases and sensor noise streams, and variants
    are compared on paired flights."""
    ids: dict[tuple, int] = {}
    out = []
    for values in conditions:
        world = tuple(sorted((k, repr(v)) for k, v in values.items()
                             if k != "case" and not k.startswith(("estimator.", "gains.", "flight.failsafe.", "flow."))))
        out.append(ids.setdefault(world, len(ids)))
    return out


def batch_params(slices: list[tuple[int, Spec, int, int]], rollouts: int, seed: int, geo: vehicle.Geometry,
                 tex_ids: list[int] | None = None) -> sim.Params:
    """Stack rollout slices into one Params with a leading batch axis.

    slices: [(noise group, scenario, r0, r1)] for rollouts r0 <= r < r1 (see
    :func:`noise_groups`); rollout r of noise group g gets the key
    fold_in(fold_in(key(seed), g), r), independent of how rollouts are batched.
    rollouts: per condition (bounds r1)."""
    trees, keys = [], []
    root = jax.random.key(seed)
    for j, (gi, sc, r0, r1) in enumerate(slices):
        if not 0 <= r0 < r1 <= rollouts:
            raise ValueError(f"rollout slice [{r0}, {r1}) outside [0, {rollouts})")
        t = condition_params(sc, geo, tex_ids[j] if tex_ids else 0)
        trees.append(jax.tree_util.tree_map(lambda x: np.broadcast_to(x, (r1 - r0,) + np.shape(x)), t))
        kc = jax.random.fold_in(root, gi)
        keys.append(jax.vmap(lambda r: jax.random.fold_in(kc, r))(jnp.arange(r0, r1)))
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.concatenate(xs, 0)), *trees)
    return stacked.replace(keys=jax.vmap(sim.stream_keys)(jnp.concatenate(keys, 0)))
