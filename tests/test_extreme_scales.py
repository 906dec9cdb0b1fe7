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


@pytest.mark.parametrize("n", [3, 10])
@pytest.mark.parametrize("dtype, c, gap", TINY)
def test_backward_at_tiny_scale_is_the_scaled_gradient(gen, n, dtype, c, gap):
    A = spectrum_matrix(gen, n, gap, dtype)
    G1 = torch.randn(n, n, generator=gen, dtype=dtype)
    G2 = torch.randn(n, n, generator=gen, dtype=dtype)

    def grad_at(X):
        X = X.clone().requires_grad_()
        return torch.autograd.grad(third_vector_loss(*torch_svdjac.svd(X), G1, G2), X)[0]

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
    """dU[:, k] of a separated s_k scales as 1/c; those of the close pair truly overflow."""
    A = spectrum_matrix(gen, n, gap, dtype)
    J1, Jc = torch_svdjac.svd_jacobian(A), torch_svdjac.svd_jacobian(A * c)
    ref = reference.svd_jacobian(*reference.svd(A * c))
    for dU in (Jc.dU, ref[0]):
        assert dU[:, 2:].isfinite().all()
        scale = J1.dU[:, 2:].abs().max().item()
        torch.testing.assert_close(dU[:, 2:] * c, J1.dU[:, 2:], rtol=RTOL[dtype], atol=RTOL[dtype] * scale)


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
