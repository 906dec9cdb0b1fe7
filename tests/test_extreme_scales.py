"""Derivatives at the edges of the floating-point range, checked by scale invariance.

For a power of two c, the SVD of c·A has the factors of A and c·S. So the gradient of a loss of
U and V alone scales as 1/c, and the JVP along dA = A is exactly dS = S, dU = dVh = 0. Both hold
where 1/(s_l - s_k) or P_kl + P_lk overflow: a gap above the tolerance at a tiny scale, or a
tangent near the top of the range. The couplings are then formed in units of s_max (see
``reference.Coupling``); before that, these cases gave NaN.
"""
import pytest
import torch

import torch_svdjac
from torch_svdjac import reference

# (dtype, tiny scale, relative gap of s_1 and s_2): the gap is above the default tolerance
# (8 K eps s_max) but c·gap is below 1/max(dtype), so 1/(s_1 - s_2) overflows.
TINY = [(torch.float64, 2.0**-1000, 1e-9), (torch.float32, 2.0**-120, 1e-3)]
RTOL = {torch.float64: 1e-9, torch.float32: 2e-3}


def spectrum_matrix(gen, n, gap, dtype):
    """Q1 diag(1, 1 - gap, then spread down to 0.1) Q2^T: s_3.. far from the close pair."""
    Q1 = torch.linalg.qr(torch.randn(n, n, generator=gen, dtype=torch.float64))[0]
    Q2 = torch.linalg.qr(torch.randn(n, n, generator=gen, dtype=torch.float64))[0]
    s = torch.linspace(0.6, 0.1, n, dtype=torch.float64)
    s[0], s[1] = 1.0, 1.0 - gap
    return (Q1 * s @ Q2.mT).to(dtype)


def third_vector_loss(U, S, Vh, G1, G2):
    """u_3^T G1 u_3 + v_3^T G2 v_3: gauge-invariant, and blind to the close pair's rotation."""
    u, v = U[..., :, 2], Vh[..., 2, :]
    return (u @ G1 @ u + v @ G2 @ v).sum()


def spectrum_rect(gen, m, n, gap, dtype):
    """An m x n matrix with the spectrum of spectrum_matrix (min(m, n) values)."""
    k = min(m, n)
    Q1 = torch.linalg.qr(torch.randn(m, k, generator=gen, dtype=torch.float64))[0]
    Q2 = torch.linalg.qr(torch.randn(n, k, generator=gen, dtype=torch.float64))[0]
    s = torch.linspace(0.6, 0.1, k, dtype=torch.float64)
    s[0], s[1] = 1.0, 1.0 - gap
    return (Q1 * s @ Q2.mT).to(dtype)


SHAPES = [(3, 3), (10, 10), (5, 3), (3, 6), (12, 9)]  # fused and LAPACK paths, and D3 (tall, wide)


@pytest.mark.parametrize("full_matrices", [False, True])
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype, c, gap", TINY)
def test_backward_at_tiny_scale_is_the_scaled_gradient(gen, shape, full_matrices, dtype, c, gap):
    m, n = shape
    A = spectrum_rect(gen, m, n, gap, dtype)
    G1 = torch.randn(m, m, generator=gen, dtype=dtype)
    G2 = torch.randn(n, n, generator=gen, dtype=dtype)
    G3 = torch.randn(m, n, generator=gen, dtype=dtype)

    def grad_at(X):
        X = X.clone().requires_grad_()
        U, S, Vh = torch_svdjac.svd(X, full_matrices)
        loss = third_vector_loss(U, S, Vh, G1, G2)
        if full_matrices and m != n:  # the complement, through its projector (D6)
            loss = loss + (U[:, n:] @ U[:, n:].mT * G1).sum() + (Vh[m:].mT @ Vh[m:] * G2).sum()
        if m != n:  # the S+ term of D3: the polar factor's u_3 v_3^T part, scaled by nothing
            loss = loss + (torch.outer(U[:, 2], Vh[2]) * G3).sum()
        return torch.autograd.grad(loss, X)[0]

    g1, gc = grad_at(A), grad_at(A * c)
    assert gc.isfinite().all()  # entries up to ~1/c: large, but finite
    torch.testing.assert_close(gc * c, g1, rtol=RTOL[dtype], atol=RTOL[dtype] * g1.abs().max().item())


@pytest.mark.parametrize("dtype, c, gap", TINY)
def test_reference_backward_at_tiny_scale_is_the_scaled_gradient(gen, dtype, c, gap):
    A = spectrum_matrix(gen, 4, gap, dtype)
    G1 = torch.randn(4, 4, generator=gen, dtype=dtype)

    def grad_at(X):
        U, S, Vh = reference.svd(X)
        gU = torch.zeros_like(U)
        gU[:, 2] = (G1 + G1.mT) @ U[:, 2]
        return reference.svd_backward(gU, None, None, U, S, Vh, False)

    g1, gc = grad_at(A), grad_at(A * c)
    torch.testing.assert_close(gc * c, g1, rtol=RTOL[dtype], atol=RTOL[dtype] * g1.abs().max().item())


@pytest.mark.parametrize("n", [3, 10])
@pytest.mark.parametrize("dtype, c, gap", TINY)
def test_jacobian_columns_of_separated_vectors_at_tiny_scale(gen, n, dtype, c, gap):
    """dU[:, k] of a separated s_k scales as 1/c. Those of the close pair overflow here (its
    gap c · gap is below 1 / max), so svd_jacobian refuses the call: it had returned inf and NaN
    in their columns, which nothing flagged. The reference twin still returns the separated
    columns (README, a known limit), and they scale as 1/c."""
    A = spectrum_matrix(gen, n, gap, dtype)
    assert c * gap * torch.finfo(dtype).max < 1
    with pytest.raises(ValueError, match=f"svd_jacobian\\(\\): the Jacobian overflows {str(dtype)[6:]}"):
        torch_svdjac.svd_jacobian(A * c)
    J1 = torch_svdjac.svd_jacobian(A)
    torch.testing.assert_close(torch_svdjac.svd_jacobian(A * 2.0**-20).dU * 2.0**-20, J1.dU, rtol=RTOL[dtype], atol=0)
    dU = reference.svd_jacobian(*reference.svd(A * c))[0]
    assert dU[:, 2:].isfinite().all()
    scale = J1.dU[:, 2:].abs().max().item()
    torch.testing.assert_close(dU[:, 2:] * c, J1.dU[:, 2:], rtol=RTOL[dtype], atol=RTOL[dtype] * scale)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype, c, gap", TINY)
def test_jvp_at_tiny_scale_is_the_scaled_jvp(gen, shape, dtype, c, gap):
    """jvp(cA, c dA) = (dU, c dS, dVh) of jvp(A, dA), for the columns of the separated s_3..."""
    m, n = shape
    A = spectrum_rect(gen, m, n, gap, dtype)
    dA = torch.randn(m, n, generator=gen, dtype=dtype)

    def jvp(X, T):
        return torch.func.jvp(lambda Y: tuple(torch_svdjac.svd(Y)), (X,), (T,))[1]

    (dU1, dS1, dVh1), (dUc, dSc, dVhc) = jvp(A, dA), jvp(A * c, dA * c)
    for got, want in ((dUc[:, 2:], dU1[:, 2:]), (dSc[2:] / c, dS1[2:]), (dVhc[2:], dVh1[2:])):
        assert got.isfinite().all()
        torch.testing.assert_close(got, want, rtol=RTOL[dtype], atol=RTOL[dtype] * want.abs().max().item())


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_zero_tolerance_at_the_top_of_the_range(dtype):
    """degenerate_tol = 0 with s_max far above the unscaled window and s_2, s_3 so small that
    scaled by s_max they underflow (their reciprocals would overflow, and the backward was NaN
    in a first version of the scaling); such a tolerance keeps the couplings unscaled. Factors
    of a diagonal matrix, so the answers are known exactly."""
    top, low = (2.0**1000, 2.0**-100) if dtype == torch.float64 else (2.0**110, 2.0**-60)
    s2, s3 = low, low / 2
    S = torch.tensor([top, s2, s3], dtype=dtype)
    U, Vh = torch.eye(4, 3, dtype=dtype), torch.eye(3, dtype=dtype)
    gU = torch.zeros(4, 3, dtype=dtype)
    gU[3, 2] = 1.0  # through S+ (D3): dL/dA[3, 2] = 1/s_3
    gU2 = torch.zeros(4, 3, dtype=dtype)
    gU2[1, 2] = 1.0  # through E, F of the pair (s_2, s_3)
    for backward in (torch.ops.svdjac.svd_backward, reference.svd_backward):
        g = backward(gU, None, None, U, S, Vh, False, 0.0)
        assert float(g[3, 2]) == 1 / s3 and g.isfinite().all()
        g2 = backward(gU2, None, None, U, S, Vh, False, 0.0)
        assert g2.isfinite().all()
        d = s3 * s3 - s2 * s2  # gP_kl = (J_kl - J_lk)(E_kl + F_kl) / 2 with J = e_1 e_2^T
        want = torch.tensor([[0.0, s3 / d], [s2 / d, 0.0]], dtype=torch.float64)
        torch.testing.assert_close(g2[1:3, 1:3].double(), want, rtol=1e-6, atol=0)


# (dtype, c): s_max·c just under max(dtype), so P_kk + P_kk overflows for dA = A.
HUGE = [(torch.float64, 2.0**1023), (torch.float32, 2.0**127)]


@pytest.mark.parametrize("n", [3, 10])
@pytest.mark.parametrize("dtype, c", HUGE)
def test_jvp_along_the_matrix_near_the_top_of_the_range(gen, n, dtype, c):
    A = spectrum_matrix(gen, n, 0.25, dtype) * c * 1.5  # s_max = 1.5 c
    eps = torch.finfo(dtype).eps
    _, (dU, dS, dVh) = torch.func.jvp(lambda X: tuple(torch_svdjac.svd(X)), (A,), (A,))
    U, S, Vh = reference.svd(A)
    refs = [reference.svd_jvp(A, U, S, Vh, False)]
    for got_U, got_S, got_Vh in [(dU, dS, dVh)] + refs:
        torch.testing.assert_close(got_S, torch_svdjac.svdvals(A), rtol=100 * n * eps, atol=0)
        assert got_U.abs().max() < 100 * n * eps and got_Vh.abs().max() < 100 * n * eps
