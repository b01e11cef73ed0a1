// Schema, argument checks and CPU registration of detr3d_ops::deformable_aggregation and its backward.
//
// The Python wrapper validates shapes and dtypes with friendlier messages; these checks exist so that a direct
// torch.ops call can never make the kernels read or write out of bounds. spatial_shape and scale_start_index
// are data that index memory, so their values are read here and checked against mc_ms_feat's dim 1.
#include <torch/library.h>

#include <string>

#include "deformable_aggregation.h"

namespace detr3d_ops {
namespace {

void check_floating(const at::Tensor& t, const char* name, at::ScalarType dtype) {
  TORCH_CHECK_TYPE(t.scalar_type() == dtype, name, ": expected dtype ", dtype, " like mc_ms_feat, got ",
                   t.scalar_type());
  TORCH_CHECK_VALUE(t.device().is_cpu(), name, ": expected a CPU tensor, got device ", t.device());
}

AggregationProblem make_problem(const at::Tensor& mc_ms_feat, const at::Tensor& spatial_shape,
                                const at::Tensor& scale_start_index, const at::Tensor& sampling_location,
                                const at::Tensor& weights) {
  TORCH_CHECK_VALUE(mc_ms_feat.dim() == 3, "mc_ms_feat: expected a 3-D tensor (bs, sum of H*W, C), got ",
                    mc_ms_feat.sizes());
  const auto dtype = mc_ms_feat.scalar_type();
  TORCH_CHECK_TYPE(dtype == at::kFloat || dtype == at::kDouble, "mc_ms_feat: expected float32 or float64, got ",
                   dtype);
  check_floating(mc_ms_feat, "mc_ms_feat", dtype);
  AggregationProblem p;
  p.B = mc_ms_feat.size(0);
  p.F = mc_ms_feat.size(1);
  p.C = mc_ms_feat.size(2);
  TORCH_CHECK_VALUE(spatial_shape.dim() == 3 && spatial_shape.size(2) == 2,
                    "spatial_shape: expected shape (num_cams, num_levels, 2), got ", spatial_shape.sizes());
  p.N = spatial_shape.size(0);
  p.L = spatial_shape.size(1);
  TORCH_CHECK_VALUE(scale_start_index.dim() == 2 && scale_start_index.size(0) == p.N &&
                        scale_start_index.size(1) == p.L,
                    "scale_start_index: expected shape (num_cams, num_levels) = (", p.N, ", ", p.L,
                    ") like spatial_shape, got ", scale_start_index.sizes());
  const std::vector<int64_t> shapes = integer_values(spatial_shape, "spatial_shape");
  const std::vector<int64_t> starts = integer_values(scale_start_index, "scale_start_index");
  for (int64_t k = 0; k < p.N * p.L; ++k) {
    const int64_t n = k / p.L, l = k % p.L, H = shapes[2 * k], W = shapes[2 * k + 1], start = starts[k];
    TORCH_CHECK_VALUE(H >= 1 && W >= 1, "spatial_shape[", n, ", ", l, "]: expected (H, W) >= 1, got (", H, ", ",
                      W, ")");
    // start + H * W <= F, decided without overflow (flat_maps.h).
    TORCH_CHECK_VALUE(map_fits(H, W, start, p.F),
                      "scale_start_index[", n, ", ", l, "] = ", start, " with spatial_shape[", n, ", ", l, "] = (",
                      H, ", ", W, "): the map's H * W rows from row ", start,
                      " must lie inside mc_ms_feat's dim 1 (size ", p.F, ")");
    p.maps.push_back({H, W, start});
  }
  TORCH_CHECK_VALUE(sampling_location.dim() == 5 && sampling_location.size(0) == p.B &&
                        sampling_location.size(3) == p.N && sampling_location.size(4) == 2,
                    "sampling_location: expected shape (bs=", p.B, ", num_anchor, num_pts, num_cams=", p.N,
                    ", 2), got ", sampling_location.sizes());
  check_floating(sampling_location, "sampling_location", dtype);
  p.A = sampling_location.size(1);
  p.P = sampling_location.size(2);
  TORCH_CHECK_VALUE(weights.dim() == 6 && weights.size(0) == p.B && weights.size(1) == p.A &&
                        weights.size(2) == p.P && weights.size(3) == p.N && weights.size(4) == p.L &&
                        weights.size(5) >= 1,
                    "weights: expected shape (bs, num_anchor, num_pts, num_cams, num_levels, num_groups) = (", p.B,
                    ", ", p.A, ", ", p.P, ", ", p.N, ", ", p.L, ", G), got ", weights.sizes());
  TORCH_CHECK_VALUE(p.C % weights.size(5) == 0, "weights: the group count G=", weights.size(5),
                    " must divide the channel count C=", p.C);
  check_floating(weights, "weights", dtype);
  p.G = weights.size(5);
  p.feats = mc_ms_feat.contiguous();
  p.locations = sampling_location.contiguous();
  p.weights = weights.contiguous();
  return p;
}

at::Tensor deformable_aggregation_cpu(const at::Tensor& mc_ms_feat, const at::Tensor& spatial_shape,
                                      const at::Tensor& scale_start_index, const at::Tensor& sampling_location,
                                      const at::Tensor& weights) {
  return aggregation_forward(make_problem(mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights));
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> deformable_aggregation_backward_cpu(
    const at::Tensor& grad_out, const at::Tensor& mc_ms_feat, const at::Tensor& spatial_shape,
    const at::Tensor& scale_start_index, const at::Tensor& sampling_location, const at::Tensor& weights,
    std::array<bool, 3> output_mask) {
  const AggregationProblem problem =
      make_problem(mc_ms_feat, spatial_shape, scale_start_index, sampling_location, weights);
  TORCH_CHECK_VALUE(grad_out.dim() == 3 && grad_out.size(0) == problem.B && grad_out.size(1) == problem.A &&
                        grad_out.size(2) == problem.C,
                    "grad_out: expected shape (bs, num_anchor, C) = (", problem.B, ", ", problem.A, ", ", problem.C,
                    "), got ", grad_out.sizes());
  check_floating(grad_out, "grad_out", problem.feats.scalar_type());
  AggregationRequest request;
  request.feats = output_mask[0];
  request.locations = output_mask[1];
  request.weights = output_mask[2];
  AggregationGradients g = aggregation_backward(problem, grad_out.contiguous(), request);
  // Gradients nobody asked for are returned as empty tensors (a custom op cannot return None).
  const auto none = [&](at::Tensor& t) { return t.defined() ? t : grad_out.new_empty({0}); };
  return {none(g.feats), none(g.locations), none(g.weights)};
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(detr3d_ops, m) {
  m.def(
      "deformable_aggregation(Tensor mc_ms_feat, Tensor spatial_shape, Tensor scale_start_index, "
      "Tensor sampling_location, Tensor weights) -> Tensor");
  m.def(
      "deformable_aggregation_backward(Tensor grad_out, Tensor mc_ms_feat, Tensor spatial_shape, "
      "Tensor scale_start_index, Tensor sampling_location, Tensor weights, bool[3] output_mask) "
      "-> (Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(detr3d_ops, CPU, m) {
  m.impl("deformable_aggregation", &deformable_aggregation_cpu);
  m.impl("deformable_aggregation_backward", &deformable_aggregation_backward_cpu);
}

}  // namespace detr3d_ops
