// Maps stored flattened along one dimension of rows: map k holds rows [start, start + H * W) of that dimension,
// pixel (y, x) at row start + y W + x (Sparse4D's mc_ms_feat, multi-scale deformable attention's value). Shared
// by the ops that take such maps: reading and checking the integer tensors that place them (their entry
// points). The owner-writes plan of their gradient is in flat_map_scatter.h (their kernels).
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

}  // namespace
}  // namespace detr3d_ops
