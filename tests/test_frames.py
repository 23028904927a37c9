"""Frame and quaternion conventions, checked against MuJoCo's own routines."""
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from estimators import frames

RNG = np.random.default_rng(0)


def _rand_quats(n):
    q = RNG.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def test_rotation_matches_mujoco():
    for q in _rand_quats(20):
        v = RNG.normal(size=3)
        ref = np.zeros(3)
        mujoco.mju_rotVecQuat(ref, v, q)
        got = np.asarray(frames.rotate_body_to_world(jnp.asarray(q, jnp.float32), jnp.asarray(v, jnp.float32)))
        np.testing.assert_allclose(got, ref, atol=1e-5)


def test_product_matches_mujoco():
    for a, b in zip(_rand_quats(10), _rand_quats(10)):
        ref = np.zeros(4)
        mujoco.mju_mulQuat(ref, a, b)
        got = np.asarray(frames.quat_wxyz_mul(jnp.asarray(a, jnp.float32), jnp.asarray(b, jnp.float32)))
        np.testing.assert_allclose(got, ref, atol=1e-6)


def test_euler_round_trip():
    rpy = jnp.asarray(RNG.uniform([-1.5, -1.4, -3.1], [1.5, 1.4, 3.1], size=(50, 3)), jnp.float32)
    back = frames.quat_wxyz_to_euler(frames.euler_to_quat_wxyz(rpy))
    np.testing.assert_allclose(np.asarray(back), np.asarray(rpy), atol=2e-5)


@pytest.mark.parametrize("rpy,thrust_dir", [
    ((0.0, 0.1, 0.0), (np.sin(0.1), 0.0, np.cos(0.1))),    # pitch + : nose down, thrust toward +x
    ((0.1, 0.0, 0.0), (0.0, -np.sin(0.1), np.cos(0.1))),   # roll + : right side down, thrust toward -y
    ((0.0, 0.0, 0.5), (0.0, 0.0, 1.0)),                    # yaw leaves thrust vertical
])
def test_tilt_conventions(rpy, thrust_dir):
    q = frames.euler_to_quat_wxyz(jnp.asarray(rpy, jnp.float32))
    z_body_in_world = frames.rotate_body_to_world(q, jnp.asarray([0.0, 0.0, 1.0], jnp.float32))
    np.testing.assert_allclose(np.asarray(z_body_in_world), thrust_dir, atol=1e-6)


def test_yaw_rotates_forward_axis_ccw():
    q = frames.euler_to_quat_wxyz(jnp.asarray([0.0, 0.0, np.pi / 2], jnp.float32))
    fwd = frames.rotate_body_to_world(q, jnp.asarray([1.0, 0.0, 0.0], jnp.float32))
    np.testing.assert_allclose(np.asarray(fwd), [0.0, 1.0, 0.0], atol=1e-6)  # east -> north


@pytest.mark.parametrize("rv", [[1e-9, 0.0, 0.0], [0.3, -0.2, 0.9], [0.0, 2.5, 0.0]])
def test_rotvec_exponential_matches_mujoco(rv):
    rv = np.asarray(rv)
    angle = np.linalg.norm(rv)
    ref = np.zeros(4)
    mujoco.mju_axisAngle2Quat(ref, rv / angle, angle)
    got = np.asarray(frames.quat_wxyz_from_rotvec(jnp.asarray(rv, jnp.float32)))
    np.testing.assert_allclose(got, ref, atol=1e-6)


def test_rotvec_zero_is_identity():
    got = np.asarray(frames.quat_wxyz_from_rotvec(jnp.zeros(3, jnp.float32)))
    np.testing.assert_array_equal(got, [1.0, 0.0, 0.0, 0.0])
