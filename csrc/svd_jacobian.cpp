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
// The work is a grid of pieces (k, g): singular index k and a group g of up to four rows a of
// dU[:, k] or rows b of dVh[k]. A piece computes the table rows its group needs and writes its
// blocks of the answer while they are hot. X1 and Y2 are symmetric in their last two indices
// and X2 is Y1 transposed, so a piece computes (with register-blocked vector panels) only
// the columns of X1/Y2 from its own 8-aligned diagonal block on, and takes the others and X2
// from rows that earlier pieces of the same k left in the thread's scratch: the tables cost
// about K^2 (M + N)^2 / 2 multiply-adds and the answer, O(K M N (M + N)), is written once.
// Which entries are computed and which taken depends only on their position, so results are
// bit-identical whatever the thread count or batch split.
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <memory>
#include <vector>

#include "common.h"
#include "ops.h"
#include "small.h"

namespace svdjac {
namespace {

using at::Tensor;


// Vector width of the table products: 64 bytes where the x86-64-v4 (AVX-512) clone of the
// drivers runs, else 32 (one AVX2 register; GCC lowers 64-byte vectors on AVX2 through
// memory, ~50x slower). SVDJAC_VECTOR_BYTES=32|64 overrides it (tests run both paths).
bool wide_vectors() {
  if (const char* env = std::getenv("SVDJAC_VECTOR_BYTES")) return std::atoi(env) == 64;
#if defined(__x86_64__) && defined(__GNUC__) && !defined(__clang__) && __GNUC__ >= 11
  return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
         __builtin_cpu_supports("avx512cd") && __builtin_cpu_supports("avx512dq") &&
         __builtin_cpu_supports("avx512vl");
#else
  return false;
#endif
}
const bool kWideVectors = wide_vectors();

// Blocks of the answer this large or larger prefetch the next block while they are written:
// at 32 x 32 (8 KB blocks in float64) that took 5-13 % off the call on an AVX2 machine with a
// 32 MB L3 (in-process A/B); smaller blocks lost 4-12 % (docs/performance.md).
constexpr int64_t kPrefetchBlockBytes = 8192;

// out[r * ldo + c] = sum_m coef[r * K + m] R[m * ldr + c] for r < RB, c < V W, with W lanes of
// BYTES bytes: a register block of RB x V vectors of accumulators, so that each vector of R
// loaded serves RB multiply-adds.
#if defined(__GNUC__)
// GCC vector extension types, unaligned (attributes on a dependent type would be ignored).
template <typename scalar_t, int BYTES>
struct Lanes;
template <>
struct Lanes<double, 64> {
  typedef double type __attribute__((vector_size(64), aligned(8)));
};
template <>
struct Lanes<double, 32> {
  typedef double type __attribute__((vector_size(32), aligned(8)));
};
template <>
struct Lanes<float, 64> {
  typedef float type __attribute__((vector_size(64), aligned(4)));
};
template <>
struct Lanes<float, 32> {
  typedef float type __attribute__((vector_size(32), aligned(4)));
};

template <int RB, int V, int BYTES, typename scalar_t>
SVDJAC_INLINE void panel(scalar_t* __restrict__ out, int64_t ldo, const scalar_t* __restrict__ coef,
                         const scalar_t* __restrict__ R, int64_t ldr, int64_t K) {
  using vec = typename Lanes<scalar_t, BYTES>::type;
  constexpr int W = BYTES / sizeof(scalar_t);
  vec acc[RB][V] = {};
  for (int64_t m = 0; m < K; ++m) {
    const vec* __restrict__ row = reinterpret_cast<const vec*>(R + m * ldr);
    vec x[V];
    for (int v = 0; v < V; ++v) x[v] = row[v];
    for (int r = 0; r < RB; ++r) {
      const scalar_t w = coef[r * K + m];
      for (int v = 0; v < V; ++v) acc[r][v] += w * x[v];
    }
  }
  for (int r = 0; r < RB; ++r)
    for (int v = 0; v < V; ++v) *reinterpret_cast<vec*>(out + r * ldo + W * v) = acc[r][v];
}
#else
template <int RB, int V, int BYTES, typename scalar_t>
inline void panel(scalar_t* out, int64_t ldo, const scalar_t* coef, const scalar_t* R, int64_t ldr,
                  int64_t K) {
  constexpr int C = V * BYTES / sizeof(scalar_t);
  scalar_t acc[RB][C] = {};
  for (int64_t m = 0; m < K; ++m)
    for (int r = 0; r < RB; ++r)
      for (int j = 0; j < C; ++j) acc[r][j] += coef[r * K + m] * R[m * ldr + j];
  for (int r = 0; r < RB; ++r)
    for (int j = 0; j < C; ++j) out[r * ldo + j] = acc[r][j];
}
#endif

// out[r * ldo + c] = sum_m coef[r * K + m] R[m * ldr + c] for r < RB, c < cols: RB rows of a
// small matrix product, in column panels of two vectors and one, then one column at a time.
template <int RB, int BYTES, typename scalar_t>
SVDJAC_INLINE void rows_times_w(scalar_t* __restrict__ out, int64_t ldo, const scalar_t* __restrict__ coef,
                                const scalar_t* __restrict__ R, int64_t ldr, int64_t cols, int64_t K) {
  constexpr int W = BYTES / sizeof(scalar_t);
  int64_t c = 0;
  for (; c + 2 * W <= cols; c += 2 * W) panel<RB, 2, BYTES>(out + c, ldo, coef, R + c, ldr, K);
  for (; c + W <= cols; c += W) panel<RB, 1, BYTES>(out + c, ldo, coef, R + c, ldr, K);
  for (; c < cols; ++c) {
    scalar_t acc[RB] = {};
    for (int64_t m = 0; m < K; ++m)
      for (int r = 0; r < RB; ++r) acc[r] += coef[r * K + m] * R[m * ldr + c];
    for (int r = 0; r < RB; ++r) out[r * ldo + c] = acc[r];
  }
}

template <int RB, typename scalar_t>
SVDJAC_INLINE void rows_times(scalar_t* __restrict__ out, int64_t ldo, const scalar_t* __restrict__ coef,
                              const scalar_t* __restrict__ R, int64_t ldr, int64_t cols, int64_t K) {
  if (kWideVectors)
    rows_times_w<RB, 64>(out, ldo, coef, R, ldr, cols, K);
  else
    rows_times_w<RB, 32>(out, ldo, coef, R, ldr, cols, K);
}

// o[i, j] = X[i * xs] V[j] + Ut[i] Y[j] for rows i0 <= i < i1 of an M x N block of the answer.
// With `next` (the block written after this one, or null), row i also prefetches row i of it.
template <typename scalar_t>
SVDJAC_INLINE void block(scalar_t* __restrict__ o, const scalar_t* __restrict__ X, int64_t xs,
                         const scalar_t* __restrict__ Y, const scalar_t* __restrict__ V,
                         const scalar_t* __restrict__ Ut, int64_t i0, int64_t i1, int64_t N,
                         const scalar_t* next) {
  for (int64_t i = i0; i < i1; ++i) {
    const scalar_t xi = X[i * xs], ui = Ut[i];
    scalar_t* __restrict__ row = o + i * N;
    if (next)
      for (int64_t j = 0; j < N; j += kLineBytes / int64_t(sizeof(scalar_t)))
        __builtin_prefetch(next + i * N + j, 1, 3);
    for (int64_t j = 0; j < N; ++j) row[j] = xi * V[j] + ui * Y[j];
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
  static constexpr int RB = MC && MC < 4 ? MC : 4;  // rows per group

  // n rounded up to whole 64-byte lines of scalar_t.
  static constexpr int64_t kLine = kLineBytes / sizeof(scalar_t);
  static constexpr int64_t line(int64_t n) { return (n + kLine - 1) / kLine * kLine; }

  JacobianKernel(int64_t M, int64_t N, int64_t K, std::optional<double> tol)
      : M_(MC ? MC : M), N_(NC ? NC : N), K_(MC && NC ? std::min(MC, NC) : K), tol_(tol),
        prefetch_(M_ * N_ * int64_t(sizeof(scalar_t)) >= kPrefetchBlockBytes) {}

  // Per-matrix scratch: Ut (K, M), V (N, K), E, F and the transposes of C+/2 and C-/2
  // (K, K), rho_u, rho_v (K).
  // Each part starts on a 64-byte line (kLine elements), as do the buffers (AlignedBuffer).
  int64_t scratch_size() const { return line(K_ * M_) + line(N_ * K_) + 4 * line(K_ * K_) + 2 * line(K_); }
  // Per-thread scratch (Work below): two coefficient panels (RB, K) and the tables of the
  // current k: X1 (M, M), Y1 (M, N) twice, Y2 (N, N).
  int64_t piece_scratch_size() const {
    return 2 * line(RB * K_) + line(M_ * M_) + 2 * line(M_ * N_) + line(N_ * N_);
  }
  int64_t groups_u() const { return (M_ + RB - 1) / RB; }
  int64_t groups() const { return groups_u() + (N_ + RB - 1) / RB; }
  int64_t pieces() const { return K_ * groups(); }
  int64_t piece_work() const { return RB * (M_ + N_) * (K_ + M_ * N_); }  // multiply-adds, stores

  // Ut, V and the coupling of D2 with the tolerance of D8.
  // False where the couplings overflow out of scalar_coupling's units (a singular value or a
  // gap below ~1/max: subnormal inputs), whose Jacobian entries overflow or come out NaN.
  SVDJAC_INLINE bool prepare(const Matrix<scalar_t>& x, scalar_t* scratch) const {
    const int64_t M = MC ? MC : M_, N = NC ? NC : N_, K = MC && NC ? std::min(MC, NC) : K_;
    Layout p = layout(scratch);
    for (int64_t i = 0; i < M; ++i)
      for (int64_t m = 0; m < K; ++m) p.Ut[m * M + i] = x.U[i * K + m];
    for (int64_t m = 0; m < K; ++m)
      for (int64_t b = 0; b < N; ++b) p.V[b * K + m] = x.Vh[m * N + b];
    // E, F and S+ (D2, D3, D8); C+/2 and C-/2 stored transposed (cp[k * K + m] = C+_mk / 2).
    const double tol_value = tol_.value_or(0.0);
    // Taken out of scalar_coupling's units at once: Jacobian entries that overflow are those
    // of a gap or s_k below ~1/max, which do overflow.
    const scalar_t inv = scalar_coupling(x.S, K, tol_ ? &tol_value : nullptr, p.E, p.F, p.rho_u);
    for (int64_t k = 0; k < K; ++k)
      for (int64_t m = 0; m < K; ++m) {
        const scalar_t e = p.E[m * K + k], f = p.F[m * K + k];
        p.cp[k * K + m] = scalar_t(0.5) * (e + f) * inv;
        p.cm[k * K + m] = scalar_t(0.5) * (e - f) * inv;
      }
    bool finite = true;
    for (int64_t k = 0; k < K; ++k) {
      const scalar_t sinv = p.rho_u[k] * inv;
      p.rho_u[k] = M > K ? sinv : scalar_t(0);
      p.rho_v[k] = N > K ? sinv : scalar_t(0);
      finite &= std::isfinite(p.rho_u[k]) && std::isfinite(p.rho_v[k]);
    }
    for (int64_t i = 0; i < K * K; ++i) finite &= std::isfinite(p.cp[i]) && std::isfinite(p.cm[i]);
    return finite;
  }

  // Pieces [q0, q1) of the grid, q = k * groups() + g (after prepare). `work`: per-thread
  // scratch of piece_scratch_size(). A range that starts inside a k first recomputes the
  // table rows of that k's earlier groups (without writing their blocks). The loop is
  // software-pipelined: the table rows of piece q + 1 are computed between the block writes
  // of piece q, while the stores of q drain, so that compute does not leave the memory
  // system idle (Y1 is double-buffered by the parity of k, because the first piece of k + 1
  // writes Y1 rows that the last pieces of k still read).
  SVDJAC_INLINE void run(const Matrix<scalar_t>& x, const scalar_t* scratch, int64_t q0, int64_t q1,
                         scalar_t* work) const {
    if (MC && NC && q0 == 0 && q1 == pieces()) {
      // Compile-time sizes (a whole small matrix): one group per side, loops fully unrolled.
      static_assert(MC == NC && MC <= RB, "compile-time sizes are square and at most one group");
      for (int64_t k = 0; k < MC; ++k)
        for (const bool left : {true, false}) {
          tables<RB>(x, scratch, k, left, 0, work, 0);
          tables<RB>(x, scratch, k, left, 0, work, 1);
          writes<RB>(x, scratch, k, left, 0, work, 0, RB);
          if (left) write_dS(x, scratch, k);
        }
      return;
    }
    if (q0 >= q1) return;
    const int64_t G = groups();
    for (int64_t h = q0 / G * G; h <= q0; ++h) {
      piece_tables(x, scratch, h, work, 0);
      piece_tables(x, scratch, h, work, 1);
    }
    for (int64_t q = q0; q < q1; ++q) {
      const bool next = q + 1 < q1;
      piece_writes(x, scratch, q, work, 0);
      if (next) piece_tables(x, scratch, q + 1, work, 0);
      piece_writes(x, scratch, q, work, 1);
      if (next) piece_tables(x, scratch, q + 1, work, 1);
      if (q % G == 0) write_dS(x, scratch, q / G);
    }
  }

 private:
  struct Layout {
    scalar_t *Ut, *V, *E, *F, *cp, *cm, *rho_u, *rho_v;
  };
  Layout layout(scalar_t* s) const {
    Layout p;
    p.Ut = s;
    p.V = p.Ut + line(K_ * M_);
    p.E = p.V + line(N_ * K_);
    p.F = p.E + line(K_ * K_);
    p.cp = p.F + line(K_ * K_);
    p.cm = p.cp + line(K_ * K_);
    p.rho_u = p.cm + line(K_ * K_);
    p.rho_v = p.rho_u + line(K_);
    return p;
  }
  // Per-thread scratch: coefficient panels cx, cy (RB, K); X1 (M, M); Y1 (M, N) twice (by the
  // parity of k); Y2 (N, N).
  struct Work {
    scalar_t *cx, *cy, *X1, *Y1, *Y2;
  };
  SVDJAC_INLINE Work work_layout(scalar_t* w, int64_t k) const {
    const int64_t M = MC ? MC : M_, N = NC ? NC : N_, K = MC && NC ? std::min(MC, NC) : K_;
    Work t;
    t.cx = w;
    t.cy = t.cx + line(RB * K);
    t.X1 = t.cy + line(RB * K);
    t.Y1 = t.X1 + line(M * M) + (k & 1) * line(M * N);
    t.Y2 = t.X1 + line(M * M) + 2 * line(M * N);
    return t;
  }

  // The rows of piece q = (k, g): the side, the first row and the row count.
  struct Rows {
    int64_t k, r0, count;
    bool left;  // rows a of dU, else rows b of dVh
  };
  SVDJAC_INLINE Rows rows_of(int64_t q) const {
    const int64_t G = groups(), Gu = groups_u(), k = q / G, g = q % G;
    const bool left = g < Gu;
    const int64_t r0 = (left ? g : g - Gu) * RB;
    return {k, r0, std::min<int64_t>(RB, (left ? M_ : N_) - r0), left};
  }

  SVDJAC_INLINE void piece_tables(const Matrix<scalar_t>& x, const scalar_t* scratch, int64_t q,
                                  scalar_t* work, int part) const {
    const Rows p = rows_of(q);
    if (p.count == RB) {
      tables<RB>(x, scratch, p.k, p.left, p.r0, work, part);
    } else {
      // One row at a time, each with its own slot of the coefficient panels (part 1 reads them).
      for (int64_t r = 0; r < p.count; ++r) tables<1>(x, scratch, p.k, p.left, p.r0 + r, work, part, r);
    }
  }

  // Blocks of the first (half 0) or the other (half 1) half of the rows of piece q.
  SVDJAC_INLINE void piece_writes(const Matrix<scalar_t>& x, const scalar_t* scratch, int64_t q,
                                  scalar_t* work, int half) const {
    const Rows p = rows_of(q);
    const int64_t mid = (p.count + 1) / 2;
    scalar_t* after = nullptr;  // the first block of piece q + 1
    if (prefetch_ && q + 1 < pieces()) {
      const Rows n = rows_of(q + 1);
      after = n.left ? x.dU + (n.r0 * K_ + n.k) * M_ * N_ : x.dVh + (n.k * N_ + n.r0) * M_ * N_;
    }
    writes<RB>(x, scratch, p.k, p.left, p.r0, work, half ? mid : 0, half ? p.count : mid, p.count, after);
  }

  SVDJAC_INLINE void write_dS(const Matrix<scalar_t>& x, const scalar_t* scratch, int64_t k) const {
    const int64_t M = MC ? MC : M_, N = NC ? NC : N_;
    Layout p = layout(const_cast<scalar_t*>(scratch));
    scalar_t* o = x.dS + k * M * N;
    for (int64_t i = 0; i < M; ++i)
      for (int64_t j = 0; j < N; ++j) o[i * N + j] = p.Ut[k * M + i] * x.Vh[k * N + j];
  }

  // Rows r0 .. r0 + B of the tables of this k (coefficient panels at row `slot` of cx, cy):
  //   left:  X1[k, a, :] = sum_m U_am (C+_mk/2 - rho_u) Ut[m, :] + rho_u e_a   (part 0),
  //          Y1[k, a, :] = sum_m U_am C-_mk/2 Vh[m, :]                        (part 1);
  //   right: Y2[k, b, :] = sum_m V_bm (C+_mk/2 - rho_v) Vh[m, :] + rho_v e_b   (part 0).
  // Columns of X1 / Y2 left of c0 (the 8-aligned start of the rows' diagonal block) are not
  // computed but taken from the rows above, which earlier groups of this k computed (read in
  // place for X1 by writes(), copied here for Y2).
  template <int B>
  SVDJAC_INLINE void tables(const Matrix<scalar_t>& x, const scalar_t* scratch, int64_t k, bool left,
                            int64_t r0, scalar_t* work, int part, int64_t slot = 0) const {
    const int64_t M = MC ? MC : M_, N = NC ? NC : N_, K = MC && NC ? std::min(MC, NC) : K_;
    Layout p = layout(const_cast<scalar_t*>(scratch));
    Work t = work_layout(work, k);
    t.cx += slot * K;
    t.cy += slot * K;
    const scalar_t* src = (left ? x.U : p.V) + r0 * K;
    if (part == 1) {
      if (left) rows_times<B>(t.Y1 + r0 * N, N, t.cy, x.Vh, N, N, K);
      return;
    }
    const scalar_t rho = left ? p.rho_u[k] : p.rho_v[k];
    const scalar_t *cp = p.cp + k * K, *cm = p.cm + k * K;
    const int64_t c0 = MC && NC ? 0 : r0 / 8 * 8;  // compile-time sizes are below 8
    // The symmetric table of this side (X1 or Y2), its size L, and the rows' coefficients.
    scalar_t* T = left ? t.X1 : t.Y2;
    const int64_t L = left ? M : N;
    for (int r = 0; r < B; ++r)
      for (int64_t m = 0; m < K; ++m) {
        const scalar_t v = src[r * K + m];
        t.cx[r * K + m] = v * (cp[m] - rho);
        if (left) t.cy[r * K + m] = v * cm[m];
      }
    rows_times<B>(T + r0 * L + c0, L, t.cx, (left ? p.Ut : x.Vh) + c0, L, L - c0, K);
    for (int r = 0; r < B; ++r) {
      scalar_t* row = T + (r0 + r) * L;
      row[r0 + r] += rho;
      // Y2 rows are read whole by writes(); X1 rows left of c0 are read from the rows above.
      if (!left)
        for (int64_t j = 0; j < c0; ++j) row[j] = T[j * L + r0 + r];
    }
  }

  // Blocks of rows r0 + r, r_begin <= r < r_end, of dU[:, k] (left) or dVh[k] (right):
  //   dU[a, k] = X1 V_k^T + U_k Y1^T,   dVh[k, b] = X2 V_k^T + U_k Y2^T with X2[k, b, :] = Y1[k, :, b].
  // Where prefetch_, each block prefetches the next: that of row r + 1 while r + 1 < count, else
  // `after` (null: none).
  template <int B>
  SVDJAC_INLINE void writes(const Matrix<scalar_t>& x, const scalar_t* scratch, int64_t k, bool left,
                            int64_t r0, scalar_t* work, int64_t r_begin, int64_t r_end,
                            int64_t count = 0, const scalar_t* after = nullptr) const {
    const int64_t M = MC ? MC : M_, N = NC ? NC : N_, K = MC && NC ? std::min(MC, NC) : K_;
    Layout p = layout(const_cast<scalar_t*>(scratch));
    const Work t = work_layout(work, k);
    const scalar_t *V = x.Vh + k * N, *Uk = p.Ut + k * M;
    for (int64_t r = r_begin; r < r_end; ++r) {
      const int64_t row = r0 + r;
      if (left) {
        const int64_t c0 = MC && NC ? 0 : row / 8 * 8;
        scalar_t* o = x.dU + (row * K + k) * M * N;
        const scalar_t* next = !prefetch_ ? nullptr : r + 1 < count ? o + K * M * N : after;
        block(o, t.X1 + row, M, t.Y1 + row * N, V, Uk, 0, c0, N, next);  // X1[k, row, i] = X1[k, i, row]
        block(o, t.X1 + row * M, 1, t.Y1 + row * N, V, Uk, c0, M, N, next);
      } else {
        scalar_t* o = x.dVh + (k * N + row) * M * N;
        const scalar_t* next = !prefetch_ ? nullptr : r + 1 < count ? o + M * N : after;
        block(o, t.Y1 + row, N, t.Y2 + row * N, V, Uk, 0, M, N, next);  // X2 = Y1^T
      }
    }
  }

  int64_t M_, N_, K_;
  std::optional<double> tol_;
  bool prefetch_;  // whether blocks prefetch the next (blocks of kPrefetchBlockBytes or more)
};

// Drivers (SVDJAC_HOT_FMA clones each): whole matrices [m0, m1) of a batch, or the pieces
// [q0, q1) of one matrix.
// jacobian_matrices returns the first matrix whose couplings overflow (see prepare), else -1.
template <typename scalar_t, typename Kernel>
SVDJAC_HOT_FMA int64_t jacobian_matrices(const Kernel& kernel, const scalar_t* U,
                                  const scalar_t* S, const scalar_t* Vh, scalar_t* dU,
                                  scalar_t* dS, scalar_t* dVh, int64_t M, int64_t N, int64_t K,
                                  int64_t m0, int64_t m1, scalar_t* scratch, scalar_t* piece) {
  for (int64_t m = m0; m < m1; ++m) {
    const Matrix<scalar_t> x{U + m * M * K,         S + m * K,         Vh + m * K * N,
                             dU + m * M * K * M * N, dS + m * K * M * N, dVh + m * K * N * M * N};
    if (!kernel.prepare(x, scratch)) return m;
    kernel.run(x, scratch, 0, kernel.pieces(), piece);
  }
  return -1;
}

template <typename scalar_t, typename Kernel>
SVDJAC_HOT_FMA void jacobian_pieces(const Kernel& kernel, const Matrix<scalar_t>& x,
                                const scalar_t* scratch, int64_t q0, int64_t q1, scalar_t* piece) {
  kernel.run(x, scratch, q0, q1, piece);
}

// [0, K) split into one contiguous range per thread, each range [next, end) one atomic word,
// so that its owner (from the front) and helpers (from the back) never take the same k.
class KRanges {
 public:
  // Whether one matrix is split this way: enough k's per thread to balance by whole k's.
  static bool serves(int64_t K, int64_t threads) { return threads > 1 && K >= 4 * threads; }
  // The first k of range t.
  static int64_t first(int64_t t, int64_t K, int64_t ranges) { return t * K / ranges; }

  KRanges(int64_t ranges, int64_t K) : n_(ranges), r_(new std::atomic<uint64_t>[ranges]) {
    for (int64_t t = 0; t < n_; ++t) r_[t].store(pack(first(t, K, n_), first(t + 1, K, n_)));
  }
  bool take_front(int64_t t, int64_t& k) {
    uint64_t cur = r_[t].load();
    for (;;) {
      const uint64_t next = cur & kLow, end = cur >> 32;
      if (next >= end) return false;
      if (r_[t].compare_exchange_weak(cur, pack(next + 1, end))) {
        k = static_cast<int64_t>(next);
        return true;
      }
    }
  }
  // From the back of the range with the most k's left; false when all are empty.
  bool take_back(int64_t& k) {
    for (;;) {
      int64_t best = -1;
      uint64_t most = 0;
      for (int64_t t = 0; t < n_; ++t) {
        const uint64_t cur = r_[t].load(), next = cur & kLow, end = cur >> 32;
        if (end > next && end - next > most) {
          most = end - next;
          best = t;
        }
      }
      if (best < 0) return false;
      uint64_t cur = r_[best].load();
      const uint64_t next = cur & kLow, end = cur >> 32;
      if (next < end && r_[best].compare_exchange_weak(cur, pack(next, end - 1))) {
        k = static_cast<int64_t>(end - 1);
        return true;
      }
    }
  }

 private:
  static constexpr uint64_t kLow = 0xffffffffu;
  static uint64_t pack(uint64_t next, uint64_t end) { return (end << 32) | next; }
  int64_t n_;
  std::unique_ptr<std::atomic<uint64_t>[]> r_;
};

// The answer for b matrices, flat: dU (b, M, K, M, N), dS (b, K, M, N), dVh (b, K, N, M, N).
struct Answer {
  Tensor dU, dS, dVh;
  Answer(int64_t b, int64_t M, int64_t N, int64_t K, const at::TensorOptions& options)
      : dU(at::empty({b, M, K, M, N}, options)),
        dS(at::empty({b, K, M, N}, options)),
        dVh(at::empty({b, K, N, M, N}, options)) {}
  // Viewed with the batch dims of `like` (whose last `core` dims are not batch).
  std::tuple<Tensor, Tensor, Tensor> shaped(const Tensor& like, int64_t core) const {
    const int64_t M = dU.size(1), K = dU.size(2), N = dU.size(4);
    return {dU.view(batch_shape(like, core, {M, K, M, N})), dS.view(batch_shape(like, core, {K, M, N})),
            dVh.view(batch_shape(like, core, {K, N, M, N}))};
  }
};

// The kernel on flattened contiguous factors U (b, M, K), S (b, K), Vh (b, K, N) into `out`.
// Returns the first matrix whose Jacobian overflows (nothing written for it), else -1.
int64_t jacobian_into(const Tensor& U, const Tensor& S, const Tensor& Vh, std::optional<double> tol,
                      const Answer& out) {
  std::atomic<int64_t> overflowed{INT64_MAX};
  const Tensor &dU = out.dU, &dS = out.dS, &dVh = out.dVh;
  const int64_t b = U.size(0), M = U.size(1), K = U.size(2), N = Vh.size(2);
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
            AlignedBuffer<scalar_t> scratch(kernel.scratch_size()), piece(kernel.piece_scratch_size());
            const int64_t bad = jacobian_matrices<scalar_t>(kernel, u, sv, vh, du, ds, dvh, M, N, K, begin,
                                                            end, scratch.data(), piece.data());
            if (bad >= 0) {
              int64_t cur = overflowed.load();
              while (bad < cur && !overflowed.compare_exchange_weak(cur, bad)) {
              }
            }
          });  // (a task's scratch is about one matrix's answer at most: bounded by the batch's)
        } else {
          // One (large) matrix: its pieces in parallel.
          AlignedBuffer<scalar_t> scratch(kernel.scratch_size());
          const Matrix<scalar_t> x{u, sv, vh, du, ds, dvh};
          if (!kernel.prepare(x, scratch.data())) {
            overflowed = 0;
            return;
          }
          const int64_t threads = at::get_num_threads(), G = kernel.groups();
          if (KRanges::serves(K, threads)) {
            // Whole k's, balanced: thread t takes the k's of its contiguous range from the
            // front, then takes k's from the back of the fullest other range. Contiguous k's
            // write contiguous runs of dU and dVh (faster than dealing k's out one by one),
            // and a core slowed by other load is helped out instead of waited for.
            KRanges ranges(threads, K);
            at::parallel_for(0, threads, 1, [&](int64_t t0, int64_t t1) {
              AlignedBuffer<scalar_t> work(kernel.piece_scratch_size());
              auto pieces_of = [&](int64_t k) {
                jacobian_pieces<scalar_t>(kernel, x, scratch.data(), k * G, (k + 1) * G, work.data());
              };
              int64_t k;
              for (int64_t t = t0; t < t1; ++t)
                while (ranges.take_front(t, k)) pieces_of(k);
              while (ranges.take_back(k)) pieces_of(k);
            });
          } else {
            // Few k's per thread: the pieces split evenly (a range that starts inside a k
            // recomputes that k's earlier table rows).
            // Each task keeps the tables of a k (X1 is M x M), as large as the whole answer of a
            // thin matrix (K = 1: dU is M x 1 x M x 1): where that binds, no more tasks than keep
            // their scratch within the answer's size.
            const int64_t pieces = kernel.pieces();
            const int64_t max_tasks = std::max<int64_t>(1, work / kernel.piece_scratch_size());
            int64_t grain = std::max<int64_t>(1, (int64_t(1) << 16) / kernel.piece_work());
            if (max_tasks < threads) grain = std::max(grain, (pieces + max_tasks - 1) / max_tasks);
            at::parallel_for(0, pieces, grain, [&](int64_t q0, int64_t q1) {
              AlignedBuffer<scalar_t> work(kernel.piece_scratch_size());
              jacobian_pieces<scalar_t>(kernel, x, scratch.data(), q0, q1, work.data());
            });
          }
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
  const int64_t bad = overflowed.load();
  return bad == INT64_MAX ? -1 : bad;
}

// Refuses an answer whose matrix `bad` (flat index over the batch dims of `like`, whose last
// `core` dims are not batch; -1: none) overflowed.
void check_overflow(int64_t bad, const Tensor& like, int64_t core) {
  if (bad < 0) return;
  const at::IntArrayRef batch = like.sizes().slice(0, like.dim() - core);
  const char* dtype = like.scalar_type() == at::kFloat ? "float32" : "float64";
  TORCH_CHECK_VALUE(false, "svd_jacobian(): the Jacobian overflows ", dtype,
                    batch.empty() ? std::string("") : " in the matrix at batch index " + batch_index_string(bad, batch),
                    ": a singular value, or a gap between two, is below about 1 / (the largest ", dtype,
                    ") (subnormal inputs); the Jacobian of c A is that of A divided by c, so scale A up");
}

// Writes zeros over the first k's of range t of `threads` (about `bytes` of dU, dS, dVh, in
// the order the kernel writes them), so that the thread that takes them finds their lines in
// its cache, already owned.
template <typename scalar_t>
void pretouch(scalar_t* du, scalar_t* ds, scalar_t* dvh, int64_t M, int64_t N, int64_t K,
              int64_t t, int64_t threads, int64_t bytes) {
  const int64_t MN = M * N, per_k = MN * (M + N + 1) * int64_t(sizeof(scalar_t));
  const int64_t k0 = KRanges::first(t, K, threads);
  const int64_t k1 = std::min(KRanges::first(t + 1, K, threads), k0 + bytes / per_k);
  for (int64_t k = k0; k < k1; ++k) {
    for (int64_t a = 0; a < M; ++a) std::memset(du + (a * K + k) * MN, 0, MN * sizeof(scalar_t));
    std::memset(ds + k * MN, 0, MN * sizeof(scalar_t));
    std::memset(dvh + k * N * MN, 0, N * MN * sizeof(scalar_t));
  }
}

}  // namespace

std::tuple<Tensor, Tensor, Tensor> svd_jacobian(const Tensor& U_in, const Tensor& S_in,
                                                const Tensor& Vh_in, std::optional<double> tol) {
  int64_t M, N, K;
  std::tie(M, N, K) = check_factors(U_in, S_in, Vh_in, false, "svd_jacobian");
  check_tol(tol, "svd_jacobian");
  const Tensor U = flatten_batch(U_in.detach(), 2).contiguous();
  const Tensor S = flatten_batch(S_in.detach(), 1).contiguous();
  const Tensor Vh = flatten_batch(Vh_in.detach(), 2).contiguous();
  const Answer out(U.size(0), M, N, K, U.options());
  check_overflow(jacobian_into(U, S, Vh, tol, out), U_in, 2);
  return out.shaped(U_in, 2);
}

std::tuple<Tensor, Tensor, Tensor, Tensor, Tensor, Tensor> svd_with_jacobian(const Tensor& A_in,
                                                                            std::optional<double> tol) {
  check_matrix(A_in, "svd_jacobian", "A");  // errors name the public function
  check_tol(tol, "svd_jacobian");
  const Tensor A = A_in.detach();
  const int64_t M = A.size(-2), N = A.size(-1), K = std::min(M, N);
  const int64_t b = c10::multiply_integers(A.sizes().begin(), A.sizes().end() - 2);
  const Answer out(b, M, N, K, A.options());
  Tensor U, S, Vh;
  const int64_t threads = at::get_num_threads();
  if (b == 1 && KRanges::serves(K, threads) && !at::in_parallel_region()) {
    // One matrix split by whole k's: LAPACK runs on one thread (inside the parallel region,
    // serially) while the others write zeros over the first k's of their ranges, which then
    // cost them no trip to memory (whole k's within 2 MB, the L2 cache of a core here).
    at::parallel_for(0, threads, 1, [&](int64_t t0, int64_t t1) {
      for (int64_t t = t0; t < t1; ++t) {
        if (t == 0) {
          std::tie(U, S, Vh) = svdjac::svd_named(A, false, "svd_jacobian");
        } else {
          AT_DISPATCH_FLOATING_TYPES(A.scalar_type(), "svd_with_jacobian", [&] {
            pretouch(out.dU.data_ptr<scalar_t>(), out.dS.data_ptr<scalar_t>(), out.dVh.data_ptr<scalar_t>(), M,
                     N, K, t, threads, int64_t(1) << 21);
          });
        }
      }
    });
  } else {
    std::tie(U, S, Vh) = svdjac::svd_named(A, false, "svd_jacobian");
  }
  check_singular_values(S, K, "svd_jacobian", true);
  check_overflow(jacobian_into(flatten_batch(U, 2), flatten_batch(S, 1), flatten_batch(Vh, 2), tol, out), A, 2);
  const auto [dU, dS, dVh] = out.shaped(A, 2);
  return {U, S, Vh, dU, dS, dVh};
}

}  // namespace svdjac
