// Reverse mode (VJP) of the SVD: DESIGN.md D5, with the full_matrices columns of D6. Per
// matrix: the fused loops of small_grad.cpp up to 8 x 8, ?gemm products above (dense_grad.cpp).
#include "common.h"
#include "dense.h"
#include "ops.h"
#include "small.h"

namespace svdjac {

using at::Tensor;

Tensor svd_backward(const std::optional<Tensor>& gU, const std::optional<Tensor>& gS,
                    const std::optional<Tensor>& gVh, const Tensor& U, const Tensor& S,
                    const Tensor& Vh, bool full_matrices, std::optional<double> tol) {
  int64_t M, N, K;
  std::tie(M, N, K) = check_factors(U, S, Vh, full_matrices, "svd_backward");
  check_tol(tol, "svd_backward");
  if (gU) check_like(*gU, U, "svd_backward", "gU", U.sizes());
  if (gS) check_like(*gS, U, "svd_backward", "gS", S.sizes());
  if (gVh) check_like(*gVh, U, "svd_backward", "gVh", Vh.sizes());
  const std::vector<int64_t> shape = batch_shape(U, 2, {M, N});

  auto flat = [](const std::optional<Tensor>& t, int64_t core) -> std::optional<Tensor> {
    if (!t) return std::nullopt;
    return flatten_batch(t->detach(), core);
  };
  const auto gUf = flat(gU, 2), gSf = flat(gS, 1), gVhf = flat(gVh, 2);
  const Tensor Uf = flatten_batch(U.detach(), 2), Sf = flatten_batch(S.detach(), 1),
               Vhf = flatten_batch(Vh.detach(), 2);
  const int64_t b = Uf.size(0);
  if (K == 0 || !(gU || gS || gVh)) return at::zeros({b, M, N}, U.options()).view(shape);
  Tensor gA = at::empty({b, M, N}, U.options());  // every path writes all of it

  const bool small = use_small_path(M, N);
  const int64_t ku = U.size(-1), kv = Vh.size(-2);
  auto contiguous = [](const std::optional<Tensor>& t) -> Tensor {
    return t ? t->contiguous() : Tensor();
  };
  const Tensor gUc = contiguous(gUf), gSc = contiguous(gSf), gVhc = contiguous(gVhf);
  const Tensor Uc = Uf.contiguous(), Sc = Sf.contiguous(), Vhc = Vhf.contiguous();
  AT_DISPATCH_FLOATING_TYPES(U.scalar_type(), "svd_backward", [&] {
    auto ptr = [](const Tensor& t) { return t.defined() ? t.const_data_ptr<scalar_t>() : nullptr; };
    const scalar_t *gu = ptr(gUc), *gs = ptr(gSc), *gvh = ptr(gVhc);
    const scalar_t *u = ptr(Uc), *s = ptr(Sc), *vh = ptr(Vhc);
    scalar_t* ga = gA.data_ptr<scalar_t>();
    const double tol_value = tol.value_or(0.0);
    const double* tol_ptr = tol ? &tol_value : nullptr;
    for_each_chunk(b, 8 * M * N * K, [&](int64_t begin, int64_t end) {
      AlignedBuffer<scalar_t> scratch(small ? 0 : dense_backward_scratch(M, N));
      for (int64_t m = begin; m < end; ++m) {
        const scalar_t *gum = gu ? gu + m * M * ku : nullptr, *gsm = gs ? gs + m * K : nullptr,
                       *gvhm = gvh ? gvh + m * kv * N : nullptr;
        if (small)
          small_backward<scalar_t>(gum, gsm, gvhm, u + m * M * ku, s + m * K, vh + m * kv * N, M, N, ku, kv,
                                   tol_ptr, ga + m * M * N);
        else
          dense_backward<scalar_t>(gum, gsm, gvhm, u + m * M * ku, s + m * K, vh + m * kv * N, M, N, ku, kv,
                                   tol_ptr, ga + m * M * N, scratch.data());
      }
    });
  });
  return gA.view(shape);
}

}  // namespace svdjac
