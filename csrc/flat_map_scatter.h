// The owner-writes scatter plan of a gradient of maps stored flattened along one dimension (flat_maps.h), for
// the kernels of the ops that take such maps (Sparse4D's deformable aggregation, multi-scale deformable
// attention): their taps in buckets, and the tasks that each zero and then fill a range of the gradient's rows.
#pragma once

#include <algorithm>
#include <cstdint>
#include <utility>
#include <vector>

#include "bilinear_taps.h"
#include "flat_maps.h"

namespace detr3d_ops {
namespace {

// Taps in buckets, each a contiguous range of `taps` sorted by tap_before (so by y0); bucket k samples map
// k % (number of maps) (the ops number their buckets so).
template <typename T>
struct TapBuckets {
  std::vector<Tap<T>> taps;
  std::vector<int64_t> start;  // buckets + 1

  // The taps of bucket k touching image row y (those with y0 = y - 1 or y0 = y): [first, last) of `taps`.
  std::pair<int64_t, int64_t> touching(int64_t k, int64_t y) const {
    const auto y0_below = [](const Tap<T>& t, int64_t row) { return t.y0 < row; };
    const auto begin = taps.begin() + start[k], end = taps.begin() + start[k + 1];
    const auto first = std::lower_bound(begin, end, y - 1, y0_below);
    const auto last = std::lower_bound(first, end, y + 1, y0_below);
    return {first - taps.begin(), last - taps.begin()};
  }

  // For each map, the image rows some tap touches (y0 and y0 + 1, inside the map): ascending, each once. At most
  // two per tap, whatever the maps' declared sizes.
  std::vector<std::vector<int64_t>> touched_rows(const std::vector<FlatMap>& maps) const {
    const int64_t num_maps = static_cast<int64_t>(maps.size());
    std::vector<std::vector<int64_t>> touched(num_maps);
    for (int64_t k = 0; k + 1 < static_cast<int64_t>(start.size()); ++k) {
      std::vector<int64_t>& ys = touched[k % num_maps];
      const int64_t H = maps[k % num_maps].H;
      const auto first = static_cast<std::ptrdiff_t>(ys.size());
      for (int64_t i = start[k]; i < start[k + 1]; ++i) {
        for (const int64_t y : {taps[i].y0, taps[i].y0 + 1}) {
          if (y >= 0 && y < H && (static_cast<std::ptrdiff_t>(ys.size()) == first || ys.back() < y)) ys.push_back(y);
        }
      }
      std::inplace_merge(ys.begin(), ys.begin() + first, ys.end());
      ys.erase(std::unique(ys.begin(), ys.end()), ys.end());
    }
    return touched;
  }
};

// The owner-writes plan of one batch element's map gradient (the same for every batch element). Each image row
// (map, y) covers rows [start + y W, start + (y + 1) W). The image rows some tap touches, sorted by that interval
// and merged where they overlap, form the scatter tasks ("clusters"): a cluster zeroes the rows from the end of
// the previous task to its own end, then scatters its image rows in order. Rows no tap touches are only zeroed:
// a gap of more than kZeroPiece elements becomes zero-only tasks of that size (its rest goes to the next task),
// and so do the rows after the last cluster, up to `rows`. The plan thus holds at most two image rows per tap
// and one task per kZeroPiece elements of the gradient: its memory grows with the taps and the tensor, never
// with the maps' declared sizes (overlapping maps may declare the rows many times over). A row receives the
// taps of the image rows covering it, which overlap there and so share a cluster, in (interval start, map, y)
// order. Without overlapping maps every cluster is one image row.
struct ImageRow {
  int64_t map, y;
};

struct Cluster {
  int64_t zero_begin, zero_end;  // rows this task zeroes
  int64_t first_row, last_row;   // its image rows: plan.rows[first_row, last_row) (none for zero-only tasks)
};

struct ScatterPlan {
  std::vector<ImageRow> rows;
  std::vector<Cluster> clusters;
};

constexpr int64_t kZeroPiece = int64_t{1} << 16;  // elements a zero-only task zeroes (256 KiB of float32)

// touched[k]: the image rows of map k to scatter into (TapBuckets::touched_rows); row_elems: the elements of
// one row of the gradient.
inline ScatterPlan plan_scatter(const std::vector<FlatMap>& maps, const std::vector<std::vector<int64_t>>& touched,
                                int64_t rows, int64_t row_elems) {
  ScatterPlan plan;
  for (int64_t k = 0; k < static_cast<int64_t>(maps.size()); ++k) {
    for (const int64_t y : touched[k]) plan.rows.push_back({k, y});
  }
  const auto begin_of = [&](const ImageRow& r) { return maps[r.map].start + r.y * maps[r.map].W; };
  const auto end_of = [&](const ImageRow& r) { return begin_of(r) + maps[r.map].W; };
  std::stable_sort(plan.rows.begin(), plan.rows.end(),
                   [&](const ImageRow& a, const ImageRow& b) { return begin_of(a) < begin_of(b); });
  const int64_t image_rows = static_cast<int64_t>(plan.rows.size());
  const int64_t piece = std::max<int64_t>(1, kZeroPiece / std::max<int64_t>(row_elems, 1));  // rows
  int64_t covered = 0;  // rows zeroed by the tasks so far
  const auto zero_only_until = [&](int64_t end, int64_t at_row) {
    for (; end - covered > piece; covered += piece) plan.clusters.push_back({covered, covered + piece, at_row, at_row});
  };
  for (int64_t i = 0; i < image_rows;) {
    int64_t j = i + 1, span_end = end_of(plan.rows[i]);
    while (j < image_rows && begin_of(plan.rows[j]) < span_end) {
      span_end = std::max(span_end, end_of(plan.rows[j]));
      ++j;
    }
    zero_only_until(begin_of(plan.rows[i]), i);
    plan.clusters.push_back({covered, span_end, i, j});
    covered = span_end;
    i = j;
  }
  zero_only_until(rows, image_rows);
  if (covered < rows) plan.clusters.push_back({covered, rows, image_rows, image_rows});
  return plan;
}

}  // namespace
}  // namespace detr3d_ops
