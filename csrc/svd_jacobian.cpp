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
// X1 and Y2 are symmetric in their last two indices and X2 is Y1 transposed, so the tables
// cost K^2 (M + N)^2 / 2 multiply-adds; the fill writes the O(K M N (M + N)) answer once.
// Every element is computed by the same instructions whatever the batch split, so results
// do not depend on the thread count.
#include <limits>
#include <vector>

#include "common.h"
#include "ops.h"

namespace svdjac {
namespace {

using at::Tensor;

#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__)
// The two hot loops get an AVX2/FMA clone chosen at load time; the default clone runs anywhere.
#define SVDJAC_HOT __attribute__((target_clones("avx2,fma", "default")))
#else
#define SVDJAC_HOT
#endif

// out[r, c] = sum_m L[r, m] (w[m] - rho) R[m, c] + delta_rc rho, with L[r, m] at
// L[r * l_row + m * l_col], R row-major (K, cols), w[m] at w[m * w_stride]. If symmetric
// (L = R^T), only c >= r is computed and mirrored.
template <typename scalar_t>
SVDJAC_HOT void table(scalar_t* __restrict__ out, int64_t rows, const scalar_t* __restrict__ L,
                      int64_t l_row, int64_t l_col, const scalar_t* __restrict__ R, int64_t cols,
                      const scalar_t* __restrict__ w, int64_t w_stride, int64_t K, scalar_t rho,
                      bool symmetric) {
  for (int64_t r = 0; r < rows; ++r) {
    const int64_t c0 = symmetric ? r : 0;
    scalar_t* __restrict__ o = out + r * cols;
    for (int64_t c = c0; c < cols; ++c) o[c] = scalar_t(0);
    for (int64_t m = 0; m < K; ++m) {
      const scalar_t coef = L[r * l_row + m * l_col] * (w[m * w_stride] - rho);
      const scalar_t* __restrict__ row = R + m * cols;
      for (int64_t c = c0; c < cols; ++c) o[c] += coef * row[c];
    }
    if (rho != scalar_t(0)) o[r] += rho;
  }
  if (symmetric)
    for (int64_t r = 0; r < rows; ++r)
      for (int64_t c = 0; c < r; ++c) out[r * cols + c] = out[c * cols + r];
}

// o[i, j] = X[i * x_stride] V[j] + Ut[i] Y[j]: one M x N block of the answer.
template <typename scalar_t>
SVDJAC_HOT void block(scalar_t* __restrict__ o, const scalar_t* __restrict__ X, int64_t x_stride,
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

template <typename scalar_t>
class JacobianKernel {
 public:
  JacobianKernel(int64_t M, int64_t N, int64_t K, std::optional<double> tol)
      : M_(M), N_(N), K_(K), tol_(tol) {}

  // Scratch for one matrix: Ut (K, M), C+/2 and C-/2 (K, K), rho_u, rho_v (K), and the
  // tables X1 (K, M, M), Y1 (K, M, N), Y2 (K, N, N).
  int64_t scratch_size() const {
    return K_ * M_ + 2 * K_ * K_ + 2 * K_ + K_ * (M_ * M_ + M_ * N_ + N_ * N_);
  }

  // Ut and the coupling of D2 with the tolerance of D8.
  void prepare(const Matrix<scalar_t>& x, scalar_t* scratch) const {
    const int64_t M = M_, N = N_, K = K_;
    Layout p = layout(scratch);
    for (int64_t i = 0; i < M; ++i)
      for (int64_t m = 0; m < K; ++m) p.Ut[m * M + i] = x.U[i * K + m];
    const double eps = std::numeric_limits<scalar_t>::epsilon();
    const double tau = tol_.has_value() ? *tol_ : 8.0 * K * eps * static_cast<double>(x.S[0]);
    for (int64_t m = 0; m < K; ++m) {
      for (int64_t k = 0; k < K; ++k) {
        const scalar_t diff = x.S[k] - x.S[m], sum = x.S[k] + x.S[m];
        const scalar_t e = (m != k && std::abs(diff) > tau) ? scalar_t(1) / diff : scalar_t(0);
        const scalar_t f = (m != k && sum > tau) ? scalar_t(1) / sum : scalar_t(0);
        p.cp[m * K + k] = scalar_t(0.5) * (e + f);
        p.cm[m * K + k] = scalar_t(0.5) * (e - f);
      }
    }
    for (int64_t k = 0; k < K; ++k) {
      const scalar_t sinv = x.S[k] > tau ? scalar_t(1) / x.S[k] : scalar_t(0);
      p.rho_u[k] = M > K ? sinv : scalar_t(0);
      p.rho_v[k] = N > K ? sinv : scalar_t(0);
    }
  }

  // The tables X1, Y1, Y2 for k in [k0, k1) (after prepare).
  void tables(const Matrix<scalar_t>& x, scalar_t* scratch, int64_t k0, int64_t k1) const {
    const int64_t M = M_, N = N_, K = K_;
    Layout p = layout(scratch);
    for (int64_t k = k0; k < k1; ++k) {
      // U_am is U[a * K + m]; V_bm is Vh[m * N + b].
      table(p.X1 + k * M * M, M, x.U, K, 1, p.Ut, M, p.cp + k, K, K, p.rho_u[k], true);
      table(p.Y1 + k * M * N, M, x.U, K, 1, x.Vh, N, p.cm + k, K, K, scalar_t(0), false);
      table(p.Y2 + k * N * N, N, x.Vh, 1, N, x.Vh, N, p.cp + k, K, K, p.rho_v[k], true);
    }
  }

  // Fills output rows t in [t0, t1): t < M are rows a of dU, t >= M rows b = t - M of dVh;
  // t == M + N is dS.
  void fill(const Matrix<scalar_t>& x, const scalar_t* scratch, int64_t t0, int64_t t1) const {
    const int64_t M = M_, N = N_, K = K_;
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
    scalar_t *Ut, *cp, *cm, *rho_u, *rho_v, *X1, *Y1, *Y2;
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
    return p;
  }
  int64_t M_, N_, K_;
  std::optional<double> tol_;
};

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
      const JacobianKernel<scalar_t> kernel(M, N, K, tol);
      auto matrix = [&](int64_t m) {
        return Matrix<scalar_t>{U.const_data_ptr<scalar_t>() + m * M * K,
                                S.const_data_ptr<scalar_t>() + m * K,
                                Vh.const_data_ptr<scalar_t>() + m * K * N,
                                dU.data_ptr<scalar_t>() + m * M * K * M * N,
                                dS.data_ptr<scalar_t>() + m * K * M * N,
                                dVh.data_ptr<scalar_t>() + m * K * N * M * N};
      };
      const int64_t work = K * M * N * (M + N + 1);  // outputs per matrix
      if (b > 1) {
        // Many matrices: one task per group of matrices, scratch allocated once per task.
        for_each_chunk(b, work, [&](int64_t begin, int64_t end) {
          std::vector<scalar_t> scratch(kernel.scratch_size());
          for (int64_t m = begin; m < end; ++m) {
            const auto x = matrix(m);
            kernel.prepare(x, scratch.data());
            kernel.tables(x, scratch.data(), 0, K);
            kernel.fill(x, scratch.data(), 0, kernel.rows());
          }
        });
      } else {
        // One (large) matrix: tables parallel over k, then the fill parallel over rows.
        std::vector<scalar_t> scratch(kernel.scratch_size());
        const auto x = matrix(0);
        kernel.prepare(x, scratch.data());
        at::parallel_for(0, K, 1, [&](int64_t k0, int64_t k1) {
          kernel.tables(x, scratch.data(), k0, k1);
        });
        at::parallel_for(0, kernel.rows(), 1, [&](int64_t t0, int64_t t1) {
          kernel.fill(x, scratch.data(), t0, t1);
        });
      }
    });
  }
  return {dU.view(with({M, K, M, N})), dS.view(with({K, M, N})), dVh.view(with({K, N, M, N}))};
}

}  // namespace svdjac
