// Bilinear taps on channels-last maps, shared by the CPU kernels of feature_sampling, deformable_aggregation
// and multi_scale_deformable_attention: a sample's footprint on one map (a "tap": four offsets and weights, grid_sample's
// zeros padding), the loops that read a tap's four C-vectors per channel group (the forward's row sums, with
// their prefetching, and the backward's sums), and the deterministic owner-writes feature gradient: one task
// zeroes one gradient image row and gathers, in a fixed order, every tap that touches it, so no two tasks
// write the same memory and the bits do not depend on the thread count. Also: the parallel grain and the
// gradient buffers.
//
// A "map" is any struct with fields H, W (size) and sY, sX (element strides of its rows and pixels).
#pragma once

#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty_like.h>
#include <ATen/ops/from_blob.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <utility>
#include <vector>

#if defined(__linux__)
#include <sys/mman.h>
#endif

#include "channel_loops.h"

namespace detr3d_ops {
namespace {

template <typename T>
struct Tap {  // footprint of one entry on one level
  int64_t e, q;     // the entry and its query
  int64_t offset;   // element offset of tap (y0, x0) in a plane / map (used only for taps inside)
  int64_t x0, y0;
  T xw, xe, yn, ys;  // ix - x0, x0 + 1 - ix, iy - y0, y0 + 1 - iy
  T w[4];            // weights of taps (y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1)
  unsigned inside;   // bit k: tap k lies inside the map
};

// std::floor(v) for |v| < 2^62, every value the callers pass (their coordinates lie within (-1, W) and (-1, H)):
// a truncation, corrected for negative non-integers. bilinear_tap (the backward's and Sparse4D's taps) is
// baseline x86-64 code, which has no rounding instruction; std::floor's portable sequence there was the
// costliest step of listing taps. (The forward's per-ISA bilinear_footprints uses std::floor: the same values.)
template <typename T>
inline T floor_of(T v) {
  const T t = static_cast<T>(static_cast<int64_t>(v));
  if (t > v) return t - T(1);
  return t == v ? v : t;  // v itself when it is an integer (keeps -0.0)
}

// The footprint of the sample at pixel coordinates (ix, iy) (pixel centres at integers) on map `m`, in the
// arithmetic of the forward's `bilinear_footprints` (channel_loops.h).
template <typename T, typename Map>
inline Tap<T> bilinear_tap(T ix, T iy, int64_t e, int64_t q, const Map& m) {
  const T fx = floor_of(ix), fy = floor_of(iy);
  Tap<T> t;
  t.e = e;
  t.q = q;
  t.x0 = static_cast<int64_t>(fx);
  t.y0 = static_cast<int64_t>(fy);
  t.xw = ix - fx;
  t.xe = (fx + T(1)) - ix;
  t.yn = iy - fy;
  t.ys = (fy + T(1)) - iy;
  corner_weights(t.xw, t.xe, t.yn, t.ys, t.w);
  t.inside = corners_inside(t.x0, t.y0, m.W, m.H);
  t.offset = t.y0 * m.sY + t.x0 * m.sX;
  return t;
}

template <typename T>
struct Pixel {
  T x, y;
};

// The pixel coordinates (x W - 0.5, y H - 0.5) (pixel centres at integers) of a location loc = (x, y) in [0, 1]
// of map `m`, as the CUDA kernels of Sparse4D and of multi-scale deformable attention compute them (a product,
// then a difference; equal to grid_sample's at 2 loc - 1 up to rounding).
template <typename T, typename Map>
inline Pixel<T> unit_to_pixel(const T* loc, const Map& m) {
  return {loc[0] * static_cast<T>(m.W) - T(0.5), loc[1] * static_cast<T>(m.H) - T(0.5)};
}

// The order of the taps of one bucket (one map): by row, column, entry. Total, so sorting is deterministic.
template <typename T>
inline bool tap_before(const Tap<T>& a, const Tap<T>& b) {
  if (a.y0 != b.y0) return a.y0 < b.y0;
  if (a.x0 != b.x0) return a.x0 < b.x0;
  return a.e < b.e;
}

// Below this many multiply-adds an op runs on the calling thread: waking the pool would cost more.
constexpr int64_t kMinParallelWork = int64_t{1} << 15;

inline int64_t grain_for(int64_t tasks, int64_t work) {
  return work < kMinParallelWork ? std::max<int64_t>(tasks, 1) : 1;
}

// Pointers to the four taps' C-vectors of one entry on one map; taps outside point at zeros.
template <typename T>
struct TapVectors {
  const T* t[4];
};

// The C-vectors of the corners of a footprint whose top-left corner is element `offset` of `map`; corners
// outside (bit k of `inside` clear) point at zeros.
template <typename T, typename Map>
inline TapVectors<T> corner_vectors(const T* map, int64_t offset, unsigned inside, const Map& m, const T* zeros) {
  const int64_t o[4] = {offset, offset + m.sX, offset + m.sY, offset + m.sY + m.sX};
  TapVectors<T> v;
  for (int k = 0; k < 4; ++k) v.t[k] = (inside >> k) & 1u ? map + o[k] : zeros;
  return v;
}

template <typename T, typename Map>
inline TapVectors<T> tap_vectors(const T* map, const Tap<T>& tap, const Map& m, const T* zeros) {
  return corner_vectors(map, tap.offset, tap.inside, m, zeros);
}

// The taps of a block of consecutive output rows, listed by a kernel for sum_rows: each tap's four C-vectors
// and, per channel group, its four weights (an attention coefficient times the bilinear weights).
template <typename T>
struct RowBlock {
  std::vector<TapVectors<T>> vectors;
  std::vector<T> weights;        // G * 4 per tap, for the first vectors.size() taps (it only grows)
  std::vector<size_t> row_end;   // per row: one past its last tap
  std::vector<T> divisors;       // per row: its sum is divided by it (the masked average's count of samples)

  void clear() {
    vectors.clear();
    row_end.clear();
    divisors.clear();
  }

  // A tap of the current row: its four C-vectors, weighted coefficient[g] * bilinear[j] in group g.
  void add(const TapVectors<T>& v, const T* bilinear, const T* coefficient, int64_t G) {
    const size_t first = vectors.size() * G * 4;
    vectors.push_back(v);
    if (weights.size() < first + G * 4) weights.resize(std::max(2 * weights.size(), first + G * 4));
    T* w = weights.data() + first;
    for (int64_t g = 0; g < G; ++g) {
      for (int j = 0; j < 4; ++j) w[g * 4 + j] = coefficient[g] * bilinear[j];
    }
  }

  // Closes the current row.
  void end_row(T divisor) {
    row_end.push_back(vectors.size());
    divisors.push_back(divisor);
  }
};

// Rows listed per call of a kernel's fill_block: enough to amortise its per-block work (the DETR3D forward
// projects a block's points in vectorised loops), few enough that a block's taps stay in cache.
constexpr int64_t kRowsPerBlock = 32;

// out[row] (C channels) for every row in [begin, end): the sum over the row's taps of weight x sample per
// channel group, divided by the row's divisor. fill_block(b0, b1, block, zeros) lists the taps of rows
// [b0, b1) (calling block.end_row once per row); `zeros` holds C zeros, for tap_vectors. While one tap is
// summed the next one's C-vectors are prefetched (the next block is listed before a block is summed, so
// this runs across blocks too): in a model the features are evicted between two calls, and each tap's four
// runs of memory would otherwise start with a full miss the hardware prefetcher cannot foresee.
template <typename T, typename FillBlock>
void sum_rows(int64_t begin, int64_t end, int64_t C, int64_t G, T* out, const FillBlock& fill_block) {
  const int64_t group = C / G;
  const std::vector<T> zeros(C, T(0));
  const TapVectors<T> nothing{{zeros.data(), zeros.data(), zeros.data(), zeros.data()}};
  RowBlock<T> current, next;
  if (begin < end) fill_block(begin, std::min(end, begin + kRowsPerBlock), current, zeros.data());
  for (int64_t b0 = begin; b0 < end; b0 += kRowsPerBlock) {
    const int64_t b1 = std::min(end, b0 + kRowsPerBlock);
    next.clear();
    if (b1 < end) fill_block(b1, std::min(end, b1 + kRowsPerBlock), next, zeros.data());
    const size_t taps = current.vectors.size();
    size_t k = 0;
    for (int64_t row = b0; row < b1; ++row) {
      T* acc = out + row * C;
      std::fill(acc, acc + C, T(0));
      for (; k < current.row_end[row - b0]; ++k) {
        const TapVectors<T>& v = current.vectors[k];
        const TapVectors<T>& ahead =
            k + 1 < taps ? current.vectors[k + 1] : next.vectors.empty() ? nothing : next.vectors[0];
        const T* w = current.weights.data() + k * G * 4;
        for (int64_t g = 0; g < G; ++g) {
          const int64_t c0 = g * group;
          const T* ahead_g[4] = {ahead.t[0] + c0, ahead.t[1] + c0, ahead.t[2] + c0, ahead.t[3] + c0};
          accumulate_taps(acc + c0, v.t[0] + c0, v.t[1] + c0, v.t[2] + c0, v.t[3] + c0, w + g * 4, group,
                          ahead_g);
        }
      }
      const T divisor = current.divisors[row - b0];
      if (divisor != T(1)) {
        for (int64_t c = 0; c < C; ++c) acc[c] /= divisor;
      }
    }
    std::swap(current, next);
  }
}

// Per group g, out[g * 3 + (0, 1, 2)] = sum over the group's channels of go * (sample, d sample / d ix,
// d sample / d iy) at tap t (the tap's bilinear weights, not multiplied by any attention weight).
template <typename T, typename Map>
inline void tap_group_dots(const T* go, const T* map, const Tap<T>& t, const Map& m, const T* zeros, int64_t G,
                           int64_t group, T* out) {
  const TapVectors<T> v = tap_vectors(map, t, m, zeros);
  for (int64_t g = 0; g < G; ++g) {
    const int64_t c0 = g * group;
    tap_dots(go + c0, v.t[0] + c0, v.t[1] + c0, v.t[2] + c0, v.t[3] + c0, t.w[0], t.w[1], t.w[2], t.w[3], t.xw,
             t.xe, t.yn, t.ys, group, out + g * 3);
  }
}

// For taps[begin, end) of one map sorted by tap_before, first[j] (j in [0, H + 2)) is the first tap with
// y0 + 1 >= j: the taps touching row y are [first[y], first[y + 2]).
template <typename T>
inline void index_rows(const Tap<T>* taps, int64_t begin, int64_t end, int64_t H, std::vector<int64_t>& first) {
  first.resize(H + 2);
  int64_t k = begin;
  for (int64_t j = 0; j < H + 2; ++j) {
    while (k < end && taps[k].y0 + 1 < j) ++k;
    first[j] = k;
  }
}

// Owner-writes scatter of one gradient image row: grad_row (row y of one map, pixels at stride sX, each a
// C-vector) receives go_rows[t.q * C + c] * weight_of(t, k, g, j) from every inside tap j on row y of taps[k],
// k in [first, last) (taps with y0 = y - 1 or y0 = y), in that order. The caller owns the row (and has
// zeroed it).
template <typename T, typename WeightOf>
inline void scatter_taps_on_row(T* grad_row, int64_t sX, int64_t y, const Tap<T>* taps, int64_t first, int64_t last,
                                const T* go_rows, int64_t C, int64_t G, int64_t group, const WeightOf& weight_of) {
  for (int64_t k = first; k < last; ++k) {
    const Tap<T>& t = taps[k];
    const int top = t.y0 == y ? 0 : 2;  // taps 0, 1 lie on row y0; taps 2, 3 on row y0 + 1
    const T* go = go_rows + t.q * C;
    for (int j = top; j < top + 2; ++j) {
      if (!((t.inside >> j) & 1u)) continue;
      T* pix = grad_row + (t.x0 + (j - top)) * sX;
      for (int64_t g = 0; g < G; ++g) {
        const int64_t c0 = g * group;
        scatter_tap(pix + c0, go + c0, weight_of(t, k, g, j), group);
      }
    }
  }
}

// scatter_taps_on_row for the taps of row y listed by index_rows: [first[y], first[y + 2]).
template <typename T, typename WeightOf>
inline void scatter_row_taps(T* grad_row, int64_t sX, int64_t y, const Tap<T>* taps, const std::vector<int64_t>& first,
                             const T* go_rows, int64_t C, int64_t G, int64_t group, const WeightOf& weight_of) {
  scatter_taps_on_row(grad_row, sX, y, taps, first[y], first[y + 2], go_rows, C, G, group, weight_of);
}

inline void zero_plane_or_map(void* base, int64_t elem, int64_t H, int64_t W, int64_t sY, int64_t sX,
                              int64_t vector) {
  // Zero an H x W grid of `vector`-long contiguous runs at strides (sY, sX) elements.
  char* p = static_cast<char*>(base);
  if (sX == vector && sY == W * vector) {
    std::memset(p, 0, static_cast<size_t>(H * W * vector * elem));
    return;
  }
  for (int64_t y = 0; y < H; ++y) {
    for (int64_t x = 0; x < W; ++x) std::memset(p + (y * sY + x * sX) * elem, 0, static_cast<size_t>(vector * elem));
  }
}

// A feature gradient shaped (and strided) like ``f``, uninitialised. Large ones are mapped directly with
// transparent huge pages requested: the backward's cost is dominated by faulting in these fresh pages (189 MB
// at the paper's configuration), and 2 MiB pages make the faults 512x rarer (what PyTorch's
// THP_MEM_ALLOC_ENABLE=1 does for every allocation, here for these tensors only).
// DETR3D_HUGE_PAGES=0 in the environment turns this off (PyTorch's allocator then serves them).
inline bool huge_page_gradients() {
  static const bool enabled = [] {
    const char* value = std::getenv("DETR3D_HUGE_PAGES");
    return value == nullptr || std::strcmp(value, "0") != 0;
  }();
  return enabled;
}

inline at::Tensor empty_gradient_like(const at::Tensor& f) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  constexpr size_t kHuge = size_t(2) << 20;
  if (!huge_page_gradients()) return at::empty_like(f, at::MemoryFormat::Preserve);
  const at::Tensor layout = at::empty_like(f, f.options().device(at::kMeta), at::MemoryFormat::Preserve);
  int64_t extent = 1;  // elements spanned by the strides (dense result: numel)
  for (int64_t d = 0; d < layout.dim(); ++d) extent += (layout.size(d) - 1) * layout.stride(d);
  const size_t bytes = layout.numel() == 0 ? 0 : size_t(extent) * f.element_size();
  if (bytes >= 2 * kHuge) {
    const size_t mapped = bytes + kHuge;  // room to start on a 2 MiB boundary
    void* base = mmap(nullptr, mapped, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (base != MAP_FAILED) {
      auto* aligned = reinterpret_cast<char*>((reinterpret_cast<uintptr_t>(base) + kHuge - 1) & ~(kHuge - 1));
      madvise(aligned, bytes, MADV_HUGEPAGE);  // advice only: without THP these are ordinary pages
      return at::from_blob(
          aligned, layout.sizes(), layout.strides(), [base, mapped](void*) { munmap(base, mapped); },
          f.options());
    }
  }
#endif
  return at::empty_like(f, at::MemoryFormat::Preserve);
}

}  // namespace
}  // namespace detr3d_ops
