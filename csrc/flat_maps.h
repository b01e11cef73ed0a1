// Maps stored flattened along one dimension of rows: map k holds rows [start, start + H * W) of that dimension,
// pixel (y, x) at row start + y W + x (Sparse4D's mc_ms_feat, multi-scale deformable attention's value). Shared
// by the ops that take such maps: reading and checking the integer tensors that place them (their entry
// points), and the owner-writes plan of their feature gradient (their kernels).
#pragma once

#include <ATen/core/Tensor.h>

#include <algorithm>
#include <cstdint>
#include <vector>

namespace detr3d_ops {

struct FlatMap {
  int64_t H = 0, W = 0, start = 0;
};

namespace {

// The values of an int32 / int64 CPU tensor, in memory order of its contiguous form.
inline std::vector<int64_t> integer_values(const at::Tensor& t, const char* name) {
  TORCH_CHECK_TYPE(t.scalar_type() == at::kInt || t.scalar_type() == at::kLong, name,
                   ": expected an integer tensor (int32 or int64), got ", t.scalar_type());
  TORCH_CHECK_VALUE(t.device().is_cpu(), name, ": expected a CPU tensor, got device ", t.device());
  const at::Tensor c = t.contiguous();
  std::vector<int64_t> out(c.numel());
  if (c.scalar_type() == at::kInt) {
    const int32_t* p = c.data_ptr<int32_t>();
    for (int64_t i = 0; i < c.numel(); ++i) out[i] = p[i];
  } else {
    const int64_t* p = c.data_ptr<int64_t>();
    for (int64_t i = 0; i < c.numel(); ++i) out[i] = p[i];
  }
  return out;
}

// Whether rows [start, start + H * W) lie inside [0, rows), decided without overflow: for positive integers,
// H * W <= room exactly when H <= room / W (integer division), and nothing here is multiplied.
inline bool map_fits(int64_t H, int64_t W, int64_t start, int64_t rows) {
  if (H < 1 || W < 1 || start < 0 || start > rows) return false;
  return H <= (rows - start) / W;
}

// The owner-writes plan of one batch element's map gradient (the same for every batch element). Each image row
// (map, y) covers rows [start + y W, start + (y + 1) W). Image rows sorted by that interval and merged where they
// overlap form the tasks ("clusters"). A cluster zeroes the rows from the end of the previous cluster (or 0) to
// its own end (the last one: to `rows`, so rows no map covers are zeroed too), then scatters its image rows in
// order. Without overlapping maps every cluster is one image row.
struct ImageRow {
  int64_t map, y;
};

struct Cluster {
  int64_t zero_begin, zero_end;  // rows this task zeroes
  int64_t first_row, last_row;   // its image rows: plan.rows[first_row, last_row)
};

struct ScatterPlan {
  std::vector<ImageRow> rows;
  std::vector<Cluster> clusters;
};

inline ScatterPlan plan_scatter(const std::vector<FlatMap>& maps, int64_t rows) {
  ScatterPlan plan;
  for (int64_t k = 0; k < static_cast<int64_t>(maps.size()); ++k) {
    for (int64_t y = 0; y < maps[k].H; ++y) plan.rows.push_back({k, y});
  }
  const auto begin_of = [&](const ImageRow& r) { return maps[r.map].start + r.y * maps[r.map].W; };
  const auto end_of = [&](const ImageRow& r) { return begin_of(r) + maps[r.map].W; };
  std::stable_sort(plan.rows.begin(), plan.rows.end(),
                   [&](const ImageRow& a, const ImageRow& b) { return begin_of(a) < begin_of(b); });
  int64_t covered = 0;  // rows zeroed by the clusters so far
  for (int64_t i = 0; i < static_cast<int64_t>(plan.rows.size());) {
    int64_t j = i + 1, span_end = end_of(plan.rows[i]);
    while (j < static_cast<int64_t>(plan.rows.size()) && begin_of(plan.rows[j]) < span_end) {
      span_end = std::max(span_end, end_of(plan.rows[j]));
      ++j;
    }
    plan.clusters.push_back({covered, span_end, i, j});
    covered = span_end;
    i = j;
  }
  if (plan.clusters.empty()) {
    plan.clusters.push_back({0, rows, 0, 0});
  } else {
    plan.clusters.back().zero_end = rows;
  }
  return plan;
}

}  // namespace
}  // namespace detr3d_ops
