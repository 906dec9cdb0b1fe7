// Forward SVD: the fused Jacobi kernels for small shapes, else LAPACK's ?gesdd (through
// at::linalg_svd where torch does not export it), parallel over the batch.
#include <algorithm>
#include <atomic>
#include <cmath>
#include <limits>
#include <type_traits>
#include <vector>

#include <ATen/record_function.h>

#include "common.h"
#include "ops.h"
#include "small.h"

// LAPACK's divide-and-conquer SVD, which torch's CPU builds link in (MKL in the x86-64 wheels)
// and, where they export it, the svd calls directly.
// Declared weak: where the symbol is missing, the svd falls back to at::linalg_svd.
#if defined(__GNUC__) && defined(__ELF__)
#define SVDJAC_HAVE_GESDD 1
extern "C" {
void dgesdd_(const char* jobz, const int* m, const int* n, double* a, const int* lda, double* s,
             double* u, const int* ldu, double* vt, const int* ldvt, double* work, const int* lwork,
             int* iwork, int* info) __attribute__((weak));
void sgesdd_(const char* jobz, const int* m, const int* n, float* a, const int* lda, float* s,
             float* u, const int* ldu, float* vt, const int* ldvt, float* work, const int* lwork,
             int* iwork, int* info) __attribute__((weak));
}
#endif

namespace svdjac {
namespace {

#ifdef SVDJAC_HAVE_GESDD
template <typename T>
struct Gesdd;
template <>
struct Gesdd<double> {
  static bool available() { return dgesdd_ != nullptr; }
  template <typename... Args>
  static void call(Args... args) { dgesdd_(args...); }
};
template <>
struct Gesdd<float> {
  static bool available() { return sgesdd_ != nullptr; }
  template <typename... Args>
  static void call(Args... args) { sgesdd_(args...); }
};

// SVDs of matrices [begin, end) straight through ?gesdd (no ATen dispatch, allocation or
// TensorIterator copies per call). LAPACK gets the column-major copy of A and the arguments
// at::linalg_svd would pass, so the factors are the ones torch.linalg.svd computes; they are
// transposed into the row-major outputs. Returns false at the first non-finite entry (nothing
// is decomposed from there); `failed` gets the smallest index whose call did not converge.
template <typename T>
bool gesdd_chunk(const T* a, int64_t bs, int64_t rs, int64_t cs, int64_t begin, int64_t end,
                 int M, int N, bool full_matrices, T* U, T* S, T* Vh, std::atomic<int64_t>& failed) {
  const int K = std::min(M, N), ku = full_matrices ? M : K, kv = full_matrices ? N : K;
  const char jobz = full_matrices ? 'A' : 'S';
  // 64-byte aligned, as the tensors torch hands LAPACK are.
  AlignedBuffer<T> ac(int64_t(M) * N), uc(int64_t(M) * ku), vc(int64_t(kv) * N);
  std::vector<int> iwork(8 * static_cast<size_t>(K));
  int info = 0, query = -1;
  T size = T(0);
  Gesdd<T>::call(&jobz, &M, &N, ac.data(), &M, S, uc.data(), &M, vc.data(), &kv, &size, &query,
                 iwork.data(), &info);
  // The size comes back as a T: in float, sizes above 2^24 may be rounded down; a small
  // margin covers that (double gets exactly the size torch would pass).
  const double need = std::is_same_v<T, float> ? double(size) * (1 + 1e-6) : double(size);
  const int lwork = std::max(1, static_cast<int>(std::ceil(need)));
  AlignedBuffer<T> work(lwork);
  for (int64_t m = begin; m < end; ++m) {
    bool ok = true;
    for (int j = 0; j < N; ++j)
      for (int i = 0; i < M; ++i) {
        const T v = a[m * bs + i * rs + j * cs];
        ok &= std::isfinite(v);
        ac[i + static_cast<size_t>(j) * M] = v;
      }
    if (!ok) return false;
    Gesdd<T>::call(&jobz, &M, &N, ac.data(), &M, S + m * K, uc.data(), &M, vc.data(), &kv, work.data(),
                   &lwork, iwork.data(), &info);
    TORCH_INTERNAL_ASSERT(info >= 0, "svd(): ?gesdd rejected argument ", -info);
    if (info > 0) {
      int64_t seen = failed.load();
      while (m < seen && !failed.compare_exchange_weak(seen, m)) {
      }
    }
    T* u = U + m * M * ku;
    for (int i = 0; i < M; ++i)
      for (int c = 0; c < ku; ++c) u[i * ku + c] = uc[i + static_cast<size_t>(c) * M];
    T* vh = Vh + m * kv * N;
    for (int r = 0; r < kv; ++r)
      for (int j = 0; j < N; ++j) vh[r * N + j] = vc[r + static_cast<size_t>(j) * kv];
  }
  return true;
}
#endif

// dst (row-major, contiguous) = src, a (b, r, c) tensor of any strides.
template <typename scalar_t>
void copy_matrices(const at::Tensor& src, scalar_t* dst) {
  const scalar_t* p = src.const_data_ptr<scalar_t>();
  const int64_t b = src.size(0), r = src.size(1), c = src.size(2);
  const int64_t s0 = src.stride(0), s1 = src.stride(1), s2 = src.stride(2);
  for (int64_t m = 0; m < b; ++m)
    for (int64_t i = 0; i < r; ++i)
      for (int64_t j = 0; j < c; ++j) *dst++ = p[m * s0 + i * s1 + j * s2];
}

}  // namespace

std::tuple<at::Tensor, at::Tensor, at::Tensor> svd(const at::Tensor& A_in, bool full_matrices) {
  return svd_named(A_in, full_matrices, "svd");
}

std::tuple<at::Tensor, at::Tensor, at::Tensor> svd_named(const at::Tensor& A_in, bool full_matrices, const char* op) {
  check_matrix(A_in, op, "A");
  const at::Tensor A = A_in.detach();
  const int64_t M = A.size(-2), N = A.size(-1), K = std::min(M, N);
  const at::IntArrayRef batch = A.sizes().slice(0, A.dim() - 2);
  const at::Tensor Af = flatten_batch(A, 2);
  const int64_t b = Af.size(0);

  // Non-finite input would make LAPACK return garbage (or loop): refuse it, naming the
  // first offending matrix. Each task checks its chunk (the fused kernel while it loads) and
  // raises a flag; the error is built after the parallel loop.
  auto refuse_non_finite = [&] {
    const at::Tensor bad = at::isfinite(Af).logical_not().flatten(1).any(1);
    const int64_t first = bad.nonzero().select(1, 0)[0].item<int64_t>();
    TORCH_CHECK_VALUE(false, op, "(): argument 'A' contains non-finite values (NaN or Inf)",
                      batch.empty() ? std::string("")
                                    : " in the matrix at batch index " +
                                          batch_index_string(first, batch));
  };
  const bool small = M > 0 && N > 0 && use_small_path(M, N);
  // Which path ran, for the profiler (a tensor-free record costs a flag check when it is off).
  RECORD_FUNCTION(small ? "svdjac::svd_jacobi" : "svdjac::svd_lapack", std::vector<c10::IValue>());

  const int64_t ku = full_matrices ? M : K, kv = full_matrices ? N : K;
  at::Tensor U = at::empty({b, M, ku}, A.options());
  at::Tensor S = at::empty({b, K}, A.options());
  at::Tensor Vh = at::empty({b, kv, N}, A.options());
  if (M == 0 || N == 0) {
    // Nothing to decompose; LAPACK is not needed for the identity blocks.
    U.copy_(at::eye(M, ku, A.options()).expand({b, M, ku}));
    Vh.copy_(at::eye(kv, N, A.options()).expand({b, kv, N}));
  } else {
    std::atomic<bool> finite{true};
    std::atomic<int64_t> not_converged{b};
    AT_DISPATCH_FLOATING_TYPES(A.scalar_type(), "svd", [&] {
      // ?gesdd directly where torch exports it and the sizes fit its 32-bit integers
      // (a generous bound: its workspace is O(K^2 + M N)).
      bool direct = false;
#ifdef SVDJAC_HAVE_GESDD
      direct = Gesdd<scalar_t>::available() && std::max(M, N) <= (int64_t(1) << 13);
#endif
      const scalar_t* a = Af.const_data_ptr<scalar_t>();
      scalar_t* u = U.data_ptr<scalar_t>();
      scalar_t* s = S.data_ptr<scalar_t>();
      scalar_t* vh = Vh.data_ptr<scalar_t>();
      const int64_t bs = Af.stride(0), rs = Af.stride(1), cs = Af.stride(2);
      for_each_chunk(b, 4 * M * N * K, [&](int64_t begin, int64_t end) {
        if (small) {
          if (!small_svd<scalar_t>(a + begin * bs, bs, rs, cs, end - begin, M, N, full_matrices,
                                   u + begin * M * ku, s + begin * K, vh + begin * kv * N))
            finite.store(false);
        } else if (direct) {
#ifdef SVDJAC_HAVE_GESDD
          if (!gesdd_chunk<scalar_t>(a, bs, rs, cs, begin, end, static_cast<int>(M), static_cast<int>(N),
                                     full_matrices, u, s, vh, not_converged)) {
            finite.store(false);
            return;
          }
#endif
        } else {
          // The chunk is checked before LAPACK sees it (a plain loop: cheaper than
          // isfinite().all(), most of all right after other work has flushed the caches).
          bool ok = true;
          for (int64_t m = begin; m < end; ++m)
            for (int64_t i = 0; i < M; ++i)
              for (int64_t j = 0; j < N; ++j) ok &= std::isfinite(a[m * bs + i * rs + j * cs]);
          if (!ok) {
            finite.store(false);
            return;
          }
          at::AutoDispatchBelowADInplaceOrView guard;
          auto [lu, ls, lvh] = at::linalg_svd(Af.narrow(0, begin, end - begin), full_matrices);
          // LAPACK's U and Vh are column-major: plain strided copies into the row-major outputs.
          copy_matrices(lu, u + begin * M * ku);
          copy_matrices(ls.unsqueeze(-1), s + begin * K);
          copy_matrices(lvh, vh + begin * kv * N);
        }
        for (int64_t m = begin; m < end; ++m)
          normalize_signs<scalar_t>(u + m * M * ku, vh + m * kv * N, M, N, ku, kv);
      });
    });
    if (!finite.load()) refuse_non_finite();
    TORCH_CHECK(not_converged.load() == b, op, "(): LAPACK's divide-and-conquer SVD did not converge for argument 'A'",
                batch.empty() ? std::string("")
                              : " (the matrix at batch index " + batch_index_string(not_converged.load(), batch) + ")",
                "; the input may be badly scaled or contain extreme values");
  }
  return {U.view(batch_shape(A, 2, {M, ku})), S.view(batch_shape(A, 2, {K})), Vh.view(batch_shape(A, 2, {kv, N}))};
}

void check_singular_values(const at::Tensor& S, int64_t K, const char* op, bool of_A) {
  // Singular values that overflowed (a finite float32 A with entries near its largest gives
  // S = inf, as torch.linalg.svd does) have no derivative: every coupling would count as
  // degenerate and the result would be finite but meaningless. O(K) per matrix.
  AT_DISPATCH_FLOATING_TYPES(S.scalar_type(), "check_singular_values", [&] {
    const at::Tensor s = S.contiguous();
    const scalar_t* p = s.const_data_ptr<scalar_t>();
    for (int64_t i = 0, n = s.numel(); i < n; ++i)
      if (!std::isfinite(p[i])) {
        const at::IntArrayRef batch = S.sizes().slice(0, S.dim() - 1);
        TORCH_CHECK_VALUE(false, op, of_A ? "(): the singular values of argument 'A' overflow its dtype"
                                          : "(): argument 'S' has non-finite values",
                          batch.empty() ? std::string("") : " in the matrix at batch index " + batch_index_string(i / K, batch),
                          ": singular values that overflowed (e.g. those of a float32 A with entries near 3.4e38) "
                          "have no derivative; compute the SVD in float64");
      }
  });
}

std::tuple<int64_t, int64_t, int64_t> check_factors(const at::Tensor& U, const at::Tensor& S,
                                                    const at::Tensor& Vh, bool full_matrices,
                                                    const char* op) {
  check_matrix(U, op, "U");
  check_matrix(Vh, op, "Vh");
  const int64_t M = U.size(-2), N = Vh.size(-1), K = std::min(M, N);
  check_like(U, U, op, "U", batch_shape(U, 2, {M, full_matrices ? M : K}));
  check_like(S, U, op, "S", batch_shape(U, 2, {K}));
  check_like(Vh, U, op, "Vh", batch_shape(U, 2, {full_matrices ? N : K, N}));
  check_singular_values(S, K, op, false);
  return {M, N, K};
}

}  // namespace svdjac
