// Forward mode (JVP) of the SVD: DESIGN.md D4 = D1 + D2 + D3, with the full_matrices columns
// of D6. Per matrix as svd_backward.cpp: fused loops, BLAS, or (without ?gemm) batched ATen.
#include "common.h"
#include "dense.h"
#include "ops.h"
#include "small.h"

namespace svdjac {
namespace {

using at::Tensor;

std::tuple<Tensor, Tensor, Tensor> jvp_chunk(const Tensor& dA, const Tensor& U, const Tensor& S,
                                             const Tensor& Vh, int64_t M, int64_t N, int64_t K,
                                             bool full_matrices, std::optional<double> tol) {
  const Tensor Uk = U.narrow(-1, 0, K);        // (b, M, K)
  const Tensor Vk = Vh.narrow(-2, 0, K).mT();  // (b, N, K)
  const Coupling c = coupling(S, tol);
  const Tensor sinv_cols = c.Sinv.unsqueeze(-2);

  const Tensor dAV = at::matmul(dA, Vk);                // (b, M, K)
  const Tensor dAtU = at::matmul(dA.mT(), Uk);          // (b, N, K)
  const Tensor P = at::matmul(Uk.mT(), dAV);            // P = U^T dA V
  const Tensor dS = P.diagonal(0, -2, -1).contiguous();  // D1
  // D2: x + y = (P + P^T) o E, x - y = (P - P^T) o F
  const Tensor sym = (P + P.mT()) * c.E, skew = (P - P.mT()) * c.F;
  Tensor dUk = at::matmul(Uk, 0.5 * (sym + skew));
  Tensor dVk = at::matmul(Vk, 0.5 * (sym - skew));
  // D3: the components outside span(U) / span(V)
  if (M > K) dUk = dUk + (dAV - at::matmul(Uk, P)) * sinv_cols;
  if (N > K) dVk = dVk + (dAtU - at::matmul(Vk, P.mT())) * sinv_cols;

  Tensor dU = dUk, dV = dVk;
  if (full_matrices && M > K) {
    // D6: dU_perp = -U S+ V^T dA^T U_perp = -U (S+ o (U_perp^T dA V)^T)
    const Tensor Up = U.narrow(-1, K, M - K);
    const Tensor dUp = -at::matmul(Uk, at::matmul(Up.mT(), dAV).mT() * c.Sinv.unsqueeze(-1));
    dU = at::cat({dUk, dUp}, -1);
  }
  if (full_matrices && N > K) {
    // D6: dV_perp = -V S+ U^T dA V_perp
    const Tensor Vp = Vh.narrow(-2, K, N - K).mT();
    const Tensor dVp = -at::matmul(Vk, at::matmul(Vp.mT(), dAtU).mT() * c.Sinv.unsqueeze(-1));
    dV = at::cat({dVk, dVp}, -1);
  }
  return {dU, dS, dV.mT()};
}

}  // namespace

std::tuple<Tensor, Tensor, Tensor> svd_jvp(const Tensor& dA, const Tensor& U, const Tensor& S,
                                           const Tensor& Vh, bool full_matrices,
                                           std::optional<double> tol) {
  int64_t M, N, K;
  std::tie(M, N, K) = check_factors(U, S, Vh, full_matrices, "svd_jvp");
  const std::vector<int64_t> shape = batch_shape(U, 2, {M, N});
  check_like(dA, U, "svd_jvp", "dA", shape);

  const Tensor dAf = flatten_batch(dA.detach(), 2), Uf = flatten_batch(U.detach(), 2),
               Sf = flatten_batch(S.detach(), 1), Vhf = flatten_batch(Vh.detach(), 2);
  const int64_t b = Uf.size(0);
  // Every path writes all of the tangents; K == 0 leaves nothing but empty or zero ones.
  auto make = [&](const Tensor& like) {
    return K > 0 ? at::empty(like.sizes(), U.options()) : at::zeros(like.sizes(), U.options());
  };
  Tensor dU = make(Uf), dS = make(Sf), dVh = make(Vhf);
  const bool small = use_small_path(M, N);
  if (K > 0 && (small || dense_serves(M, N, U.scalar_type() == at::kDouble))) {
    const int64_t ku = U.size(-1), kv = Vh.size(-2);
    const Tensor dAc = dAf.contiguous(), Uc = Uf.contiguous(), Sc = Sf.contiguous(),
                 Vhc = Vhf.contiguous();
    AT_DISPATCH_FLOATING_TYPES(U.scalar_type(), "svd_jvp", [&] {
      const scalar_t *da = dAc.const_data_ptr<scalar_t>(), *u = Uc.const_data_ptr<scalar_t>(),
                     *s = Sc.const_data_ptr<scalar_t>(), *vh = Vhc.const_data_ptr<scalar_t>();
      scalar_t *du = dU.data_ptr<scalar_t>(), *ds = dS.data_ptr<scalar_t>(),
               *dvh = dVh.data_ptr<scalar_t>();
      const double tol_value = tol.value_or(0.0);
      const double* tol_ptr = tol ? &tol_value : nullptr;
      for_each_chunk(b, 8 * M * N * K, [&](int64_t begin, int64_t end) {
        AlignedBuffer<scalar_t> scratch(small ? 0 : dense_jvp_scratch(M, N));
        for (int64_t m = begin; m < end; ++m) {
          if (small)
            small_jvp<scalar_t>(da + m * M * N, u + m * M * ku, s + m * K, vh + m * kv * N, M, N, ku, kv, tol_ptr,
                                du + m * M * ku, ds + m * K, dvh + m * kv * N);
          else
            dense_jvp<scalar_t>(da + m * M * N, u + m * M * ku, s + m * K, vh + m * kv * N, M, N, ku, kv, tol_ptr,
                                du + m * M * ku, ds + m * K, dvh + m * kv * N, scratch.data());
        }
      });
    });
  } else if (K > 0) {
    for_each_chunk(b, 8 * M * N * K, [&](int64_t begin, int64_t end) {
      at::AutoDispatchBelowADInplaceOrView guard;
      const int64_t n = end - begin;
      auto [u, s, vh] = jvp_chunk(dAf.narrow(0, begin, n), Uf.narrow(0, begin, n),
                                  Sf.narrow(0, begin, n), Vhf.narrow(0, begin, n), M, N, K,
                                  full_matrices, tol);
      dU.narrow(0, begin, n).copy_(u);
      dS.narrow(0, begin, n).copy_(s);
      dVh.narrow(0, begin, n).copy_(vh);
    });
  }
  return {dU.view(U.sizes()), dS.view(S.sizes()), dVh.view(Vh.sizes())};
}

}  // namespace svdjac
