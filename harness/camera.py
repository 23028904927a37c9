"""The downward camera: a global-shutter render of the textured floor, in JAX.

Each pixel's ray is intersected with the floor plane z = 0 and with the box
tops (exact for a flat floor at any tilt; box sides are not drawn), and the
floor texture is sampled trilinearly from its mip atlas at the level that
matches the pixel's footprint, so a change of height does not alias.

Frames: the camera looks along body -z; image x (u, columns) runs along body
+x, image y (v, rows) along body -y.  Pixel (col, row) has its centre at
integer coordinates; the principal point is the image centre.  In level
flight at height h, moving forward at v m/s shifts the image content by
u = -f v dt / h pixels per frame.

Photometry: grey level x illumination (flicker) x moving dark blobs
('people walking'), then shot noise and read noise in electrons (MT9V034:
42 dB peak SNR -> 15850 e- full well, 55 dB dynamic range -> 28 e- read
noise), then an 8-bit ADC.  Images are float32 in digital numbers (DN).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from estimators import frames
from estimators.struct import pytree
from harness import textures
from harness.vehicle import Boxes


@pytree
class CameraParams:
    f_px: jnp.ndarray            # () focal length in (binned) pixels
    texel_m: jnp.ndarray         # () texture texel size at mip level 0
    tex_id: jnp.ndarray          # () int32 index into the texture bank
    pos_b_m: jnp.ndarray         # (3,) camera position from the CG, body FLU
    exposure: jnp.ndarray        # () fraction of full well at grey level 1
    full_well_e: jnp.ndarray     # ()
    read_noise_e: jnp.ndarray    # ()
    adc_levels: jnp.ndarray      # () 255 for 8 bit; 0 = no quantisation
    flicker_amp: jnp.ndarray     # () relative illumination amplitude
    flicker_hz: jnp.ndarray      # ()
    blackout: jnp.ndarray        # () 1.0 = lens covered (tests degradation)
    blobs: jnp.ndarray           # (n_blob, 6) x0, y0 m, vx, vy m/s, radius m, darkness 0..1


def pixel_rays_cam(width: int, height: int, f_px):
    """(H, W, 3) ray directions in the camera frame (z along the optical axis)."""
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    xs = (jnp.arange(width, dtype=jnp.float32) - cx) / f_px
    ys = (jnp.arange(height, dtype=jnp.float32) - cy) / f_px
    X, Y = jnp.meshgrid(xs, ys, indexing="xy")
    return jnp.stack([X, Y, jnp.ones_like(X)], -1)


def cam_to_body(d_cam):
    """Camera frame -> body FLU: x_cam = +x_body, y_cam = -y_body, z_cam = -z_body."""
    return d_cam * jnp.asarray([1.0, -1.0, -1.0], d_cam.dtype)


def _sample(bank_flat, base, p_xy, lod, texel_m):
    """Trilinear sample of the atlas at floor points p_xy (..., 2) m, level lod (...)."""
    offsets, sizes = textures.atlas_layout()
    offsets, sizes = jnp.asarray(offsets), jnp.asarray(sizes)
    l0 = jnp.clip(jnp.floor(lod), 0, textures.N_LEVELS - 1).astype(jnp.int32)
    l1 = jnp.minimum(l0 + 1, textures.N_LEVELS - 1)
    w1 = jnp.clip(lod - l0.astype(lod.dtype), 0.0, 1.0)

    def bilinear(l):
        size = sizes[l]
        scale = texel_m * (2.0 ** l.astype(jnp.float32))
        s = p_xy / scale[..., None] - 0.5
        i0 = jnp.floor(s)
        f = s - i0
        i0 = i0.astype(jnp.int32)
        def at(dx, dy):
            # sizes are powers of two: & (size - 1) is the mod (also for
            # negative indices, two's complement), without a division
            ix = jnp.bitwise_and(i0[..., 0] + dx, size - 1)
            iy = jnp.bitwise_and(i0[..., 1] + dy, size - 1)
            return bank_flat[base + offsets[l] + iy * size + ix]
        fx, fy = f[..., 0], f[..., 1]
        return ((1 - fx) * (1 - fy) * at(0, 0) + fx * (1 - fy) * at(1, 0)
                + (1 - fx) * fy * at(0, 1) + fx * fy * at(1, 1))

    return (1 - w1) * bilinear(l0) + w1 * bilinear(l1)


def render(qpos, t_s, key, cp: CameraParams, bank_flat, boxes: Boxes, shape: tuple[int, int]):
    """One frame (H, W) float32 DN.  qpos (7,) free joint; bank_flat
    (n_tex * atlas_len,) all textures' atlases; shape (H, W) static."""
    height, width = shape
    R = frames.quat_wxyz_to_rotmat(qpos[3:7])
    c_w = qpos[:3] + R @ cp.pos_b_m
    d_c = pixel_rays_cam(width, height, cp.f_px)
    d_w = cam_to_body(d_c) @ R.T                         # (H, W, 3)
    down = -d_w[..., 2]
    ok = down > 1e-6
    safe = jnp.where(ok, down, 1.0)
    t = jnp.where(ok, c_w[2] / safe, jnp.inf)            # floor z = 0
    if boxes.top_z_m.shape[0]:
        tb = (c_w[2] - boxes.top_z_m) / safe[..., None]  # (H, W, n)
        hit = c_w[None, None, None, :2] + tb[..., None] * d_w[..., None, :2]
        inside = jnp.all(jnp.abs(hit - boxes.center_xy_m) <= boxes.half_xy_m, -1)
        inside = inside & ok[..., None] & (c_w[2] > boxes.top_z_m) & (tb > 0)
        t = jnp.minimum(t, jnp.where(inside, tb, jnp.inf).min(-1))
    visible = jnp.isfinite(t) & (t > 0)
    t = jnp.where(visible, t, 0.0)
    p = c_w[:2] + t[..., None] * d_w[..., :2]
    norm = jnp.linalg.norm(d_w, axis=-1)
    footprint = t * norm * norm / (cp.f_px * jnp.linalg.norm(d_c, axis=-1) * safe)
    lod = jnp.log2(jnp.maximum(footprint / cp.texel_m, 1.0))
    atlas_len = int(textures.atlas_layout()[0][-1]) + 1
    grey = _sample(bank_flat, cp.tex_id * atlas_len, p, lod, cp.texel_m)
    grey = jnp.where(visible, grey, 0.0)
    # moving blobs darken the floor under them
    if cp.blobs.shape[0]:
        centre = cp.blobs[:, :2] + t_s * cp.blobs[:, 2:4]
        r2 = jnp.sum((p[..., None, :] - centre) ** 2, -1) / (cp.blobs[:, 4] ** 2)
        grey = grey * jnp.prod(1.0 - cp.blobs[:, 5] * jnp.exp(-0.5 * r2), -1)
    illum = 1.0 + cp.flicker_amp * jnp.sin(2 * jnp.pi * cp.flicker_hz * t_s)
    electrons = grey * illum * cp.exposure * cp.full_well_e * (1.0 - cp.blackout)
    k1, k2 = jax.random.split(key)
    noisy = electrons + jnp.sqrt(jnp.maximum(electrons, 0.0)) * jax.random.normal(k1, electrons.shape) \
        + cp.read_noise_e * jax.random.normal(k2, electrons.shape)
    dn = jnp.clip(noisy / cp.full_well_e, 0.0, 1.0) * 255.0
    return jnp.where(cp.adc_levels > 0, jnp.round(dn * (cp.adc_levels / 255.0)) * (255.0 / jnp.maximum(cp.adc_levels, 1.0)), dn)


def camera_pose_world(qpos: np.ndarray, cam_pos_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R body -> world (3, 3), camera centre (3,) m world), numpy float64 (the
    OpenCV reference renderer's side of the camera model)."""
    import mujoco
    Rm = np.zeros(9)
    mujoco.mju_quat2Mat(Rm, np.asarray(qpos[3:7], np.float64))
    R = Rm.reshape(3, 3)
    return R, np.asarray(qpos[:3], np.float64) + R @ np.asarray(cam_pos_b, np.float64)


def homography_floor_to_image(qpos: np.ndarray, cam_pos_b: np.ndarray, f_px: float, width: int, height: int) -> np.ndarray:
    """3x3 map from floor coordinates (x, y, 1) in m to pixel (col, row, 1), numpy,
    float64 (for the OpenCV reference renderer: cv2.warpPerspective)."""
    R, c = camera_pose_world(qpos, cam_pos_b)     # body -> world, camera centre
    B = np.diag([1.0, -1.0, -1.0])                # camera -> body (its own inverse)
    R_cw = (R @ B).T                              # world -> camera
    t = -R_cw @ c
    K = np.array([[f_px, 0, (width - 1) / 2], [0, f_px, (height - 1) / 2], [0, 0, 1]])
    return K @ np.column_stack([R_cw[:, 0], R_cw[:, 1], t])
