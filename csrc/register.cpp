// Operator registration (TORCH_LIBRARY) and the stub Python module _C whose
// import loads this library.
#include <Python.h>
#include <torch/csrc/autograd/autograd_not_implemented_fallback.h>
#include <torch/library.h>

#include "common.h"
#include "ops.h"
#include "small.h"

extern "C" {
// `import torch_svdjac._C` runs the static registrations below.
PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}
}

TORCH_LIBRARY(svdjac, m) {
  m.def("svd(Tensor A, bool full_matrices) -> (Tensor U, Tensor S, Tensor Vh)");
  m.def(
      "svd_backward(Tensor? gU, Tensor? gS, Tensor? gVh, Tensor U, Tensor S, Tensor Vh, "
      "bool full_matrices, float? tol) -> Tensor");
  m.def(
      "svd_jvp(Tensor dA, Tensor U, Tensor S, Tensor Vh, bool full_matrices, float? tol) "
      "-> (Tensor dU, Tensor dS, Tensor dVh)");
  // Which kernels serve small matrices: 0 auto (fused up to 8 x 8), 1 LAPACK and BLAS only.
  m.def("_set_path(int path) -> ()", [](int64_t path) { svdjac::set_path(path); });
  m.def("_get_path() -> int", []() { return svdjac::get_path(); });
  m.def("svd_jacobian(Tensor U, Tensor S, Tensor Vh, float? tol) -> (Tensor dU, Tensor dS, Tensor dVh)");
  // svd with the degeneracy tolerance of its derivative in the schema, so that its reverse mode
  // can be registered on the operator itself (torch_svdjac/autograd.py): what torch.compile runs.
  m.def("svd_differentiable(Tensor A, bool full_matrices, float? tol) -> (Tensor U, Tensor S, Tensor Vh)");
  m.def(
      "svd_with_jacobian(Tensor A, float? tol) "
      "-> (Tensor U, Tensor S, Tensor Vh, Tensor dU, Tensor dS, Tensor dVh)");
}

TORCH_LIBRARY_IMPL(svdjac, CPU, m) {
  m.impl("svd", &svdjac::svd);
  m.impl("svd_differentiable", [](const at::Tensor& A, bool full_matrices, std::optional<double> tol) {
    svdjac::check_tol(tol, "svd_differentiable");  // its backward takes it
    return svdjac::svd(A, full_matrices);
  });
  m.impl("svd_backward", &svdjac::svd_backward);
  m.impl("svd_jvp", &svdjac::svd_jvp);
  m.impl("svd_jacobian", &svdjac::svd_jacobian);
  m.impl("svd_with_jacobian", &svdjac::svd_with_jacobian);
}

// The operators have no derivatives of their own (torch_svdjac.svd and svd_jacobian carry them,
// and svd_differentiable's is registered from Python): backward through a direct call on a
// tensor that requires grad raises, instead of leaving the gradients None. The fallback is C++,
// so calls without grad cost nothing extra (a Python autograd kernel had added ~5 us per call).
TORCH_LIBRARY_IMPL(svdjac, Autograd, m) {
  for (const char* op : {"svd", "svd_backward", "svd_jvp", "svd_jacobian", "svd_with_jacobian"})
    m.impl(op, torch::autograd::autogradNotImplementedFallback());
}
