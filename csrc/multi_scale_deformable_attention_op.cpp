// Schema, argument checks and CPU registration of detr3d_ops::multi_scale_deformable_attention and its backward.
//
// The Python wrapper checks shapes and dtypes first (detr3d_ops/msda/_args.py); these checks exist so that a
// direct torch.ops call can never make the kernels read or write out of bounds. spatial_shapes and
// level_start_index are data that index memory, so their values are read here and checked against value's
// dim 1 without overflow.
#include <torch/library.h>

#include "multi_scale_deformable_attention.h"

namespace detr3d_ops {
namespace {

void check_floating(const at::Tensor& t, const char* name, at::ScalarType dtype) {
  TORCH_CHECK_TYPE(t.scalar_type() == dtype, name, ": expected dtype ", dtype, " like value, got ", t.scalar_type());
  TORCH_CHECK_VALUE(t.device().is_cpu(), name, ": expected a CPU tensor, got device ", t.device());
}

MsdaProblem make_problem(const at::Tensor& value, const at::Tensor& spatial_shapes,
                         const at::Tensor& level_start_index, const at::Tensor& sampling_locations,
                         const at::Tensor& attention_weights) {
  TORCH_CHECK_VALUE(value.dim() == 4, "value: expected a 4-D tensor (bs, num_keys, num_heads, head_dim), got ",
                    value.sizes());
  const auto dtype = value.scalar_type();
  TORCH_CHECK_TYPE(dtype == at::kFloat || dtype == at::kDouble, "value: expected float32 or float64, got ", dtype);
  check_floating(value, "value", dtype);
  MsdaProblem p;
  p.B = value.size(0);
  p.K = value.size(1);
  p.M = value.size(2);
  p.D = value.size(3);
  TORCH_CHECK_VALUE(spatial_shapes.dim() == 2 && spatial_shapes.size(1) == 2 && spatial_shapes.size(0) >= 1,
                    "spatial_shapes: expected shape (num_levels >= 1, 2), got ", spatial_shapes.sizes());
  p.L = spatial_shapes.size(0);
  TORCH_CHECK_VALUE(level_start_index.dim() == 1 && level_start_index.size(0) == p.L,
                    "level_start_index: expected shape (num_levels,) = (", p.L, ",) like spatial_shapes, got ",
                    level_start_index.sizes());
  const std::vector<int64_t> shapes = integer_values(spatial_shapes, "spatial_shapes");
  const std::vector<int64_t> starts = integer_values(level_start_index, "level_start_index");
  for (int64_t l = 0; l < p.L; ++l) {
    const int64_t H = shapes[2 * l], W = shapes[2 * l + 1], start = starts[l];
    TORCH_CHECK_VALUE(H >= 1 && W >= 1, "spatial_shapes[", l, "]: expected (H, W) >= 1, got (",
                      H, ", ", W, ")");
    TORCH_CHECK_VALUE(map_fits(H, W, start, p.K), "level_start_index[", l, "] = ", start, " with spatial_shapes[",
                      l, "] = (", H, ", ", W, "): the level's H * W keys from key ", start,
                      " must lie inside value's dim 1 (num_keys = ", p.K, ")");
    p.levels.push_back({H, W, start});
  }
  TORCH_CHECK_VALUE(sampling_locations.dim() == 6 && sampling_locations.size(0) == p.B &&
                        sampling_locations.size(2) == p.M && sampling_locations.size(3) == p.L &&
                        sampling_locations.size(5) == 2,
                    "sampling_locations: expected shape (bs=", p.B, ", num_queries, num_heads=", p.M,
                    ", num_levels=", p.L, ", num_points, 2), got ", sampling_locations.sizes());
  check_floating(sampling_locations, "sampling_locations", dtype);
  p.Q = sampling_locations.size(1);
  p.P = sampling_locations.size(4);
  TORCH_CHECK_VALUE(attention_weights.dim() == 5 && attention_weights.size(0) == p.B &&
                        attention_weights.size(1) == p.Q && attention_weights.size(2) == p.M &&
                        attention_weights.size(3) == p.L && attention_weights.size(4) == p.P,
                    "attention_weights: expected shape (bs, num_queries, num_heads, num_levels, num_points) = (",
                    p.B, ", ", p.Q, ", ", p.M, ", ", p.L, ", ", p.P, ") like sampling_locations, got ",
                    attention_weights.sizes());
  check_floating(attention_weights, "attention_weights", dtype);
  p.value = value.contiguous();  // a non-contiguous value is read from a contiguous copy
  p.locations = sampling_locations.contiguous();
  p.weights = attention_weights.contiguous();
  return p;
}

at::Tensor msda_cpu(const at::Tensor& value, const at::Tensor& spatial_shapes, const at::Tensor& level_start_index,
                    const at::Tensor& sampling_locations, const at::Tensor& attention_weights) {
  return msda_forward(make_problem(value, spatial_shapes, level_start_index, sampling_locations, attention_weights));
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> msda_backward_cpu(
    const at::Tensor& grad_out, const at::Tensor& value, const at::Tensor& spatial_shapes,
    const at::Tensor& level_start_index, const at::Tensor& sampling_locations, const at::Tensor& attention_weights,
    std::array<bool, 3> output_mask) {
  const MsdaProblem problem =
      make_problem(value, spatial_shapes, level_start_index, sampling_locations, attention_weights);
  TORCH_CHECK_VALUE(grad_out.dim() == 3 && grad_out.size(0) == problem.B && grad_out.size(1) == problem.Q &&
                        grad_out.size(2) == problem.M * problem.D,
                    "grad_out: expected shape (bs, num_queries, num_heads * head_dim) = (", problem.B, ", ",
                    problem.Q, ", ", problem.M * problem.D, "), got ", grad_out.sizes());
  check_floating(grad_out, "grad_out", problem.value.scalar_type());
  MsdaRequest request;
  request.value = output_mask[0];
  request.locations = output_mask[1];
  request.weights = output_mask[2];
  MsdaGradients g = msda_backward(problem, grad_out.contiguous(), request);
  // Gradients nobody asked for are returned as empty tensors (a custom op cannot return None).
  const auto none = [&](at::Tensor& t) { return t.defined() ? t : grad_out.new_empty({0}); };
  return {none(g.value), none(g.locations), none(g.weights)};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(detr3d_ops, m) {
  m.def(
      "multi_scale_deformable_attention(Tensor value, Tensor spatial_shapes, Tensor level_start_index, "
      "Tensor sampling_locations, Tensor attention_weights) -> Tensor");
  m.def(
      "multi_scale_deformable_attention_backward(Tensor grad_out, Tensor value, Tensor spatial_shapes, "
      "Tensor level_start_index, Tensor sampling_locations, Tensor attention_weights, bool[3] output_mask) "
      "-> (Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(detr3d_ops, CPU, m) {
  m.impl("multi_scale_deformable_attention", &msda_cpu);
  m.impl("multi_scale_deformable_attention_backward", &msda_backward_cpu);
}

}  // namespace detr3d_ops
