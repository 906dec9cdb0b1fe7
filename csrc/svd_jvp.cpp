// Forward mode (JVP) of the SVD: DESIGN.md D4 = D1 + D2 + D3, with the full_matrices columns
// of D6. Per matrix as svd_backward.cpp: fused loops up to 8 x 8, ?gemm products above.
#include "common.h"
#include "dense.h"
#include "ops.h"
#include "small.h"

namespace svdjac {

using at::Tensor;

std::tuple<Tensor, Tensor, Tensor> svd_jvp(const Tensor& dA, const Tensor& U, const Tensor& S,
                                           const Tensor& Vh, bool full_matrices,
                                           std::optional<double> tol) {
  int64_t M, N, K;
  std::tie(M, N, K) = check_factors(U, S, Vh, full_matrices, "svd_jvp");
  check_tol(tol, "svd_jvp");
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
  if (K > 0) {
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
  }
  return {dU.view(U.sizes()), dS.view(S.sizes()), dVh.view(Vh.sizes())};
}

}  // namespace svdjac
