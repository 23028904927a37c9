// The CPU's vision kernels as XLA FFI custom calls (estimators/native/__init__.py builds and
// registers them).  Each is the same arithmetic as its XLA path, in the same order but for the
// sums' reduction order; tests/test_native.py holds them to it:
//
// * HarnessRegionLk: estimators.flow._lk_level with a zero initial flow (one pyramid level):
//   per region, the template and its +-1 px windows from `prev` (edge replication as jnp.pad
//   "edge" by `region` px, window starts clamped as _region_windows clamps them), central
//   differences, the structure tensor, `iters` Gauss-Newton steps on the bilinearly warped
//   `cur` (a step only where |det| > 1e-9), and the smaller eigenvalue per pixel.
// * HarnessFloorRender: harness.world.camera.render's grey levels of a frame of the floor alone:
//   each pixel's floor point from the camera's ray matrix and position, the trilinear tap of
//   camera._sample between the two mip levels around the frame's lod, from the flat bank (each
//   texel's +x, +y, +xy neighbours wrapped within the level, the values of camera.quad_bank's
//   form), and zero where the pixel does not see the floor.
//
// Leading dimensions are the batch (jax.vmap with vmap_method="expand_dims": an input that
// is not batched has leading dimensions of 1 and is shared).  The batch is split over
// threads; every rollout's numbers are its own, whatever the split.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

int64_t Count(ffi::Span<const int64_t> dims, size_t drop) {
  int64_t n = 1;
  for (size_t i = 0; i + drop < dims.size(); ++i) n *= dims[i];
  return n;
}

template <class F>
void ForBatch(int64_t batch, F&& f) {
  int64_t hw = std::max<int64_t>(1, std::thread::hardware_concurrency());
  int64_t nt = std::min<int64_t>(hw, batch);
  if (nt <= 1) {
    for (int64_t b = 0; b < batch; ++b) f(b);
    return;
  }
  std::vector<std::thread> pool;
  for (int64_t t = 0; t < nt; ++t)
    pool.emplace_back([&, t] {
      for (int64_t b = t; b < batch; b += nt) f(b);
    });
  for (auto& th : pool) th.join();
}

// One region's window of the edge-padded image (pad px each side), (r + 1)^2 values from the
// clamped start, as _region_windows reads it.
inline void Window(const float* img, int64_t H, int64_t W, int64_t pad, int64_t r, int64_t sx,
                   int64_t sy, float* win) {
  const int64_t x0 = sx - pad;
  const bool inside = x0 >= 0 && x0 + r < W;     // the row needs no clamping: a straight copy
  for (int64_t j = 0; j <= r; ++j) {
    int64_t y = std::clamp<int64_t>(sy + j - pad, 0, H - 1);
    const float* row = img + y * W;
    float* o = win + j * (r + 1);
    if (inside) {
      std::copy(row + x0, row + x0 + r + 1, o);
    } else {
      for (int64_t i = 0; i <= r; ++i) o[i] = row[std::clamp<int64_t>(x0 + i, 0, W - 1)];
    }
  }
}

// sum_i a[i] * b[i] over n values in 8 interleaved partial sums (then added pairwise): a
// reduction the compiler vectorises without reassociating on its own (-fno-fast-math).
inline float Dot(const float* a, const float* b, int64_t n) {
  float acc[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  int64_t i = 0;
  for (; i + 8 <= n; i += 8)
    for (int k = 0; k < 8; ++k) acc[k] += a[i + k] * b[i + k];
  for (int k = 0; i < n; ++i, ++k) acc[k] += a[i] * b[i];
  return ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
}

// The bilinear region samples (r * r) of img at first pixel (bx, by): _region_windows.
inline void Samples(const float* img, int64_t H, int64_t W, int64_t r, float bx, float by, float* win,
                    float* J) {
  const int64_t pad = r, Hp = H + 2 * pad, Wp = W + 2 * pad;
  float ix0 = std::floor(bx), iy0 = std::floor(by);
  float fx = bx - ix0, fy = by - iy0;
  int64_t sx = std::clamp<int64_t>(static_cast<int64_t>(ix0) + pad, 0, Wp - r - 1);
  int64_t sy = std::clamp<int64_t>(static_cast<int64_t>(iy0) + pad, 0, Hp - r - 1);
  Window(img, H, W, pad, r, sx, sy, win);
  const float w00 = (1 - fx) * (1 - fy), w01 = fx * (1 - fy), w10 = (1 - fx) * fy, w11 = fx * fy;
  for (int64_t j = 0; j < r; ++j) {
    const float* a = win + j * (r + 1);
    const float* c = a + (r + 1);
    float* o = J + j * r;
    for (int64_t i = 0; i < r; ++i) o[i] = w00 * a[i] + w01 * a[i + 1] + w10 * c[i] + w11 * c[i + 1];
  }
}

ffi::Error RegionLkImpl(ffi::Buffer<ffi::F32> prev, ffi::Buffer<ffi::F32> cur, ffi::Buffer<ffi::F32> centres,
                        ffi::ResultBuffer<ffi::F32> d_out, ffi::ResultBuffer<ffi::F32> eig_out, int64_t region,
                        int64_t iters) {
  auto pd = prev.dimensions();
  auto cd = centres.dimensions();
  if (pd.size() < 2 || cd.size() < 2 || cd.back() != 2)
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "HarnessRegionLk: prev (..., H, W), centres (..., n, 2)");
  const int64_t H = pd[pd.size() - 2], W = pd[pd.size() - 1], n = cd[cd.size() - 2], r = region;
  const int64_t batch = Count(pd, 2);
  const int64_t c_stride = Count(cd, 2) == 1 ? 0 : n * 2;
  const float* P = prev.typed_data();
  const float* C = cur.typed_data();
  const float* cen = centres.typed_data();
  float* D = d_out->typed_data();
  float* E = eig_out->typed_data();
  const float half = (r - 1) / 2.0f;
  ForBatch(batch, [&](int64_t b) {
    const float* p = P + b * H * W;
    const float* c = C + b * H * W;
    const float* ce = cen + b * c_stride;
    std::vector<float> win((r + 1) * (r + 1)), T(r * r), xp(r * r), xm(r * r), yp(r * r), ym(r * r), Ix(r * r),
        Iy(r * r), J(r * r);
    for (int64_t k = 0; k < n; ++k) {
      const float bx = ce[2 * k] - half, by = ce[2 * k + 1] - half;
      // the template and its +-1 px windows: zero fractions, so each sample is the pixel itself
      Samples(p, H, W, r, bx, by, win.data(), T.data());
      Samples(p, H, W, r, bx + 1.0f, by, win.data(), xp.data());
      Samples(p, H, W, r, bx - 1.0f, by, win.data(), xm.data());
      Samples(p, H, W, r, bx, by + 1.0f, win.data(), yp.data());
      Samples(p, H, W, r, bx, by - 1.0f, win.data(), ym.data());
      for (int64_t i = 0; i < r * r; ++i) {
        Ix[i] = 0.5f * (xp[i] - xm[i]);
        Iy[i] = 0.5f * (yp[i] - ym[i]);
      }
      const float gxx = Dot(Ix.data(), Ix.data(), r * r), gxy = Dot(Ix.data(), Iy.data(), r * r),
                  gyy = Dot(Iy.data(), Iy.data(), r * r);
      const float det = gxx * gyy - gxy * gxy;
      const bool ok = std::fabs(det) > 1e-9f;
      const float safe = ok ? det : 1.0f;
      float dx = 0, dy = 0;
      for (int64_t it = 0; it < iters; ++it) {
        Samples(c, H, W, r, bx + dx, by + dy, win.data(), J.data());
        for (int64_t i = 0; i < r * r; ++i) J[i] -= T[i];     // the error image It
        const float sx = Dot(Ix.data(), J.data(), r * r), sy = Dot(Iy.data(), J.data(), r * r);
        const float bxv = -sx, byv = -sy;
        const float stx = (gyy * bxv - gxy * byv) / safe, sty = (gxx * byv - gxy * bxv) / safe;
        if (ok) {
          dx += stx;
          dy += sty;
        }
      }
      const float tr = gxx + gyy;
      const float disc = std::max((gxx - gyy) * (gxx - gyy) + 4.0f * gxy * gxy, 0.0f);
      D[(b * n + k) * 2] = dx;
      D[(b * n + k) * 2 + 1] = dy;
      E[b * n + k] = 0.5f * (tr - std::sqrt(disc)) / static_cast<float>(r * r);
    }
  });
  return ffi::Error::Success();
}

ffi::Error FloorRenderImpl(ffi::Buffer<ffi::F32> bank, ffi::Buffer<ffi::S32> base, ffi::Buffer<ffi::F32> ray_m,
                           ffi::Buffer<ffi::F32> cam_w, ffi::Buffer<ffi::F32> lod, ffi::Buffer<ffi::F32> texel,
                           ffi::Buffer<ffi::S32> offsets, ffi::Buffer<ffi::S32> sizes, ffi::ResultBuffer<ffi::F32> out) {
  auto od = out->dimensions();
  if (od.size() < 2 || ray_m.element_count() % 9 || cam_w.element_count() % 3)
    return ffi::Error(ffi::ErrorCode::kInvalidArgument, "HarnessFloorRender: M (..., 3, 3), c_w (..., 3), out (..., H, W)");
  const int64_t H = od[od.size() - 2], W = od[od.size() - 1];
  const int64_t batch = Count(od, 2);
  const bool per_m = ray_m.element_count() > 9, per_c = cam_w.element_count() > 3;
  const float* Mall = ray_m.typed_data();
  const float* Call = cam_w.typed_data();
  const int64_t n_levels = sizes.element_count();
  const bool per_b = base.element_count() > 1, per_lod = lod.element_count() > 1, per_tex = texel.element_count() > 1;
  const float* Q = bank.typed_data();
  const int32_t* B = base.typed_data();
  const float* L = lod.typed_data();
  const float* Tx = texel.typed_data();
  const int32_t* off = offsets.typed_data();
  const int32_t* siz = sizes.typed_data();
  float* O = out->typed_data();
  ForBatch(batch, [&](int64_t b) {
    const float lodv = L[per_lod ? b : 0], tex = Tx[per_tex ? b : 0];
    const int64_t bs = B[per_b ? b : 0];
    const float fl = std::floor(lodv);
    const int32_t l0 = static_cast<int32_t>(std::clamp<float>(fl, 0.0f, static_cast<float>(n_levels - 1)));
    const int32_t l1 = std::min<int32_t>(l0 + 1, static_cast<int32_t>(n_levels - 1));
    const float w1 = std::clamp(lodv - static_cast<float>(l0), 0.0f, 1.0f);
    const int32_t lv[2] = {l0, l1};
    float inv[2];
    for (int q = 0; q < 2; ++q) inv[q] = 1.0f / (tex * std::ldexp(1.0f, lv[q]));
    const float* M = Mall + (per_m ? b * 9 : 0);
    const float* cw = Call + (per_c ? b * 3 : 0);
    const float h = cw[2];
    float* o = O + b * H * W;
    // Row by row, in passes the compiler vectorises (the tap coordinates, then the blends) around
    // the one that cannot be (the four-texel loads at data-dependent addresses).
    std::vector<float> px(W), py(W), vis(W), fx(W), fy(W), v0(W), t0(W), t1(W), t2(W), t3(W);
    std::vector<int32_t> idx(W), ixs(W);
    for (int64_t row = 0; row < H; ++row) {
      // each pixel's floor point, as camera.render computes it: the world ray M (col, row, 1), its
      // slope over the downward component, from the camera's height
      const float v = static_cast<float>(row);
      const float b0 = M[1] * v + M[2], b1 = M[4] * v + M[5], b2 = M[7] * v + M[8];
      for (int64_t i = 0; i < W; ++i) {
        const float u = static_cast<float>(i);
        const float r0 = M[0] * u + b0, r1 = M[3] * u + b1, down = -(M[6] * u + b2);
        const bool ok = down > 1e-6f;
        const float inv_down = 1.0f / (ok ? down : 1.0f);
        px[i] = cw[0] + h * (r0 * inv_down);
        py[i] = cw[1] + h * (r1 * inv_down);
        vis[i] = (ok && h > 0.0f) ? 1.0f : 0.0f;
      }
      float* orow = o + row * W;
      for (int q = 0; q < 2; ++q) {
        // a level of zero weight adds exactly 0 to the blend (its taps are finite): not read
        if ((q == 0 && w1 == 1.0f) || (q == 1 && w1 == 0.0f)) continue;
        const int32_t size = siz[lv[q]], mask = size - 1;
        const int64_t first = bs + off[lv[q]];
        const float iq = inv[q];
        for (int64_t i = 0; i < W; ++i) {
          const float sx = px[i] * iq - 0.5f, sy = py[i] * iq - 0.5f;
          const float ix0 = std::floor(sx), iy0 = std::floor(sy);
          fx[i] = sx - ix0;
          fy[i] = sy - iy0;
          ixs[i] = static_cast<int32_t>(ix0) & mask;
          idx[i] = static_cast<int32_t>(iy0) & mask;
        }
        const float* level = Q + first;
        for (int64_t i = 0; i < W; ++i) {
          const int32_t x0 = ixs[i], x1 = (x0 + 1) & mask, y0 = idx[i], y1 = (y0 + 1) & mask;
          const float* r0 = level + static_cast<int64_t>(y0) * size;
          const float* r1 = level + static_cast<int64_t>(y1) * size;
          t0[i] = r0[x0];
          t1[i] = r0[x1];
          t2[i] = r1[x0];
          t3[i] = r1[x1];
        }
        float* v = q == 0 ? v0.data() : orow;
        for (int64_t i = 0; i < W; ++i) {
          const float top = t0[i] + fx[i] * (t1[i] - t0[i]);
          const float bot = t2[i] + fx[i] * (t3[i] - t2[i]);
          v[i] = top + fy[i] * (bot - top);
        }
      }
      if (w1 == 0.0f) {
        for (int64_t i = 0; i < W; ++i) orow[i] = vis[i] * v0[i];
      } else if (w1 == 1.0f) {
        for (int64_t i = 0; i < W; ++i) orow[i] = vis[i] * orow[i];
      } else {
        for (int64_t i = 0; i < W; ++i) orow[i] = vis[i] * ((1.0f - w1) * v0[i] + w1 * orow[i]);
      }
    }
  });
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(HarnessRegionLk, RegionLkImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Attr<int64_t>("region")
                                  .Attr<int64_t>("iters"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(HarnessFloorRender, FloorRenderImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Arg<ffi::Buffer<ffi::S32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());
