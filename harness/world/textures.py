"""Floor textures and their mip pyramids.

Every texture is one square tile of ``TILE_PX`` texels, grey level in [0, 1],
repeated over the floor plane; ``tile_m`` sets its physical size.  Kinds:

* ``checker``: black/white squares of ``checker_m``;
* ``noise``: tileable fBm of Perlin gradient noise, base wavelength
  ``feature_m``, 5 octaves, persistence 0.5;
* ``white``: a uniform 0.8 grey (only the camera's noise is left to track);
* ``grass``, ``gravel``, ``brick``: the photographs scikit-image ships;
* any other string: an image file, read with OpenCV (grey), resized to the tile.

A photograph (or image file) does not tile: its left edge does not continue its
right one, and repeated over the floor its borders are straight false edges in
the camera's view.  So it is replaced by its periodic component (Moisan's
periodic plus smooth decomposition, J. Math. Imaging Vis. 39, 2011,
:func:`periodic_component`): the image minus the smooth field whose Laplacian
is the border jump, which keeps the texture inside and removes the seams.

``contrast`` scales the grey levels about their mean.  The mip pyramid is
built with ``cv2.pyrDown`` on the wrapped tile (so level edges tile too) and
packed, level after level, into one flat atlas per texture (``atlas_layout``).
"""
from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
from harness.errors import TextureError

TILE_PX = 512
N_LEVELS = 10  # 512 .. 1 texel
PHOTOS = ("grass", "gravel", "brick")  # scikit-image's photographs (skimage.data)
KINDS = ("checker", "noise", "white") + PHOTOS  # the schema (harness.scenario) reads them from here




def _perlin_tileable(n: int, period: int, rng: np.random.Generator) -> np.ndarray:
    """(n, n) Perlin gradient noise with `period` lattice cells per tile, in ~[-1, 1]."""
    ang = rng.uniform(0, 2 * np.pi, (period, period))
    g = np.stack([np.cos(ang), np.sin(ang)], -1)
    x = np.arange(n) * period / n
    xi = np.floor(x).astype(int)
    xf = x - xi
    X0, Y0 = np.meshgrid(xi, xi, indexing="xy")
    FX, FY = np.meshgrid(xf, xf, indexing="xy")
    fade = lambda t: t * t * t * (t * (t * 6 - 15) + 10)

    def dot(ix, iy, dx, dy):
        gg = g[iy % period, ix % period]
        return gg[..., 0] * dx + gg[..., 1] * dy

    n00 = dot(X0, Y0, FX, FY)
    n10 = dot(X0 + 1, Y0, FX - 1, FY)
    n01 = dot(X0, Y0 + 1, FX, FY - 1)
    n11 = dot(X0 + 1, Y0 + 1, FX - 1, FY - 1)
    u, v = fade(FX), fade(FY)
    return (n00 * (1 - u) + n10 * u) * (1 - v) + (n01 * (1 - u) + n11 * u) * v


def make(kind: str, tile_m: float, contrast: float = 1.0, checker_m: float = 0.125,
         feature_m: float = 0.1, seed: int = 0) -> np.ndarray:
    """One tile, float32 (TILE_PX, TILE_PX) in [0, 1].  An image path is used
    as given (the scenario loader has resolved it against the file naming it)."""
    import cv2
    n = TILE_PX
    if kind == "checker":
        sq = max(1, int(round(n * checker_m / tile_m)))
        i = np.arange(n) // sq
        tex = ((i[:, None] + i[None, :]) % 2).astype(np.float64)
    elif kind == "noise":
        rng = np.random.default_rng(seed)
        period = max(1, int(round(tile_m / feature_m)))
        tex = sum(0.5 ** o * _perlin_tileable(n, period * 2 ** o, rng) for o in range(5) if period * 2 ** o <= n)
        tex = 0.5 + 0.5 * tex / max(np.abs(tex).max(), 1e-9)
    elif kind == "white":
        tex = np.full((n, n), 0.8)
    elif kind in PHOTOS:
        import skimage.data
        tex = periodic_component(cv2.resize(getattr(skimage.data, kind)(), (n, n), interpolation=cv2.INTER_AREA) / 255.0)
    else:
        img = _read_image(kind)
        tex = periodic_component(cv2.resize(img, (n, n), interpolation=cv2.INTER_AREA) / 255.0)
    mean = tex.mean()
    return np.clip(mean + contrast * (tex - mean), 0.0, 1.0).astype(np.float32)


def periodic_component(u: np.ndarray) -> np.ndarray:
    """The periodic component p of an image u (M, N), float64: u = p + s with s
    smooth and p seamless when tiled (Moisan 2011).  s solves the discrete
    Poisson equation whose right-hand side is the jump across u's borders, by
    FFT; s has zero mean, so p has u's mean."""
    u = np.asarray(u, np.float64)
    M, N = u.shape
    v = np.zeros_like(u)
    v[0, :] += u[-1, :] - u[0, :]
    v[-1, :] += u[0, :] - u[-1, :]
    v[:, 0] += u[:, -1] - u[:, 0]
    v[:, -1] += u[:, 0] - u[:, -1]
    q = np.arange(M)[:, None]
    r = np.arange(N)[None, :]
    den = 2 * np.cos(2 * np.pi * q / M) + 2 * np.cos(2 * np.pi * r / N) - 4
    den[0, 0] = 1.0
    s_hat = np.fft.fft2(v) / den
    s_hat[0, 0] = 0.0
    return u - np.real(np.fft.ifft2(s_hat))


def describe(tile: np.ndarray, tile_m: float) -> dict[str, float]:
    """A tile's texture in physical terms: ``rms_contrast``, the grey levels' std over their mean;
    ``feature_m``, the correlation length (the lag, in metres on the floor, at which the tile's
    circular autocorrelation, averaged over directions, first falls to 1/e; 0 for a uniform tile)."""
    t = np.asarray(tile, np.float64)
    n = t.shape[0]
    mean = float(t.mean())
    z = t - mean
    var = float((z * z).mean())
    if var <= 1e-18 * max(mean * mean, 1e-30):   # uniform, to rounding
        return {"rms_contrast": 0.0, "feature_m": 0.0}
    f = np.fft.fft2(z)
    ac = np.real(np.fft.ifft2(f * np.conj(f))) / (z.size * var)          # circular, ac[0, 0] = 1
    k = np.fft.fftfreq(n) * n
    r = np.hypot(k[:, None], k[None, :]).round().astype(int)              # radial lag, texels
    prof = np.bincount(r.ravel(), ac.ravel()) / np.maximum(np.bincount(r.ravel()), 1)
    below = np.nonzero(prof[: n // 2] < math.exp(-1.0))[0]
    lag = float(below[0]) if below.size else float(n // 2)
    if below.size and below[0] > 0:                                        # linear between the two lags
        a, b = prof[below[0] - 1], prof[below[0]]
        lag = below[0] - 1 + (a - math.exp(-1.0)) / (a - b)
    return {"rms_contrast": math.sqrt(var) / mean if mean > 0 else float("inf"), "feature_m": float(lag * tile_m / n)}


def _read_image(path: str) -> np.ndarray:
    """The grey image of a texture file (uint8), or TextureError."""
    import cv2
    p = Path(path)
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) if p.is_file() else None
    if img is None or img.size == 0:
        raise TextureError(f"{p}: texture image missing or unreadable")
    return img


def check(texture: str) -> str | None:
    """Why ``texture`` cannot be made (a one-line reason), or None when it can:
    a kind, or a file that OpenCV reads as an image.  Without OpenCV (a machine
    that flies atlases cached elsewhere) a file is only checked to exist."""
    if texture in KINDS:
        return None
    p = Path(texture)
    if not p.is_file():
        return "neither a texture kind nor an existing image file"
    st = p.stat()
    return _check_file(str(p), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=256)
def _check_file(path: str, mtime_ns: int, size: int) -> str | None:
    try:
        import cv2  # noqa: F401
    except ImportError:
        return None
    try:
        _read_image(path)
    except TextureError:
        return "unreadable as an image"
    return None


def pyramid(tile: np.ndarray) -> list[np.ndarray]:
    """Mip levels of a tile: level l has TILE_PX / 2**l texels a side."""
    import cv2
    levels = [tile.astype(np.float32)]
    while levels[-1].shape[0] > 1:
        t = levels[-1]
        pad = 4 if t.shape[0] >= 8 else t.shape[0]
        big = np.pad(t, pad, mode="wrap")
        down = cv2.pyrDown(big)
        p2 = pad // 2
        levels.append(down[p2:p2 + t.shape[0] // 2, p2:p2 + t.shape[0] // 2])
    return levels


def atlas_layout(n: int = TILE_PX) -> tuple[np.ndarray, np.ndarray]:
    """(offset, size) per level of the flat atlas; int32 (N_LEVELS,)."""
    sizes = np.array([n >> l for l in range(N_LEVELS)], np.int32)
    offsets = np.concatenate([[0], np.cumsum(sizes.astype(np.int64) ** 2)[:-1]]).astype(np.int32)
    return offsets, sizes


def atlas(tile: np.ndarray) -> np.ndarray:
    """Flat float32 atlas of all mip levels of one tile."""
    return np.concatenate([lvl.reshape(-1) for lvl in pyramid(tile)]).astype(np.float32)
