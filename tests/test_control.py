"""The cascaded controller's loops (harness/world/control.py) open loop, against
the frame conventions, the gains' closed forms and MuJoCo's own actuator
forces: hover equilibrium, the direction of the tilt toward a position
error at any heading, the altitude loop's limits, the attitude loop's
small-angle gain, and the rate loop's torque as MuJoCo applies it."""
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from estimators import frames
from estimators.pipeline import Estimate
from harness import scenario
from harness.world import control, vehicle
from harness.engine import params

GEO = vehicle.geometry(vehicle.load_mjmodel(500))
SC = scenario.load(scenario.SCENARIO_DIR / "hover.toml").spec
CP = params.condition_params(SC, GEO).ctrl
G = float(CP.gravity_mps2)
M_NOM = float(CP.mass_kg)
f32 = lambda x: jnp.asarray(x, jnp.float32)


def est(pos=(0.0, 0.0), vel=(0.0, 0.0), h=1.0, h_dot=0.0, rpy=(0.0, 0.0, 0.0), rate=(0.0, 0.0, 0.0)):
    q = frames.euler_to_quat_wxyz(f32(rpy))
    return Estimate(quat_wxyz=q, rpy_rad=f32(rpy), rate_rps=f32(rate), h_m=f32(h), h_dot_mps=f32(h_dot), scale_h_m=f32(h), aided_xy=jnp.array(True),
                    vel_xy_mps=f32(vel), pos_xy_m=f32(pos), flow_nis=f32(0.0))


def sp(h=1.0, pos=(0.0, 0.0), yaw=0.0):
    return control.Setpoint(h_m=f32(h), vz_ff_mps=f32(0.0), pos_xy_m=f32(pos), yaw_rad=f32(yaw), level=jnp.array(False),
                            excite_mps2=f32([0.0, 0.0, 0.0]), excite_tilt_rad=f32(0.0))


_pos = jax.jit(control.position_loop)
_att = jax.jit(control.attitude_loop)
_rate = jax.jit(control.rate_loop)


def test_hover_equilibrium_is_weight_and_level():
    c = _pos(control.init(CP), est(), sp(), jnp.array(True), CP)
    assert float(c.thrust_n) == pytest.approx(M_NOM * G, rel=1e-6)
    np.testing.assert_allclose(np.asarray(c.tilt_sp), 0.0, atol=1e-9)


@pytest.mark.parametrize("yaw_deg", [0.0, 90.0, -135.0])
@pytest.mark.parametrize("err", [(0.1, 0.0), (0.0, -0.1), (0.06, 0.08)])
def test_tilt_points_the_thrust_toward_the_setpoint(yaw_deg, err):
    """A small position error at any heading: the thrust vector of the
    commanded attitude (frames.euler_to_quat_wxyz, checked against MuJoCo in
    test_frames) leans toward the setpoint, by atan(a / g) with
    a = kp_vel kp_pos |error| (integrators off)."""
    yaw = math.radians(yaw_deg)
    c = _pos(control.init(CP), est(pos=(0.0, 0.0), rpy=(0.0, 0.0, yaw)), sp(pos=err, yaw=yaw), jnp.array(False), CP)
    roll, pitch = np.asarray(c.tilt_sp, np.float64)
    z_b = np.asarray(frames.quat_wxyz_to_rotmat(frames.euler_to_quat_wxyz(f32([roll, pitch, yaw]))), np.float64)[:, 2]
    lean = z_b[:2] / z_b[2]                        # horizontal thrust per unit vertical
    a = float(CP.hor_kp_vel) * float(CP.hor_kp_pos) * np.asarray(err)
    np.testing.assert_allclose(lean, a / G, rtol=2e-3, atol=1e-6)


def test_tilt_and_climb_limits():
    # a position error far away asks for vel_max toward it (tilt atan(kp_vel vmax / g))
    c = _pos(control.init(CP), est(pos=(-50.0, 0.0)), sp(h=5.0), jnp.array(False), CP)
    vmax = float(CP.hor_vmax)
    assert float(jnp.linalg.norm(c.tilt_sp)) == pytest.approx(math.atan(float(CP.hor_kp_vel) * vmax / G), rel=2e-3)
    # and a large velocity error saturates at tilt_max
    c = _pos(control.init(CP), est(vel=(-20.0, 10.0)), sp(h=5.0), jnp.array(False), CP)
    assert float(jnp.linalg.norm(c.tilt_sp)) == pytest.approx(float(CP.tilt_max_rad), rel=1e-5)
    # far below the setpoint: climb at vel_up_max, thrust = m (g + kp_vel vup)
    vup = float(CP.alt_vup)
    assert float(c.thrust_n) == pytest.approx(M_NOM * (G + float(CP.alt_kp_vel) * vup), rel=1e-5)
    # above it: descend at vel_down_max, less thrust than the weight
    c = _pos(control.init(CP), est(h=4.0), sp(h=1.0), jnp.array(False), CP)
    assert float(c.thrust_n) == pytest.approx(M_NOM * (G - float(CP.alt_kp_vel) * float(CP.alt_vdown)), rel=1e-5)
    # tilted: the collective grows by 1 / (cos roll cos pitch) so the vertical part is the weight
    c = _pos(control.init(CP), est(rpy=(0.2, -0.1, 0.0)), sp(), jnp.array(False), CP)
    assert float(c.thrust_n) * math.cos(0.2) * math.cos(0.1) == pytest.approx(M_NOM * G, rel=1e-5)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_attitude_loop_is_proportional_to_the_angle_error(axis):
    """A 0.02 rad error about one axis: rate setpoint att_kp * 0.02 about that
    axis (small-angle quaternion error), in the right direction; a large
    error saturates at the rate limit."""
    c0 = control.init(CP)
    rpy_sp = np.zeros(3)
    rpy_sp[axis] = 0.02
    c = c0.replace(tilt_sp=f32(rpy_sp[:2]))
    r = np.asarray(_att(c, est(), sp(yaw=float(rpy_sp[2])), CP).rate_sp, np.float64)
    expect = np.zeros(3)
    expect[axis] = float(np.asarray(CP.att_kp)[axis]) * 0.02
    np.testing.assert_allclose(r, expect, rtol=1e-3, atol=1e-6)
    big = c0.replace(tilt_sp=f32([1.0, 0.0]))
    r = np.asarray(_att(big, est(), sp(), CP).rate_sp)
    assert r[0] == pytest.approx(float(np.asarray(CP.att_rate_lim)[0]), rel=1e-6)


def test_rate_loop_torque_is_what_mujoco_applies():
    """A body-rate error through the rate loop and the mixer to four rotor
    thrusts; MuJoCo, given those thrusts, applies the collective along body z
    and the body torque J_nom (kp e + ki e dt) (first tick: the integrator
    holds one step, the derivative is zero from rest)."""
    e = np.array([0.3, -0.2, 0.1])
    c = control.init(CP).replace(rate_sp=f32(e), thrust_n=f32(M_NOM * G))
    out = _rate(c, est(), jnp.array(True), jnp.array(True), CP)
    f = np.asarray(out.motor_cmd_n, np.float64)
    assert np.all((f > 0) & (f < float(CP.thrust_max_n)))
    m = vehicle.load_mjmodel(500)
    d = mujoco.MjData(m)
    d.qpos[3] = 1.0
    d.act[:] = f
    mujoco.mj_forward(m, d)
    J = np.asarray(CP.inertia_kgm2, np.float64)
    alpha = np.asarray(CP.rate_kp, np.float64) * e + np.asarray(CP.rate_ki, np.float64) * e * float(CP.dt_s)
    np.testing.assert_allclose(d.qfrc_actuator[:3], [0.0, 0.0, M_NOM * G], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(d.qfrc_actuator[3:], J * alpha, rtol=1e-4, atol=1e-7)
    # the D term acts on the measured rate only (no derivative kick from a setpoint step):
    # the vehicle spinning up at 1 rad/s^2 over one tick, with no error, gets -kd J rate_dot
    c = control.init(CP).replace(rate_sp=f32([0.002, 0.0, 0.0]), prev_rate=f32([0.0, 0.0, 0.0]), thrust_n=f32(M_NOM * G))
    out = _rate(c, est(rate=(0.002, 0.0, 0.0)), jnp.array(False), jnp.array(True), CP)
    d.act[:] = np.asarray(out.motor_cmd_n, np.float64)
    mujoco.mj_forward(m, d)
    expect = -float(np.asarray(CP.rate_kd)[0]) * 0.002 / float(CP.dt_s) * J[0]
    assert d.qfrc_actuator[3] == pytest.approx(expect, rel=1e-3)
    # disarmed: no thrust at all
    out = _rate(c, est(), jnp.array(True), jnp.array(False), CP)
    assert np.all(np.asarray(out.motor_cmd_n) == 0.0)
