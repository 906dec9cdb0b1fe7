// The svdjac operators (schemas in register.cpp). Shapes: A (..., M, N),
// K = min(M, N); U (..., M, K|M), S (..., K), Vh (..., K|N, N) for
// full_matrices false|true. All outputs are contiguous.
#pragma once

#include <ATen/ATen.h>

#include <optional>
#include <tuple>

namespace svdjac {

std::tuple<at::Tensor, at::Tensor, at::Tensor> svd(const at::Tensor& A, bool full_matrices);
// svd whose errors name `op` (svd_with_jacobian passes "svd_jacobian").
std::tuple<at::Tensor, at::Tensor, at::Tensor> svd_named(const at::Tensor& A, bool full_matrices, const char* op);

at::Tensor svd_backward(const std::optional<at::Tensor>& gU, const std::optional<at::Tensor>& gS,
                        const std::optional<at::Tensor>& gVh, const at::Tensor& U,
                        const at::Tensor& S, const at::Tensor& Vh, bool full_matrices,
                        std::optional<double> tol);

std::tuple<at::Tensor, at::Tensor, at::Tensor> svd_jvp(const at::Tensor& dA, const at::Tensor& U,
                                                       const at::Tensor& S, const at::Tensor& Vh,
                                                       bool full_matrices,
                                                       std::optional<double> tol);

// The full Jacobian (DESIGN.md D7) of a thin SVD: dU (..., M, K, M, N),
// dS (..., K, M, N), dVh (..., K, N, M, N).
std::tuple<at::Tensor, at::Tensor, at::Tensor> svd_jacobian(const at::Tensor& U,
                                                            const at::Tensor& S,
                                                            const at::Tensor& Vh,
                                                            std::optional<double> tol);

// The thin SVD of A and its full Jacobian in one call: svd(A, false) then svd_jacobian, with
// the output's first lines written while LAPACK runs.
std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor, at::Tensor> svd_with_jacobian(
    const at::Tensor& A, std::optional<double> tol);

// ValueError where S has a non-finite entry (an overflowed SVD has no derivative); of_A: the
// message names the input A whose SVD overflowed, not an argument S.
void check_singular_values(const at::Tensor& S, int64_t K, const char* op, bool of_A);
// Checks U, S, Vh against each other and S's values; returns (M, N, K).
std::tuple<int64_t, int64_t, int64_t> check_factors(const at::Tensor& U, const at::Tensor& S,
                                                    const at::Tensor& Vh, bool full_matrices,
                                                    const char* op);

}  // namespace svdjac
