"""The downward camera: a global-shutter render of the textured floor, in JAX.

Each pixel's ray is intersected with the floor plane z = 0 and with the box
tops through the plane's homography (exact for a flat floor at any tilt; box
sides are not drawn), and the floor texture is sampled trilinearly from its
mip atlas at the level that matches the footprint on that plane (one level
per frame and plane), so a change of height does not alias.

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
from estimators.struct import pytree, static
from harness.world import textures
from harness.world.vehicle import Boxes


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
    # "auto", "xla" or "native": a frame of the floor alone (no box tops, no blobs) drawn by the C++
    # kernel of estimators/native (the same arithmetic and texels, from the flat bank;
    # tests/test_native.py).  "auto": native where native.available() (the CPU with a C++
    # compiler), XLA elsewhere (native_floor).
    sample_kernel: str = static("auto")


def frame_lod(height_m, down, f_px, texel_m):
    """Level of detail of one frame on one plane: log2 of the pixel footprint
    (m) over the texel, at least 0.  height_m: the camera's height above the
    plane; down: the optical axis' downward component (cos of the tilt).  The
    footprint along the optical axis is height / (f cos^2 tilt); over a
    near-nadir image it varies by a few percent (tests/test_camera.py measures
    the grey-level error this makes against a per-pixel level).  jnp or numpy
    scalars (the reference engine uses it too)."""
    xp = jnp if isinstance(height_m, jnp.ndarray) else np
    footprint = height_m / (f_px * xp.maximum(down, 1e-6) ** 2)
    return xp.log2(xp.maximum(footprint / texel_m, 1.0))


def _atlas_len() -> int:
    """Texels in one texture's atlas (every mip level)."""
    offsets, sizes = textures.atlas_layout()
    return int(offsets[-1]) + int(sizes[-1]) ** 2


def quad_bank(bank_flat):
    """The texture bank in its sampling form: for every texel of every level
    of every atlas, itself and its +x, +y and +x+y neighbours (wrapped
    within the level), (n_tex * atlas_len, 4) float32, so one bilinear tap is
    one gather of four values.  bank_flat: (n_tex * atlas_len,), as
    params.texture_bank makes it.  The engine converts once per run."""
    offsets, sizes = textures.atlas_layout()
    banks = jnp.reshape(bank_flat, (-1, _atlas_len()))
    out = []
    for off, n in zip(offsets.tolist(), sizes.tolist()):
        lvl = banks[:, off:off + n * n].reshape(-1, n, n)
        right = jnp.roll(lvl, -1, axis=2)
        out.append(jnp.stack([lvl, right, jnp.roll(lvl, -1, axis=1), jnp.roll(right, -1, axis=1)], -1).reshape(-1, n * n, 4))
    return jnp.concatenate(out, 1).reshape(-1, 4)


def _sample(bank4, base, p_xy, lod, texel_m):
    """Trilinear sample of the atlas at floor points p_xy (..., 2) m between
    the two mip levels around lod: a scalar (one level per frame and plane)
    or per point (...).  bank4: :func:`quad_bank`'s form."""
    offsets, sizes = textures.atlas_layout()
    offsets, sizes = jnp.asarray(offsets), jnp.asarray(sizes)
    l0 = jnp.clip(jnp.floor(lod), 0, textures.N_LEVELS - 1).astype(jnp.int32)
    l1 = jnp.minimum(l0 + 1, textures.N_LEVELS - 1)
    w1 = jnp.clip(lod - l0.astype(lod.dtype), 0.0, 1.0)

    def bilinear(l):
        size = sizes[l]
        inv = 1.0 / (texel_m * (2.0 ** l.astype(jnp.float32)))
        sx = p_xy[..., 0] * inv - 0.5
        sy = p_xy[..., 1] * inv - 0.5
        ix0, iy0 = jnp.floor(sx), jnp.floor(sy)
        fx, fy = sx - ix0, sy - iy0
        # sizes are powers of two: & (size - 1) is the mod (also for negative
        # indices, two's complement), without a division
        ix = jnp.bitwise_and(ix0.astype(jnp.int32), size - 1)
        iy = jnp.bitwise_and(iy0.astype(jnp.int32), size - 1)
        q = bank4[base + offsets[l] + iy * size + ix]                 # (..., 4): the texel and its +x, +y, +xy
        top = q[..., 0] + fx * (q[..., 1] - q[..., 0])
        bot = q[..., 2] + fx * (q[..., 3] - q[..., 2])
        return top + fy * (bot - top)

    return (1 - w1) * bilinear(l0) + w1 * bilinear(l1)


def native_floor(cp: CameraParams, boxes: Boxes) -> bool:
    """Whether :func:`render` draws with the CPU's C++ kernel (estimators/native): a frame of the
    floor alone (no box tops, no blobs) where cp.sample_kernel is "native", or "auto" and the
    kernels are available.  Static (shapes and metadata only)."""
    if boxes.top_z_m.shape[-1] or cp.blobs.shape[-2]:
        return False
    if cp.sample_kernel == "auto":
        from estimators import native
        return native.available()
    return cp.sample_kernel == "native"


_ROT = ((13, 15, 26, 6), (17, 29, 16, 24))


def threefry2x32(k0, k1, x0, x1):
    """Threefry-2x32 with 20 rounds (Salmon et al., "Parallel random numbers:
    as easy as 1, 2, 3", SC 2011), the generator jax.random's default keys
    use, written out round by round: uint32 key words k0, k1 () and counter
    words x0, x1 (...) -> two uint32 words (...).  Bit for bit
    ``jax.extend.random.threefry_2x32`` (tests/test_camera.py checks it);
    JAX's own CPU lowering runs the rounds as a rolled loop, which costs
    about as much as the rest of the frame, this one is straight-line code
    on every backend."""
    u = lambda c: jnp.uint32(c)
    ks = (k0, k1, k0 ^ k1 ^ u(0x1BD11BDA))
    x0, x1 = x0 + ks[0], x1 + ks[1]
    for i in range(5):
        for r in _ROT[i % 2]:
            x0 = x0 + x1
            x1 = (x1 << u(r)) | (x1 >> u(32 - r))
            x1 = x0 ^ x1
        x0 = x0 + ks[(i + 1) % 3]
        x1 = x1 + ks[(i + 2) % 3] + u(i + 1)
    return x0, x1


def pixel_normals(key, shape: tuple[int, int]):
    """(H, W) independent standard normals for one frame from a (typed,
    threefry) key: the frame's pixels are the counters of
    :func:`threefry2x32` (two pixels per evaluation), each 32-bit word mapped
    to a normal by :func:`normal_from_bits`.  tests/test_camera.py checks the mean, the
    variance, the tails and the independence of neighbouring pixels."""
    kd = jax.random.key_data(key)
    n = shape[0] * shape[1]
    half = (n + 1) // 2
    c = jnp.arange(half, dtype=jnp.uint32)
    y0, y1 = threefry2x32(kd[0], kd[1], c, c + jnp.uint32(half))
    return normal_from_bits(jnp.concatenate([y0, y1])[:n]).reshape(shape)


def normal_from_bits(bits):
    """Standard normals from uint32 words (...): the top 24 bits as x on the
    open interval (-1, 1), symmetric, x = (k - 2^23 + 1/2) 2^-23 for k in
    0 .. 2^24 - 1 (every value exact in float32, so x never reaches +-1 and
    the normal is finite: |z| <= 5.46, which a true normal exceeds with
    probability 5e-8), then z = sqrt(2) erfinv(x)."""
    k = (bits >> jnp.uint32(8)).astype(jnp.int32) - jnp.int32(1 << 23)
    x = (k.astype(jnp.float32) + 0.5) * (1.0 / 8388608.0)
    return np.float32(np.sqrt(2.0)) * jax.lax.erf_inv(x)


def render(qpos, t_s, key, cp: CameraParams, bank_flat, boxes: Boxes, shape: tuple[int, int], normals=None):
    """One frame (H, W) float32 DN.  qpos (7,) free joint; bank_flat
    (n_tex * atlas_len,) all textures' atlases, or their :func:`quad_bank`
    form (n_tex * atlas_len, 4), which a caller rendering many frames makes
    once; shape (H, W) static; normals: the frame's ``pixel_normals(key,
    shape)`` where the caller has drawn them already (the same numbers).

    A plane z = z_p under a pinhole camera maps to the image by a homography,
    so a pixel's floor point is affine in the pixel before one division: with
    the pixel's world ray d = M (col, row, 1) (M = R B K^-1: intrinsics,
    camera -> body, body -> world), the point on the plane is c_xy + (c_z -
    z_p) d_xy / (-d_z).  The slope d_xy / (-d_z) is shared by the floor and
    every box top; each plane has one level of detail per frame
    (:func:`frame_lod`)."""
    height, width = shape
    R = frames.quat_wxyz_to_rotmat(qpos[3:7])
    c_w = qpos[:3] + R @ cp.pos_b_m
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    Kinv = jnp.stack([jnp.stack([1.0 / cp.f_px, 0.0, -cx / cp.f_px]),
                      jnp.stack([0.0, 1.0 / cp.f_px, -cy / cp.f_px]),
                      jnp.asarray([0.0, 0.0, 1.0], jnp.float32)])
    M = (R * jnp.asarray([1.0, -1.0, -1.0], jnp.float32)) @ Kinv      # pixel (col, row, 1) -> world ray
    base = cp.tex_id * _atlas_len()
    axis_down = -M[2, 2] - M[2, 0] * cx - M[2, 1] * cy                  # the optical axis' down component
    if native_floor(cp, boxes):
        # the floor alone, every pixel's floor point and taps in the CPU's C++ kernel (the same arithmetic)
        from estimators import native
        offsets, sizes = textures.atlas_layout()
        flat = bank_flat if bank_flat.ndim == 1 else bank_flat[:, 0]      # the quad form's first column
        grey = native.floor_render(flat, base, M, c_w, frame_lod(c_w[2], axis_down, cp.f_px, cp.texel_m),
                                   cp.texel_m, offsets, sizes, shape)
        return _photometry(grey, t_s, key, cp, normals)
    bank4 = quad_bank(bank_flat) if bank_flat.ndim == 1 else bank_flat
    u = jnp.arange(width, dtype=jnp.float32)[None, :]
    v = jnp.arange(height, dtype=jnp.float32)[:, None]
    ray = lambda i: M[i, 0] * u + (M[i, 1] * v + M[i, 2])            # (H, W), separable in u and v
    down = -ray(2)
    ok = down > 1e-6
    inv_down = 1.0 / jnp.where(ok, down, 1.0)
    slope = jnp.stack([ray(0) * inv_down, ray(1) * inv_down], -1)     # (H, W, 2) m per m of height
    h_floor = c_w[2]
    visible = ok & (h_floor > 0)
    p = c_w[:2] + h_floor * slope
    lod = frame_lod(h_floor, axis_down, cp.f_px, cp.texel_m)
    if boxes.top_z_m.shape[0]:
        # the highest box top under the pixel's ray, above the floor and below the camera
        best_z = jnp.zeros(down.shape, jnp.float32)
        on_box = jnp.zeros(down.shape, bool)
        box_lod = jnp.full(down.shape, lod)
        for j in range(boxes.top_z_m.shape[0]):
            hj = c_w[2] - boxes.top_z_m[j]
            hit = c_w[:2] + hj * slope
            inside = jnp.all(jnp.abs(hit - boxes.center_xy_m[j]) <= boxes.half_xy_m[j], -1)
            inside = inside & ok & (hj > 0) & (boxes.top_z_m[j] > best_z)
            best_z = jnp.where(inside, boxes.top_z_m[j], best_z)
            on_box = on_box | inside
            p = jnp.where(inside[..., None], hit, p)
            box_lod = jnp.where(inside, frame_lod(hj, axis_down, cp.f_px, cp.texel_m), box_lod)
        visible = visible | on_box
        grey = _sample(bank4, base, p, box_lod, cp.texel_m)
    else:
        grey = _sample(bank4, base, p, lod, cp.texel_m)
    grey = jnp.where(visible, grey, 0.0)
    # moving blobs darken the floor under them
    if cp.blobs.shape[0]:
        centre = cp.blobs[:, :2] + t_s * cp.blobs[:, 2:4]
        r2 = jnp.sum((p[..., None, :] - centre) ** 2, -1) / (cp.blobs[:, 4] ** 2)
        grey = grey * jnp.prod(1.0 - cp.blobs[:, 5] * jnp.exp(-0.5 * r2), -1)
    return _photometry(grey, t_s, key, cp, normals)


def _photometry(grey, t_s, key, cp: CameraParams, normals=None):
    """Grey levels (H, W) to the frame in DN: flicker, shot and read noise, the ADC."""
    illum = 1.0 + cp.flicker_amp * jnp.sin(2 * jnp.pi * cp.flicker_hz * t_s)
    electrons = grey * illum * cp.exposure * cp.full_well_e * (1.0 - cp.blackout)
    # Shot noise (Gaussian, variance = electrons) plus read noise (variance
    # read_noise_e^2): independent Gaussians, so their sum is one Gaussian of
    # the summed variance, drawn with one normal per pixel.
    sigma_e = jnp.sqrt(jnp.maximum(electrons, 0.0) + cp.read_noise_e * cp.read_noise_e)
    z = pixel_normals(key, electrons.shape) if normals is None else normals
    noisy = electrons + sigma_e * z
    dn = jnp.clip(noisy / cp.full_well_e, 0.0, 1.0) * 255.0
    return jnp.where(cp.adc_levels > 0, jnp.round(dn * (cp.adc_levels / 255.0)) * (255.0 / jnp.maximum(cp.adc_levels, 1.0)), dn)


def axis_floor_point(qpos, cam_pos_b):
    """Where the optical axis (body -z) meets the floor z = 0: (point (3,) m world, ok ()
    bool: the camera is above the floor and looks down).  jnp; the flat floor only (a box
    top under the axis is not seen)."""
    R = frames.quat_wxyz_to_rotmat(qpos[3:7])
    c_w = qpos[:3] + R @ cam_pos_b
    axis = -R[:, 2]
    ok = (axis[2] < -1e-3) & (c_w[2] > 0)
    return c_w + axis * (c_w[2] / jnp.where(ok, -axis[2], 1.0)), ok


def image_offset_px(qpos, cam_pos_b, f_px, pt_w):
    """A world point's image position relative to the principal point, (col, row) px (image u
    along body +x, v along body -y), and whether it is in front of the camera.  jnp."""
    R = frames.quat_wxyz_to_rotmat(qpos[3:7])
    b = R.T @ (pt_w - (qpos[:3] + R @ cam_pos_b))       # body frame
    x_c, y_c, z_c = b[0], -b[1], -b[2]                  # camera = diag(1, -1, -1) body
    ok = z_c > 1e-3
    z = jnp.where(ok, z_c, 1.0)
    return f_px * jnp.stack([x_c / z, y_c / z]), ok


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
