// The module `import detr3d_ops._C` loads (loading it registers the ops): functions reporting the ISA variants of
// the vectorised loops (cpu_isa.h), and the entry of a plain call of detr3d_ops.feature_sampling.
//
// A plain call (a list of CPU tensors, CPU tensors, plain numbers; nothing to differentiate, no autocast, no
// mode, transform or tracer active) goes from Python straight to the op below autograd here, in one C call. In a
// model the caches are cold at every call, and cold this path costs ~0.16 ms against ~0.4 ms for the same call
// through Python and torch.ops (docs/experiments.md, "fourth pass"). Anything else returns None: the Python
// wrapper then takes its general path, whose checks give the error messages. Tensor errors of a plain call come
// from the op's own checks, which are the same on every path.
#include <ATen/PythonTorchFunctionTLS.h>
#include <ATen/core/dispatch/Dispatcher.h>
#include <c10/core/GradMode.h>
#include <c10/core/impl/LocalDispatchKeySet.h>
#include <torch/csrc/Exceptions.h>
#include <torch/csrc/autograd/python_variable.h>

#include <array>
#include <cmath>
#include <optional>
#include <tuple>
#include <vector>

#include "cpu_isa.h"

namespace {

PyObject* cpu_isa(PyObject*, PyObject*) {
  try {
    return PyUnicode_FromString(detr3d_ops::isa_name(detr3d_ops::active_isa()));
  } catch (const c10::Error& e) {  // an invalid DETR3D_ISA
    PyErr_SetString(PyExc_ValueError, e.what_without_backtrace());
    return nullptr;
  }
}

PyObject* resolve_isa(PyObject*, PyObject* name) {
  const char* text = PyUnicode_AsUTF8(name);
  if (text == nullptr) return nullptr;
  try {
    return PyUnicode_FromString(detr3d_ops::isa_name(detr3d_ops::isa_from_name(text)));
  } catch (const c10::Error& e) {
    PyErr_SetString(PyExc_ValueError, e.what_without_backtrace());
    return nullptr;
  }
}

PyObject* supported_isas(PyObject*, PyObject*) {
  PyObject* names = PyList_New(0);
  if (names == nullptr) return nullptr;
  for (const detr3d_ops::Isa isa : detr3d_ops::supported_isas()) {
    PyObject* name = PyUnicode_FromString(detr3d_ops::isa_name(isa));
    const bool ok = name != nullptr && PyList_Append(names, name) == 0;
    Py_XDECREF(name);
    if (!ok) {
      Py_DECREF(names);
      return nullptr;
    }
  }
  return names;
}

// ---------------------------------------------------------------------------------------------------------------
// The plain call of feature_sampling.
// ---------------------------------------------------------------------------------------------------------------

// The op's scalar arguments, as detr3d_ops._validation.check_scalars makes them from the public ones.
struct Scalars {
  double image_height, image_width, eps;
  std::optional<std::array<double, 6>> pc_range;
};

// An exact float, or an exact int that converts to a double (bool is not a plain number), as Python's float().
bool plain_number(PyObject* value, double& out) {
  if (PyFloat_CheckExact(value)) {
    out = PyFloat_AS_DOUBLE(value);
    return true;
  }
  if (PyLong_CheckExact(value)) {
    out = PyLong_AsDouble(value);
    if (out == -1.0 && PyErr_Occurred()) {
      PyErr_Clear();
      return false;
    }
    return true;
  }
  return false;
}

bool positive_finite(PyObject* value, double& out) { return plain_number(value, out) && std::isfinite(out) && out > 0; }

bool exact_sequence(PyObject* value, Py_ssize_t size) {
  return (PyList_CheckExact(value) || PyTuple_CheckExact(value)) && PySequence_Fast_GET_SIZE(value) == size;
}

// The scalars when check_scalars accepts them as plain numbers, else nothing (a subset of what it accepts, with
// the same values: tests/ops/test_plain_call.py compares the two).
std::optional<Scalars> plain_scalars(PyObject* image_size, PyObject* pc_range, PyObject* eps) {
  Scalars s;
  if (!exact_sequence(image_size, 2) || !positive_finite(PySequence_Fast_GET_ITEM(image_size, 0), s.image_height) ||
      !positive_finite(PySequence_Fast_GET_ITEM(image_size, 1), s.image_width) || !positive_finite(eps, s.eps)) {
    return std::nullopt;
  }
  if (pc_range != Py_None) {
    if (!exact_sequence(pc_range, 6)) return std::nullopt;
    std::array<double, 6> v;
    for (Py_ssize_t i = 0; i < 6; ++i) {
      if (!plain_number(PySequence_Fast_GET_ITEM(pc_range, i), v[i]) || !std::isfinite(v[i])) return std::nullopt;
    }
    for (int axis = 0; axis < 3; ++axis) {
      if (!(v[axis] < v[axis + 3])) return std::nullopt;
    }
    s.pc_range = v;
  }
  return s;
}

// A tensor of the exact class torch.Tensor on the CPU, unpacked into `out`.
bool plain_cpu_tensor(PyObject* value, const at::Tensor*& out) {
  if (!THPVariable_CheckExact(value)) return false;
  out = &THPVariable_Unpack(value);
  return out->is_cpu();
}

// Eager dispatch as plain as it gets: no key included beyond the defaults (Python modes, functorch transforms and
// the JIT tracer include theirs), CPU autocast off, no torch function mode.
bool plain_dispatch_state() {
  return (c10::impl::tls_local_dispatch_key_set().included_ - c10::default_included_set).empty() &&
         c10::impl::tls_is_dispatch_key_excluded(c10::DispatchKey::AutocastCPU) &&
         at::impl::PythonTorchFunctionTLS::stack_len() == 0;
}

using FeatureSampling = std::tuple<at::Tensor, at::Tensor>(at::TensorList, const at::Tensor&, const at::Tensor&,
                                                           double, double, std::optional<at::ArrayRef<double>>,
                                                           const std::optional<at::Tensor>&, double);

// sample_plain(feats, reference_points, lidar2img, image_size, pc_range, weights, eps): (out, mask) of the op
// for a plain call, else None.
PyObject* sample_plain(PyObject*, PyObject* const* args, Py_ssize_t nargs) {
  HANDLE_TH_ERRORS
  if (nargs != 7) {
    PyErr_Format(PyExc_TypeError, "sample_plain: expected 7 arguments, got %zd", nargs);
    return nullptr;
  }
  PyObject* const feats = args[0];
  if (!(PyList_CheckExact(feats) || PyTuple_CheckExact(feats)) || PySequence_Fast_GET_SIZE(feats) == 0 ||
      !plain_dispatch_state()) {
    Py_RETURN_NONE;
  }
  const std::optional<Scalars> scalars = plain_scalars(args[3], args[4], args[6]);
  if (!scalars) Py_RETURN_NONE;
  const Py_ssize_t num_levels = PySequence_Fast_GET_SIZE(feats);
  std::vector<at::Tensor> levels;
  levels.reserve(num_levels);
  const at::Tensor* t = nullptr;
  for (Py_ssize_t l = 0; l < num_levels; ++l) {
    if (!plain_cpu_tensor(PySequence_Fast_GET_ITEM(feats, l), t)) Py_RETURN_NONE;
    levels.push_back(*t);
  }
  const at::Tensor *points = nullptr, *lidar2img = nullptr;
  if (!plain_cpu_tensor(args[1], points) || !plain_cpu_tensor(args[2], lidar2img)) Py_RETURN_NONE;
  std::optional<at::Tensor> weights;
  if (args[5] != Py_None) {
    if (!plain_cpu_tensor(args[5], t)) Py_RETURN_NONE;
    weights = *t;
  }
  // A call autograd must record goes through torch.library's autograd kernel: one with an input that requires
  // grad (in grad mode), or with a dual tensor of forward-mode AD (in any mode), which that kernel refuses.
  const bool grad_mode = at::GradMode::is_enabled();
  const auto differentiable = [grad_mode](const at::Tensor& x) {
    return (grad_mode && x.requires_grad()) || x._fw_grad(/*level=*/0).defined();
  };
  bool any_differentiable = differentiable(*points) || differentiable(*lidar2img) || (weights && differentiable(*weights));
  for (const at::Tensor& f : levels) any_differentiable = any_differentiable || differentiable(f);
  if (any_differentiable) Py_RETURN_NONE;
  static const auto op =
      c10::Dispatcher::singleton().findSchemaOrThrow("detr3d_ops::feature_sampling", "").typed<FeatureSampling>();
  std::tuple<at::Tensor, at::Tensor> result;
  {
    pybind11::gil_scoped_release no_gil;
    at::AutoDispatchBelowAutograd below_autograd;
    result = op.call(levels, *points, *lidar2img, scalars->image_height, scalars->image_width,
                     scalars->pc_range ? std::optional<at::ArrayRef<double>>(*scalars->pc_range) : std::nullopt,
                     weights, scalars->eps);
  }
  PyObject* out = THPVariable_Wrap(std::move(std::get<0>(result)));
  PyObject* mask = out == nullptr ? nullptr : THPVariable_Wrap(std::move(std::get<1>(result)));
  PyObject* pair = mask == nullptr ? nullptr : PyTuple_Pack(2, out, mask);
  Py_XDECREF(out);
  Py_XDECREF(mask);
  return pair;
  END_HANDLE_TH_ERRORS
}

// plain_scalars(image_size, pc_range, eps): (image_height, image_width, pc_range or None, eps) as sample_plain
// reads them, or None when it leaves them to Python (for the tests).
PyObject* plain_scalars_py(PyObject*, PyObject* const* args, Py_ssize_t nargs) {
  if (nargs != 3) {
    PyErr_Format(PyExc_TypeError, "plain_scalars: expected 3 arguments, got %zd", nargs);
    return nullptr;
  }
  const std::optional<Scalars> s = plain_scalars(args[0], args[1], args[2]);
  if (!s) Py_RETURN_NONE;
  if (!s->pc_range) return Py_BuildValue("(ddOd)", s->image_height, s->image_width, Py_None, s->eps);
  const auto& r = *s->pc_range;
  return Py_BuildValue("(dd(dddddd)d)", s->image_height, s->image_width, r[0], r[1], r[2], r[3], r[4], r[5], s->eps);
}

PyMethodDef module_methods[] = {
    {"cpu_isa", cpu_isa, METH_NOARGS,
     "The ISA variant the kernels run: DETR3D_ISA when set, else the widest this CPU supports."},
    {"resolve_isa", resolve_isa, METH_O, "The variant DETR3D_ISA=name selects (ValueError if invalid here)."},
    {"supported_isas", supported_isas, METH_NOARGS, "The ISA variants this CPU can run, narrowest first."},
    {"sample_plain", reinterpret_cast<PyCFunction>(reinterpret_cast<void (*)()>(sample_plain)), METH_FASTCALL,
     "feature_sampling's op called directly for a plain call (see python_module.cpp), else None."},
    {"plain_scalars", reinterpret_cast<PyCFunction>(reinterpret_cast<void (*)()>(plain_scalars_py)), METH_FASTCALL,
     "The scalars sample_plain takes as plain, else None."},
    {nullptr, nullptr, 0, nullptr}};

}  // namespace

extern "C" PyMODINIT_FUNC PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, module_methods};
  return PyModule_Create(&module_def);
}
