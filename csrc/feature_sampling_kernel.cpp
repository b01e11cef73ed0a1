// CPU kernels of the fused DETR3D feature sampler: forward and hand-written backward, both layouts.
//
// Every (b, q, n, p) is projected once; the valid ones become "entries" whose bilinear footprint on each level
// (a "tap": four offsets and weights) is shared by all channels. Two loop orders use them:
//  * planes (any strides, the NCHW fast path): a task owns whole (b, c) feature planes and walks each camera's
//    entries sorted by image row, so a plane is read (and its gradient zeroed and scattered) while in cache;
//  * channels-last (C stride 1): a task owns whole output rows (b, q) / gradient image rows and moves
//    contiguous C-vectors with vectorised loops; the forward projects its rows itself, in the same pass (a
//    block of rows at a time), and prefetches each tap's vectors while the previous tap is summed
//    (bilinear_taps.h's sum_rows).
// Every output element has exactly one owning task and every sum runs in a fixed order, so results are
// bit-identical for any thread count; no atomics. Compiled with -ffp-contract=off so that the arithmetic
// is the same as the reference chain's (projection, grid_sample's tap weights) operation for operation.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/TensorOperators.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/zeros.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include "bilinear_taps.h"
#include "checked_arithmetic.h"
#include "feature_sampling.h"

namespace detr3d_ops {
namespace {

// ---------------------------------------------------------------------------------------------------------
// Geometry: projection, validity, bilinear taps, attention coefficients, per-camera orderings.
// ---------------------------------------------------------------------------------------------------------
struct Level {
  int64_t H, W;                  // map size
  int64_t sB, sN, sC, sY, sX;    // element strides of the feature tensor (and of its gradient)
};

template <typename T>
struct Entry {  // one valid (b, q, n, p)
  int64_t b, q, n, p;
  T x, y, z;      // the metric point
  T u, v, depth;  // pixel coordinates and depth of its projection
  T gx, gy;       // grid_sample coordinates in (-1, 1)
};

template <typename T>
struct Geometry {
  std::vector<Entry<T>> entries;        // (b, q, n, p) order
  std::vector<int64_t> row_start;       // B * Q + 1: entries of output row (b, q)
  std::vector<T> row_denominator;       // B * Q: masked-average divisor (weights mode: unused)
  std::vector<T> coef;                  // E * L * G: attention weight (masked average: 1)
  // Taps grouped in (b, n, l) buckets, each sorted by (y0, x0, entry): a plane is then walked in memory
  // order, and the channels-last backward finds the taps touching an image row with two lookups.
  std::vector<Tap<T>> taps;             // E * L
  std::vector<int64_t> bucket_start;    // B * N * L + 1
  std::vector<int64_t> tap_of;          // E * L: position in `taps` of entry e's tap on level l
  std::vector<T> tap_weights;           // E * L * G * 4: coefficient times bilinear weight, per tap and group
  bool average = true;
};

std::vector<Level> describe_levels(const SamplingProblem& pr) {
  std::vector<Level> levels;
  for (const at::Tensor& f : pr.feats) {
    levels.push_back({f.size(3), f.size(4), f.stride(0), f.stride(1), f.stride(2), f.stride(3), f.stride(4)});
  }
  return levels;
}

bool is_channels_last(const SamplingProblem& pr) {
  if (pr.C < 2) return false;
  return std::all_of(pr.feats.begin(), pr.feats.end(), [](const at::Tensor& f) { return f.stride(2) == 1; });
}

template <typename T>
Tap<T> make_tap(const Entry<T>& e, int64_t index, const Level& lv) {
  const T ix = grid_to_pixel(e.gx, static_cast<T>(lv.W) / T(2));
  const T iy = grid_to_pixel(e.gy, static_cast<T>(lv.H) / T(2));
  return bilinear_tap(ix, iy, index, e.q, lv);
}

// pc_range's denormalisation of the points, x * span + lo per axis (none without pc_range).
template <typename T>
struct PointScale {
  bool active = false;
  T lo[3] = {0, 0, 0}, span[3] = {1, 1, 1};
};

template <typename T>
PointScale<T> point_scale(const SamplingProblem& pr) {
  PointScale<T> s;
  if (pr.pc_range) {
    s.active = true;
    for (int k = 0; k < 3; ++k) {
      s.lo[k] = static_cast<T>((*pr.pc_range)[k]);
      s.span[k] = static_cast<T>((*pr.pc_range)[k + 3]) - s.lo[k];
    }
  }
  return s;
}

// The projection's scalar parameters, in the points' dtype.
template <typename T>
struct Camera {
  T eps, width, height;
};

// All 12 entries of a matrix's rows 0-2 (the ones the projection reads) are finite.
template <typename T>
inline bool matrix_finite(const T* m) {
  bool ok = true;
  for (int k = 0; k < 12; ++k) ok = ok && std::isfinite(m[k]);
  return ok;
}

// std::isfinite, in a form the compiler vectorises.
template <typename T>
inline bool finite(T v) {
  return std::abs(v) <= std::numeric_limits<T>::max();
}

// A block of points projected by one matrix, structure of arrays.
template <typename T>
struct ProjectedPoints {
  T *u, *v, *depth;  // pixel coordinates and (clamped) depth
  T *gx, *gy;        // grid_sample coordinates
  int32_t* ok;       // 1 when the projection counts
};

// Projects the n metric points (x, y, z) by the rows 0-2 of lidar2img matrix m, in a branch-free loop that the
// compiler vectorises (the projections are about 18% valid, at random; every pointer is a separate array). A
// projection counts when everything is finite, it lies in front of the camera (depth > eps) and strictly
// inside the image.
template <typename T>
void project_points(const T* m, bool matrix_ok, const T* __restrict x, const T* __restrict y,
                    const T* __restrict z, int64_t n, const Camera<T>& cam, T* __restrict u, T* __restrict v,
                    T* __restrict depth, T* __restrict gx, T* __restrict gy, int32_t* __restrict ok) {
  const T m0 = m[0], m1 = m[1], m2 = m[2], m3 = m[3], m4 = m[4], m5 = m[5], m6 = m[6], m7 = m[7];
  const T m8 = m[8], m9 = m[9], m10 = m[10], m11 = m[11];
  const T eps = cam.eps, width = cam.width, height = cam.height;
  const bool matrix = matrix_ok;
  for (int64_t i = 0; i < n; ++i) {
    const T px = x[i], py = y[i], pz = z[i];
    const T hx = m0 * px + m1 * py + m2 * pz + m3;
    const T hy = m4 * px + m5 * py + m6 * pz + m7;
    const T hz = m8 * px + m9 * py + m10 * pz + m11;
    const T d = hz < eps ? eps : hz;  // std::max(hz, eps)
    const T pu = hx / d, pv = hy / d;
    const T a = (pu / width - T(0.5)) * T(2), b = (pv / height - T(0.5)) * T(2);
    u[i] = pu;
    v[i] = pv;
    depth[i] = d;
    gx[i] = a;
    gy[i] = b;
    ok[i] = matrix & finite(px) & finite(py) & finite(pz) & finite(hx) & finite(hy) & finite(hz) & (hz > eps) &
            (a > T(-1)) & (a < T(1)) & (b > T(-1)) & (b < T(1));
  }
}

// The masked average's divisor of an output row with `count` valid projections: its number of samples.
template <typename T>
inline T average_divisor(int64_t count, int64_t L) {
  return static_cast<T>(std::max<int64_t>(1, count * L));
}

// Projects the points of output rows (b, q): the problem's points, matrices and scalar parameters, read once.
template <typename T>
class Projector {
 public:
  explicit Projector(const SamplingProblem& pr)
      : Q_(pr.Q), N_(pr.N), P_(pr.P), points_(pr.reference_points.data_ptr<T>()),
        matrices_(pr.lidar2img.data_ptr<T>()), scale_(point_scale<T>(pr)),
        cam_{static_cast<T>(pr.eps), static_cast<T>(pr.image_width), static_cast<T>(pr.image_height)} {
    for (int64_t bn = 0; bn < pr.B * pr.N; ++bn) matrix_ok_.push_back(matrix_finite(matrices_ + bn * 16));
  }

  // Working memory of project_rows, for a caller that projects block after block.
  struct Scratch {
    std::vector<T> buffer;
    std::vector<int32_t> ok;
    std::vector<ProjectedPoints<T>> cams;
  };

  // Projects the N * P points of every row in [begin, end) (row = b * Q + q): writes their mask (when given)
  // and appends their valid projections to `entries` in (row, n, p) order; row_end[row - begin] is where the
  // row's entries end. Rows go a block at a time, camera by camera.
  void project_rows(int64_t begin, int64_t end, bool* mask, std::vector<Entry<T>>& entries,
                    std::vector<size_t>& row_end, Scratch& scratch) const {
    constexpr int64_t kRows = 64;
    row_end.resize(end - begin);
    if (begin == end) return;  // (no rows: N may be a declared size with no matrix behind it, B = 0)
    const int64_t N = N_, P = P_, rows = std::min(kRows, end - begin);
    if (scratch.buffer.size() < static_cast<size_t>((3 + 5 * N) * rows * P)) {
      scratch.buffer.resize((3 + 5 * N) * rows * P);
      scratch.ok.resize(N * rows * P);
    }
    scratch.cams.resize(N);
    std::vector<ProjectedPoints<T>>& cams = scratch.cams;
    for (int64_t r0 = begin; r0 < end;) {
      const int64_t b = r0 / Q_, r1 = std::min({end, (b + 1) * Q_, r0 + kRows}), n = (r1 - r0) * P;
      T* x = scratch.buffer.data();  // the metric points, after pc_range's denormalisation
      T* y = x + n;
      T* z = y + n;
      for (int64_t i = 0; i < n; ++i) {
        const T* r = points_ + (r0 * P + i) * 3;
        x[i] = scale_.active ? r[0] * scale_.span[0] + scale_.lo[0] : r[0];
        y[i] = scale_.active ? r[1] * scale_.span[1] + scale_.lo[1] : r[1];
        z[i] = scale_.active ? r[2] * scale_.span[2] + scale_.lo[2] : r[2];
      }
      for (int64_t c = 0; c < N; ++c) {
        T* f = z + n + c * 5 * n;
        const ProjectedPoints<T> pc{f, f + n, f + 2 * n, f + 3 * n, f + 4 * n, scratch.ok.data() + c * n};
        project_points(matrices_ + (b * N + c) * 16, matrix_ok_[b * N + c] != 0, x, y, z, n, cam_, pc.u, pc.v,
                       pc.depth, pc.gx, pc.gy, pc.ok);
        cams[c] = pc;
      }
      for (int64_t row = r0; row < r1; ++row) {
        const int64_t q = row - b * Q_;
        for (int64_t c = 0; c < N; ++c) {
          const ProjectedPoints<T>& pc = cams[c];
          for (int64_t p = 0; p < P; ++p) {
            const int64_t i = (row - r0) * P + p;
            if (mask != nullptr) mask[(row * N + c) * P + p] = pc.ok[i] != 0;
            if (pc.ok[i]) {
              entries.push_back({b, q, c, p, x[i], y[i], z[i], pc.u[i], pc.v[i], pc.depth[i], pc.gx[i], pc.gy[i]});
            }
          }
        }
        row_end[row - begin] = entries.size();
      }
      r0 = r1;
    }
  }

 private:
  int64_t Q_, N_, P_;
  const T* points_;
  const T* matrices_;
  PointScale<T> scale_;
  Camera<T> cam_;
  std::vector<char> matrix_ok_;  // per (b, n)
};

// Projects every (b, q, n, p): writes the mask (when given), keeps the valid ones as entries in (b, q, n, p)
// order and records each output row's entries and masked-average divisor.
template <typename T>
void project_entries(const SamplingProblem& pr, bool* mask, Geometry<T>& geo) {
  const int64_t rows = pr.B * pr.Q;
  std::vector<size_t> row_end;
  typename Projector<T>::Scratch scratch;
  Projector<T>(pr).project_rows(0, rows, mask, geo.entries, row_end, scratch);
  geo.row_start.assign(rows + 1, 0);
  geo.row_denominator.assign(rows, T(1));
  for (int64_t row = 0; row < rows; ++row) {
    geo.row_start[row + 1] = static_cast<int64_t>(row_end[row]);
    geo.row_denominator[row] = average_divisor<T>(geo.row_start[row + 1] - geo.row_start[row], pr.L);
  }
}

// Every entry's attention weights per (level, group): the caller's weights, or 1 for the masked average.
template <typename T>
void attention_coefficients(const SamplingProblem& pr, Geometry<T>& geo) {
  const int64_t Q = pr.Q, N = pr.N, P = pr.P, L = pr.L, G = pr.G;
  const int64_t E = static_cast<int64_t>(geo.entries.size());
  geo.coef.assign(E * L * G, T(1));
  const T* weights = pr.weights ? pr.weights->data_ptr<T>() : nullptr;
  if (weights == nullptr) return;
  for (int64_t e = 0; e < E; ++e) {
    const Entry<T>& en = geo.entries[e];
    const T* w = weights + (((en.b * Q + en.q) * N + en.n) * P + en.p) * L * G;
    std::copy(w, w + L * G, geo.coef.begin() + e * L * G);
  }
}

// Every entry's tap on every level, grouped into (b, n, l) buckets in entry order (a counting sort).
template <typename T>
void bucket_taps(const SamplingProblem& pr, const std::vector<Level>& levels, Geometry<T>& geo) {
  const int64_t N = pr.N, L = pr.L;
  const int64_t E = static_cast<int64_t>(geo.entries.size());
  const int64_t buckets = pr.B * N * L;
  geo.bucket_start.assign(buckets + 1, 0);
  for (const Entry<T>& en : geo.entries) {
    for (int64_t l = 0; l < L; ++l) ++geo.bucket_start[(en.b * N + en.n) * L + l + 1];
  }
  for (int64_t k = 0; k < buckets; ++k) geo.bucket_start[k + 1] += geo.bucket_start[k];
  geo.taps.resize(E * L);
  std::vector<int64_t> fill(geo.bucket_start.begin(), geo.bucket_start.end() - 1);
  for (int64_t e = 0; e < E; ++e) {
    const Entry<T>& en = geo.entries[e];
    for (int64_t l = 0; l < L; ++l) geo.taps[fill[(en.b * N + en.n) * L + l]++] = make_tap(en, e, levels[l]);
  }
}

// Sorts each bucket by (y0, x0, entry) and records where every (entry, level) tap ended up.
template <typename T>
void order_buckets(const SamplingProblem& pr, Geometry<T>& geo) {
  const int64_t L = pr.L, buckets = pr.B * pr.N * L;
  geo.tap_of.resize(geo.taps.size());
  for (int64_t k = 0; k < buckets; ++k) {
    const int64_t l = k % L;
    auto first = geo.taps.begin() + geo.bucket_start[k], last = geo.taps.begin() + geo.bucket_start[k + 1];
    std::sort(first, last, tap_before<T>);
    for (int64_t i = geo.bucket_start[k]; i < geo.bucket_start[k + 1]; ++i) geo.tap_of[geo.taps[i].e * L + l] = i;
  }
}

// Per tap and group, the attention coefficient times the four bilinear weights, in `taps` order.
template <typename T>
void weight_taps(const SamplingProblem& pr, Geometry<T>& geo) {
  const int64_t L = pr.L, G = pr.G, buckets = pr.B * pr.N * L;
  geo.tap_weights.resize(geo.taps.size() * G * 4);
  for (int64_t k = 0; k < buckets; ++k) {
    const int64_t l = k % L;
    for (int64_t i = geo.bucket_start[k]; i < geo.bucket_start[k + 1]; ++i) {
      const Tap<T>& t = geo.taps[i];
      for (int64_t g = 0; g < G; ++g) {
        const T a = geo.coef[(t.e * L + l) * G + g];
        for (int j = 0; j < 4; ++j) geo.tap_weights[(i * G + g) * 4 + j] = a * t.w[j];
      }
    }
  }
}

// Everything the plane kernels and the backward need from the geometry, computed once per call; `mask`
// (B, Q, N, P) when not null. (The channels-last forward projects its rows itself, a block at a time.)
template <typename T>
Geometry<T> build_geometry(const SamplingProblem& pr, const std::vector<Level>& levels, bool* mask) {
  Geometry<T> geo;
  geo.average = !pr.weights.has_value();
  project_entries(pr, mask, geo);
  attention_coefficients(pr, geo);
  bucket_taps(pr, levels, geo);
  order_buckets(pr, geo);
  weight_taps(pr, geo);
  return geo;
}

template <typename T>
std::vector<const T*> level_data(const SamplingProblem& pr) {
  std::vector<const T*> out;
  for (const at::Tensor& f : pr.feats) out.push_back(f.data_ptr<T>());
  return out;
}

// Bilinear sample of one plane at one tap, exactly as grid_sample sums it (taps outside are skipped).
template <typename T>
inline T sample_plane(const T* plane, const Tap<T>& t, const T* w, int64_t sX, int64_t sY) {
  const int64_t o = t.offset;
  if (t.inside == 15u) return plane[o] * w[0] + plane[o + sX] * w[1] + plane[o + sY] * w[2] + plane[o + sY + sX] * w[3];
  T s = T(0);
  if (t.inside & 1u) s += plane[o] * w[0];
  if (t.inside & 2u) s += plane[o + sX] * w[1];
  if (t.inside & 4u) s += plane[o + sY] * w[2];
  if (t.inside & 8u) s += plane[o + sY + sX] * w[3];
  return s;
}

// ---------------------------------------------------------------------------------------------------------
// Forward
// ---------------------------------------------------------------------------------------------------------
constexpr int64_t kPlaneChunk = 16;  // channels per plane-kernel task

// Prefetch, into L2, the two cache lines a tap reads in the plane the walk visits next.
template <typename T>
inline void prefetch_tap(const T* next_plane, const Tap<T>& t, int64_t sY) {
  __builtin_prefetch(next_plane + t.offset, 0, 2);
  __builtin_prefetch(next_plane + t.offset + sY, 0, 2);
}

template <typename T>
void forward_planes(const SamplingProblem& pr, const std::vector<Level>& levels, const Geometry<T>& geo,
                    T* out_bcq) {
  const int64_t N = pr.N, C = pr.C, Q = pr.Q, L = pr.L, G = pr.G, group = pr.C / pr.G;
  const int64_t chunks = (C + kPlaneChunk - 1) / kPlaneChunk;
  const std::vector<const T*> data = level_data<T>(pr);
  const int64_t work = saturating_mul(static_cast<int64_t>(geo.taps.size()), C);
  at::parallel_for(0, pr.B * chunks, grain_for(pr.B * chunks, work), [&](int64_t begin, int64_t end) {
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / chunks, c_begin = (task % chunks) * kPlaneChunk;
      const int64_t c_end = std::min(C, c_begin + kPlaneChunk);
      std::fill(out_bcq + (b * C + c_begin) * Q, out_bcq + (b * C + c_end) * Q, T(0));
      for (int64_t n = 0; n < N; ++n) {
        for (int64_t l = 0; l < L; ++l) {
          const Level& lv = levels[l];
          const int64_t bucket = (b * N + n) * L + l;
          const Tap<T>* first = geo.taps.data() + geo.bucket_start[bucket];
          const Tap<T>* last = geo.taps.data() + geo.bucket_start[bucket + 1];
          // Four channels per walk over the taps: their planes share offsets and weights (same group when
          // the group size allows) and give the core four independent gathers to overlap.
          int64_t c = c_begin;
          for (; c + 4 <= c_end && (group % 4 == 0 || G == 1); c += 4) {
            const T* plane = data[l] + b * lv.sB + n * lv.sN + c * lv.sC;
            const int64_t sC = lv.sC;
            const T* next = c + 8 <= c_end ? plane + 4 * sC : plane;
            const T* w = geo.tap_weights.data() + (geo.bucket_start[bucket] * G + c / group) * 4;
            T* acc = out_bcq + (b * C + c) * Q;
            for (const Tap<T>* t = first; t != last; ++t, w += 4 * G) {
              for (int j = 0; j < 4; ++j) prefetch_tap(next + j * sC, *t, lv.sY);
              const T s0 = sample_plane(plane, *t, w, lv.sX, lv.sY);
              const T s1 = sample_plane(plane + sC, *t, w, lv.sX, lv.sY);
              const T s2 = sample_plane(plane + 2 * sC, *t, w, lv.sX, lv.sY);
              const T s3 = sample_plane(plane + 3 * sC, *t, w, lv.sX, lv.sY);
              acc[t->q] += s0;
              acc[Q + t->q] += s1;
              acc[2 * Q + t->q] += s2;
              acc[3 * Q + t->q] += s3;
            }
          }
          for (; c < c_end; ++c) {
            const T* plane = data[l] + b * lv.sB + n * lv.sN + c * lv.sC;
            const T* w = geo.tap_weights.data() + (geo.bucket_start[bucket] * G + c / group) * 4;
            T* acc = out_bcq + (b * C + c) * Q;
            for (const Tap<T>* t = first; t != last; ++t, w += 4 * G) acc[t->q] += sample_plane(plane, *t, w, lv.sX, lv.sY);
          }
        }
      }
      if (geo.average) {
        for (int64_t c = c_begin; c < c_end; ++c) {
          T* acc = out_bcq + (b * C + c) * Q;
          for (int64_t q = 0; q < Q; ++q) acc[q] /= geo.row_denominator[b * Q + q];
        }
      }
    }
  });
}

// Channels-last forward in one pass: a task owns output rows (b, q), projects their points a block of rows at a
// time (writing their mask), turns the valid projections into footprints level by level (bilinear_footprints)
// and sums their taps with sum_rows, in (camera, point, level) order.
template <typename T>
void forward_channels_last(const SamplingProblem& pr, const std::vector<Level>& levels, bool* mask, T* out) {
  const int64_t N = pr.N, P = pr.P, L = pr.L, G = pr.G;
  const std::vector<const T*> data = level_data<T>(pr);
  const T* weights = pr.weights ? pr.weights->data_ptr<T>() : nullptr;
  const Projector<T> projector(pr);
  const T one = T(1);  // the masked average's coefficient (G = 1), the same on every level
  const int64_t level_stride = weights == nullptr ? 0 : G;
  const int64_t work = saturating_mul(pr.B, pr.Q, N, P, L, pr.C);
  at::parallel_for(0, pr.B * pr.Q, grain_for(pr.B * pr.Q, work), [&](int64_t begin, int64_t end) {
    std::vector<Entry<T>> entries;
    std::vector<size_t> row_end;
    typename Projector<T>::Scratch scratch;
    std::vector<T> gx, gy, bilinear;  // per entry; bilinear: 4 per level and entry
    std::vector<int64_t> offset;       // per level and entry
    std::vector<unsigned> inside;      // per level and entry
    const auto fill_block = [&](int64_t b0, int64_t b1, RowBlock<T>& block, const T* zeros) {
      entries.clear();
      projector.project_rows(b0, b1, mask, entries, row_end, scratch);
      const int64_t E = static_cast<int64_t>(entries.size());
      gx.resize(E);
      gy.resize(E);
      for (int64_t e = 0; e < E; ++e) {
        gx[e] = entries[e].gx;
        gy[e] = entries[e].gy;
      }
      offset.resize(L * E);
      inside.resize(L * E);
      bilinear.resize(L * E * 4);
      for (int64_t l = 0; l < L; ++l) {  // make_tap's footprints, a level at a time in the active ISA's loop
        const Level& lv = levels[l];
        bilinear_footprints(gx.data(), gy.data(), E, lv.W, lv.H, lv.sY, lv.sX, offset.data() + l * E,
                            inside.data() + l * E, bilinear.data() + l * E * 4);
      }
      const int64_t* offsets = offset.data();
      const unsigned* insides = inside.data();
      const T* bilinears = bilinear.data();
      int64_t e = 0;
      for (int64_t row = b0; row < b1; ++row) {
        const int64_t first = e;
        for (; e < static_cast<int64_t>(row_end[row - b0]); ++e) {
          const Entry<T>& en = entries[e];
          const T* coefficient = weights == nullptr ? &one : weights + ((row * N + en.n) * P + en.p) * L * G;
          for (int64_t l = 0; l < L; ++l) {
            const Level& lv = levels[l];
            const int64_t k = l * E + e;
            block.add(corner_vectors(data[l] + en.b * lv.sB + en.n * lv.sN, offsets[k], insides[k], lv, zeros),
                      bilinears + k * 4, coefficient + l * level_stride, G);
          }
        }
        block.end_row(weights == nullptr ? average_divisor<T>(e - first, L) : T(1));
      }
    };
    sum_rows(begin, end, pr.C, G, out, fill_block);
  });
}

// ---------------------------------------------------------------------------------------------------------
// Backward
// ---------------------------------------------------------------------------------------------------------

// Per (entry, level, group): sum over the group's channels of grad_out * (sample, d/d ix, d/d iy).
template <typename T>
using TapSums = std::vector<T>;  // E * L * G * 3

// The largest divisor of `group` that is at most 16: channel chunks never straddle a weight group.
int64_t chunk_size(int64_t group) {
  for (int64_t s = std::min<int64_t>(16, group); s > 1; --s) {
    if (group % s == 0) return s;
  }
  return 1;
}

template <typename T>
void backward_planes(const SamplingProblem& pr, const std::vector<Level>& levels, const Geometry<T>& geo,
                     const T* go_bcq, const std::vector<T*>& grad_feats, bool zero_grads, TapSums<T>* sums) {
  const int64_t B = pr.B, N = pr.N, C = pr.C, Q = pr.Q, L = pr.L, G = pr.G, group = pr.C / pr.G;
  const int64_t taps = static_cast<int64_t>(geo.taps.size());
  const int64_t cs = chunk_size(group), chunks = C / cs;
  const bool want_feats = !grad_feats.empty(), want_sums = sums != nullptr;
  const std::vector<const T*> data = level_data<T>(pr);
  std::vector<T> partial(want_sums ? chunks * taps * 3 : 0, T(0));  // (chunk, tap, 3)
  // A task owns the planes of one channel chunk of one (b, n, l) bucket; chunk-major order spreads the
  // heavy (large-level) tasks evenly over the threads' contiguous ranges.
  int64_t work = saturating_mul(taps, C);
  for (const at::Tensor& f : pr.feats) work = saturating_add(work, want_feats ? f.numel() : 0);
  // Exact whenever it fits, which it does: B * N * C <= a level's numel, or one of them is 0 (and then so is the
  // product, although B * N * L alone may pass int64 with C = 0).
  const int64_t tasks = saturating_mul(B, N, L, chunks);
  at::parallel_for(0, tasks, grain_for(tasks, work), [&](int64_t begin, int64_t end) {
    for (int64_t task = begin; task < end; ++task) {
      const int64_t chunk = task / (B * N * L), bucket = task % (B * N * L);
      const int64_t b = bucket / (N * L), n = bucket / L % N, l = bucket % L;
      T* part = want_sums ? partial.data() + chunk * taps * 3 : nullptr;
      {
        {
          const Level& lv = levels[l];
          const int64_t k_begin = geo.bucket_start[bucket], k_end = geo.bucket_start[bucket + 1];
          for (int64_t c = chunk * cs; c < (chunk + 1) * cs; ++c) {
            const T* go = go_bcq + (b * C + c) * Q;
            const int64_t g = c / group;
            const int64_t base = b * lv.sB + n * lv.sN + c * lv.sC;
            const T* plane = data[l] + base;
            const T* next = c + 1 < (chunk + 1) * cs ? plane + lv.sC : plane;
            T* gplane = want_feats ? grad_feats[l] + base : nullptr;
            // Each gradient plane is zeroed right before its taps are scattered, while it is in cache.
            if (want_feats && zero_grads) zero_plane_or_map(gplane, sizeof(T), lv.H, lv.W, lv.sY, lv.sX, 1);
            for (int64_t k = k_begin; k < k_end; ++k) {
              const Tap<T>& t = geo.taps[k];
              const T gq = go[t.q];
              const int64_t o[4] = {t.offset, t.offset + lv.sX, t.offset + lv.sY, t.offset + lv.sY + lv.sX};
              if (want_sums) {
                prefetch_tap(next, t, lv.sY);
                T v[4];
                for (int j = 0; j < 4; ++j) v[j] = (t.inside >> j) & 1u ? plane[o[j]] : T(0);
                T* acc = part + k * 3;
                acc[0] += gq * (v[0] * t.w[0] + v[1] * t.w[1] + v[2] * t.w[2] + v[3] * t.w[3]);
                acc[1] += gq * ((v[1] - v[0]) * t.ys + (v[3] - v[2]) * t.yn);
                acc[2] += gq * ((v[2] - v[0]) * t.xe + (v[3] - v[1]) * t.xw);
              }
              if (want_feats) {
                const T* w = geo.tap_weights.data() + (k * G + g) * 4;
                for (int j = 0; j < 4; ++j) {
                  if ((t.inside >> j) & 1u) gplane[o[j]] += gq * w[j];
                }
              }
            }
          }
        }
      }
    }
  });
  if (!want_sums) return;
  // Reduce the chunks of each group in chunk order (fixed, independent of the thread count).
  const int64_t per_group = group / cs;
  at::parallel_for(0, taps, std::max<int64_t>(64, grain_for(taps, taps * chunks)), [&](int64_t begin, int64_t end) {
    for (int64_t k = begin; k < end; ++k) {
      const int64_t l = (std::upper_bound(geo.bucket_start.begin(), geo.bucket_start.end(), k) -
                         geo.bucket_start.begin() - 1) % L;
      for (int64_t g = 0; g < G; ++g) {
        T r[3] = {0, 0, 0};
        for (int64_t chunk = g * per_group; chunk < (g + 1) * per_group; ++chunk) {
          const T* src = partial.data() + (chunk * taps + k) * 3;
          for (int j = 0; j < 3; ++j) r[j] += src[j];
        }
        std::copy(r, r + 3, sums->begin() + ((geo.taps[k].e * L + l) * G + g) * 3);
      }
    }
  });
}

template <typename T>
void backward_sums_channels_last(const SamplingProblem& pr, const std::vector<Level>& levels,
                                 const Geometry<T>& geo, const T* go_bqc, TapSums<T>& sums) {
  const int64_t C = pr.C, L = pr.L, G = pr.G, group = pr.C / pr.G;
  const std::vector<const T*> data = level_data<T>(pr);
  const int64_t work = saturating_mul(static_cast<int64_t>(geo.taps.size()), C);
  at::parallel_for(0, pr.B * pr.Q, grain_for(pr.B * pr.Q, work), [&](int64_t begin, int64_t end) {
    const std::vector<T> zeros(C, T(0));
    for (int64_t row = begin; row < end; ++row) {
      const T* go = go_bqc + row * C;
      for (int64_t e = geo.row_start[row]; e < geo.row_start[row + 1]; ++e) {
        const Entry<T>& en = geo.entries[e];
        for (int64_t l = 0; l < L; ++l) {
          const Level& lv = levels[l];
          const Tap<T>& t = geo.taps[geo.tap_of[e * L + l]];
          tap_group_dots(go, data[l] + en.b * lv.sB + en.n * lv.sN, t, lv, zeros.data(), G, group,
                         sums.data() + (e * L + l) * G * 3);
        }
      }
    }
  });
}

template <typename T>
void backward_feats_channels_last(const SamplingProblem& pr, const std::vector<Level>& levels,
                                  const Geometry<T>& geo, const T* go_bqc, const std::vector<T*>& grad_feats,
                                  bool zero_grads) {
  const int64_t B = pr.B, N = pr.N, C = pr.C, L = pr.L, G = pr.G, group = pr.C / pr.G;
  // A task zeroes one image row (b, n, l, y) of the gradient and scatters the taps that fall on it. Tasks are
  // numbered camera-major, (b, n) then level then row, so the threads' contiguous ranges get equal areas.
  // row_first[(b * N + n) * L + l][j] is the first tap of the bucket with y0 + 1 >= j, so the taps touching
  // row y are [row_first[y], row_first[y + 2]).
  std::vector<int64_t> level_start(L + 1, 0);  // row offset of each level inside one camera's tasks
  for (int64_t l = 0; l < L; ++l) level_start[l + 1] = level_start[l] + levels[l].H;
  const int64_t rows_per_camera = level_start[L];
  std::vector<std::vector<int64_t>> row_first(B * N * L);
  for (int64_t bucket = 0; bucket < B * N * L; ++bucket) {
    index_rows(geo.taps.data(), geo.bucket_start[bucket], geo.bucket_start[bucket + 1], levels[bucket % L].H,
               row_first[bucket]);
  }
  int64_t work = saturating_mul(static_cast<int64_t>(geo.taps.size()), C);
  for (const at::Tensor& f : pr.feats) work = saturating_add(work, f.numel());
  const int64_t tasks = B * N * rows_per_camera;
  at::parallel_for(0, tasks, grain_for(tasks, work), [&](int64_t begin, int64_t end) {
    for (int64_t task = begin; task < end; ++task) {
      const int64_t bn = task / rows_per_camera, row = task % rows_per_camera;
      const int64_t l = std::upper_bound(level_start.begin(), level_start.end(), row) - level_start.begin() - 1;
      const int64_t y = row - level_start[l], b = bn / N, n = bn % N;
      const Level& lv = levels[l];
      T* grow = grad_feats[l] + b * lv.sB + n * lv.sN + y * lv.sY;
      if (zero_grads) zero_plane_or_map(grow, sizeof(T), 1, lv.W, 0, lv.sX, C);
      const auto weight_of = [&](const Tap<T>&, int64_t k, int64_t g, int j) {
        return geo.tap_weights[(k * G + g) * 4 + j];
      };
      scatter_row_taps(grow, lv.sX, y, geo.taps.data(), row_first[bn * L + l], go_bqc + b * pr.Q * C, C, G, group,
                       weight_of);
    }
  });
}

// Chain rule from the per-tap sums to points, matrices and weights; one pass in entry order.
template <typename T>
void finish_geometry_gradients(const SamplingProblem& pr, const std::vector<Level>& levels,
                               const Geometry<T>& geo, const TapSums<T>& sums, const GradientRequest& req,
                               SamplingGradients& out) {
  const int64_t Q = pr.Q, N = pr.N, P = pr.P, L = pr.L, G = pr.G;
  const T* matrices = pr.lidar2img.data_ptr<T>();
  T* d_points = req.reference_points ? out.reference_points.data_ptr<T>() : nullptr;
  T* d_matrices = req.lidar2img ? out.lidar2img.data_ptr<T>() : nullptr;
  T* d_weights = req.weights ? out.weights.data_ptr<T>() : nullptr;
  const PointScale<T> scale = point_scale<T>(pr);
  const T width = static_cast<T>(pr.image_width), height = static_cast<T>(pr.image_height);
  for (int64_t e = 0; e < static_cast<int64_t>(geo.entries.size()); ++e) {
    const Entry<T>& en = geo.entries[e];
    T d_gx = 0, d_gy = 0;
    for (int64_t l = 0; l < L; ++l) {
      T d_ix = 0, d_iy = 0;
      for (int64_t g = 0; g < G; ++g) {
        const T* s = sums.data() + ((e * L + l) * G + g) * 3;
        const T a = geo.coef[(e * L + l) * G + g];
        d_ix += a * s[1];
        d_iy += a * s[2];
        if (d_weights != nullptr) d_weights[((((en.b * Q + en.q) * N + en.n) * P + en.p) * L + l) * G + g] = s[0];
      }
      d_gx += d_ix * (static_cast<T>(levels[l].W) / T(2));
      d_gy += d_iy * (static_cast<T>(levels[l].H) / T(2));
    }
    const T du = d_gx * T(2) / width, dv = d_gy * T(2) / height;
    const T dhx = du / en.depth, dhy = dv / en.depth, dhz = -(du * en.u + dv * en.v) / en.depth;
    if (d_matrices != nullptr) {
      T* dm = d_matrices + (en.b * N + en.n) * 16;
      const T homog[4] = {en.x, en.y, en.z, T(1)};
      for (int j = 0; j < 4; ++j) {
        dm[j] += dhx * homog[j];
        dm[4 + j] += dhy * homog[j];
        dm[8 + j] += dhz * homog[j];
      }
    }
    if (d_points != nullptr) {
      const T* m = matrices + (en.b * N + en.n) * 16;
      T* dp = d_points + ((en.b * Q + en.q) * P + en.p) * 3;
      for (int j = 0; j < 3; ++j) dp[j] += (m[j] * dhx + m[4 + j] * dhy + m[8 + j] * dhz) * scale.span[j];
    }
  }
}

template <typename T>
SamplingGradients backward_typed(const SamplingProblem& pr, const at::Tensor& grad_out,
                                 const GradientRequest& req, const std::vector<at::Tensor>* accumulate_into) {
  const std::vector<Level> levels = describe_levels(pr);
  const Geometry<T> geo = build_geometry<T>(pr, levels, nullptr);
  const int64_t E = static_cast<int64_t>(geo.entries.size());
  const bool want_sums = req.reference_points || req.lidar2img || req.weights;
  SamplingGradients out;
  std::vector<T*> grad_ptrs;
  const bool zero_grads = accumulate_into == nullptr;
  if (req.feats && accumulate_into != nullptr) {
    for (const at::Tensor& g : *accumulate_into) grad_ptrs.push_back(g.data_ptr<T>());
  } else if (req.feats) {
    for (const at::Tensor& f : pr.feats) {
      out.feats.push_back(empty_gradient_like(f));  // every element written below
      grad_ptrs.push_back(out.feats.back().data_ptr<T>());
    }
  }
  // The masked average divides by a per-row count: its gradient is grad_out / count.
  at::Tensor go = grad_out;
  if (geo.average) {
    const at::Tensor denominator = at::from_blob(const_cast<T*>(geo.row_denominator.data()), {pr.B, pr.Q, 1},
                                                 grad_out.options());
    go = grad_out / denominator;
  }
  TapSums<T> sums(want_sums ? E * pr.L * pr.G * 3 : 0, T(0));
  if (req.feats || want_sums) {
    if (is_channels_last(pr)) {
      const T* go_bqc = go.data_ptr<T>();
      if (want_sums) backward_sums_channels_last(pr, levels, geo, go_bqc, sums);
      if (req.feats) backward_feats_channels_last(pr, levels, geo, go_bqc, grad_ptrs, zero_grads);
    } else {
      const at::Tensor go_bcq = go.transpose(1, 2).contiguous();
      backward_planes(pr, levels, geo, go_bcq.data_ptr<T>(), grad_ptrs, zero_grads, want_sums ? &sums : nullptr);
    }
  }
  const auto opts = grad_out.options();
  if (req.reference_points) out.reference_points = at::zeros(pr.reference_points.sizes(), opts);
  if (req.lidar2img) out.lidar2img = at::zeros(pr.lidar2img.sizes(), opts);
  if (req.weights) out.weights = at::zeros(pr.weights->sizes(), opts);
  if (want_sums) finish_geometry_gradients(pr, levels, geo, sums, req, out);
  return out;
}

template <typename T>
std::tuple<at::Tensor, at::Tensor> forward_typed(const SamplingProblem& pr) {
  const std::vector<Level> levels = describe_levels(pr);
  const auto opts = pr.reference_points.options();
  at::Tensor mask = at::empty({pr.B, pr.Q, pr.N, pr.P}, opts.dtype(at::kBool));
  if (is_channels_last(pr)) {
    at::Tensor out = at::empty({pr.B, pr.Q, pr.C}, opts);
    forward_channels_last(pr, levels, mask.data_ptr<bool>(), out.data_ptr<T>());
    return {out, mask};
  }
  const Geometry<T> geo = build_geometry<T>(pr, levels, mask.data_ptr<bool>());
  at::Tensor out_bcq = at::empty({pr.B, pr.C, pr.Q}, opts);
  // (With Q = 0 its B * C planes hold nothing, and B * C is bounded by no tensor when N = 0.)
  if (out_bcq.numel() > 0) forward_planes(pr, levels, geo, out_bcq.data_ptr<T>());
  return {out_bcq.transpose(1, 2).contiguous(), mask};
}

}  // namespace

std::tuple<at::Tensor, at::Tensor> sampling_forward(const SamplingProblem& problem) {
  active_isa();  // an invalid DETR3D_ISA raises here, on every call, before any parallel region
  return AT_DISPATCH_FLOATING_TYPES(problem.reference_points.scalar_type(), "feature_sampling",
                                    [&] { return forward_typed<scalar_t>(problem); });
}

SamplingGradients sampling_backward(const SamplingProblem& problem, const at::Tensor& grad_out,
                                    const GradientRequest& request,
                                    const std::vector<at::Tensor>* accumulate_into) {
  active_isa();
  return AT_DISPATCH_FLOATING_TYPES(problem.reference_points.scalar_type(), "feature_sampling_backward", [&] {
    return backward_typed<scalar_t>(problem, grad_out, request, accumulate_into);
  });
}

}  // namespace detr3d_ops
