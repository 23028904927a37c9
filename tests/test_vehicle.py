"""The forces harness/world/vehicle.py adds to MuJoCo, against closed forms."""
import math

import jax.numpy as jnp
import numpy as np
import pytest

from estimators import frames
from harness.world import vehicle

GEO = vehicle.geometry(vehicle.load_mjmodel(500))
NO_BOXES = vehicle.Boxes(center_xy_m=jnp.zeros((0, 2)), half_xy_m=jnp.zeros((0, 2)),
                         top_z_m=jnp.zeros((0,)), absorption=jnp.zeros((0,)))
NO_PULSES = jnp.zeros((0, 8))


def vp(**kw):
    base = dict(mass_kg=1.4, inertia_kgm2=[0.0211, 0.0219, 0.0366], motor_tau_s=0.02, thrust_max_n=11.2,
                thrust_coeff=1.105e-5, body_drag_coeff=0.055, rotor_drag_coeff=8.06428e-5, ground_effect=1.0,
                rotor_radius_m=0.127)
    base.update(kw)
    return vehicle.VehicleParams(**{k: jnp.asarray(v, jnp.float32) for k, v in base.items()})


def wrench(z=2.0, vel=(0, 0, 0), wind=(0, 0, 0), thrust=3.4, rpy=(0, 0, 0), t=0.0, pulses=NO_PULSES, **kw):
    q = frames.euler_to_quat_wxyz(jnp.asarray(rpy, jnp.float32))
    qpos = jnp.concatenate([jnp.asarray([0.0, 0.0, z], jnp.float32), q])
    qvel = jnp.asarray([*vel, 0.0, 0.0, 0.0], jnp.float32)
    f, tau, fn = vehicle.external_wrench(qpos, qvel, jnp.full(4, thrust, jnp.float32), jnp.asarray(wind, jnp.float32),
                                         jnp.float32(t), vp(**kw), GEO, NO_BOXES, pulses)
    return np.asarray(f), np.asarray(tau), float(fn)


def test_no_force_in_still_air_far_from_the_ground():
    f, tau, fn = wrench(z=5.0, ground_effect=0.0)
    assert np.abs(f).max() < 1e-5 and np.abs(tau).max() < 1e-6 and fn == 0.0


def test_drag_on_the_air_relative_velocity():
    # Still vehicle in a 3 m/s wind toward +x == vehicle at -3 m/s in still air.
    fa, _, _ = wrench(z=5.0, wind=(3.0, 0, 0), ground_effect=0.0)
    fb, _, _ = wrench(z=5.0, vel=(-3.0, 0, 0), ground_effect=0.0)
    np.testing.assert_allclose(fa, fb, atol=1e-6)
    omega = math.sqrt(3.4 / 1.105e-5)
    expect = 0.055 * 9.0 + 4 * 8.06428e-5 * omega * 3.0
    assert fa[0] == pytest.approx(expect, rel=1e-5)
    assert abs(fa[1]) < 1e-6 and abs(fa[2]) < 1e-6
    # rotor drag acts in the rotor plane only: a vertical air flow sees body drag alone
    fz, _, _ = wrench(z=5.0, vel=(0, 0, 2.0), ground_effect=0.0)
    assert fz[2] == pytest.approx(-0.055 * 4.0, rel=1e-5)


@pytest.mark.parametrize("h_over_r", [1.5, 2.0, 4.0])  # gear clear of the floor
def test_ground_effect_is_cheeseman_bennett(h_over_r):
    R = 0.127
    z_rotor_offset = float(GEO.rotor_pos_b[0, 2])
    z = h_over_r * R - z_rotor_offset
    f, _, _ = wrench(z=z, thrust=3.0)
    gain = 1.0 / (1.0 - (R / (4 * h_over_r * R)) ** 2)
    assert f[2] == pytest.approx(4 * 3.0 * (gain - 1.0), rel=1e-4)
    off, _, _ = wrench(z=z, thrust=3.0, ground_effect=0.0)
    assert abs(off[2]) < 1e-6


def test_landing_gear_holds_the_vehicle_at_rest():
    z_rest = -float(GEO.gear_pos_b[0, 2]) - 1.4 * 9.81 / (4 * vehicle.GEAR_K_N_PER_M)
    f, tau, fn = wrench(z=z_rest, thrust=0.0, ground_effect=0.0)
    assert fn == pytest.approx(1.4 * 9.81, rel=1e-4)
    assert np.abs(tau).max() < 1e-4


def test_pulse_is_on_only_in_its_window():
    pulses = jnp.asarray([[1.0, 0.5, 1.0, 2.0, 3.0, 0.1, 0.0, 0.0]], jnp.float32)
    for t, on in ((0.99, False), (1.0, True), (1.49, True), (1.5, False)):
        f, tau, _ = wrench(z=5.0, thrust=0.0, t=t, pulses=pulses)
        np.testing.assert_allclose(f, [1.0, 2.0, 3.0] if on else [0, 0, 0], atol=1e-6)
        np.testing.assert_allclose(tau, [0.1, 0, 0] if on else [0, 0, 0], atol=1e-6)
    # pulse torque is in the body frame
    f, tau, _ = wrench(z=5.0, thrust=0.0, t=1.2, pulses=pulses, rpy=(0, 0, math.pi / 2))
    np.testing.assert_allclose(tau, [0.0, 0.1, 0.0], atol=1e-6)


def mujoco_wrench(f_rotor, rpy=(0.0, 0.0, 0.0)):
    """MuJoCo's C engine's own generalised actuator force on the free joint
    for rotor thrusts f_rotor (4,) N (the activations): (force world (3,),
    torque body (3,)), from the MJCF's sites and gears alone."""
    import mujoco
    m = vehicle.load_mjmodel(500)
    d = mujoco.MjData(m)
    d.qpos[3:7] = np.asarray(frames.euler_to_quat_wxyz(jnp.asarray(rpy, jnp.float32)), np.float64)
    d.act[:] = f_rotor
    mujoco.mj_forward(m, d)
    return d.qfrc_actuator[:3].copy(), d.qfrc_actuator[3:6].copy()


@pytest.mark.parametrize("u", [[14.0, 0.1, -0.2, 0.03], [12.0, -0.3, 0.25, -0.05]])
def test_mixer_inverts_the_allocation(u):
    """mixer_inverse turns [T, tau] into four thrusts; MuJoCo, given those
    thrusts, applies exactly that collective thrust along body z and that
    body torque (roll, pitch from the rotor positions, yaw from the MJCF's
    reaction-torque gears): an independent route, not the matrix restated."""
    from harness.world import control
    M = control.mixer_inverse(np.asarray(GEO.rotor_pos_b), np.asarray(GEO.rotor_spin), float(GEO.torque_per_thrust_m))
    f = M @ np.asarray(u)
    assert np.all(f > 0)
    force, tau = mujoco_wrench(f)
    np.testing.assert_allclose(force, [0.0, 0.0, u[0]], atol=1e-9)
    np.testing.assert_allclose(tau, u[1:], rtol=1e-6, atol=1e-9)
    # tilted: the thrust follows body z, the torque stays in the body frame
    rpy = (0.2, -0.1, 0.7)
    force, tau = mujoco_wrench(f, rpy)
    z_b = np.asarray(frames.quat_wxyz_to_rotmat(frames.euler_to_quat_wxyz(jnp.asarray(rpy, jnp.float32))))[:, 2]
    np.testing.assert_allclose(force, u[0] * z_b, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(tau, u[1:], rtol=1e-5, atol=1e-6)


def test_per_rollout_airframe_reaches_mjx():
    """vehicle.model_with under vmap: three rollouts with their own mass,
    inertia, motor lag and thrust limit, one MJX step each from the same
    state and commands, against MuJoCo's C engine with its model edited the
    same way (the command above the lower thrust limits is clamped by the
    actuator's ctrlrange; the lag follows each tau)."""
    import jax
    import mujoco
    from harness.world.vehicle import mjx
    m = vehicle.load_mjmodel(500)
    bid = GEO.body_id
    cases = [dict(mass_kg=1.1, inertia_kgm2=[0.015, 0.017, 0.03], motor_tau_s=0.015, thrust_max_n=9.0),
             dict(mass_kg=1.4, inertia_kgm2=[0.0211, 0.0219, 0.0366], motor_tau_s=0.02, thrust_max_n=11.2),
             dict(mass_kg=1.8, inertia_kgm2=[0.03, 0.028, 0.05], motor_tau_s=0.03, thrust_max_n=6.0)]
    qpos0 = np.array([0.0, 0.0, 2.0, 0.995, 0.0499, 0.0, 0.0998]); qpos0[3:] /= np.linalg.norm(qpos0[3:])
    qvel0 = np.array([0.2, -0.1, 0.05, 0.3, -0.2, 0.4])
    act0, ctrl = np.array([3.0, 3.5, 2.5, 4.0]), np.array([12.0, 3.0, 0.0, 7.0])
    expect = []
    for c in cases:
        mc = vehicle.load_mjmodel(500)
        mc.body_mass[bid] = c["mass_kg"]
        mc.body_inertia[bid] = c["inertia_kgm2"]
        mc.actuator_dynprm[:, 0] = c["motor_tau_s"]
        mc.actuator_ctrlrange[:, 1] = c["thrust_max_n"]
        d = mujoco.MjData(mc)
        mujoco.mj_setConst(mc, d)           # the C engine's derived quantities (subtree masses) after the edit
        d.qpos[:], d.qvel[:], d.act[:], d.ctrl[:] = qpos0, qvel0, act0, ctrl
        for _ in range(5):
            mujoco.mj_step(mc, d)
        expect.append(np.concatenate([d.qvel, d.act]))
    vps = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[vp(**c) for c in cases])
    mx = mjx.put_model(m)
    d0 = mjx.make_data(mx).replace(qpos=jnp.asarray(qpos0, jnp.float32), qvel=jnp.asarray(qvel0, jnp.float32),
                                   act=jnp.asarray(act0, jnp.float32), ctrl=jnp.asarray(ctrl, jnp.float32))

    @jax.jit
    @jax.vmap
    def five(v):
        model = vehicle.model_with(mx, v, bid)
        d = d0
        for _ in range(5):
            with jax.numpy_dtype_promotion("standard"):
                d = mjx.step(model, d)
        return jnp.concatenate([d.qvel, d.act])

    got = np.asarray(five(vps), np.float64)
    np.testing.assert_allclose(got, np.stack(expect), rtol=1e-5, atol=2e-6)
    # and the three really differ (mass and inertia change the accelerations)
    assert np.abs(got[0] - got[2]).max() > 1e-2


def test_drag_wrench_matches_the_law_on_mujocos_own_rotor_velocities():
    """The drag model through an independent route: a tilted, spinning,
    moving vehicle in a gusty wind.  MuJoCo's C engine gives each rotor
    site's world velocity (mj_objectVelocity: CG velocity plus omega x r, in
    its own frames) and thrust axis (site_xmat); the stated law (airframe
    drag -C |v_rel| v_rel at the CG, rotor drag -k w_i (v_rel_i in the rotor
    plane), w_i = sqrt(T_i / c_T)) applied to those gives force and torque
    about the CG that harness/vehicle.external_wrench must reproduce."""
    import mujoco
    m = vehicle.load_mjmodel(500)
    d = mujoco.MjData(m)
    rpy, vel, omega_b = (0.3, -0.2, 1.1), np.array([1.2, -0.7, 0.4]), np.array([2.0, -1.5, 3.0])
    wind = np.array([3.0, 1.0, -0.5])
    thrust = np.array([3.0, 4.0, 2.5, 3.5])
    q = np.asarray(frames.euler_to_quat_wxyz(jnp.asarray(rpy, jnp.float32)), np.float64)
    d.qpos[:] = [0.3, -0.4, 5.0, *(q / np.linalg.norm(q))]
    d.qvel[:] = [*vel, *omega_b]
    mujoco.mj_forward(m, d)
    cd, k, ct = 0.055, 8.06428e-5, 1.105e-5
    v_rel = vel - wind
    force = -cd * np.linalg.norm(v_rel) * v_rel
    torque = np.zeros(3)
    cg = d.xipos[GEO.body_id]
    for i, name in enumerate(vehicle.ROTOR_SITES):
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, name)
        v6 = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, sid, v6, 0)   # [angular, linear], world axes
        z = d.site_xmat[sid].reshape(3, 3)[:, 2]
        vr = v6[3:] - wind
        f = -k * np.sqrt(thrust[i] / ct) * (vr - (vr @ z) * z)
        force += f
        torque += np.cross(d.site_xpos[sid] - cg, f)
    f, tau, _ = vehicle.external_wrench(jnp.asarray(d.qpos, jnp.float32), jnp.asarray(d.qvel, jnp.float32),
                                        jnp.asarray(thrust, jnp.float32), jnp.asarray(wind, jnp.float32),
                                        jnp.float32(0.0), vp(ground_effect=0.0), GEO, NO_BOXES, NO_PULSES)
    np.testing.assert_allclose(np.asarray(f), force, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(tau), torque, rtol=1e-4, atol=1e-6)
    assert np.linalg.norm(torque) > 1e-3       # the rotation makes the rotors' drag differ: a real torque
