"""The JAX floor renderer against OpenCV's warpPerspective, the frame
conventions, mip filtering, boxes and the sensor noise model."""
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimators import frames
from harness.world import camera, textures, vehicle

W, H, F = 188, 120, 666.7
CAM_B = np.array([0.0, 0.0, -0.04], np.float32)
NO_BOXES = vehicle.Boxes(center_xy_m=jnp.zeros((0, 2)), half_xy_m=jnp.zeros((0, 2)),
                         top_z_m=jnp.zeros((0,)), absorption=jnp.zeros((0,)))


def cam(**kw):
    base = dict(f_px=F, texel_m=1 / 512, tex_id=0, exposure=1.0, full_well_e=1e30, read_noise_e=0.0, adc_levels=0.0,
                flicker_amp=0.0, flicker_hz=0.0, blackout=0.0)
    base.update(kw)
    vals = {k: (jnp.int32(v) if k == "tex_id" else jnp.float32(v)) for k, v in base.items() if k != "blobs"}
    return camera.CameraParams(blobs=jnp.asarray(kw.get("blobs", np.zeros((0, 6))), jnp.float32),
                               pos_b_m=jnp.asarray(CAM_B), **vals)


def qpos(x, y, z, rpy=(0.0, 0.0, 0.0)):
    q = np.asarray(frames.euler_to_quat_wxyz(jnp.asarray(rpy, jnp.float32)))
    return np.concatenate([[x, y, z], q]).astype(np.float32)


_render = jax.jit(camera.render, static_argnums=(6,))


def render(tile, qp, cp=None, boxes=NO_BOXES, t=0.0, key=0):
    bank = jnp.asarray(textures.atlas(tile))
    return np.asarray(_render(jnp.asarray(qp), jnp.float32(t), jax.random.key(key), cp or cam(), bank, boxes, (H, W)))


def opencv_render(tile, qp, plane_z=0.0):
    """Reference: the tiled texture warped by the floor-to-image homography."""
    q = qp.copy()
    q[2] -= plane_z
    Hm = camera.homography_floor_to_image(q, CAM_B, F, W, H)
    texel = 1 / 512
    S = np.array([[texel, 0, 0.5 * texel - 1.0], [0, texel, 0.5 * texel - 1.0], [0, 0, 1]])  # 3x3 tiles from -1 m
    return cv2.warpPerspective(np.tile(tile, (3, 3)).astype(np.float32), Hm @ S, (W, H), flags=cv2.INTER_LINEAR) * 255


@pytest.mark.parametrize("pose", [(0.3, 0.2, 0.3, (0, 0, 0)), (0.3, 0.2, 0.3, (0.1, -0.05, 0.4)),
                                  (-0.2, 0.4, 1.0, (0.0, 0.0, 0.0)), (0.1, 0.1, 0.9, (-0.08, 0.06, -2.0))])
def test_render_matches_opencv_warp_where_no_mip_is_needed(pose):
    # Below ~1.3 m the pixel footprint (h/f) is under one texel: level 0, bilinear.
    tile = textures.make("gravel", 1.0)
    x, y, z, rpy = pose
    a = render(tile, qpos(x, y, z, rpy))
    b = opencv_render(tile, qpos(x, y, z, rpy))
    assert np.abs(a - b)[2:-2, 2:-2].max() < 0.05  # DN of 255


def test_forward_motion_shifts_the_image_by_minus_f_v_dt_over_h():
    tile = textures.make("noise", 1.0, feature_m=0.05)
    h, dx = 0.96, 0.004  # camera height (CG at 1.0 m), 4 mm of forward motion
    a = render(tile, qpos(0.0, 0.0, h + 0.04))
    b = render(tile, qpos(dx, 0.0, h + 0.04))
    win = cv2.createHanningWindow((W, H), cv2.CV_64F)
    (su, sv), _ = cv2.phaseCorrelate(a.astype(np.float64), b.astype(np.float64), win)
    assert su == pytest.approx(-F * dx / h, abs=0.05) and abs(sv) < 0.05
    # moving left (+y body) shifts the content along +v (image v is body -y)
    c = render(tile, qpos(0.0, dx, h + 0.04))
    (su, sv), _ = cv2.phaseCorrelate(a.astype(np.float64), c.astype(np.float64), win)
    assert sv == pytest.approx(F * dx / h, abs=0.05) and abs(su) < 0.05


def test_mip_filtering_removes_aliasing_at_height():
    # 4 mm checker squares seen from 6 m (9 mm per pixel): over two squares
    # per pixel.  Point sampling aliases into high-contrast moire; the
    # mip-mapped render is the mean grey.
    tile = textures.make("checker", 1.0, checker_m=1 / 256)
    ours = render(tile, qpos(0.013, 0.007, 6.0))
    aliased = opencv_render(tile, qpos(0.013, 0.007, 6.0))
    assert ours.mean() == pytest.approx(127.5, abs=2.0)
    assert ours.std() < 3.0
    assert aliased.std() > 10 * ours.std()


def test_box_top_is_drawn_at_its_height():
    tile = textures.make("gravel", 1.0)
    box = vehicle.Boxes(center_xy_m=jnp.asarray([[0.0, 0.0]]), half_xy_m=jnp.asarray([[2.0, 2.0]]),
                        top_z_m=jnp.asarray([0.3]), absorption=jnp.asarray([0.0]))
    qp = qpos(0.2, -0.1, 0.9, (0.05, 0.02, 0.3))
    a = render(tile, qp, boxes=box)
    b = opencv_render(tile, qp, plane_z=0.3)
    assert np.abs(a - b)[2:-2, 2:-2].max() < 0.05


def test_shot_and_read_noise_and_adc():
    tile = textures.make("white", 1.0)   # uniform 0.8 grey
    fw, rd, ex = 15850.0, 28.0, 0.5
    imgs = np.stack([render(tile, qpos(0, 0, 1.0), cam(exposure=ex, full_well_e=fw, read_noise_e=rd), key=k) for k in range(4)])
    e = 0.8 * ex * fw
    assert imgs.mean() == pytest.approx(e / fw * 255, abs=0.1)
    assert imgs.std() == pytest.approx(math.sqrt(e + rd * rd) / fw * 255, rel=0.03)
    q = render(tile, qpos(0, 0, 1.0), cam(exposure=ex, full_well_e=fw, read_noise_e=rd, adc_levels=255.0))
    np.testing.assert_array_equal(q, np.round(q))


def test_blackout_and_blobs():
    tile = textures.make("white", 1.0)
    assert render(tile, qpos(0, 0, 1.0), cam(blackout=1.0)).max() == 0.0
    blob = np.array([[0.0, 0.0, 0.0, 0.0, 0.05, 0.9]])   # a dark spot under the camera
    img = render(tile, qpos(0, 0, 1.0), cam(blobs=blob))
    assert img[H // 2, W // 2] == pytest.approx(0.8 * 0.1 * 255, rel=0.01)
    assert img[0, 0] == pytest.approx(0.8 * 255, rel=0.01)
    moved = render(tile, qpos(0, 0, 1.0), cam(blobs=np.array([[0.0, 0.0, 1.0, 0.0, 0.05, 0.9]])), t=0.05)
    col = int(np.argmin(moved[H // 2]))  # blob centre moved 5 cm to +x: +f * 0.05 / 0.96 px along u
    assert col - (W - 1) / 2 == pytest.approx(F * 0.05 / 0.96, abs=1.0)


def test_flicker_modulates_the_illumination():
    """flicker_amp 0.2 at 10 Hz on the 0.8-grey floor: the frame's mean level
    follows 0.8 (1 + 0.2 sin(2 pi 10 t)) x 255 DN (no sensor noise here), and
    the frame stays uniform (flicker is global illumination, not texture)."""
    tile = textures.make("white", 1.0)
    cp = cam(flicker_amp=0.2, flicker_hz=10.0)
    for t in (0.0, 0.025, 0.075, 0.0125):
        img = render(tile, qpos(0, 0, 1.0), cp, t=t)
        expect = 0.8 * (1 + 0.2 * math.sin(2 * math.pi * 10.0 * t)) * 255
        assert img.mean() == pytest.approx(expect, rel=1e-4), t
        assert img.std() < 1e-3 * expect


def test_unreadable_texture_file_is_a_clear_error(tmp_path):
    with pytest.raises(textures.TextureError, match="missing or unreadable"):
        textures.make(str(tmp_path / "nope.png"), 1.0)
    (tmp_path / "bad.png").write_text("not an image")
    with pytest.raises(textures.TextureError, match="bad.png"):
        textures.make(str(tmp_path / "bad.png"), 1.0)


def test_texture_atlases_are_cached_by_content(tmp_path, monkeypatch):
    """The atlas cache returns the atlas OpenCV made, without OpenCV (what a
    GPU machine without it flies), and an image file is keyed by its bytes."""
    from harness.engine import params
    monkeypatch.setattr(params, "TEXTURE_CACHE", tmp_path / "cache")
    key = ("gravel", 1.0, 1.0, 0.125, 0.1, 0)
    made = params._atlas_cached(key)
    assert len(list((tmp_path / "cache").glob("*.npy"))) == 1

    def no_opencv(*a, **k):
        raise ImportError("no cv2 here")
    monkeypatch.setattr(textures, "make", no_opencv)
    np.testing.assert_array_equal(params._atlas_cached(key), made)
    monkeypatch.undo()
    monkeypatch.setattr(params, "TEXTURE_CACHE", tmp_path / "cache")
    img = tmp_path / "floor.png"
    rng = np.random.default_rng(0)
    cv2.imwrite(str(img), rng.integers(0, 255, (64, 64), dtype=np.uint8))
    a = params._atlas_cached((str(img), 1.0, 1.0, 0.125, 0.1, 0))
    cv2.imwrite(str(img), rng.integers(0, 255, (64, 64), dtype=np.uint8))
    b = params._atlas_cached((str(img), 1.0, 1.0, 0.125, 0.1, 0))
    assert not np.array_equal(a, b)


def test_threefry_is_jax_threefry_bit_for_bit():
    from jax.extend import random as jxr
    for seed in (0, 7, 2 ** 31 + 5):
        kd = jax.random.key_data(jax.random.key(seed))
        c = jnp.arange(2 * 5000, dtype=jnp.uint32) * jnp.uint32(2654435761)   # arbitrary counters
        ref = np.asarray(jxr.threefry_2x32(kd, c))
        y0, y1 = camera.threefry2x32(kd[0], kd[1], c[:5000], c[5000:])
        np.testing.assert_array_equal(np.concatenate([np.asarray(y0), np.asarray(y1)]), ref)


def test_engine_lowers_jax_threefry_straight_line_with_the_same_bits():
    """The engine lowers jax.random's hash on the CPU without JAX's rolled loop
    (sim.threefry_straight_line_on_cpu): no while op is left, and the bits are
    this module's independent threefry's."""
    from jax.extend import random as jxr
    from harness.engine import sim
    assert sim.THREEFRY_STRAIGHT_LINE
    kd = jax.random.key_data(jax.random.key(11))
    c = jnp.arange(2 * 777, dtype=jnp.uint32) * jnp.uint32(40503)
    f = jax.jit(jxr.threefry_2x32)
    if jax.default_backend() == "cpu":
        assert " while(" not in f.lower(kd, c).compile().as_text()
    y0, y1 = camera.threefry2x32(kd[0], kd[1], c[:777], c[777:])
    np.testing.assert_array_equal(np.asarray(f(kd, c)), np.concatenate([np.asarray(y0), np.asarray(y1)]))


def test_pixel_noise_is_standard_normal_and_independent():
    from scipy import stats
    z = np.stack([np.asarray(camera.pixel_normals(jax.random.key(k), (H, W))) for k in range(20)])  # 451,200 draws
    n = z.size
    assert abs(z.mean()) < 4 / math.sqrt(n)
    assert z.var() == pytest.approx(1.0, abs=4 * math.sqrt(2 / n))
    # the tails: the fraction beyond 3 sigma against the normal's, within 4 binomial sigmas
    p3 = 2 * stats.norm.sf(3.0)
    assert abs(np.mean(np.abs(z) > 3.0) - p3) < 4 * math.sqrt(p3 / n)
    assert stats.kstest(z.ravel()[::7], "norm").pvalue > 1e-3
    # neighbours along rows and columns, and the two halves of a threefry pair (pixel i and i + n/2)
    flat = z.reshape(20, -1)
    for a, b in ((z[:, :, :-1], z[:, :, 1:]), (z[:, :-1, :], z[:, 1:, :]),
                 (flat[:, : flat.shape[1] // 2], flat[:, flat.shape[1] // 2:]), (z[:-1], z[1:])):
        r = np.corrcoef(a.ravel(), b.ravel())[0, 1]
        assert abs(r) < 4 / math.sqrt(a.size), r
    # the extreme words map to finite normals, symmetric, beyond 5 sigma (24 bits: a
    # float32 uniform on (0, 1) from 24 bits reaches 1.0 and gives erfinv(1) = inf)
    ext = np.asarray(camera.normal_from_bits(jnp.asarray([0, 255, 2 ** 32 - 256, 2 ** 32 - 1], jnp.uint32)))
    assert np.all(np.isfinite(ext)) and ext[0] == -ext[-1] and 5.0 < ext[-1] < 5.6 and ext[0] == ext[1]
    # a broken generator fails: the same key twice is perfectly correlated
    assert np.corrcoef(z[0].ravel(), np.asarray(camera.pixel_normals(jax.random.key(0), (H, W))).ravel())[0, 1] > 0.999


def _per_pixel_lod_render(tile, qp):
    """The renderer as it was before one level per frame: the level of detail
    from each pixel's own footprint (t |d|^2 / (f |d_cam| down))."""
    bank4 = camera.quad_bank(jnp.asarray(textures.atlas(tile)))
    cp = cam()
    R = np.asarray(frames.quat_wxyz_to_rotmat(jnp.asarray(qp[3:7])), np.float64)
    c = qp[:3] + R @ CAM_B
    u, v = np.meshgrid(np.arange(W), np.arange(H), indexing="xy")
    d_c = np.stack([(u - (W - 1) / 2) / F, (v - (H - 1) / 2) / F, np.ones_like(u, float)], -1)
    d_w = (d_c * [1.0, -1.0, -1.0]) @ R.T
    down = -d_w[..., 2]
    t = c[2] / down
    p = c[:2] + t[..., None] * d_w[..., :2]
    norm = np.linalg.norm(d_w, axis=-1)
    footprint = t * norm * norm / (F * np.linalg.norm(d_c, axis=-1) * down)
    lod = np.log2(np.maximum(footprint / cp.texel_m, 1.0))
    g = camera._sample(bank4, jnp.int32(0), jnp.asarray(p, jnp.float32), jnp.asarray(lod, jnp.float32), cp.texel_m)
    return np.asarray(g) * 255.0


@pytest.mark.parametrize("z, rpy", [(2.0, (0.15, -0.1, 0.3)), (3.0, (0.2, 0.1, -1.0)), (1.5, (0.25, 0.0, 0.5))])
def test_one_level_per_frame_is_within_one_dn_of_per_pixel_levels(z, rpy):
    # Tilted and high enough that the footprint is over a texel and varies
    # over the image (mip levels 0 to 2): the frame's one level (its optical
    # axis' footprint) against every pixel's own, noise-free: the mean |diff|
    # under the ADC's 1 DN (the measure the renderer is held to against
    # warpPerspective).  Measured: mean 0.29 / 0.38 / 0.35 DN, 99th percentile
    # 1.8 / 2.2 / 2.0 DN, about the pixel noise's sigma (1.4 DN at exposure 0.5
    # of a 15850 e- well).  At the paper's heights (<= 1.3 m at f = 667 px)
    # every pixel is at level 0 under either rule.
    tile = textures.make("gravel", 1.0)
    qp = qpos(0.1, -0.2, z, rpy)
    a = render(tile, qp)
    b = _per_pixel_lod_render(tile, qp)
    d = np.abs(a - b)
    print(f"h {z} m, rpy {rpy}: mean |diff| {d.mean():.3f} DN, p99 {np.percentile(d, 99):.3f}, max {d.max():.2f}")
    assert d.mean() < 1.0
    # and the comparison can fail: two levels off is far more than 1 DN
    assert np.abs(a - _per_pixel_lod_render(tile, np.concatenate([qp[:2], [4 * z], qp[3:]]))).mean() > 1.0


@pytest.mark.parametrize("kind", textures.PHOTOS)
def test_photographs_tile_without_seams(kind):
    """A photograph repeated over the floor once had straight false edges at its borders (its
    left edge does not continue its right one).  Its periodic component (Moisan 2011) tiles:
    the jump across the wrap is no bigger than between neighbouring rows and columns inside,
    up to what the picture's own structure leaves (brick's courses do not repeat at the tile:
    their rows), with the photograph's mean and contrast kept."""
    import skimage.data
    n = textures.TILE_PX
    raw = cv2.resize(getattr(skimage.data, kind)(), (n, n), interpolation=cv2.INTER_AREA) / 255.0
    tile = textures.make(kind, 1.0)
    p = textures.periodic_component(raw)
    assert abs(p.mean() - raw.mean()) < 1e-9
    assert p.std() == pytest.approx(raw.std(), rel=0.01)

    def seam(x, axis):   # mean |jump| across the wrap over the mean |step| inside
        x = np.moveaxis(x, axis, 0)
        return np.abs(x[0] - x[-1]).mean() / np.abs(np.diff(x, axis=0)).mean()
    for axis in (0, 1):
        assert seam(raw, axis) > 1.9                                      # the seams it had
        limit = 2.1 if (kind, axis) == ("brick", 0) else 1.0
        assert seam(tile, axis) < limit
        assert seam(tile, axis) < 0.35 * seam(raw, axis)


def test_periodic_component_of_a_ramp_is_flat():
    # a linear ramp is all seam and no texture: its periodic component is flat at its mean
    ramp = np.add.outer(np.arange(64.0), np.arange(64.0)) / 128.0
    p = textures.periodic_component(ramp)
    assert p.std() < 0.02 * ramp.std() and abs(p.mean() - ramp.mean()) < 1e-12
    np.testing.assert_allclose(textures.periodic_component(np.full((8, 8), 0.3)), 0.3, atol=1e-15)


def test_texture_description_in_physical_units():
    """textures.describe on a texture of known statistics: white noise smoothed by a Gaussian of
    sigma texels has the autocorrelation exp(-r^2 / (4 sigma^2)), so its correlation length is
    2 sigma; its RMS contrast is std / mean, and floor.contrast scales it linearly."""
    n, sig, tile_m = textures.TILE_PX, 4.0, 2.0
    rng = np.random.default_rng(5)
    k = np.fft.fftfreq(n)
    g = np.exp(-2 * (np.pi * sig) ** 2 * (k[:, None] ** 2 + k[None, :] ** 2))   # Gaussian's transfer function
    z = np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((n, n))) * g))
    tile = 0.5 + 0.1 * z / z.std()
    d = textures.describe(tile, tile_m)
    assert d["rms_contrast"] == pytest.approx(tile.std() / tile.mean(), rel=1e-9) == pytest.approx(0.2, rel=0.01)
    assert d["feature_m"] == pytest.approx(2 * sig * tile_m / n, rel=0.05)
    assert textures.describe(np.full((n, n), 0.8), 1.0) == {"rms_contrast": 0.0, "feature_m": 0.0}
    g1, g2 = (textures.describe(textures.make("gravel", 1.0, contrast=c), 1.0) for c in (1.0, 0.1))
    assert g2["rms_contrast"] == pytest.approx(0.1 * g1["rms_contrast"], rel=1e-3)
    assert g2["feature_m"] == pytest.approx(g1["feature_m"], rel=1e-3)


@pytest.mark.parametrize("move, rpy1", [((0.004, 0.0, 0.0), (0.0, 0.0, 0.0)), ((0.0, -0.003, 0.0), (0.0, 0.0, 0.0)),
                                        ((0.0, 0.0, 0.0), (0.0, 0.004, 0.0)), ((0.002, 0.002, 0.01), (0.003, 0.0, 0.0))])
def test_true_image_motion_is_the_rendered_shift(move, rpy1):
    """camera.image_offset_px of the last frame's axis point on the floor (the flow ceiling's
    truth, harness/engine/sim.py take_flow) is the shift of the rendered image between the two poses
    (phase correlation of the frames): translation, pitch and roll, signs and magnitude, to
    0.05 px."""
    tile = textures.make("noise", 1.0, feature_m=0.05)
    q0 = qpos(0.0, 0.0, 1.0)
    q1 = qpos(move[0], move[1], 1.0 + move[2], rpy1)
    pt, ok = camera.axis_floor_point(jnp.asarray(q0), jnp.asarray(CAM_B))
    true_px, ahead = camera.image_offset_px(jnp.asarray(q1), jnp.asarray(CAM_B), jnp.float32(F), pt)
    assert bool(ok) and bool(ahead)
    assert np.asarray(pt)[2] == pytest.approx(0.0, abs=1e-6)
    win = cv2.createHanningWindow((W, H), cv2.CV_64F)
    (su, sv), _ = cv2.phaseCorrelate(render(tile, q0).astype(np.float64), render(tile, q1).astype(np.float64), win)
    assert np.hypot(*true_px) > 1.0                   # a shift the check can see
    assert float(true_px[0]) == pytest.approx(su, abs=0.05) and float(true_px[1]) == pytest.approx(sv, abs=0.05)
