// The full SVD Jacobian in O(N^4) (DESIGN.md D7, paper Eqs. 7-9).
//
// With C+ = E + F and C- = E - F (D2, indexed [m, k]):
//   T1[k,a,i] = sum_m U_am U_im C+_mk     T2[k,a,j] = sum_m U_am V_jm C-_mk
//   T3[k,b,i] = sum_m V_bm U_im C-_mk     T4[k,b,j] = sum_m V_bm V_jm C+_mk
//   dU[a,k,i,j]  = V_jk (T1/2 + [(I - UU^T)_ai / s_k]) + U_ik T2/2      (brackets: M > K, D3)
//   dVh[k,b,i,j] = V_jk T3/2 + U_ik (T4/2 + [(I - VV^T)_bj / s_k])      (brackets: N > K, D3)
//   dS[k,i,j]    = U_ik V_jk                                              (D1)
// The T's are K small GEMMs each (batched ATen matmuls); the fill of the O(M N K (M + N))
// output is one memory-bound pass, parallel over output rows.
#include "common.h"
#include "ops.h"

namespace svdjac {
namespace {

using at::Tensor;

// out{r, k}[i, j] = X[k, r, i] * P[k, j] + Q[i, k] * Y[k, r, j] for one matrix and rows
// r in [r0, r1), where block {r, k} (M x N) starts at (r * r_stride + k * k_stride) * M * N:
// (r_stride, k_stride) = (K, 1) lays out dU[r, k, i, j], (1, R) lays out dVh[k, r, i, j].
// Shapes: X (K, R, M), Y (K, R, N), P (K, N), Q (M, K).
template <typename scalar_t>
void fill_rows(scalar_t* out, const scalar_t* X, const scalar_t* Y, const scalar_t* P,
               const scalar_t* Q, int64_t R, int64_t K, int64_t M, int64_t N, int64_t r0,
               int64_t r1, int64_t r_stride, int64_t k_stride) {
  for (int64_t r = r0; r < r1; ++r) {
    for (int64_t k = 0; k < K; ++k) {
      const scalar_t* x = X + (k * R + r) * M;
      const scalar_t* y = Y + (k * R + r) * N;
      const scalar_t* p = P + k * N;
      scalar_t* o = out + (r * r_stride + k * k_stride) * M * N;
      for (int64_t i = 0; i < M; ++i, o += N) {
        const scalar_t xi = x[i], qi = Q[i * K + k];
        for (int64_t j = 0; j < N; ++j) o[j] = xi * p[j] + qi * y[j];
      }
    }
  }
}

}  // namespace

std::tuple<Tensor, Tensor, Tensor> svd_jacobian(const Tensor& U_in, const Tensor& S_in,
                                                const Tensor& Vh_in, std::optional<double> tol) {
  int64_t M, N, K;
  std::tie(M, N, K) = check_factors(U_in, S_in, Vh_in, false, "svd_jacobian");
  std::vector<int64_t> batch(U_in.sizes().begin(), U_in.sizes().end() - 2);
  auto with = [&](std::initializer_list<int64_t> core) {
    std::vector<int64_t> s = batch;
    s.insert(s.end(), core);
    return s;
  };
  const Tensor U = flatten_batch(U_in.detach(), 2).contiguous();       // (b, M, K)
  const Tensor S = flatten_batch(S_in.detach(), 1).contiguous();       // (b, K)
  const Tensor V = flatten_batch(Vh_in.detach(), 2).mT().contiguous();  // (b, N, K)
  const int64_t b = U.size(0);
  Tensor dU = at::empty({b, M, K, M, N}, U.options());
  Tensor dS = at::empty({b, K, M, N}, U.options());
  Tensor dVh = at::empty({b, K, N, M, N}, U.options());
  if (b == 0 || K == 0) return {dU.view(with({M, K, M, N})), dS.view(with({K, M, N})),
                                dVh.view(with({K, N, M, N}))};

  Tensor X1, Y1, X2, Y2, Ut, Vt;
  {
    at::AutoDispatchBelowADInplaceOrView guard;
    const Coupling c = coupling(S, tol);
    // Scale column m of U (or V) by C[m, k] for every k: (b, K, R, K) [k, r, m].
    const Tensor cp = (c.E + c.F).mT().unsqueeze(-2);  // (b, K, 1, K) [k, ., m]
    const Tensor cm = (c.E - c.F).mT().unsqueeze(-2);
    const Tensor Ub = U.unsqueeze(1), Vb = V.unsqueeze(1);  // (b, 1, R, K)
    const Tensor UtB = U.mT().unsqueeze(1), VtB = V.mT().unsqueeze(1);
    X1 = at::matmul(Ub * cp, UtB).mul_(0.5);  // T1/2 (b, K, M, M)
    Y1 = at::matmul(Ub * cm, VtB).mul_(0.5);  // T2/2 (b, K, M, N)
    X2 = at::matmul(Vb * cm, UtB).mul_(0.5);  // T3/2 (b, K, N, M)
    Y2 = at::matmul(Vb * cp, VtB).mul_(0.5);  // T4/2 (b, K, N, N)
    const Tensor sinv = c.Sinv.view({b, K, 1, 1});
    if (M > K) {  // + (I - U U^T)_ai / s_k
      const Tensor Pu = at::eye(M, U.options()) - at::matmul(U, U.mT());
      X1 = X1 + Pu.unsqueeze(1) * sinv;
    }
    if (N > K) {  // + (I - V V^T)_bj / s_k
      const Tensor Pv = at::eye(N, U.options()) - at::matmul(V, V.mT());
      Y2 = Y2 + Pv.unsqueeze(1) * sinv;
    }
    X1 = X1.contiguous();
    Y1 = Y1.contiguous();
    X2 = X2.contiguous();
    Y2 = Y2.contiguous();
    Vt = V.mT().contiguous();  // (b, K, N): P rows are V_jk over j
    // dS[k, i, j] = U_ik V_jk
    dS.copy_(U.mT().unsqueeze(-1) * Vt.unsqueeze(-2));
  }

  // One task per output row (a of dU, b of dV) of every matrix.
  AT_DISPATCH_FLOATING_TYPES(U.scalar_type(), "svd_jacobian", [&] {
    const scalar_t* u = U.data_ptr<scalar_t>();
    const scalar_t* vt = Vt.data_ptr<scalar_t>();
    const scalar_t* x1 = X1.data_ptr<scalar_t>();
    const scalar_t* y1 = Y1.data_ptr<scalar_t>();
    const scalar_t* x2 = X2.data_ptr<scalar_t>();
    const scalar_t* y2 = Y2.data_ptr<scalar_t>();
    scalar_t* du = dU.data_ptr<scalar_t>();
    scalar_t* dv = dVh.data_ptr<scalar_t>();
    const int64_t rows = M + N;  // per matrix: M rows of dU, then N rows of dV
    const int64_t row_work = K * M * N;
    const int64_t grain = std::max<int64_t>(1, (1 << 15) / std::max<int64_t>(1, row_work));
    at::parallel_for(0, b * rows, grain, [&](int64_t begin, int64_t end) {
      for (int64_t t = begin; t < end;) {
        const int64_t m = t / rows, r = t % rows;
        const int64_t stop = std::min(end - m * rows, rows);  // stay within matrix m
        const scalar_t* um = u + m * M * K;
        const scalar_t* vm = vt + m * K * N;
        if (r < M) {  // dU rows [r, min(stop, M))
          const int64_t r1 = std::min(stop, M);
          fill_rows(du + m * M * K * M * N, x1 + m * K * M * M, y1 + m * K * M * N, vm, um, M,
                    K, M, N, r, r1, K, 1);
          t = m * rows + r1;
        } else {  // dV rows [r - M, stop - M), stored as dVh[k, r', i, j]
          fill_rows(dv + m * K * N * M * N, x2 + m * K * N * M, y2 + m * K * N * N, vm, um, N,
                    K, M, N, r - M, stop - M, 1, N);
          t = m * rows + stop;
        }
      }
    });
  });
  return {dU.view(with({M, K, M, N})), dS.view(with({K, M, N})), dVh.view(with({K, N, M, N}))};
}

}  // namespace svdjac
