"""The seed's flow pipeline, open loop on rendered frames: metric velocity
from pure translation, and rotation compensation from pure rotation."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimators import flow, horizontal
from harness import scenario
from harness.engine import params
from harness.world import textures, vehicle
from test_camera import CAM_B, F, H, W, qpos, render

GEO = vehicle.geometry(vehicle.load_mjmodel(500))
SC = scenario.load(scenario.SCENARIO_DIR / "hover.toml").spec
P = params.condition_params(SC, GEO)
DT = 1.0 / SC.camera.rate_hz
_frame_flow = jax.jit(flow.frame_flow)


def test_scenario_camera_is_the_px4flow_geometry():
    assert params.image_shape(SC) == (H, W)
    assert float(P.est.flow.f_px) == pytest.approx(F, rel=1e-3)
    np.testing.assert_allclose(np.asarray(GEO.camera_pos_b), CAM_B)
    np.testing.assert_allclose(np.asarray(P.camera.pos_b_m), CAM_B)


@pytest.mark.parametrize("kind", ["gravel", "noise", "grass"])
@pytest.mark.parametrize("v_world,yaw", [((0.3, 0.0), 0.0), ((0.2, -0.25), 0.4), ((-0.1, 0.35), -2.0)])
def test_pure_translation_gives_velocity_within_2_percent(kind, v_world, yaw):
    tile = textures.make(kind, 1.0)
    z = 1.0                                  # CG height; camera 0.96 m above the floor
    v = np.asarray(v_world)
    a = render(tile, qpos(0.0, 0.0, z, (0.0, 0.0, yaw)))
    b = render(tile, qpos(v[0] * DT, v[1] * DT, z, (0.0, 0.0, yaw)))
    mean, q, *_ = _frame_flow(jnp.asarray(a), jnp.asarray(b), P.flow)
    v_b = horizontal.flow_to_body_velocity(mean, jnp.float32(z - 0.04), jnp.zeros(3), P.est.flow)
    c, s = math.cos(yaw), math.sin(yaw)
    v_w = np.array([c * v_b[0] - s * v_b[1], s * v_b[0] + c * v_b[1]])
    assert float(q) >= 0.5   # at least half the regions textured enough and kept
    assert np.linalg.norm(v_w - v) < 0.02 * np.linalg.norm(v), (v_w, v)


@pytest.mark.parametrize("axis", ["pitch", "roll"])
def test_pure_rotation_is_compensated(axis, capsys):
    """Rotating about the CG by 0.5 deg between frames (camera 4 cm below the
    CG, so it also moves by the lever arm).  corrected and gyro compensation
    leave a velocity residual near zero; the paper's formula, whose pixel
    scale for u is R_y / F_alpha instead of R_x / F_alpha, leaves the
    predicted part of the pitch flow."""
    tile = textures.make("gravel", 1.0)
    d = math.radians(0.5)
    r0 = np.array([0.01, -0.02, 0.3])
    r1 = r0 + (np.array([0.0, d, 0.0]) if axis == "pitch" else np.array([d, 0.0, 0.0]))
    a = render(tile, qpos(0.0, 0.0, 1.0, tuple(r0)))
    b = render(tile, qpos(0.0, 0.0, 1.0, tuple(r1)))
    mean, q, *_ = _frame_flow(jnp.asarray(a), jnp.asarray(b), P.flow)
    rate = jnp.asarray((r1 - r0) / DT, jnp.float32)     # body rates for small angles about a level attitude
    d_rpy = jnp.asarray(r1 - r0, jnp.float32)
    gyro_int = rate * DT
    raw_v = horizontal.flow_to_body_velocity(mean, jnp.float32(0.96), jnp.zeros(3), P.est.flow)
    out = {}
    for mode in ("seed", "corrected", "gyro"):
        comp = horizontal.rotation_flow_px(d_rpy, gyro_int, P.est.flow, mode)
        v = horizontal.flow_to_body_velocity(mean - comp, jnp.float32(0.96), rate, P.est.flow)
        out[mode] = (np.asarray(mean - comp), np.asarray(v))
    with capsys.disabled():
        print(f"\n{axis} 0.5 deg: raw flow {np.asarray(mean).round(3)} px = {np.asarray(raw_v).round(3)} m/s")
        for mode, (res_px, v) in out.items():
            print(f"  {mode:9s} residual flow {res_px.round(3)} px, velocity residual {v.round(4)} m/s")
    assert np.linalg.norm(np.asarray(raw_v)) > 0.3          # uncompensated, rotation looks like 0.4 m/s
    for mode in ("corrected", "gyro"):
        assert np.abs(out[mode][1]).max() < 0.01, mode
    seed_res = out["seed"][1]
    if axis == "pitch":
        # predicted: d * (R_x - R_y) / F_alpha px of u left over
        left = d * (W - H) / (2 * math.atan(W / 2 / F))
        assert seed_res[0] == pytest.approx(-left * 0.96 / (F * DT), rel=0.1)
    else:
        # for roll the seed uses R_x / F_beta on v: it over-compensates
        over = d * (W - H) / (2 * math.atan(H / 2 / F))
        assert seed_res[1] == pytest.approx(-over * 0.96 / (F * DT), rel=0.1)


@pytest.mark.parametrize("rpy_deg", [(0.0, 5.0, 0.0), (5.0, 0.0, 0.0), (0.0, -8.0, 40.0)])
def test_vertical_motion_under_tilt_reads_as_translation(rpy_deg):
    """Climbing at 0.5 m/s while tilted: the expansion about the nadir, which
    the tilt moves off the image centre, leaves a mean flow of
    (f tan(pitch), f tan(roll)) vz dt / h; divergence_flow_px predicts it."""
    tile = textures.make("gravel", 1.0)
    rpy = tuple(math.radians(a) for a in rpy_deg)
    vz = 0.5
    a = render(tile, qpos(0.0, 0.0, 1.0, rpy))
    b = render(tile, qpos(0.0, 0.0, 1.0 + vz * DT, rpy))
    mean, *_ = _frame_flow(jnp.asarray(a), jnp.asarray(b), P.flow)
    pred = horizontal.divergence_flow_px(jnp.asarray(rpy, jnp.float32), jnp.float32(vz), jnp.float32(0.96), P.est.flow)
    assert np.abs(np.asarray(pred)).max() > 0.25      # a real effect: ~0.3 px, 0.045 m/s
    np.testing.assert_allclose(np.asarray(mean), np.asarray(pred), atol=0.02)
