// Reverse mode (VJP) of the SVD: DESIGN.md D5, with the full_matrices columns of D6. Per
// matrix: the fused loops of small_grad.cpp up to 8 x 8, BLAS above (dense_grad.cpp); the
// batched ATen code here only where torch exports no ?gemm (or SVDJAC_DENSE=0).
#include "common.h"
#include "dense.h"
#include "ops.h"
#include "small.h"

namespace svdjac {
namespace {

using at::Tensor;

// gA for one chunk. All tensors have a leading batch dim b.
Tensor backward_chunk(const std::optional<Tensor>& gU, const std::optional<Tensor>& gS,
                      const std::optional<Tensor>& gVh, const Tensor& U, const Tensor& S,
                      const Tensor& Vh, int64_t M, int64_t N, int64_t K,
                      std::optional<double> tol) {
  const Tensor Uk = U.narrow(-1, 0, K);          // (b, M, K)
  const Tensor Vk = Vh.narrow(-2, 0, K).mT();    // (b, N, K)
  const Coupling c = coupling(S, tol);
  const Tensor sinv_cols = c.Sinv.unsqueeze(-2);  // scales column k by 1/s_k

  // gP = diag(gS) + 1/2 (J_U - J_U^T) o (E + F) + 1/2 (J_V - J_V^T) o (E - F)   (D5)
  Tensor gP = gS ? at::diag_embed(*gS) : at::zeros({S.size(0), K, K}, S.options());
  Tensor left;   // (b, M, K): the part of gA that multiplies V^T from the left
  Tensor right;  // (b, N, K): the part of gA^T that multiplies U^T from the left
  if (gU) {
    const Tensor gUk = gU->narrow(-1, 0, K);
    const Tensor JU = at::matmul(Uk.mT(), gUk);
    gP = gP + 0.5 * (JU - JU.mT()) * (c.E + c.F);
    if (M > K) {
      // (I - U U^T) gU S+  (D3), minus U_perp gU_perp^T U S+ under full_matrices (D6)
      Tensor t = gUk - at::matmul(Uk, JU);
      if (gU->size(-1) > K) {
        const Tensor Up = U.narrow(-1, K, M - K), gUp = gU->narrow(-1, K, M - K);
        t = t - at::matmul(Up, at::matmul(gUp.mT(), Uk));
      }
      left = t * sinv_cols;
    }
  }
  if (gVh) {
    const Tensor gVk = gVh->narrow(-2, 0, K).mT();
    const Tensor JV = at::matmul(Vk.mT(), gVk);
    gP = gP + 0.5 * (JV - JV.mT()) * (c.E - c.F);
    if (N > K) {
      // (I - V V^T) gV S+  (D3), minus V_perp gV_perp^T V S+ under full_matrices (D6)
      Tensor t = gVk - at::matmul(Vk, JV);
      if (gVh->size(-2) > K) {
        const Tensor Vp = Vh.narrow(-2, K, N - K).mT(), gVp = gVh->narrow(-2, K, N - K).mT();
        t = t - at::matmul(Vp, at::matmul(gVp.mT(), Vk));
      }
      right = t * sinv_cols;
    }
  }
  // gA = U gP V^T + left V^T + U right^T
  Tensor gA = at::matmul(left.defined() ? at::matmul(Uk, gP) + left : at::matmul(Uk, gP), Vk.mT());
  if (right.defined()) gA = gA + at::matmul(Uk, right.mT());
  return gA;
}

}  // namespace

Tensor svd_backward(const std::optional<Tensor>& gU, const std::optional<Tensor>& gS,
                    const std::optional<Tensor>& gVh, const Tensor& U, const Tensor& S,
                    const Tensor& Vh, bool full_matrices, std::optional<double> tol) {
  int64_t M, N, K;
  std::tie(M, N, K) = check_factors(U, S, Vh, full_matrices, "svd_backward");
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
  if (small || dense_serves(M, N, U.scalar_type() == at::kDouble)) {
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
  for_each_chunk(b, 8 * M * N * K, [&](int64_t begin, int64_t end) {
    at::AutoDispatchBelowADInplaceOrView guard;
    const int64_t n = end - begin;
    auto part = [&](const std::optional<Tensor>& t) -> std::optional<Tensor> {
      if (!t) return std::nullopt;
      return t->narrow(0, begin, n);
    };
    gA.narrow(0, begin, n)
        .copy_(backward_chunk(part(gUf), part(gSf), part(gVhf), Uf.narrow(0, begin, n),
                              Sf.narrow(0, begin, n), Vhf.narrow(0, begin, n), M, N, K, tol));
  });
  return gA.view(shape);
}

}  // namespace svdjac
