// Schema, argument checks and CPU registration of detr3d_ops::feature_sampling and its backward.
//
// The op takes the public forms of the points and weights; its checks are the tensor checks of a plain CPU call
// (the Python wrapper checks only the scalars there) and keep any direct torch.ops call in bounds.
#include <ATen/MemoryOverlap.h>
#include <torch/library.h>

#include <cmath>

#include "feature_sampling.h"

namespace detr3d_ops {
namespace {

// The Python wrapper leaves the tensor checks of a plain CPU call to these (its own, in _validation.py, serve the
// fake kernels and the reference chain): each check and message here is the same as there, in the same order,
// so that a misuse reads the same on every path. Shapes and dtypes are written as Python writes them.
std::string py_shape(at::IntArrayRef shape) {
  std::string out = "(";
  for (size_t i = 0; i < shape.size(); ++i) out += (i ? ", " : "") + std::to_string(shape[i]);
  return out + (shape.size() == 1 ? ",)" : ")");
}

std::string py_dtype(at::ScalarType dtype) { return "torch." + std::string(c10::getDtypeNames(dtype).first); }

void check_floating(const at::Tensor& t, const std::string& name) {
  TORCH_CHECK_TYPE(at::isFloatingType(t.scalar_type()), name,
                   ": expected a floating-point tensor (float32 or float64), got ", py_dtype(t.scalar_type()));
}

// dtype and device of tensor `name` against those of `like` (named `like_name`).
void check_like(const at::Tensor& t, const std::string& name, const at::Tensor& like, const std::string& like_name) {
  TORCH_CHECK_TYPE(t.scalar_type() == like.scalar_type(), name, ": expected dtype ", py_dtype(like.scalar_type()),
                   " like ", like_name, ", got ", py_dtype(t.scalar_type()));
  TORCH_CHECK_VALUE(t.device() == like.device(), name, ": expected device ", like.device(), " like ", like_name,
                    ", got ", t.device());
}

SamplingProblem make_problem(const at::TensorList feats, const at::Tensor& reference_points,
                             const at::Tensor& lidar2img, double image_height, double image_width,
                             std::optional<at::ArrayRef<double>> pc_range, const std::optional<at::Tensor>& weights,
                             double eps) {
  TORCH_CHECK_VALUE(!feats.empty(), "feats: expected at least one feature level, got an empty sequence");
  const at::Tensor& first = feats[0];
  check_floating(first, "feats[0]");
  TORCH_CHECK_VALUE(first.dim() == 5, "feats[0]: expected a 5-D tensor (B, N, C, H, W), got shape ",
                    py_shape(first.sizes()));
  const auto dtype = first.scalar_type();
  TORCH_CHECK_TYPE(dtype == at::kFloat || dtype == at::kDouble, "feats[0]: expected float32 or float64, got ",
                   py_dtype(dtype));
  // Only a direct torch.ops call can get here with another device: the dispatcher picks this kernel for CPU.
  TORCH_CHECK_VALUE(first.device().is_cpu(), "feats[0]: expected a CPU tensor, got device ", first.device());
  SamplingProblem p;
  p.B = first.size(0);
  p.N = first.size(1);
  p.C = first.size(2);
  p.L = static_cast<int64_t>(feats.size());
  for (int64_t l = 0; l < p.L; ++l) {
    const at::Tensor& f = feats[l];
    const std::string name = "feats[" + std::to_string(l) + "]";
    check_floating(f, name);
    TORCH_CHECK_VALUE(f.dim() == 5, name, ": expected a 5-D tensor (B, N, C, H, W), got shape ", py_shape(f.sizes()));
    check_like(f, name, first, "feats[0]");
    TORCH_CHECK_VALUE(f.size(0) == p.B && f.size(1) == p.N && f.size(2) == p.C, name, ": expected (B, N, C) = (",
                      p.B, ", ", p.N, ", ", p.C, ") like feats[0], got ", py_shape(f.sizes().slice(0, 3)));
    TORCH_CHECK_VALUE(f.size(3) >= 1 && f.size(4) >= 1, name, ": expected H and W >= 1, got shape ",
                      py_shape(f.sizes()));
    p.feats.push_back(f.is_non_overlapping_and_dense() ? f : f.contiguous());
  }
  // (B, Q, 3) is (B, Q, 1, 3) and weights (B, Q, N, P, L) are (B, Q, N, P, L, 1): the same memory, so the
  // kernels read either form, and each gradient comes back in its input's form.
  const at::Tensor& points = reference_points;
  check_floating(points, "reference_points");
  TORCH_CHECK_VALUE((points.dim() == 3 || points.dim() == 4) && points.size(0) == p.B && points.size(-1) == 3,
                    "reference_points: expected shape (B=", p.B, ", Q, 3) or (B=", p.B, ", Q, P, 3), got ",
                    py_shape(points.sizes()));
  check_like(points, "reference_points", first, "feats");
  p.Q = points.size(1);
  p.P = points.dim() == 4 ? points.size(2) : 1;
  p.reference_points = points.contiguous();
  check_floating(lidar2img, "lidar2img");
  TORCH_CHECK_VALUE(lidar2img.dim() == 4 && lidar2img.size(0) == p.B && lidar2img.size(1) == p.N &&
                        lidar2img.size(2) == 4 && lidar2img.size(3) == 4,
                    "lidar2img: expected shape (B=", p.B, ", N=", p.N, ", 4, 4), got ", py_shape(lidar2img.sizes()));
  check_like(lidar2img, "lidar2img", first, "feats");
  p.lidar2img = lidar2img.contiguous();
  if (weights.has_value()) {
    const at::Tensor& w = *weights;
    check_floating(w, "weights");
    const bool grouped = w.dim() == 6;
    TORCH_CHECK_VALUE((w.dim() == 5 || grouped) && w.size(0) == p.B && w.size(1) == p.Q && w.size(2) == p.N &&
                          w.size(3) == p.P && w.size(4) == p.L && (!grouped || w.size(5) >= 1),
                      "weights: expected shape (B, Q, N, P, L) = (", p.B, ", ", p.Q, ", ", p.N, ", ", p.P, ", ", p.L,
                      ") or (B, Q, N, P, L, G), got ", py_shape(w.sizes()));
    p.G = grouped ? w.size(5) : 1;
    TORCH_CHECK_VALUE(p.C % p.G == 0, "weights: the group count G=", p.G, " must divide the channel count C=", p.C);
    check_like(w, "weights", first, "feats");
    p.weights = w.contiguous();
  }
  if (pc_range.has_value()) {
    TORCH_CHECK_VALUE(pc_range->size() == 6, "pc_range: expected 6 numbers, got ", pc_range->size());
    std::array<double, 6> r{};
    for (size_t i = 0; i < 6; ++i) {
      r[i] = (*pc_range)[i];
      TORCH_CHECK_VALUE(std::isfinite(r[i]), "pc_range[", i, "]: expected a finite number, got ", r[i]);
    }
    for (size_t axis = 0; axis < 3; ++axis) {
      const char name = "xyz"[axis];
      TORCH_CHECK_VALUE(r[axis] < r[axis + 3], "pc_range: expected ", name, "_min < ", name, "_max (axis ", axis,
                        "), got ", r[axis], " and ", r[axis + 3]);
    }
    p.pc_range = r;
  }
  TORCH_CHECK_VALUE(std::isfinite(image_height) && image_height > 0,
                    "image_height: expected a positive finite number, got ", image_height);
  TORCH_CHECK_VALUE(std::isfinite(image_width) && image_width > 0,
                    "image_width: expected a positive finite number, got ", image_width);
  TORCH_CHECK_VALUE(std::isfinite(eps) && eps > 0, "eps: expected a positive finite number, got ", eps);
  p.image_height = image_height;
  p.image_width = image_width;
  p.eps = eps;
  return p;
}

void check_grad_out(const at::Tensor& grad_out, const SamplingProblem& problem) {
  TORCH_CHECK_VALUE(grad_out.dim() == 3 && grad_out.size(0) == problem.B && grad_out.size(1) == problem.Q &&
                        grad_out.size(2) == problem.C,
                    "grad_out: expected shape (B, Q, C) = (", problem.B, ", ", problem.Q, ", ", problem.C,
                    "), got ", grad_out.sizes());
  check_like(grad_out, "grad_out", problem.feats[0], "feats");
}

std::tuple<at::Tensor, at::Tensor> feature_sampling_cpu(const at::TensorList feats,
                                                        const at::Tensor& reference_points,
                                                        const at::Tensor& lidar2img, double image_height,
                                                        double image_width, std::optional<at::ArrayRef<double>> pc_range,
                                                        const std::optional<at::Tensor>& weights, double eps) {
  const SamplingProblem problem =
      make_problem(feats, reference_points, lidar2img, image_height, image_width, pc_range, weights, eps);
  return sampling_forward(problem);
}

std::tuple<std::vector<at::Tensor>, at::Tensor, at::Tensor, at::Tensor> feature_sampling_backward_cpu(
    const at::Tensor& grad_out, const at::TensorList feats, const at::Tensor& reference_points,
    const at::Tensor& lidar2img, double image_height, double image_width, std::optional<at::ArrayRef<double>> pc_range,
    const std::optional<at::Tensor>& weights, double eps, std::array<bool, 4> output_mask) {
  const SamplingProblem problem =
      make_problem(feats, reference_points, lidar2img, image_height, image_width, pc_range, weights, eps);
  check_grad_out(grad_out, problem);
  GradientRequest request;
  request.feats = output_mask[0];
  request.reference_points = output_mask[1];
  request.lidar2img = output_mask[2];
  request.weights = output_mask[3] && problem.weights.has_value();
  SamplingGradients g = sampling_backward(problem, grad_out.contiguous(), request);
  // Gradients nobody asked for are returned as empty tensors (a custom op cannot return None).
  const auto none = [&](at::Tensor& t) { return t.defined() ? t : grad_out.new_empty({0}); };
  return {g.feats, none(g.reference_points), none(g.lidar2img), none(g.weights)};
}

// A gradient buffer must not share memory with another buffer (the levels' scatters run in parallel and would
// race, adding into each other) nor with any input: the kernel reads grad_out while it scatters, and the schema
// promises that the inputs are not written.
void check_disjoint(const at::Tensor& buffer, const std::string& name, const at::Tensor& other,
                    const std::string& other_name) {
  TORCH_CHECK_VALUE(at::get_overlap_status(buffer, other) == at::MemOverlapStatus::No, name,
                    ": expected a buffer that shares no memory with ", other_name);
}

void feature_sampling_accumulate_grad_cpu(at::TensorList grad_feats, const at::Tensor& grad_out,
                                          const at::TensorList feats, const at::Tensor& reference_points,
                                          const at::Tensor& lidar2img, double image_height, double image_width,
                                          std::optional<at::ArrayRef<double>> pc_range,
                                          const std::optional<at::Tensor>& weights, double eps) {
  const SamplingProblem problem =
      make_problem(feats, reference_points, lidar2img, image_height, image_width, pc_range, weights, eps);
  check_grad_out(grad_out, problem);
  TORCH_CHECK_VALUE(static_cast<int64_t>(grad_feats.size()) == problem.L, "grad_feats: expected ", problem.L,
                    " tensors (one per level), got ", grad_feats.size());
  std::vector<at::Tensor> into;
  for (int64_t l = 0; l < problem.L; ++l) {
    const at::Tensor& g = grad_feats[l];
    const at::Tensor& f = problem.feats[l];
    const std::string name = "grad_feats[" + std::to_string(l) + "]";
    check_like(g, name, f, "feats[" + std::to_string(l) + "]");
    TORCH_CHECK_VALUE(g.sizes() == f.sizes() && g.strides() == f.strides(), name, ": expected the shape ",
                      f.sizes(), " and strides ", f.strides(), " of feats[", l, "] (dense), got ", g.sizes(),
                      " and ", g.strides());
    for (int64_t k = 0; k < l; ++k) check_disjoint(g, name, grad_feats[k], "grad_feats[" + std::to_string(k) + "]");
    for (int64_t k = 0; k < problem.L; ++k) check_disjoint(g, name, feats[k], "feats[" + std::to_string(k) + "]");
    check_disjoint(g, name, grad_out, "grad_out");
    check_disjoint(g, name, reference_points, "reference_points");
    check_disjoint(g, name, lidar2img, "lidar2img");
    if (weights.has_value()) check_disjoint(g, name, *weights, "weights");
    into.push_back(g);
  }
  GradientRequest request;
  request.feats = true;
  sampling_backward(problem, grad_out.contiguous(), request, &into);
}

}  // namespace

TORCH_LIBRARY(detr3d_ops, m) {
  m.def(
      "feature_sampling(Tensor[] feats, Tensor reference_points, Tensor lidar2img, float image_height, "
      "float image_width, float[]? pc_range, Tensor? weights, float eps) -> (Tensor, Tensor)");
  m.def(
      "feature_sampling_backward(Tensor grad_out, Tensor[] feats, Tensor reference_points, Tensor lidar2img, "
      "float image_height, float image_width, float[]? pc_range, Tensor? weights, float eps, "
      "bool[4] output_mask) -> (Tensor[], Tensor, Tensor, Tensor)");
  // The feature gradient of one call added in place into buffers shared by several calls (SharedFeatures).
  m.def(
      "feature_sampling_accumulate_grad(Tensor(a!)[] grad_feats, Tensor grad_out, Tensor[] feats, "
      "Tensor reference_points, Tensor lidar2img, float image_height, float image_width, float[]? pc_range, "
      "Tensor? weights, float eps) -> ()");
}

TORCH_LIBRARY_IMPL(detr3d_ops, CPU, m) {
  m.impl("feature_sampling", &feature_sampling_cpu);
  m.impl("feature_sampling_backward", &feature_sampling_backward_cpu);
  m.impl("feature_sampling_accumulate_grad", &feature_sampling_accumulate_grad_cpu);
}

}  // namespace detr3d_ops
