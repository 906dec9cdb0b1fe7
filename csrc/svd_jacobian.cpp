// The full SVD Jacobian in O(N^4) (DESIGN.md D7, paper Eqs. 7-9), one fused pass per matrix.
//
// With C+ = E + F and C- = E - F (D2, indexed [m, k]) and rho_k = 1/s_k (D3; 0 where
// s_k <= tau, and 0 unless the side is rectangular):
//   X1[k,a,i] = sum_m U_am U_im (C+_mk/2 - rho_k) + delta_ai rho_k   (T1/2 + (I - UU^T) / s_k)
//   Y1[k,a,j] = sum_m U_am V_jm C-_mk / 2                            (T2/2)
//   X2[k,b,i] = sum_m V_bm U_im C-_mk / 2 = Y1[k,i,b]                (T3/2)
//   Y2[k,b,j] = sum_m V_bm V_jm (C+_mk/2 - rho_k) + delta_bj rho_k   (T4/2 + (I - VV^T) / s_k)
//   dU[a,k,i,j]  = X1[k,a,i] V_jk + U_ik Y1[k,a,j]
//   dVh[k,b,i,j] = X2[k,b,i] V_jk + U_ik Y2[k,b,j]
//   dS[k,i,j]    = U_ik V_jk                                          (D1)
// X1 and Y2 are symmetric in their last two indices (the loops skip most of the lower half)
// and X2 is Y1 transposed, so the tables cost about K^2 (M + N)^2 / 2 multiply-adds; the fill
// writes the O(K M N (M + N)) answer once.
// Every element is computed by the same instructions whatever the batch split, so results
// do not depend on the thread count.
#include <vector>

#include "common.h"
#include "ops.h"
#include "small.h"

namespace svdjac {
namespace {

using at::Tensor;


// acc[j] = sum_m coef[m] R[m, c + j] for j < B: B accumulators held in registers across m.
template <int B, typename scalar_t>
SVDJAC_INLINE void accumulate(scalar_t* __restrict__ o, const scalar_t* __restrict__ coef,
                              const scalar_t* __restrict__ R, int64_t cols, int64_t K) {
  scalar_t acc[B] = {};
  for (int64_t m = 0; m < K; ++m) {
    const scalar_t cm = coef[m];
    const scalar_t* __restrict__ row = R + m * cols;
    for (int j = 0; j < B; ++j) acc[j] += cm * row[j];
  }
  for (int j = 0; j < B; ++j) o[j] = acc[j];
}

// out[r, c] = sum_m L[r, m] (w[m] - rho) R[m, c] + delta_rc rho, with L[r, m] at
// L[r * l_row + m * l_col], R row-major (K, cols), w[m] at w[m * w_stride]; coef is scratch of
// K entries. If symmetric (L = R^T), columns below the diagonal are skipped (in steps of 8 for
// wide tables) and mirrored.
template <typename scalar_t>
SVDJAC_INLINE void table(scalar_t* __restrict__ out, int64_t rows, const scalar_t* __restrict__ L,
                      int64_t l_row, int64_t l_col, const scalar_t* __restrict__ R, int64_t cols,
                      const scalar_t* __restrict__ w, int64_t w_stride, int64_t K, scalar_t rho,
                      bool symmetric, scalar_t* __restrict__ coef) {
  for (int64_t r = 0; r < rows; ++r) {
    scalar_t* __restrict__ o = out + r * cols;
    if (cols < 8) {  // tiny (e.g. the unrolled 3 x 3 kernels): no scratch round trip
      for (int64_t c = symmetric ? r : 0; c < cols; ++c) {
        scalar_t acc = scalar_t(0);
        for (int64_t m = 0; m < K; ++m) acc += L[r * l_row + m * l_col] * (w[m * w_stride] - rho) * R[m * cols + c];
        o[c] = acc;
      }
    } else {
      for (int64_t m = 0; m < K; ++m) coef[m] = L[r * l_row + m * l_col] * (w[m * w_stride] - rho);
      int64_t c = symmetric ? r / 8 * 8 : 0;
      for (; c + 32 <= cols; c += 32) accumulate<32>(o + c, coef, R + c, cols, K);
      for (; c + 8 <= cols; c += 8) accumulate<8>(o + c, coef, R + c, cols, K);
      for (; c < cols; ++c) accumulate<1>(o + c, coef, R + c, cols, K);
    }
    if (rho != scalar_t(0)) o[r] += rho;
  }
  if (symmetric)
    for (int64_t r = 0; r < rows; ++r)
      for (int64_t c = 0; c < r; ++c) out[r * cols + c] = out[c * cols + r];
}

// o[i, j] = X[i * x_stride] V[j] + Ut[i] Y[j]: one M x N block of the answer.
template <typename scalar_t>
SVDJAC_INLINE void block(scalar_t* __restrict__ o, const scalar_t* __restrict__ X, int64_t x_stride,
                      const scalar_t* __restrict__ Y, const scalar_t* __restrict__ V,
                      const scalar_t* __restrict__ Ut, int64_t M, int64_t N) {
  for (int64_t i = 0; i < M; ++i, o += N) {
    const scalar_t xi = X[i * x_stride], ui = Ut[i];
    for (int64_t j = 0; j < N; ++j) o[j] = xi * V[j] + ui * Y[j];
  }
}

template <typename scalar_t>
struct Matrix {
  // Inputs of one matrix (row-major): U (M, K), S (K), Vh (K, N).
  const scalar_t* U;
  const scalar_t* S;
  const scalar_t* Vh;
  // Outputs: dU (M, K, M, N), dS (K, M, N), dVh (K, N, M, N).
  scalar_t* dU;
  scalar_t* dS;
  scalar_t* dVh;
};

// MC, NC: compile-time sizes (0: run-time), so that the 3 x 3 and 2 x 2 loops unroll.
template <typename scalar_t, int MC = 0, int NC = 0>
class JacobianKernel {
 public:
  JacobianKernel(int64_t M, int64_t N, int64_t K, std::optional<double> tol)
      : M_(MC ? MC : M), N_(NC ? NC : N), K_(MC && NC ? std::min(MC, NC) : K), tol_(tol) {}

  // Scratch for one matrix: Ut (K, M), C+/2 and C-/2 (K, K), rho_u, rho_v (K), the
  // tables X1 (K, M, M), Y1 (K, M, N), Y2 (K, N, N), and K coefficients for tables().
  int64_t scratch_size() const {
    return K_ * M_ + 2 * K_ * K_ + 2 * K_ + K_ * (M_ * M_ + M_ * N_ + N_ * N_) + K_;
  }
  int64_t k() const { return K_; }
  scalar_t* coef(scalar_t* scratch) const { return layout(scratch).coef; }

  // Ut and the coupling of D2 with the tolerance of D8.
  SVDJAC_INLINE void prepare(const Matrix<scalar_t>& x, scalar_t* scratch) const {
    const int64_t M = MC ? MC : M_, N = NC ? NC : N_, K = MC && NC ? std::min(MC, NC) : K_;
    Layout p = layout(scratch);
    for (int64_t i = 0; i < M; ++i)
      for (int64_t m = 0; m < K; ++m) p.Ut[m * M + i] = x.U[i * K + m];
    // E, F and S+ (D2, D3, D8), stored in place as C+/2, C-/2 and rho.
    const double tol_value = tol_.value_or(0.0);
    scalar_coupling(x.S, static_cast<int>(K), tol_ ? &tol_value : nullptr, p.cp, p.cm, p.rho_u);
    for (int64_t i = 0; i < K * K; ++i) {
      const scalar_t e = p.cp[i], f = p.cm[i];
      p.cp[i] = scalar_t(0.5) * (e + f);
      p.cm[i] = scalar_t(0.5) * (e - f);
    }
    for (int64_t k = 0; k < K; ++k) {
      const scalar_t sinv = p.rho_u[k];
      p.rho_u[k] = M > K ? sinv : scalar_t(0);
      p.rho_v[k] = N > K ? sinv : scalar_t(0);
    }
  }

  // The tables X1, Y1, Y2 for k in [k0, k1) (after prepare).
  // coef: scratch of K entries, one per concurrent caller.
  SVDJAC_INLINE void tables(const Matrix<scalar_t>& x, scalar_t* scratch, int64_t k0, int64_t k1,
                            scalar_t* coef) const {
    const int64_t M = MC ? MC : M_, N = NC ? NC : N_, K = MC && NC ? std::min(MC, NC) : K_;
    Layout p = layout(scratch);
    for (int64_t k = k0; k < k1; ++k) {
      // U_am is U[a * K + m]; V_bm is Vh[m * N + b].
      table(p.X1 + k * M * M, M, x.U, K, 1, p.Ut, M, p.cp + k, K, K, p.rho_u[k], true, coef);
      table(p.Y1 + k * M * N, M, x.U, K, 1, x.Vh, N, p.cm + k, K, K, scalar_t(0), false, coef);
      table(p.Y2 + k * N * N, N, x.Vh, 1, N, x.Vh, N, p.cp + k, K, K, p.rho_v[k], true, coef);
    }
  }

  // Fills output rows t in [t0, t1): t < M are rows a of dU, t >= M rows b = t - M of dVh;
  // t == M + N is dS.
  SVDJAC_INLINE void fill(const Matrix<scalar_t>& x, const scalar_t* scratch, int64_t t0, int64_t t1) const {
    const int64_t M = MC ? MC : M_, N = NC ? NC : N_, K = MC && NC ? std::min(MC, NC) : K_;
    Layout p = layout(const_cast<scalar_t*>(scratch));
    for (int64_t t = t0; t < t1; ++t) {
      if (t < M) {
        for (int64_t k = 0; k < K; ++k)
          block(x.dU + (t * K + k) * M * N, p.X1 + (k * M + t) * M, 1, p.Y1 + (k * M + t) * N,
                x.Vh + k * N, p.Ut + k * M, M, N);
      } else if (t < M + N) {
        const int64_t b = t - M;  // X2[k, b, i] = Y1[k, i, b]
        for (int64_t k = 0; k < K; ++k)
          block(x.dVh + (k * N + b) * M * N, p.Y1 + k * M * N + b, N, p.Y2 + (k * N + b) * N,
                x.Vh + k * N, p.Ut + k * M, M, N);
      } else {
        for (int64_t k = 0; k < K; ++k) {
          scalar_t* o = x.dS + k * M * N;
          for (int64_t i = 0; i < M; ++i)
            for (int64_t j = 0; j < N; ++j) o[i * N + j] = p.Ut[k * M + i] * x.Vh[k * N + j];
        }
      }
    }
  }

  int64_t rows() const { return M_ + N_ + 1; }

 private:
  struct Layout {
    scalar_t *Ut, *cp, *cm, *rho_u, *rho_v, *X1, *Y1, *Y2, *coef;
  };
  Layout layout(scalar_t* s) const {
    Layout p;
    p.Ut = s;
    p.cp = p.Ut + K_ * M_;
    p.cm = p.cp + K_ * K_;
    p.rho_u = p.cm + K_ * K_;
    p.rho_v = p.rho_u + K_;
    p.X1 = p.rho_v + K_;
    p.Y1 = p.X1 + K_ * M_ * M_;
    p.Y2 = p.Y1 + K_ * M_ * N_;
    p.coef = p.Y2 + K_ * N_ * N_;
    return p;
  }
  int64_t M_, N_, K_;
  std::optional<double> tol_;
};

// Drivers (SVDJAC_HOT clones each): whole matrices [m0, m1) of a batch; the tables of one
// matrix for k in [k0, k1); the output rows [t0, t1) of one matrix.
template <typename scalar_t, typename Kernel>
SVDJAC_HOT void jacobian_matrices(const Kernel& kernel, const scalar_t* U,
                                  const scalar_t* S, const scalar_t* Vh, scalar_t* dU,
                                  scalar_t* dS, scalar_t* dVh, int64_t M, int64_t N, int64_t K,
                                  int64_t m0, int64_t m1, scalar_t* scratch) {
  for (int64_t m = m0; m < m1; ++m) {
    const Matrix<scalar_t> x{U + m * M * K,         S + m * K,         Vh + m * K * N,
                             dU + m * M * K * M * N, dS + m * K * M * N, dVh + m * K * N * M * N};
    kernel.prepare(x, scratch);
    kernel.tables(x, scratch, 0, K, kernel.coef(scratch));
    kernel.fill(x, scratch, 0, kernel.rows());
  }
}

template <typename scalar_t, typename Kernel>
SVDJAC_HOT void jacobian_tables(const Kernel& kernel, const Matrix<scalar_t>& x,
                                scalar_t* scratch, int64_t k0, int64_t k1) {
  std::vector<scalar_t> coef(kernel.k());  // tasks share the scratch: one coefficient row each
  kernel.tables(x, scratch, k0, k1, coef.data());
}

template <typename scalar_t, typename Kernel>
SVDJAC_HOT void jacobian_fill(const Kernel& kernel, const Matrix<scalar_t>& x,
                              const scalar_t* scratch, int64_t t0, int64_t t1) {
  kernel.fill(x, scratch, t0, t1);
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
  const Tensor U = flatten_batch(U_in.detach(), 2).contiguous();
  const Tensor S = flatten_batch(S_in.detach(), 1).contiguous();
  const Tensor Vh = flatten_batch(Vh_in.detach(), 2).contiguous();
  const int64_t b = U.size(0);
  Tensor dU = at::empty({b, M, K, M, N}, U.options());
  Tensor dS = at::empty({b, K, M, N}, U.options());
  Tensor dVh = at::empty({b, K, N, M, N}, U.options());

  if (b > 0 && K > 0) {
    AT_DISPATCH_FLOATING_TYPES(U.scalar_type(), "svd_jacobian", [&] {
      const scalar_t *u = U.const_data_ptr<scalar_t>(), *sv = S.const_data_ptr<scalar_t>(),
                     *vh = Vh.const_data_ptr<scalar_t>();
      scalar_t *du = dU.data_ptr<scalar_t>(), *ds = dS.data_ptr<scalar_t>(),
               *dvh = dVh.data_ptr<scalar_t>();
      auto run = [&](const auto& kernel) {
        const int64_t work = K * M * N * (M + N + 1);  // outputs per matrix
        if (b > 1) {
          // Many matrices: one task per group of matrices, scratch allocated once per task.
          for_each_chunk(b, work, [&](int64_t begin, int64_t end) {
            std::vector<scalar_t> scratch(kernel.scratch_size());
            jacobian_matrices<scalar_t>(kernel, u, sv, vh, du, ds, dvh, M, N, K, begin, end,
                                        scratch.data());
          });
        } else {
          // One (large) matrix: the tables parallel over k, then the fill parallel over rows.
          std::vector<scalar_t> scratch(kernel.scratch_size());
          const Matrix<scalar_t> x{u, sv, vh, du, ds, dvh};
          kernel.prepare(x, scratch.data());
          at::parallel_for(0, K, 1, [&](int64_t k0, int64_t k1) {
            jacobian_tables<scalar_t>(kernel, x, scratch.data(), k0, k1);
          });
          at::parallel_for(0, kernel.rows(), 1, [&](int64_t t0, int64_t t1) {
            jacobian_fill<scalar_t>(kernel, x, scratch.data(), t0, t1);
          });
        }
      };
      if (M == 3 && N == 3) {
        run(JacobianKernel<scalar_t, 3, 3>(M, N, K, tol));
      } else if (M == 2 && N == 2) {
        run(JacobianKernel<scalar_t, 2, 2>(M, N, K, tol));
      } else {
        run(JacobianKernel<scalar_t>(M, N, K, tol));
      }
    });
  }
  return {dU.view(with({M, K, M, N})), dS.view(with({K, M, N})), dVh.view(with({K, N, M, N}))};
}

}  // namespace svdjac
