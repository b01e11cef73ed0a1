// Overflow-checked int64 arithmetic on sizes. PyTorch bounds a tensor's sizes only through its numel and
// strides, and a dimension of size 0 lifts even that bound from the others (torch.empty(0, 2**62, 2**62) holds
// nothing), so a product or sum of declared sizes, or of sizes and index values, may pass int64: signed overflow
// is undefined behaviour, and a wrapped bound lets an out-of-bounds map through. Work estimates go through these, with the compiler's overflow
// builtins; bounds checks decide by division instead (flat_maps.h's map_fits).
#pragma once

#include <cstdint>
#include <limits>

namespace detr3d_ops {

// a * b, or INT64_MAX when it does not fit (a, b >= 0): for work estimates, where "huge" is all that matters.
inline int64_t saturating_mul(int64_t a, int64_t b) {
  int64_t product = 0;
  return __builtin_mul_overflow(a, b, &product) ? std::numeric_limits<int64_t>::max() : product;
}

template <typename... Rest>
inline int64_t saturating_mul(int64_t a, int64_t b, Rest... rest) {
  return saturating_mul(saturating_mul(a, b), rest...);
}

// a + b, or INT64_MAX when it does not fit (a, b >= 0).
inline int64_t saturating_add(int64_t a, int64_t b) {
  int64_t sum = 0;
  return __builtin_add_overflow(a, b, &sum) ? std::numeric_limits<int64_t>::max() : sum;
}

}  // namespace detr3d_ops
