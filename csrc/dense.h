// Per-matrix reverse and forward mode of the SVD through ?gemm (dense_grad.cpp), for matrices
// above the fused kernels' sizes. Row-major factors as small.h: U (M, ku), S (K), Vh (kv, N).
#pragma once

#include <cstdint>

namespace svdjac {

// Scratch elements one call needs.
int64_t dense_backward_scratch(int64_t M, int64_t N);
int64_t dense_jvp_scratch(int64_t M, int64_t N);

// gA (M x N) = VJP of DESIGN.md D5/D6; gU, gS, gVh may be null (zero).
template <typename T>
void dense_backward(const T* gU, const T* gS, const T* gVh, const T* U, const T* S, const T* Vh, int64_t M,
                    int64_t N, int64_t ku, int64_t kv, const double* tol, T* gA, T* scratch);

// (dU, dS, dVh) = JVP of DESIGN.md D4/D6 for the tangent dA (M x N); every entry is written.
template <typename T>
void dense_jvp(const T* dA, const T* U, const T* S, const T* Vh, int64_t M, int64_t N, int64_t ku, int64_t kv,
               const double* tol, T* dU, T* dS, T* dVh, T* scratch);

}  // namespace svdjac
