// Vectorised inner loops over channels shared by the CPU kernels (feature_sampling_kernel.cpp,
// deformable_aggregation_kernel.cpp): a tap's four C-vectors accumulated (while the next tap's are
// prefetched), one C-vector scattered, and the fixed-lane dot products of the backward; plus the forward's
// loop over samples that turns grid coordinates into bilinear footprints. One copy per ISA (cpu_isa.h picks
// one at run time); each gives the same bits.
// Internal linkage: every kernel file gets its own copies.
#pragma once

#include <cmath>
#include <cstdint>

#include "cpu_isa.h"

namespace detr3d_ops {
namespace {

// ---------------------------------------------------------------------------------------------------------
// Vectorised inner loops over channels, compiled once per ISA; cpu_isa.h picks the variant at run time.
// ---------------------------------------------------------------------------------------------------------
constexpr int64_t kLanes = 16;  // fixed lane count of the channel reductions: same bits on every ISA

template <typename T>
constexpr int64_t kLineElements = 64 / sizeof(T);  // elements per 64-byte cache line

// A bilinear footprint's corners, in the order (y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1): bit k
// set when corner k of the footprint with top-left pixel (x0, y0) lies inside a W x H map, and the weights of
// a sample at fractions xw = ix - x0, xe = x0 + 1 - ix, yn = iy - y0, ys = y0 + 1 - iy. Shared by
// bilinear_tap (bilinear_taps.h) and bilinear_footprints below.
inline unsigned corners_inside(int64_t x0, int64_t y0, int64_t W, int64_t H) {
  const bool x0_in = x0 >= 0 && x0 < W, x1_in = x0 + 1 >= 0 && x0 + 1 < W;
  const bool y0_in = y0 >= 0 && y0 < H, y1_in = y0 + 1 >= 0 && y0 + 1 < H;
  return (y0_in && x0_in ? 1u : 0u) | (y0_in && x1_in ? 2u : 0u) | (y1_in && x0_in ? 4u : 0u) |
         (y1_in && x1_in ? 8u : 0u);
}

// grid_sample's pixel coordinate (bilinear, align_corners=False) of grid coordinate g on an axis of `half`
// = size / 2 pixels: (g + 1) size / 2 - 1 / 2, rounded as PyTorch's vectorised CPU kernel rounds it (one fused
// multiply-add), so that both pick the same taps and weights.
template <typename T>
inline T grid_to_pixel(T g, T half) {
  return std::fma(g + T(1), half, T(-0.5));
}

template <typename T>
inline void corner_weights(T xw, T xe, T yn, T ys, T* w) {
  w[0] = xe * ys;
  w[1] = xw * ys;
  w[2] = xe * yn;
  w[3] = xw * yn;
}

#define DETR3D_DEFINE_CHANNEL_LOOPS(T, TARGET)                                                               \
  /* acc[c] += t0[c] w0 + t1[c] w1 + t2[c] w2 + t3[c] w3, prefetching ahead[k][0, n) line by line */        \
  TARGET void accumulate_taps(T* __restrict acc, const T* __restrict t0, const T* __restrict t1,           \
                              const T* __restrict t2, const T* __restrict t3, const T* w, int64_t n,          \
                              const T* const* ahead) {                                                       \
    const T w0 = w[0], w1 = w[1], w2 = w[2], w3 = w[3];                                                      \
    int64_t i = 0;                                                                                           \
    for (; i + kLineElements<T> <= n; i += kLineElements<T>) {                                               \
      for (int k = 0; k < 4; ++k) __builtin_prefetch(ahead[k] + i, 0, 3);                                    \
      for (int64_t j = i; j < i + kLineElements<T>; ++j) {                                                   \
        acc[j] += t0[j] * w0 + t1[j] * w1 + t2[j] * w2 + t3[j] * w3;                                         \
      }                                                                                                      \
    }                                                                                                        \
    if (n > 0) {                                                                                             \
      for (int k = 0; k < 4; ++k) __builtin_prefetch(ahead[k] + n - 1, 0, 3); /* a last, partial line */   \
    }                                                                                                        \
    for (; i < n; ++i) acc[i] += t0[i] * w0 + t1[i] * w1 + t2[i] * w2 + t3[i] * w3;                          \
  }                                                                                                          \
  /* g[c] += go[c] w */                                                                                      \
  TARGET void scatter_tap(T* __restrict g, const T* __restrict go, T w, int64_t n) {                        \
    for (int64_t i = 0; i < n; ++i) g[i] += go[i] * w;                                                       \
  }                                                                                                          \
  /* out = sum_c go[c] (sample, d sample / d ix, d sample / d iy) */                                         \
  TARGET void tap_dots(const T* __restrict go, const T* __restrict t0, const T* __restrict t1,              \
                       const T* __restrict t2, const T* __restrict t3, T w0, T w1, T w2, T w3, T xw,         \
                       T xe, T yn, T ys, int64_t n, T* __restrict out) {                                     \
    T s[kLanes] = {}, dx[kLanes] = {}, dy[kLanes] = {};                                                      \
    int64_t i = 0;                                                                                           \
    for (; i + kLanes <= n; i += kLanes) {                                                                   \
      for (int64_t j = 0; j < kLanes; ++j) {                                                                 \
        const T g = go[i + j], v00 = t0[i + j], v01 = t1[i + j], v10 = t2[i + j], v11 = t3[i + j];          \
        s[j] += g * (v00 * w0 + v01 * w1 + v10 * w2 + v11 * w3);                                             \
        dx[j] += g * ((v01 - v00) * ys + (v11 - v10) * yn);                                                  \
        dy[j] += g * ((v10 - v00) * xe + (v11 - v01) * xw);                                                  \
      }                                                                                                      \
    }                                                                                                        \
    for (int64_t j = 0; i < n; ++i, ++j) {                                                                   \
      const T g = go[i], v00 = t0[i], v01 = t1[i], v10 = t2[i], v11 = t3[i];                                 \
      s[j] += g * (v00 * w0 + v01 * w1 + v10 * w2 + v11 * w3);                                               \
      dx[j] += g * ((v01 - v00) * ys + (v11 - v10) * yn);                                                    \
      dy[j] += g * ((v10 - v00) * xe + (v11 - v01) * xw);                                                    \
    }                                                                                                        \
    T rs = 0, rx = 0, ry = 0;                                                                                \
    for (int64_t j = 0; j < kLanes; ++j) {                                                                   \
      rs += s[j];                                                                                            \
      rx += dx[j];                                                                                           \
      ry += dy[j];                                                                                           \
    }                                                                                                        \
    out[0] = rs;                                                                                             \
    out[1] = rx;                                                                                             \
    out[2] = ry;                                                                                             \
  }                                                                                                          \
  /* grid_sample's footprints (bilinear, zeros, align_corners=False) of n samples at grid coordinates        \
     (gx, gy) on a W x H map with row and pixel strides sY, sX: the element offset of the top-left corner    \
     (x0, y0) = floor(ix, iy), with ix = (gx + 1) W / 2 - 1 / 2 (one fused multiply-add, as PyTorch's        \
     vectorised kernel rounds it), which corners lie inside and the weights w[4 i + k] of corner k, in       \
     bilinear_tap's arithmetic. The AVX variants have std::fma and std::floor as instructions; the default    \
     one calls libm for them. */                                                                             \
  TARGET void bilinear_footprints(const T* __restrict gx, const T* __restrict gy, int64_t n, int64_t W,       \
                                  int64_t H, int64_t sY, int64_t sX, int64_t* __restrict offset,              \
                                  unsigned* __restrict inside, T* __restrict w) {                             \
    const T half_w = static_cast<T>(W) / T(2), half_h = static_cast<T>(H) / T(2);                            \
    for (int64_t i = 0; i < n; ++i) {                                                                        \
      const T ix = grid_to_pixel(gx[i], half_w), iy = grid_to_pixel(gy[i], half_h);                          \
      const T x = std::floor(ix), y = std::floor(iy);                                                        \
      const T xw = ix - x, xe = (x + T(1)) - ix, yn = iy - y, ys = (y + T(1)) - iy;                          \
      const int64_t x0 = static_cast<int64_t>(x), y0 = static_cast<int64_t>(y);                              \
      offset[i] = y0 * sY + x0 * sX;                                                                         \
      inside[i] = corners_inside(x0, y0, W, H);                                                              \
      corner_weights(xw, xe, yn, ys, w + 4 * i);                                                             \
    }                                                                                                        \
  }

#define DETR3D_DEFINE_ISA_LOOPS(ISA, TARGET) \
  namespace ISA {                             \
  DETR3D_DEFINE_CHANNEL_LOOPS(float, TARGET)  \
  DETR3D_DEFINE_CHANNEL_LOOPS(double, TARGET) \
  }
DETR3D_FOR_EACH_ISA(DETR3D_DEFINE_ISA_LOOPS)
#undef DETR3D_DEFINE_ISA_LOOPS

// The active variant's loops (fixed at the process's first call), and the calls the kernels make.
template <typename T>
struct ChannelLoops {
  void (*accumulate_taps)(T*, const T*, const T*, const T*, const T*, const T*, int64_t, const T* const*);
  void (*scatter_tap)(T*, const T*, T, int64_t);
  void (*tap_dots)(const T*, const T*, const T*, const T*, const T*, T, T, T, T, T, T, T, T, int64_t, T*);
  void (*bilinear_footprints)(const T*, const T*, int64_t, int64_t, int64_t, int64_t, int64_t, int64_t*, unsigned*, T*);
};

template <typename T>
const ChannelLoops<T>& channel_loops() {
#define DETR3D_ISA_LOOPS_ENTRY(ISA, TARGET) ChannelLoops<T>{&ISA::accumulate_taps, &ISA::scatter_tap, &ISA::tap_dots, &ISA::bilinear_footprints},
  static constexpr ChannelLoops<T> variants[] = {DETR3D_FOR_EACH_ISA(DETR3D_ISA_LOOPS_ENTRY)};
#undef DETR3D_ISA_LOOPS_ENTRY
  static const ChannelLoops<T>& active = variants[static_cast<int>(active_isa())];
  return active;
}

template <typename T>
inline void accumulate_taps(T* acc, const T* t0, const T* t1, const T* t2, const T* t3, const T* w, int64_t n,
                            const T* const* ahead) {
  channel_loops<T>().accumulate_taps(acc, t0, t1, t2, t3, w, n, ahead);
}

template <typename T>
inline void scatter_tap(T* g, const T* go, T w, int64_t n) {
  channel_loops<T>().scatter_tap(g, go, w, n);
}

template <typename T>
inline void tap_dots(const T* go, const T* t0, const T* t1, const T* t2, const T* t3, T w0, T w1, T w2, T w3, T xw,
                     T xe, T yn, T ys, int64_t n, T* out) {
  channel_loops<T>().tap_dots(go, t0, t1, t2, t3, w0, w1, w2, w3, xw, xe, yn, ys, n, out);
}

template <typename T>
inline void bilinear_footprints(const T* gx, const T* gy, int64_t n, int64_t W, int64_t H, int64_t sY, int64_t sX,
                                int64_t* offset, unsigned* inside, T* w) {
  channel_loops<T>().bilinear_footprints(gx, gy, n, W, H, sY, sX, offset, inside, w);
}

}  // namespace
}  // namespace detr3d_ops
