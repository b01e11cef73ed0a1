// Sparse4D's deformable aggregation: the contract between the op's entry points (deformable_aggregation_op.cpp:
// schema, argument checks) and its CPU kernels (deformable_aggregation_kernel.cpp).
#pragma once

#include <ATen/core/Tensor.h>

#include <array>
#include <vector>

#include "flat_maps.h"

namespace detr3d_ops {

// A checked problem: every tensor is on the CPU, contiguous, with one floating dtype; shapes agree, and every
// map lies inside mc_ms_feat's dim 1 (maps may overlap).
struct AggregationProblem {
  at::Tensor feats;      // mc_ms_feat (B, F, C)
  at::Tensor locations;  // sampling_location (B, A, P, N, 2), (x, y) in [0, 1] of the image
  at::Tensor weights;    // (B, A, P, N, L, G)
  std::vector<FlatMap> maps;  // N * L, camera-major: rows [start, start + H * W) of mc_ms_feat's dim 1
  int64_t B = 0, F = 0, C = 0, A = 0, P = 0, N = 0, L = 0, G = 1;
};

// Which gradients the backward must produce, in the order of the backward op's outputs.
struct AggregationRequest {
  bool feats = false, locations = false, weights = false;
};

struct AggregationGradients {
  at::Tensor feats, locations, weights;  // undefined when not requested
};

// out (B, A, C).
at::Tensor aggregation_forward(const AggregationProblem& problem);

AggregationGradients aggregation_backward(const AggregationProblem& problem, const at::Tensor& grad_out,
                                          const AggregationRequest& request);

}  // namespace detr3d_ops
