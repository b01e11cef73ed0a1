// The fused DETR3D multi-view feature-sampling operator: the contract between the op's entry points
// (feature_sampling_op.cpp: schema, argument checks) and its CPU kernels (feature_sampling_kernel.cpp).
#pragma once

#include <ATen/core/Tensor.h>

#include <array>
#include <optional>
#include <tuple>
#include <vector>

namespace detr3d_ops {

// A checked problem: every tensor is on the CPU with one floating dtype, shapes agree, and every feature
// level is non-overlapping and dense (the entry point makes other layouts contiguous).
struct SamplingProblem {
  std::vector<at::Tensor> feats;         // L x (B, N, C, H_l, W_l), any dense strides
  at::Tensor reference_points;           // (B, Q, P, 3) or, P = 1, (B, Q, 3); contiguous
  at::Tensor lidar2img;                  // (B, N, 4, 4), contiguous
  std::optional<at::Tensor> weights;     // (B, Q, N, P, L, G) or, G = 1, (B, Q, N, P, L); contiguous; none = masked average
  std::optional<std::array<double, 6>> pc_range;  // denormalise points when given
  double image_height = 0, image_width = 0, eps = 0;
  int64_t B = 0, N = 0, C = 0, Q = 0, P = 0, L = 0, G = 1;
};

// Which gradients the backward must produce, in the order of the backward op's outputs.
struct GradientRequest {
  bool feats = false, reference_points = false, lidar2img = false, weights = false;
};

struct SamplingGradients {
  std::vector<at::Tensor> feats;  // empty when not requested
  at::Tensor reference_points, lidar2img, weights;  // undefined when not requested
};

// out (B, Q, C) and mask (B, Q, N, P) bool.
std::tuple<at::Tensor, at::Tensor> sampling_forward(const SamplingProblem& problem);

// With `accumulate_into` (L tensors shaped and strided like the feats), feature gradients are added into
// those buffers in place instead of being returned in fresh ones.
SamplingGradients sampling_backward(const SamplingProblem& problem, const at::Tensor& grad_out,
                                    const GradientRequest& request,
                                    const std::vector<at::Tensor>* accumulate_into = nullptr);

}  // namespace detr3d_ops
