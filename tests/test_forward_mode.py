"""Forward mode: agreement with torch, the adjoint identity with the backward, forward_ad."""
import pytest
import torch
import torch.autograd.forward_ad as fwAD

import torch_svdjac
from torch_svdjac import reference
from helpers import essential, torch_svd, with_spectrum

SHAPES = [(3, 3), (5, 3), (3, 5), (4, 7, 6), (2, 6, 9)]


def inputs(gen, kind, shape):
    if kind == "generic":
        return torch.randn(shape, generator=gen, dtype=torch.float64)
    if kind == "rank_deficient":
        *batch, m, n = shape
        k = min(m, n)
        spectrum = [2.0 + i for i in range(k - 1, 0, -1)] + [0.0]
        return torch.stack([with_spectrum(gen, spectrum, m, n) for _ in range(max(1, int(torch.tensor(batch).prod())))]).reshape(shape)
    raise ValueError(kind)


@pytest.mark.parametrize("shape", SHAPES)
def test_jvp_matches_torch(gen, shape):
    """Same LAPACK factors as torch, so the tangents themselves can be compared."""
    A = torch.randn(shape, generator=gen, dtype=torch.float64)
    dA = torch.randn(shape, generator=gen, dtype=torch.float64)
    _, ours = torch.func.jvp(lambda A: tuple(torch_svdjac.svd(A)), (A,), (dA,))
    _, theirs = torch.func.jvp(lambda A: tuple(torch_svd(A)), (A,), (dA,))
    for a, b in zip(ours, theirs):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=0)


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("full_matrices", [False, True])
@pytest.mark.parametrize("kind", ["generic", "rank_deficient"])
def test_adjoint_identity(gen, shape, full_matrices, kind):
    """<Jᵀg, dA> = <g, J dA> between the C++ backward and jvp, and the reference's."""
    A = inputs(gen, kind, shape)
    U, S, Vh = torch_svdjac.svd(A, full_matrices=full_matrices)
    dA = torch.randn(shape, generator=gen, dtype=torch.float64)
    gU, gS, gVh = (torch.randn(t.shape, generator=gen, dtype=torch.float64) for t in (U, S, Vh))
    for impl in (torch.ops.svdjac, reference):
        gA = impl.svd_backward(gU, gS, gVh, U, S, Vh, full_matrices, None)
        dU, dS, dVh = impl.svd_jvp(dA, U, S, Vh, full_matrices, None)
        lhs = (gA * dA).sum()
        rhs = (gU * dU).sum() + (gS * dS).sum() + (gVh * dVh).sum()
        torch.testing.assert_close(lhs, rhs, atol=1e-10, rtol=1e-10)


def test_adjoint_identity_essential(gen):
    E = torch.stack([essential(gen) for _ in range(8)])
    U, S, Vh = torch_svdjac.svd(E)
    dA = torch.randn(E.shape, generator=gen, dtype=torch.float64)
    gU, gS, gVh = (torch.randn(t.shape, generator=gen, dtype=torch.float64) for t in (U, S, Vh))
    gA = torch.ops.svdjac.svd_backward(gU, gS, gVh, U, S, Vh, False, None)
    dU, dS, dVh = torch.ops.svdjac.svd_jvp(dA, U, S, Vh, False, None)
    torch.testing.assert_close((gA * dA).sum(), (gU * dU).sum() + (gS * dS).sum() + (gVh * dVh).sum())


def test_forward_ad_module(gen):
    """torch.autograd.forward_ad dual tensors, against torch.func.jvp of the same function."""
    A = torch.randn(5, 4, generator=gen, dtype=torch.float64)
    dA = torch.randn(5, 4, generator=gen, dtype=torch.float64)

    def fn(A):
        U, S, Vh = torch_svdjac.svd(A, full_matrices=True)
        return U[:, :2] @ U[:, :2].T + (U[:, 4:] @ U[:, 4:].T) * S.sum()

    with fwAD.dual_level():
        out = fn(fwAD.make_dual(A, dA))
        tangent = fwAD.unpack_dual(out).tangent
    _, expected = torch.func.jvp(fn, (A,), (dA,))
    torch.testing.assert_close(tangent, expected)
    # ... and against torch for the same gauge-invariant quantity (I - UUᵀ replaces U⊥U⊥ᵀ).

    def fn_torch(A):
        U, S, Vh = torch_svd(A)
        return U[:, :2] @ U[:, :2].T + (torch.eye(5, dtype=A.dtype) - U @ U.T) * S.sum()

    _, theirs = torch.func.jvp(fn_torch, (A,), (dA,))
    torch.testing.assert_close(tangent, theirs, atol=1e-10, rtol=0)


@pytest.mark.parametrize("fn", ["svdvals", "svd_U"])
def test_forward_over_reverse_with_dual_tensors(gen, fn):
    """Forward AD (dual tensors) over a plain backward, without create_graph: the backward's
    result is differentiated by the dual level, so the kernels (no derivative) must not serve.
    Against torch on the same non-degenerate, gauge-invariant function."""
    A = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    dA = torch.randn(4, 3, generator=gen, dtype=torch.float64)

    def loss(svd, X):
        U, S, _ = svd(X)
        return S.pow(3).sum() if fn == "svdvals" else (U[:, :2] @ U[:, :2].T).pow(2).sum() * S[0]

    tangents = []
    for svd in (lambda X: torch_svdjac.svd(X), torch_svd):
        with fwAD.dual_level():
            X = fwAD.make_dual(A.clone().requires_grad_(), dA)
            (g,) = torch.autograd.grad(loss(svd, X), X)
            tangents.append(fwAD.unpack_dual(g).tangent)
    ours, theirs = tangents
    assert ours is not None and theirs.abs().max() > 1e-3
    torch.testing.assert_close(ours, theirs, atol=1e-10, rtol=1e-10)
