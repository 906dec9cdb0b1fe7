// One-sided (Hestenes) Jacobi SVD for small matrices, and the sign convention.
//
// The columns g_p, g_q of G = A V are rotated until every pair is orthogonal to working
// precision (|g_p . g_q| <= M eps |g_p| |g_q|); then s_k = |g_k|, u_k = g_k / s_k, and V is the
// product of the rotations. One-sided Jacobi never forms A^T A, so small singular values keep
// their relative accuracy, and the relative orthogonality test makes U orthogonal to ~eps even
// for tiny columns. A is scaled by a power of two so that its largest entry lies in [0.5, 1):
// no squared entry overflows, and scaling back is exact.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <limits>

#include <c10/util/Exception.h>

#include "small.h"

namespace svdjac {
namespace {

std::atomic<int64_t> g_path{0};

// Gram-Schmidt, twice: makes cols[c] (an M-vector) a unit vector orthogonal to the orthonormal
// cols[0..c). Returns its squared norm after the first projection (what of it lay outside their
// span); a zero one is left unnormalised.
template <typename T>
T orthonormalize(T cols[][kSmallMax], int c, int M) {
  T* x = cols[c];
  T first = T(0);
  for (int pass = 0; pass < 2; ++pass) {
    for (int j = 0; j < c; ++j) {
      T d = T(0);
      for (int i = 0; i < M; ++i) d += cols[j][i] * x[i];
      for (int i = 0; i < M; ++i) x[i] -= d * cols[j][i];
    }
    T n2 = T(0);
    for (int i = 0; i < M; ++i) n2 += x[i] * x[i];
    if (pass == 0) first = n2;
    if (!(n2 > T(0))) break;
    const T inv = T(1) / std::sqrt(n2);
    for (int i = 0; i < M; ++i) x[i] *= inv;
  }
  return first;
}

// Orthonormal completion: appends unit columns cols[have..want) orthogonal to cols[0..have)
// (each an M-vector), by orthonormalize() of the coordinate vector with the largest
// residual. Deterministic.
template <typename T>
void complete(T cols[][kSmallMax], int have, int want, int M) {
  for (int c = have; c < want; ++c) {
    int best = 0;
    T best_norm = T(-1);
    for (int e = 0; e < M; ++e) {
      T r2 = T(1);
      for (int j = 0; j < c; ++j) r2 -= cols[j][e] * cols[j][e];
      if (r2 > best_norm + T(16) * std::numeric_limits<T>::epsilon()) {
        best_norm = r2;
        best = e;
      }
    }
    for (int i = 0; i < M; ++i) cols[c][i] = i == best ? T(1) : T(0);
    orthonormalize(cols, c, M);
  }
}


constexpr int W = 8;  // matrices rotated together, one per SIMD lane

// Working set of W tall (M >= N) matrices, lane-minor so the loops over w vectorise.
template <typename T>
struct Lanes {
  T g[kSmallMax][kSmallMax][W];  // g[k][i][w]: column k of G of lane w
  T v[kSmallMax][kSmallMax][W];  // v[k][j][w]: column k of V of lane w
  int exponent[W];
};

// Loads up to W matrices (the rest of the lanes are zero) as G = A 2^-e, V = I. Entry (r, c)
// of the tall matrix of lane w is a[w * bs + r * rs + c * cs].
template <typename T>
bool load(Lanes<T>& x, const T* a, int64_t bs, int64_t rs, int64_t cs, int n, int M, int N) {
  bool finite = true;
  for (int w = 0; w < W; ++w) {
    T amax = T(0);
    for (int k = 0; k < N; ++k)
      for (int i = 0; i < M; ++i) {
        const T value = w < n ? a[w * bs + i * rs + k * cs] : T(0);
        finite = finite && std::isfinite(value);
        x.g[k][i][w] = value;
        amax = std::max(amax, std::abs(value));
      }
    int e = 0;
    if (amax > T(0)) {
      std::frexp(amax, &e);  // largest entry -> [0.5, 1): no squared entry overflows
      const bool direct = std::abs(e) < std::numeric_limits<T>::max_exponent - 2;
      const T scale = direct ? std::ldexp(T(1), -e) : T(1);
      for (int k = 0; k < N; ++k)
        for (int i = 0; i < M; ++i)
          x.g[k][i][w] = direct ? x.g[k][i][w] * scale : std::ldexp(x.g[k][i][w], -e);
    }
    x.exponent[w] = e;
    for (int k = 0; k < N; ++k)
      for (int j = 0; j < N; ++j) x.v[k][j][w] = j == k ? T(1) : T(0);
  }
  return finite;
}

// Cyclic one-sided Jacobi on all lanes until every pair of every lane is orthogonal to
// working precision. A lane that has converged gets identity rotations (c = 1, s = 0 exactly),
// so its result does not depend on the other lanes.
template <typename T>
SVDJAC_HOT void rotate_until_orthogonal(Lanes<T>& x, int M, int N) {
  // |g_p . g_q| <= M eps |g_p| |g_q| is the convergence test: the rounding error of the
  // computed dot product is itself ~sqrt(M) eps |g_p| |g_q|, so a plain eps bound can be
  // unreachable (columns of very different norms keep re-rotating and lose orthogonality).
  const T tol = T(M) * std::numeric_limits<T>::epsilon();
  for (int sweep = 0; sweep < 40; ++sweep) {
    int rotations = 0;
    for (int p = 0; p < N - 1; ++p) {
      for (int q = p + 1; q < N; ++q) {
        T c[W], s[W];
        for (int w = 0; w < W; ++w) {
          // Norms are recomputed, not updated through the rotations: an update
          // |g_q|^2 - t gamma cancels catastrophically when the column becomes tiny.
          T alpha = T(0), beta = T(0), gamma = T(0);
          for (int i = 0; i < M; ++i) {
            alpha += x.g[p][i][w] * x.g[p][i][w];
            beta += x.g[q][i][w] * x.g[q][i][w];
            gamma += x.g[p][i][w] * x.g[q][i][w];
          }
          const bool rotate = gamma * gamma > tol * tol * alpha * beta;
          rotations += rotate;
          const T zeta = (beta - alpha) / (T(2) * (rotate ? gamma : T(1)));
          const T t = std::abs(zeta) < T(1) / std::numeric_limits<T>::epsilon()
                          ? std::copysign(T(1), zeta) / (std::abs(zeta) + std::sqrt(T(1) + zeta * zeta))
                          : T(0.5) / zeta;
          const T tr = rotate ? t : T(0);
          c[w] = T(1) / std::sqrt(T(1) + tr * tr);
          s[w] = c[w] * tr;
        }
        for (int i = 0; i < M; ++i)
          for (int w = 0; w < W; ++w) {
            const T a = x.g[p][i][w], b = x.g[q][i][w];
            x.g[p][i][w] = c[w] * a - s[w] * b;
            x.g[q][i][w] = s[w] * a + c[w] * b;
          }
        for (int j = 0; j < N; ++j)
          for (int w = 0; w < W; ++w) {
            const T a = x.v[p][j][w], b = x.v[q][j][w];
            x.v[p][j][w] = c[w] * a - s[w] * b;
            x.v[q][j][w] = s[w] * a + c[w] * b;
          }
      }
    }
    if (rotations == 0) break;
  }
}

// s_k = |g_k| sorted descending, u_k = g_k / s_k (completed where s_k <= eps s_max), V from
// the rotations, scaled back by 2^e. Writes row-major U (M x ku), S (N), Vh (kv x N) of the
// tall matrix of lane w.
template <typename T>
void finish(const Lanes<T>& x, int w, int M, int N, bool full, T* U, T* S, T* Vh) {
  constexpr T eps = std::numeric_limits<T>::epsilon();
  const int K = N, ku = full ? M : K;
  T sigma[kSmallMax];
  int order[kSmallMax];
  for (int k = 0; k < N; ++k) {
    T n2 = T(0);
    for (int i = 0; i < M; ++i) n2 += x.g[k][i][w] * x.g[k][i][w];
    sigma[k] = std::sqrt(n2);
    order[k] = k;
  }
  // Descending; ties keep column order (insertion sort: stable, N <= 8).
  for (int k = 1; k < N; ++k)
    for (int j = k; j > 0 && sigma[order[j]] > sigma[order[j - 1]]; --j) std::swap(order[j], order[j - 1]);

  T u[kSmallMax][kSmallMax];  // columns of U
  const T smax = sigma[order[0]];
  int have = 0;
  for (; have < K; ++have) {
    const int k = order[have];
    if (!(sigma[k] > eps * smax)) break;
    const T inv = T(1) / sigma[k];
    for (int i = 0; i < M; ++i) u[have][i] = x.g[k][i][w] * inv;
  }
  // A column at or below eps * s_max still carries u_k's direction when A is graded (Jacobi
  // keeps such singular values accurate, e.g. A = B diag(1, 1e-3, 1e-19)); it is taken,
  // orthogonalised against the columns before it, if that keeps at least half its norm.
  // Otherwise (rounding noise, or s_k = 0) the rest is completed: the contribution s_k u_k v_k^T
  // is below the reconstruction error, and the default tolerance counts s_k as zero (D8).
  // (Completing every such column had given u_k of the wrong sign or direction, so
  // dS_k/dA = u_k v_k^T was wrong where degenerate_tol is set below eps * s_max.)
  for (; have < K; ++have) {
    const int k = order[have];
    if (!(sigma[k] > T(0))) break;
    const T inv = T(1) / sigma[k];
    for (int i = 0; i < M; ++i) u[have][i] = x.g[k][i][w] * inv;
    if (!(orthonormalize(u, have, M) > T(0.25))) break;
  }
  complete(u, have, ku, M);

  for (int i = 0; i < M; ++i)
    for (int c = 0; c < ku; ++c) U[i * ku + c] = u[c][i];
  for (int c = 0; c < K; ++c) {
    const int k = order[c];
    S[c] = std::ldexp(sigma[k], x.exponent[w]);
    for (int j = 0; j < N; ++j) Vh[c * N + j] = x.v[k][j][w];
  }
}

template <typename T>
int argmax_abs(const T* x, int n, int stride) {
  int best = 0;
  for (int i = 1; i < n; ++i)
    if (std::abs(x[i * stride]) > std::abs(x[best * stride])) best = i;
  return best;
}

}  // namespace

bool use_small_path(int64_t M, int64_t N) {
  const int64_t path = g_path.load();
  if (path == 1) return false;
  return M <= kSmallMax && N <= kSmallMax && M > 0 && N > 0;
}

void set_path(int64_t path) {
  TORCH_CHECK_VALUE(path == 0 || path == 1, "_set_path(): argument 'path' must be 0 (auto) or 1 (lapack), got ", path);
  g_path.store(path);
}
int64_t get_path() { return g_path.load(); }

template <typename T>
bool small_svd(const T* a, int64_t bs, int64_t rs, int64_t cs, int64_t count, int M, int N,
               bool full, T* U, T* S, T* Vh) {
  bool finite = true;
  const int K = std::min(M, N), ku = full ? M : K, kv = full ? N : K;
  const bool wide = M < N;
  // A wide matrix is handled through A^T = U' S V'^T, i.e. A = V' S U'^T.
  const int tm = wide ? N : M, tn = wide ? M : N;
  const int64_t trs = wide ? cs : rs, tcs = wide ? rs : cs;
  Lanes<T> x;
  for (int64_t start = 0; start < count; start += W) {
    const int n = static_cast<int>(std::min<int64_t>(W, count - start));
    finite = load(x, a + start * bs, bs, trs, tcs, n, tm, tn) && finite;
    rotate_until_orthogonal(x, tm, tn);
    for (int w = 0; w < n; ++w) {
      const int64_t m = start + w;
      T* u = U + m * M * ku;
      T* s = S + m * K;
      T* vh = Vh + m * kv * N;
      if (!wide) {
        finish(x, w, M, N, full, u, s, vh);
        continue;
      }
      T Ut[kSmallMax * kSmallMax], Vht[kSmallMax * kSmallMax];  // U' (N x kv), Vh' (M x M)
      finish(x, w, N, M, full, Ut, s, Vht);
      for (int i = 0; i < M; ++i)
        for (int c = 0; c < ku; ++c) u[i * ku + c] = Vht[c * M + i];
      for (int r = 0; r < kv; ++r)
        for (int j = 0; j < N; ++j) vh[r * N + j] = Ut[j * kv + r];
    }
  }
  return finite;
}

template <typename T>
void normalize_signs(T* U, T* Vh, int M, int N, int ku, int kv) {
  const int K = std::min(M, N);
  for (int c = 0; c < ku; ++c) {
    if (U[argmax_abs(U + c, M, ku) * ku + c] >= T(0)) continue;
    for (int i = 0; i < M; ++i) U[i * ku + c] = -U[i * ku + c];
    if (c < K)
      for (int j = 0; j < N; ++j) Vh[c * N + j] = -Vh[c * N + j];
  }
  for (int r = K; r < kv; ++r) {
    if (Vh[r * N + argmax_abs(Vh + r * N, N, 1)] >= T(0)) continue;
    for (int j = 0; j < N; ++j) Vh[r * N + j] = -Vh[r * N + j];
  }
}

template bool small_svd<float>(const float*, int64_t, int64_t, int64_t, int64_t, int, int, bool, float*, float*, float*);
template bool small_svd<double>(const double*, int64_t, int64_t, int64_t, int64_t, int, int, bool, double*, double*, double*);
template void normalize_signs<float>(float*, float*, int, int, int, int);
template void normalize_signs<double>(double*, double*, int, int, int, int);

}  // namespace svdjac
