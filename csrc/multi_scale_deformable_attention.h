// Multi-scale deformable attention (Deformable DETR, eq. 3): the contract between the op's entry points
// (multi_scale_deformable_attention_op.cpp: schema, argument checks) and its CPU kernels
// (multi_scale_deformable_attention_kernel.cpp).
#pragma once

#include <ATen/core/Tensor.h>

#include <vector>

#include "flat_maps.h"

namespace detr3d_ops {

// A checked problem: every tensor is on the CPU, contiguous, with one floating dtype; shapes agree, and every
// level lies inside value's dim 1 (levels may overlap).
struct MsdaProblem {
  at::Tensor value;      // (B, K, M, D): K keys, M heads of D channels
  at::Tensor locations;  // sampling_locations (B, Q, M, L, P, 2), (x, y) in [0, 1] of the level
  at::Tensor weights;    // attention_weights (B, Q, M, L, P)
  std::vector<FlatMap> levels;  // L: rows [start, start + H * W) of value's dim 1
  int64_t B = 0, K = 0, M = 0, D = 0, Q = 0, L = 0, P = 0;
};

// Which gradients the backward must produce, in the order of the backward op's outputs.
struct MsdaRequest {
  bool value = false, locations = false, weights = false;
};

struct MsdaGradients {
  at::Tensor value, locations, weights;  // undefined when not requested
};

// out (B, Q, M * D).
at::Tensor msda_forward(const MsdaProblem& problem);

MsdaGradients msda_backward(const MsdaProblem& problem, const at::Tensor& grad_out, const MsdaRequest& request);

}  // namespace detr3d_ops
