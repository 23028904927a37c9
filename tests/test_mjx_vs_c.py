"""The same MJCF stepped by MuJoCo's C engine (float64) and by MJX (float32),
from the same state, with the same controls and external wrenches, over 1 s
of open-loop flight (rotor lag, reaction torques, xfrc_applied), agrees."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from harness.world import vehicle
from harness.world.vehicle import mjx

# Stated tolerance over 1 s (500 steps), max over the whole flight: position
# 1e-5 m, attitude 1e-5 rad, velocity 2e-5 m/s, rotor thrust 1e-5 N.  The
# flight moves ~0.5 m and turns ~0.5 rad; measured differences are ~1e-6
# (float32 round-off), so the tolerance is ten times what was measured.
TOL_POS_M, TOL_ANG_RAD, TOL_VEL_MPS, TOL_ACT_N = 1e-5, 1e-5, 2e-5, 1e-5


def _inputs(n, dt):
    t = np.arange(n) * dt
    hover = 1.4 * 9.81 / 4
    ctrl = np.stack([hover * (1.05 + 0.05 * np.sin(2 * np.pi * 1.3 * t + ph)) for ph in (0, 1, 2, 3)], -1)
    xfrc = np.zeros((n, 2, 6))
    xfrc[:, 1, :3] = [0.3, -0.2, 0.1]           # a steady push (world frame)
    xfrc[:, 1, 3:] = 0.002 * np.sin(t)[:, None] * np.array([1.0, -0.5, 0.2])  # a small wobble
    return ctrl, xfrc


def mujoco_rel(qa, qb):
    """Relative rotation qa^-1 * qb (wxyz), via MuJoCo's own quaternion ops."""
    inv = np.zeros(4); out = np.zeros(4)
    mujoco.mju_negQuat(inv, qa)
    mujoco.mju_mulQuat(out, inv, qb)
    return out


def test_mjx_matches_mujoco_c_over_one_second():
    m = vehicle.load_mjmodel(500)
    n = 500
    ctrl, xfrc = _inputs(n, m.opt.timestep)
    qpos0 = np.array([0.1, -0.2, 1.0, *np.asarray([0.9950, 0.0499, 0.0, 0.0998])])
    qpos0[3:] /= np.linalg.norm(qpos0[3:])
    qvel0 = np.array([0.2, 0.1, -0.1, 0.3, -0.2, 0.5])
    act0 = np.full(4, 3.0)

    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:], d.act[:] = qpos0, qvel0, act0
    c_qpos, c_qvel, c_act = [], [], []
    for i in range(n):
        d.ctrl[:] = ctrl[i]
        d.xfrc_applied[:] = xfrc[i]
        mujoco.mj_step(m, d)
        c_qpos.append(d.qpos.copy()); c_qvel.append(d.qvel.copy()); c_act.append(d.act.copy())
    c_qpos, c_qvel, c_act = map(np.array, (c_qpos, c_qvel, c_act))

    mx = mjx.put_model(m)
    dx = mjx.make_data(mx).replace(qpos=jnp.asarray(qpos0, jnp.float32), qvel=jnp.asarray(qvel0, jnp.float32),
                                   act=jnp.asarray(act0, jnp.float32))

    @jax.jit
    def roll(dx):
        def body(dx, u):
            with jax.numpy_dtype_promotion("standard"):
                dx = mjx.step(mx, dx.replace(ctrl=u[0], xfrc_applied=u[1]))
            return dx, (dx.qpos, dx.qvel, dx.act)
        return jax.lax.scan(body, dx, (jnp.asarray(ctrl, jnp.float32), jnp.asarray(xfrc, jnp.float32)))[1]

    j_qpos, j_qvel, j_act = map(np.asarray, roll(dx))
    # The flight really moves and turns (the comparison is not trivial).
    assert np.linalg.norm(c_qpos[-1, :3] - qpos0[:3]) > 0.3
    pos_err = np.abs(j_qpos[:, :3] - c_qpos[:, :3]).max()
    qj = j_qpos[:, 3:].astype(np.float64)
    qj /= np.linalg.norm(qj, axis=1, keepdims=True)
    rel = np.array([mujoco_rel(a, b) for a, b in zip(c_qpos[:, 3:], qj)])
    ang_err = (2 * np.arcsin(np.clip(np.linalg.norm(rel[:, 1:], axis=1), 0, 1))).max()
    vel_err = np.abs(j_qvel - c_qvel).max()
    act_err = np.abs(j_act - c_act).max()
    print(f"pos {pos_err:.2e} m, ang {ang_err:.2e} rad, vel {vel_err:.2e} m/s, act {act_err:.2e} N")
    assert pos_err < TOL_POS_M, pos_err
    assert ang_err < TOL_ANG_RAD, ang_err
    assert vel_err < TOL_VEL_MPS, vel_err
    assert act_err < TOL_ACT_N, act_err
    # Rotor lag: after 1 s the thrust has followed the command with tau = 0.02 s.
    assert np.abs(c_act[-1] - ctrl[-1]).max() < 0.05
