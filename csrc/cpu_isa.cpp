// Which ISA variant of the vectorised loops runs (cpu_isa.h): the CPU's features and the DETR3D_ISA override.
#include "cpu_isa.h"

#include <c10/util/Exception.h>

#include <array>
#include <cstdlib>
#include <string>

namespace detr3d_ops {
namespace {

constexpr std::array<const char*, 3> kNames = {"default", "avx2", "avx512f"};  // indexed by Isa

bool cpu_supports(Isa isa) {
#if defined(__x86_64__) && defined(__GNUC__)
  __builtin_cpu_init();  // libgcc's feature bits (also checks that the OS saves the AVX / AVX-512 state)
  switch (isa) {
    case Isa::kDefault:
      return true;
    case Isa::kAvx2:
      return __builtin_cpu_supports("avx2");
    case Isa::kAvx512f:
      return __builtin_cpu_supports("avx512f");
  }
  return false;
#else
  return isa == Isa::kDefault;
#endif
}

std::string names_of(const std::vector<Isa>& isas) {
  std::string out;
  for (const Isa isa : isas) out += (out.empty() ? "" : ", ") + std::string(isa_name(isa));
  return out;
}

struct Selection {
  Isa isa = Isa::kDefault;
  std::string error;  // non-empty: DETR3D_ISA is invalid
};

Selection select_isa() {
  Selection s;
  const char* requested = std::getenv("DETR3D_ISA");
  if (requested == nullptr || *requested == '\0') {
    s.isa = supported_isas().back();
    return s;
  }
  try {
    s.isa = isa_from_name(requested);
  } catch (const c10::Error& e) {
    s.error = e.what_without_backtrace();
  }
  return s;
}

}  // namespace

const char* isa_name(Isa isa) { return kNames[static_cast<size_t>(isa)]; }

Isa isa_from_name(const std::string& name) {
  const std::string supported = names_of(supported_isas());
  for (size_t i = 0; i < kNames.size(); ++i) {
    if (name != kNames[i]) continue;
    TORCH_CHECK_VALUE(cpu_supports(static_cast<Isa>(i)), "DETR3D_ISA=", name, ": this CPU does not support ", name,
                      " (supported: ", supported, ")");
    return static_cast<Isa>(i);
  }
  TORCH_CHECK_VALUE(false, "DETR3D_ISA=", name, ": expected one of default, avx2, avx512f (supported by this CPU: ",
                    supported, ")");
}

std::vector<Isa> supported_isas() {
  std::vector<Isa> out;
  for (const Isa isa : {Isa::kDefault, Isa::kAvx2, Isa::kAvx512f}) {
    if (cpu_supports(isa)) out.push_back(isa);
  }
  return out;
}

Isa active_isa() {
  static const Selection selection = select_isa();
  TORCH_CHECK_VALUE(selection.error.empty(), selection.error);
  return selection.isa;
}

}  // namespace detr3d_ops
