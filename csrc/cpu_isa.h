// Run-time choice of the instruction set (ISA) of the vectorised loops.
//
// A loop that benefits from wider vectors is compiled once per ISA with a target attribute (the build itself
// stays portable) and called through a pointer to the chosen variant. These are explicit variants, not GCC's
// target_clones, so that every variant is also built into, and can be selected in, the sanitizer build (see
// setup.py), and so that DETR3D_ISA can pick one for tests and benchmarks.
#pragma once

#include <string>
#include <vector>

namespace detr3d_ops {

enum class Isa : int { kDefault = 0, kAvx2 = 1, kAvx512f = 2 };  // the order of DETR3D_FOR_EACH_ISA

// The variant the kernels use, decided once per process: DETR3D_ISA=default|avx2|avx512f when set (and not
// empty), else the widest one this CPU supports (avx512f, then avx2, then default). An unknown or unsupported
// DETR3D_ISA raises ValueError naming it, at every call.
Isa active_isa();

// "default", "avx2" or "avx512f".
const char* isa_name(Isa isa);

// The variant DETR3D_ISA=name selects; ValueError naming it when it is unknown or this CPU does not support it.
Isa isa_from_name(const std::string& name);

// The variants this CPU and OS can run, narrowest first (always starts with kDefault).
std::vector<Isa> supported_isas();

}  // namespace detr3d_ops

// DETR3D_FOR_EACH_ISA(X) expands X(namespace, target attribute) once per variant, in the order of enum Isa.
#if defined(__x86_64__) && defined(__GNUC__)
#define DETR3D_FOR_EACH_ISA(X)                        \
  X(isa_default, )                                    \
  X(isa_avx2, __attribute__((target("avx2"))))       \
  X(isa_avx512f, __attribute__((target("avx512f"))))
#else  // other architectures: three copies of the portable code, of which only the default one is selected
#define DETR3D_FOR_EACH_ISA(X) X(isa_default, ) X(isa_avx2, ) X(isa_avx512f, )
#endif
