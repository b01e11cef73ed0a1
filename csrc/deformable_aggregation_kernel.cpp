// CPU kernels of Sparse4D's deformable aggregation: forward and hand-written backward, with the semantics of
// Sparse4D's CUDA kernel (deformable_aggregation_cuda.cu). A sampling location (x, y) of camera n counts when
// 0 < x < 1 and 0 < y < 1 (strictly; NaN does not count) and is then sampled on every level l of that camera
// at pixel (x W - 0.5, y H - 0.5) with bilinear weights and zeros outside the map; channel c is weighted by
// weights[..., n, l, c / (C / G)] and everything is summed into the anchor's output row.
//
// The machinery is the feature-sampling op's (bilinear_taps.h): the forward and the backward's sums walk
// output rows and move contiguous C-vectors with the shared channel loops; the feature gradient is written by
// owning tasks, each zeroing one image row of one map and gathering the taps that touch it, sorted, in a fixed
// order. No atomics, so the results are bit-identical for any thread count. The backward's plan lists only the
// image rows that taps touch, so its memory grows with the taps, never with the maps' declared sizes.
#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/ops/empty.h>

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <vector>

#include "bilinear_taps.h"
#include "checked_arithmetic.h"
#include "flat_map_scatter.h"
#include "deformable_aggregation.h"

namespace detr3d_ops {
namespace {

struct Map {  // one camera's map of one level, channels last: pixel (y, x) at element start * C + y sY + x sX
  int64_t H, W, sY, sX, base;
};

std::vector<Map> describe_maps(const AggregationProblem& pr) {
  std::vector<Map> maps;
  for (const FlatMap& m : pr.maps) maps.push_back({m.H, m.W, m.W * pr.C, pr.C, m.start * pr.C});
  return maps;
}

template <typename T>
inline bool location_valid(const T* loc) {  // (x, y) strictly inside the image; false for NaN
  return loc[0] > T(0) && loc[0] < T(1) && loc[1] > T(0) && loc[1] < T(1);
}

// The footprint of location (x, y) on map m.
template <typename T>
inline Tap<T> location_tap(const T* loc, int64_t e, int64_t q, const Map& m) {
  const Pixel<T> px = unit_to_pixel(loc, m);
  return bilinear_tap(px.x, px.y, e, q, m);
}

// The work of a pass over every (location, level) with C channels, for the parallel grain.
int64_t pass_work(const AggregationProblem& pr) { return saturating_mul(pr.B, pr.A, pr.P, pr.N, pr.L, pr.C); }

// ---------------------------------------------------------------------------------------------------------
// Forward: a task owns output rows (b, a) and adds up their locations in (point, camera, level) order.
// ---------------------------------------------------------------------------------------------------------
template <typename T>
void forward_rows(const AggregationProblem& pr, const std::vector<Map>& maps, T* out) {
  const int64_t A = pr.A, P = pr.P, N = pr.N, L = pr.L, C = pr.C, G = pr.G;
  const T* feats = pr.feats.data_ptr<T>();
  const T* locations = pr.locations.data_ptr<T>();
  const T* weights = pr.weights.data_ptr<T>();
  at::parallel_for(0, pr.B * A, grain_for(pr.B * A, pass_work(pr)), [&](int64_t begin, int64_t end) {
    const auto fill_block = [&](int64_t b0, int64_t b1, RowBlock<T>& block, const T* zeros) {
      for (int64_t row = b0; row < b1; ++row) {
        const T* batch_feats = feats + row / A * pr.F * C;
        for (int64_t pn = row * P * N; pn < (row + 1) * P * N; ++pn) {  // (b, a, p, n), flat
          const T* loc = locations + pn * 2;
          if (!location_valid(loc)) continue;
          for (int64_t l = 0; l < L; ++l) {
            const Map& m = maps[(pn % N) * L + l];
            const Tap<T> tap = location_tap(loc, pn, 0, m);
            block.add(tap_vectors(batch_feats + m.base, tap, m, zeros), tap.w, weights + (pn * L + l) * G, G);
          }
        }
        block.end_row(T(1));
      }
    };
    sum_rows(begin, end, C, G, out, fill_block);
  });
}

// ---------------------------------------------------------------------------------------------------------
// Backward
// ---------------------------------------------------------------------------------------------------------

// Gradients of the locations and weights: a task owns output rows (b, a) and writes every element of their
// locations' and weights' gradients (zeros for locations that do not count).
template <typename T>
void backward_locations_weights(const AggregationProblem& pr, const std::vector<Map>& maps, const T* grad_out,
                                T* d_locations, T* d_weights) {
  const int64_t A = pr.A, P = pr.P, N = pr.N, L = pr.L, C = pr.C, G = pr.G, group = pr.C / pr.G;
  const T* feats = pr.feats.data_ptr<T>();
  const T* locations = pr.locations.data_ptr<T>();
  const T* weights = pr.weights.data_ptr<T>();
  at::parallel_for(0, pr.B * A, grain_for(pr.B * A, pass_work(pr)), [&](int64_t begin, int64_t end) {
    const std::vector<T> zeros(C, T(0));
    std::vector<T> sums(G * 3);  // per group: sum_c go * (sample, d sample / d ix, d sample / d iy)
    for (int64_t row = begin; row < end; ++row) {
      const T* batch_feats = feats + row / A * pr.F * C;
      const T* go = grad_out + row * C;
      for (int64_t pn = row * P * N; pn < (row + 1) * P * N; ++pn) {
        const T* loc = locations + pn * 2;
        T* dw = d_weights != nullptr ? d_weights + pn * L * G : nullptr;
        if (!location_valid(loc)) {
          if (d_locations != nullptr) d_locations[pn * 2] = d_locations[pn * 2 + 1] = T(0);
          if (dw != nullptr) std::fill(dw, dw + L * G, T(0));
          continue;
        }
        T d_x = 0, d_y = 0;
        for (int64_t l = 0; l < L; ++l) {
          const Map& m = maps[(pn % N) * L + l];
          const Tap<T> t = location_tap(loc, pn, 0, m);
          tap_group_dots(go, batch_feats + m.base, t, m, zeros.data(), G, group, sums.data());
          const T* a = weights + (pn * L + l) * G;
          T d_ix = 0, d_iy = 0;
          for (int64_t g = 0; g < G; ++g) {
            if (dw != nullptr) dw[l * G + g] = sums[g * 3];
            d_ix += a[g] * sums[g * 3 + 1];
            d_iy += a[g] * sums[g * 3 + 2];
          }
          d_x += d_ix * static_cast<T>(m.W);  // ix = x W - 0.5
          d_y += d_iy * static_cast<T>(m.H);
        }
        if (d_locations != nullptr) {
          d_locations[pn * 2] = d_x;
          d_locations[pn * 2 + 1] = d_y;
        }
      }
    }
  });
}

// Every counting location's tap on every level, in (b, n, l) buckets (flat_map_scatter.h) sorted by tap_before.
template <typename T>
TapBuckets<T> bucket_taps(const AggregationProblem& pr, const std::vector<Map>& maps) {
  const int64_t B = pr.B, A = pr.A, P = pr.P, N = pr.N, L = pr.L;
  const T* locations = pr.locations.data_ptr<T>();
  TapBuckets<T> tb;
  std::vector<int64_t> count(B * N, 0);  // counting locations per (b, n)
  for (int64_t pn = 0; pn < B * A * P * N; ++pn) {
    if (location_valid(locations + pn * 2)) ++count[pn / (A * P * N) * N + pn % N];
  }
  tb.start.assign(B * N * L + 1, 0);
  for (int64_t k = 0; k < B * N * L; ++k) tb.start[k + 1] = tb.start[k] + count[k / L];
  tb.taps.resize(tb.start[B * N * L]);
  // A task fills and sorts the L buckets of one (b, n).
  at::parallel_for(0, B * N, grain_for(B * N, saturating_mul(A, P, L, 64)), [&](int64_t begin, int64_t end) {
    for (int64_t bn = begin; bn < end; ++bn) {
      const int64_t b = bn / N, n = bn % N;
      std::vector<int64_t> fill(tb.start.begin() + bn * L, tb.start.begin() + (bn + 1) * L);
      for (int64_t ap = 0; ap < A * P; ++ap) {
        const int64_t pn = (b * A * P + ap) * N + n;
        const T* loc = locations + pn * 2;
        if (!location_valid(loc)) continue;
        for (int64_t l = 0; l < L; ++l) tb.taps[fill[l]++] = location_tap(loc, pn, ap / P, maps[n * L + l]);
      }
      for (int64_t l = 0; l < L; ++l) {
        const int64_t k = bn * L + l;
        std::sort(tb.taps.begin() + tb.start[k], tb.taps.begin() + tb.start[k + 1], tap_before<T>);
      }
    }
  });
  return tb;
}

// The feature gradient (B, F, C), every element written. Needs B, F, C, A and P >= 1.
template <typename T>
void backward_feats(const AggregationProblem& pr, const std::vector<Map>& maps, const T* grad_out, T* d_feats) {
  const int64_t A = pr.A, N = pr.N, L = pr.L, C = pr.C, G = pr.G, group = pr.C / pr.G;
  const T* weights = pr.weights.data_ptr<T>();
  const TapBuckets<T> tb = bucket_taps<T>(pr, maps);
  const ScatterPlan plan = plan_scatter(pr.maps, tb.touched_rows(pr.maps), pr.F, C);
  const int64_t clusters = static_cast<int64_t>(plan.clusters.size());
  const int64_t work = saturating_add(saturating_mul(static_cast<int64_t>(tb.taps.size()), C), pr.B * pr.F * C);
  at::parallel_for(0, pr.B * clusters, grain_for(pr.B * clusters, work), [&](int64_t begin, int64_t end) {
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / clusters;
      const Cluster& cl = plan.clusters[task % clusters];
      T* batch_grad = d_feats + b * pr.F * C;
      std::memset(batch_grad + cl.zero_begin * C, 0, static_cast<size_t>((cl.zero_end - cl.zero_begin) * C) * sizeof(T));
      for (int64_t r = cl.first_row; r < cl.last_row; ++r) {
        const ImageRow& row = plan.rows[r];  // row.map = n * L + l
        const int64_t bucket = b * N * L + row.map, l = row.map % L;
        const Map& m = maps[row.map];
        const auto weight_of = [&](const Tap<T>& t, int64_t, int64_t g, int j) {
          return weights[(t.e * L + l) * G + g] * t.w[j];
        };
        const auto [first, last] = tb.touching(bucket, row.y);
        scatter_taps_on_row(batch_grad + m.base + row.y * m.sY, m.sX, row.y, tb.taps.data(), first, last,
                            grad_out + b * A * C, C, G, group, weight_of);
      }
    }
  });
}

template <typename T>
AggregationGradients backward_typed(const AggregationProblem& pr, const at::Tensor& grad_out,
                                    const AggregationRequest& req) {
  const std::vector<Map> maps = describe_maps(pr);
  const T* go = grad_out.data_ptr<T>();
  AggregationGradients out;
  if (req.locations) out.locations = at::empty_like(pr.locations);  // every element written below
  if (req.weights) out.weights = at::empty_like(pr.weights);
  if (req.locations || req.weights) {
    backward_locations_weights(pr, maps, go, req.locations ? out.locations.data_ptr<T>() : nullptr,
                               req.weights ? out.weights.data_ptr<T>() : nullptr);
  }
  if (req.feats) {
    out.feats = empty_gradient_like(pr.feats);
    if (pr.A == 0 || pr.P == 0) {
      out.feats.zero_();  // no location, no tap (and no per-(b, n) buckets for the declared sizes)
    } else if (out.feats.numel() > 0) {
      backward_feats(pr, maps, go, out.feats.data_ptr<T>());
    }
  }
  return out;
}

template <typename T>
at::Tensor forward_typed(const AggregationProblem& pr) {
  at::Tensor out = at::empty({pr.B, pr.A, pr.C}, pr.feats.options());
  forward_rows(pr, describe_maps(pr), out.data_ptr<T>());
  return out;
}

}  // namespace

at::Tensor aggregation_forward(const AggregationProblem& problem) {
  return AT_DISPATCH_FLOATING_TYPES(problem.feats.scalar_type(), "deformable_aggregation",
                                    [&] { return forward_typed<scalar_t>(problem); });
}

AggregationGradients aggregation_backward(const AggregationProblem& problem, const at::Tensor& grad_out,
                                          const AggregationRequest& request) {
  return AT_DISPATCH_FLOATING_TYPES(problem.feats.scalar_type(), "deformable_aggregation_backward",
                                    [&] { return backward_typed<scalar_t>(problem, grad_out, request); });
}

}  // namespace detr3d_ops
