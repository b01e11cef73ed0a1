// CPU kernels of multi-scale deformable attention: forward and hand-written backward, with the semantics of the
// CUDA kernel of Deformable DETR / mmcv (ms_deformable_im2col_gpu_kernel with ms_deform_attn_im2col_bilinear).
// The sample of (query q, head m, level l, point p) at location (x, y) is taken at pixel (w, h) = (x W - 0.5,
// y H - 0.5) of level l's map of head m, and counts only when -1 < h < H and -1 < w < W (so NaN never counts);
// corners outside the map read 0. Output (b, q, m) is the sum over (l, p) of attention weight x sample.
//
// The machinery is the other ops' (bilinear_taps.h, flat_map_scatter.h): an output row is one (b, q, m), a head's
// D channels contiguous in value's key rows; the forward and the backward's sums walk output rows; the value
// gradient is written by owning tasks, each zeroing the key rows of one image row of a level (all heads) and
// gathering the taps that touch it, sorted, in a fixed order. No atomics, so the results are bit-identical for
// any thread count.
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
#include "multi_scale_deformable_attention.h"

namespace detr3d_ops {
namespace {

struct Map {  // one level of head 0 of batch element 0: pixel (y, x) at element base + y sY + x sX
  int64_t H, W, sY, sX, base;
};

std::vector<Map> describe_levels(const MsdaProblem& pr) {
  const int64_t key = pr.M * pr.D;  // elements per key row
  std::vector<Map> maps;
  for (const FlatMap& m : pr.levels) maps.push_back({m.H, m.W, m.W * key, key, m.start * key});
  return maps;
}

// The sample at location `loc` on map m, when it counts (the CUDA kernel's test; false for NaN).
template <typename T>
inline bool sample_tap(const T* loc, int64_t e, int64_t row, const Map& m, Tap<T>& tap) {
  const Pixel<T> px = unit_to_pixel(loc, m);
  if (!(px.y > T(-1) && px.x > T(-1) && px.y < static_cast<T>(m.H) && px.x < static_cast<T>(m.W))) return false;
  tap = bilinear_tap(px.x, px.y, e, row, m);
  return true;
}

// The first element of head m's channels in batch element b's key rows.
template <typename T>
inline const T* head_value(const MsdaProblem& pr, const T* value, int64_t row) {
  const int64_t b = row / (pr.Q * pr.M), m = row % pr.M;
  return value + b * pr.K * pr.M * pr.D + m * pr.D;
}

// The work of a pass over every sample with D channels, for the parallel grain.
int64_t pass_work(const MsdaProblem& pr) { return saturating_mul(pr.B, pr.Q, pr.M, pr.L, pr.P, pr.D); }

// ---------------------------------------------------------------------------------------------------------
// Forward: a task owns output rows (b, q, m) and adds up their samples in (level, point) order.
// ---------------------------------------------------------------------------------------------------------
template <typename T>
void forward_rows(const MsdaProblem& pr, const std::vector<Map>& maps, T* out) {
  const int64_t rows = pr.B * pr.Q * pr.M, L = pr.L, P = pr.P;
  const T* value = pr.value.data_ptr<T>();
  const T* locations = pr.locations.data_ptr<T>();
  const T* weights = pr.weights.data_ptr<T>();
  at::parallel_for(0, rows, grain_for(rows, pass_work(pr)), [&](int64_t begin, int64_t end) {
    const auto fill_block = [&](int64_t b0, int64_t b1, RowBlock<T>& block, const T* zeros) {
      for (int64_t row = b0; row < b1; ++row) {
        const T* head = head_value(pr, value, row);
        for (int64_t l = 0; l < L; ++l) {
          const Map& m = maps[l];
          for (int64_t e = (row * L + l) * P; e < (row * L + l + 1) * P; ++e) {  // (b, q, m, l, p), flat
            Tap<T> tap;
            if (!sample_tap(locations + e * 2, e, row, m, tap)) continue;
            block.add(tap_vectors(head + m.base, tap, m, zeros), tap.w, weights + e, 1);
          }
        }
        block.end_row(T(1));
      }
    };
    sum_rows(begin, end, pr.D, 1, out, fill_block);
  });
}

// ---------------------------------------------------------------------------------------------------------
// Backward
// ---------------------------------------------------------------------------------------------------------

// Gradients of the locations and weights: a task owns output rows (b, q, m) and writes every element of their
// samples' location and weight gradients (zeros for samples that do not count).
template <typename T>
void backward_locations_weights(const MsdaProblem& pr, const std::vector<Map>& maps, const T* grad_out,
                                T* d_locations, T* d_weights) {
  const int64_t rows = pr.B * pr.Q * pr.M, L = pr.L, P = pr.P, D = pr.D;
  const T* value = pr.value.data_ptr<T>();
  const T* locations = pr.locations.data_ptr<T>();
  const T* weights = pr.weights.data_ptr<T>();
  at::parallel_for(0, rows, grain_for(rows, pass_work(pr)), [&](int64_t begin, int64_t end) {
    const std::vector<T> zeros(D, T(0));
    T sums[3];  // sum_c go * (sample, d sample / d w, d sample / d h)
    for (int64_t row = begin; row < end; ++row) {
      const T* head = head_value(pr, value, row);
      const T* go = grad_out + row * D;
      for (int64_t l = 0; l < L; ++l) {
        const Map& m = maps[l];
        for (int64_t e = (row * L + l) * P; e < (row * L + l + 1) * P; ++e) {
          Tap<T> t;
          if (!sample_tap(locations + e * 2, e, row, m, t)) {
            if (d_locations != nullptr) d_locations[e * 2] = d_locations[e * 2 + 1] = T(0);
            if (d_weights != nullptr) d_weights[e] = T(0);
            continue;
          }
          tap_group_dots(go, head + m.base, t, m, zeros.data(), 1, D, sums);
          if (d_weights != nullptr) d_weights[e] = sums[0];
          if (d_locations != nullptr) {
            d_locations[e * 2] = weights[e] * sums[1] * static_cast<T>(m.W);  // w = x W - 0.5
            d_locations[e * 2 + 1] = weights[e] * sums[2] * static_cast<T>(m.H);
          }
        }
      }
    }
  });
}

// Every counting sample's tap, in (b, m, l) buckets (flat_map_scatter.h) sorted by tap_before.
template <typename T>
TapBuckets<T> bucket_taps(const MsdaProblem& pr, const std::vector<Map>& maps) {
  const int64_t B = pr.B, Q = pr.Q, M = pr.M, L = pr.L, P = pr.P;
  const T* locations = pr.locations.data_ptr<T>();
  const int64_t buckets = B * M * L;
  TapBuckets<T> tb;
  // A task visits the samples of one (b, m): first to count its L buckets, then to fill and sort them.
  const auto for_each_tap = [&](int64_t bm, const auto& visit) {
    const int64_t b = bm / M, m = bm % M;
    for (int64_t q = 0; q < Q; ++q) {
      const int64_t row = (b * Q + q) * M + m;
      for (int64_t l = 0; l < L; ++l) {
        for (int64_t e = (row * L + l) * P; e < (row * L + l + 1) * P; ++e) {
          Tap<T> tap;
          if (sample_tap(locations + e * 2, e, row, maps[l], tap)) visit(l, tap);
        }
      }
    }
  };
  std::vector<int64_t> count(buckets, 0);
  const int64_t grain = grain_for(B * M, saturating_mul(Q, L, P, 64));
  at::parallel_for(0, B * M, grain, [&](int64_t begin, int64_t end) {
    for (int64_t bm = begin; bm < end; ++bm) for_each_tap(bm, [&](int64_t l, const Tap<T>&) { ++count[bm * L + l]; });
  });
  tb.start.assign(buckets + 1, 0);
  for (int64_t k = 0; k < buckets; ++k) tb.start[k + 1] = tb.start[k] + count[k];
  tb.taps.resize(tb.start[buckets]);
  at::parallel_for(0, B * M, grain, [&](int64_t begin, int64_t end) {
    for (int64_t bm = begin; bm < end; ++bm) {
      std::vector<int64_t> fill(tb.start.begin() + bm * L, tb.start.begin() + (bm + 1) * L);
      for_each_tap(bm, [&](int64_t l, const Tap<T>& tap) { tb.taps[fill[l]++] = tap; });
      for (int64_t l = 0; l < L; ++l) {
        const int64_t k = bm * L + l;
        std::sort(tb.taps.begin() + tb.start[k], tb.taps.begin() + tb.start[k + 1], tap_before<T>);
      }
    }
  });
  return tb;
}

// The value gradient: a task owns one cluster of image rows (flat_maps.h) of one batch element, zeroes its key
// rows (every head) and scatters into them, head by head, every tap touching them.
template <typename T>
void backward_value(const MsdaProblem& pr, const std::vector<Map>& maps, const T* grad_out, T* d_value) {
  const int64_t M = pr.M, L = pr.L, D = pr.D, key = pr.M * pr.D;
  const T* weights = pr.weights.data_ptr<T>();
  const TapBuckets<T> tb = bucket_taps<T>(pr, maps);
  const ScatterPlan plan = plan_scatter(pr.levels, tb.touched_rows(pr.levels), pr.K, key);
  const int64_t clusters = static_cast<int64_t>(plan.clusters.size());
  const int64_t work = saturating_add(saturating_mul(static_cast<int64_t>(tb.taps.size()), D), pr.B * pr.K * key);
  const auto weight_of = [&](const Tap<T>& t, int64_t, int64_t, int j) { return weights[t.e] * t.w[j]; };
  at::parallel_for(0, pr.B * clusters, grain_for(pr.B * clusters, work), [&](int64_t begin, int64_t end) {
    for (int64_t task = begin; task < end; ++task) {
      const int64_t b = task / clusters;
      const Cluster& cl = plan.clusters[task % clusters];
      T* batch_grad = d_value + b * pr.K * key;
      std::memset(batch_grad + cl.zero_begin * key, 0,
                  static_cast<size_t>((cl.zero_end - cl.zero_begin) * key) * sizeof(T));
      for (int64_t r = cl.first_row; r < cl.last_row; ++r) {
        const ImageRow& row = plan.rows[r];
        const Map& m = maps[row.map];
        for (int64_t head = 0; head < M; ++head) {
          const int64_t bucket = (b * M + head) * L + row.map;
          const auto [first, last] = tb.touching(bucket, row.y);
          scatter_taps_on_row(batch_grad + m.base + head * D + row.y * m.sY, m.sX, row.y, tb.taps.data(), first,
                              last, grad_out, D, 1, D, weight_of);
        }
      }
    }
  });
}

template <typename T>
MsdaGradients backward_typed(const MsdaProblem& pr, const at::Tensor& grad_out, const MsdaRequest& req) {
  const std::vector<Map> maps = describe_levels(pr);
  const T* go = grad_out.data_ptr<T>();
  MsdaGradients out;
  if (req.locations) out.locations = at::empty_like(pr.locations);  // every element written below
  if (req.weights) out.weights = at::empty_like(pr.weights);
  if (req.locations || req.weights) {
    backward_locations_weights(pr, maps, go, req.locations ? out.locations.data_ptr<T>() : nullptr,
                               req.weights ? out.weights.data_ptr<T>() : nullptr);
  }
  if (req.value) {
    out.value = empty_gradient_like(pr.value);
    if (out.value.numel() > 0) backward_value(pr, maps, go, out.value.data_ptr<T>());
  }
  return out;
}

template <typename T>
at::Tensor forward_typed(const MsdaProblem& pr) {
  at::Tensor out = at::empty({pr.B, pr.Q, pr.M * pr.D}, pr.value.options());
  forward_rows(pr, describe_levels(pr), out.data_ptr<T>());
  return out;
}

}  // namespace

at::Tensor msda_forward(const MsdaProblem& problem) {
  return AT_DISPATCH_FLOATING_TYPES(problem.value.scalar_type(), "multi_scale_deformable_attention",
                                    [&] { return forward_typed<scalar_t>(problem); });
}

MsdaGradients msda_backward(const MsdaProblem& problem, const at::Tensor& grad_out, const MsdaRequest& request) {
  return AT_DISPATCH_FLOATING_TYPES(problem.value.scalar_type(), "multi_scale_deformable_attention_backward",
                                    [&] { return backward_typed<scalar_t>(problem, grad_out, request); });
}

}  // namespace detr3d_ops
