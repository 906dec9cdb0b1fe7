#include "common.h"

#include <cmath>
#include <sstream>

namespace svdjac {

void check_matrix(const at::Tensor& t, const char* op, const char* name) {
  TORCH_CHECK(t.device().is_cpu(), op, "(): argument '", name,
              "' must be a CPU tensor, got device ", t.device());
  TORCH_CHECK_NOT_IMPLEMENTED(!t.is_complex(), op, "(): argument '", name,
                              "' is complex; complex inputs are not supported yet");
  TORCH_CHECK_TYPE(t.scalar_type() == at::kFloat || t.scalar_type() == at::kDouble,
                   op, "(): argument '", name, "' must be float32 or float64, got ",
                   t.scalar_type());
  TORCH_CHECK_VALUE(t.dim() >= 2, op, "(): argument '", name,
                    "' must have at least 2 dimensions (..., M, N), got ", t.dim());
}

void check_tol(std::optional<double> tol, const char* op) {
  TORCH_CHECK_VALUE(!tol || (std::isfinite(*tol) && *tol >= 0), op,
                    "(): argument 'tol' must be None or a finite number >= 0, got ", tol ? *tol : 0.0);
}

void check_like(const at::Tensor& t, const at::Tensor& ref, const char* op,
                const char* name, at::IntArrayRef expected_shape) {
  TORCH_CHECK(t.device().is_cpu(), op, "(): argument '", name, "' must be a CPU tensor");
  TORCH_CHECK_TYPE(t.scalar_type() == ref.scalar_type(), op, "(): argument '", name,
                   "' must have dtype ", ref.scalar_type(), ", got ", t.scalar_type());
  TORCH_CHECK_VALUE(t.sizes() == expected_shape, op, "(): argument '", name,
                    "' must have shape ", expected_shape, ", got ", t.sizes());
}

std::string batch_index_string(int64_t flat, at::IntArrayRef batch) {
  std::vector<int64_t> idx(batch.size());
  for (int64_t d = static_cast<int64_t>(batch.size()) - 1; d >= 0; --d) {
    idx[d] = flat % batch[d];
    flat /= batch[d];
  }
  std::ostringstream out;
  out << "(";
  for (size_t d = 0; d < idx.size(); ++d) out << (d ? ", " : "") << idx[d];
  out << (idx.size() == 1 ? ",)" : ")");
  return out.str();
}

std::vector<int64_t> batch_shape(const at::Tensor& t, int64_t core, std::initializer_list<int64_t> dims) {
  std::vector<int64_t> shape(t.sizes().begin(), t.sizes().end() - core);
  shape.insert(shape.end(), dims);
  return shape;
}

at::Tensor flatten_batch(const at::Tensor& t, int64_t core) {
  std::vector<int64_t> shape{-1};
  for (int64_t d = t.dim() - core; d < t.dim(); ++d) shape.push_back(t.size(d));
  // reshape(-1, ...) is ambiguous for an empty batch; compute it explicitly.
  int64_t b = 1;
  for (int64_t d = 0; d < t.dim() - core; ++d) b *= t.size(d);
  shape[0] = b;
  return t.reshape(shape);
}

}  // namespace svdjac
