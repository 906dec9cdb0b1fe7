"""Exact essential matrices (s = 1, 1, 0): gradients of gauge-invariant functions are finite and
equal sign-aligned finite differences; torch.linalg.svd's are not. Both sides of the
degeneracy tolerance (DESIGN.md D8)."""
import math

import pytest
import torch

import torch_svdjac
from helpers import torch_svd, aligned_central_difference, essential, essential_losses, rotation_from_essential, with_spectrum

LOSSES = essential_losses()


def thin_svd(A):
    return torch_svd(A)


def vjp(fn, svd, A, G):
    A = A.clone().requires_grad_()
    (g,) = torch.autograd.grad((fn(*svd(A)) * G).sum(), A)
    return g


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("loss", LOSSES)
def test_essential_float64_matches_aligned_fd(seed, loss):
    gen = torch.Generator().manual_seed(seed)
    E = essential(gen)
    s = torch.linalg.svdvals(E)
    assert abs(float(s[0] - s[1])) < 1e-14 and float(s[2]) < 1e-14
    fn = LOSSES[loss]
    G = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    grad = vjp(fn, torch_svdjac.svd, E, G)
    assert bool(torch.isfinite(grad).all())
    for _ in range(3):
        dA = torch.randn(3, 3, generator=gen, dtype=torch.float64)
        fd = (aligned_central_difference(fn, thin_svd, E, dA) * G).sum()
        assert abs(float((grad * dA).sum() - fd)) < 1e-6 * max(1.0, abs(float(fd)))


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("loss", LOSSES)
def test_essential_float32(seed, loss):
    """An essential matrix built in float32 counts as degenerate under the default tolerance;
    its float32 gradient agrees with float64 aligned finite differences on the same matrix."""
    gen = torch.Generator().manual_seed(100 + seed)
    E32 = essential(gen, torch.float32)
    fn = LOSSES[loss]
    G = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    grad32 = vjp(lambda U, S, Vh: fn(U.double(), S.double(), Vh.double()), torch_svdjac.svd, E32, G)
    assert grad32.dtype == torch.float32 and bool(torch.isfinite(grad32).all())
    E64 = E32.double()
    # Differentiate on the branch the float32 factors chose (see aligned_central_difference).
    ref = [t.double() for t in torch_svdjac.svd(E32)]
    for _ in range(3):
        dA = torch.randn(3, 3, generator=gen, dtype=torch.float64)
        fd = (aligned_central_difference(fn, thin_svd, E64, dA, h=1e-5, ref=ref) * G).sum()
        assert abs(float((grad32.double() * dA).sum() - fd)) < 2e-4 * max(1.0, abs(float(fd)))


def test_torch_fails_where_we_do_not():
    """E = [e_z]x R_x(0.5): LAPACK's gap s_1 - s_2 is exactly 0, torch's gradient is NaN."""
    c, s = math.cos(0.5), math.sin(0.5)
    R = torch.tensor([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=torch.float64)
    tx = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 0]], dtype=torch.float64)
    E = tx @ R
    G = torch.ones(3, 3, dtype=torch.float64)
    fn = LOSSES["rotation"]
    theirs = vjp(fn, thin_svd, E, G)
    ours = vjp(fn, torch_svdjac.svd, E, G)
    assert not bool(torch.isfinite(theirs).all())
    assert bool(torch.isfinite(ours).all())
    dA = torch.randn(3, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    fd = (aligned_central_difference(fn, thin_svd, E, dA) * G).sum()
    assert abs(float((ours * dA).sum() - fd)) < 1e-6


def test_torch_is_wrong_on_random_essentials():
    """Where torch's gradient is finite at an essential matrix, it is rounding noise divided by
    a ~1e-16 gap: far from the aligned finite difference on most matrices."""
    bad = 0
    for seed in range(10):
        gen = torch.Generator().manual_seed(seed)
        E = essential(gen)
        G = torch.randn(3, 3, generator=gen, dtype=torch.float64)
        dA = torch.randn(3, 3, generator=gen, dtype=torch.float64)
        theirs = vjp(LOSSES["rotation"], thin_svd, E, G)
        fd = (aligned_central_difference(LOSSES["rotation"], thin_svd, E, dA) * G).sum()
        if not bool(torch.isfinite(theirs).all()) or abs(float((theirs * dA).sum() - fd)) > 1e-4:
            bad += 1
    assert bad >= 5


class TestTolerance:
    def test_close_but_distinct_values_are_not_disturbed(self, gen):
        """A relative gap of 1e-9 is far above the default tolerance (~5e-15): the derivative of
        a non-invariant output (u_0 itself) equals torch's exact one."""
        A = with_spectrum(gen, [1.0 + 1e-9, 1.0, 0.5], 3, 3).requires_grad_()
        G = torch.randn(3, generator=gen, dtype=torch.float64)
        (ours,) = torch.autograd.grad((torch_svdjac.svd(A).U[:, 0] * G).sum(), A)
        (untruncated,) = torch.autograd.grad((torch_svdjac.svd(A, degenerate_tol=0.0).U[:, 0] * G).sum(), A)
        (theirs,) = torch.autograd.grad((thin_svd(A).U[:, 0] * G).sum(), A)
        assert ours.abs().max() > 1e6  # the true derivative is ~1/gap
        torch.testing.assert_close(ours, untruncated, rtol=1e-12, atol=0)
        # u_0 itself is only determined to eps/gap ~ 1e-7 here, so two SVD algorithms agree to that
        torch.testing.assert_close(ours, theirs, rtol=0, atol=1e-5 * float(theirs.abs().max()))

    def test_explicit_tolerance_truncates(self, gen):
        """degenerate_tol above the gap truncates: invariant losses stay exact, the split of the
        cluster (u_0 alone) is no longer followed — the documented bias of early truncation."""
        A = with_spectrum(gen, [1.0 + 1e-9, 1.0, 0.5], 3, 3).requires_grad_()
        G = torch.randn(3, generator=gen, dtype=torch.float64)
        (ours,) = torch.autograd.grad((torch_svdjac.svd(A, degenerate_tol=1e-6).U[:, 0] * G).sum(), A)
        (theirs,) = torch.autograd.grad((thin_svd(A).U[:, 0] * G).sum(), A)
        assert ours.abs().max() < 1e3 and not torch.allclose(ours, theirs)

        def projector(svd):
            U = svd(A).U
            return (U[:, :2] @ U[:, :2].T * torch.arange(9.0, dtype=A.dtype).view(3, 3)).sum()

        (p_ours,) = torch.autograd.grad(projector(lambda A: torch_svdjac.svd(A, degenerate_tol=1e-6)), A)
        (p_theirs,) = torch.autograd.grad(projector(thin_svd), A)
        torch.testing.assert_close(p_ours, p_theirs, rtol=0, atol=1e-6)

    def test_no_truncation_lets_rounding_noise_through(self):
        """degenerate_tol=0 at an essential matrix whose computed gap is ~1e-16 but not 0 gives a
        wrong gradient; the default tolerance gives the right one."""
        fn = LOSSES["rotation"]
        found = False
        for seed in range(20):
            gen = torch.Generator().manual_seed(seed)
            E = essential(gen)
            s = torch.linalg.svdvals(E)
            if float(s[0] - s[1]) == 0.0:
                continue
            G = torch.randn(3, 3, generator=gen, dtype=torch.float64)
            dA = torch.randn(3, 3, generator=gen, dtype=torch.float64)
            fd = float((aligned_central_difference(fn, thin_svd, E, dA) * G).sum())
            default = float((vjp(fn, torch_svdjac.svd, E, G) * dA).sum())
            untruncated = float((vjp(fn, lambda A: torch_svdjac.svd(A, degenerate_tol=0.0), E, G) * dA).sum())
            assert abs(default - fd) < 1e-6
            if not math.isfinite(untruncated) or abs(untruncated - fd) > 1e-4:
                found = True
        assert found


def test_rotation_gradient_float32_batched(gen):
    """A batch of float32 essential matrices, as a pose pipeline would see them."""
    E = torch.stack([essential(gen, torch.float32) for _ in range(16)]).requires_grad_()
    U, S, Vh = torch_svdjac.svd(E)
    R = torch.stack([rotation_from_essential(U[i], Vh[i]) for i in range(16)])
    R.sum().backward()
    assert bool(torch.isfinite(E.grad).all())
    # each entry's gradient is that of the same matrix alone (which test_essential_float32
    # checks against aligned finite differences), not merely finite
    for i in range(16):
        Ei = E[i].detach().clone().requires_grad_()
        Ui, _, Vhi = torch_svdjac.svd(Ei)
        rotation_from_essential(Ui, Vhi).sum().backward()
        torch.testing.assert_close(E.grad[i], Ei.grad, rtol=0, atol=1e-5)
    assert float(E.grad.abs().max()) > 0.1


@pytest.mark.parametrize("seed", range(3))
def test_reconstruction_at_a_repeated_value_misses_the_split_direction(seed):
    """What the README says the truncation does to U f(S) Vᵀ at a repeated σ: the gradient of
    <U S Vᵀ, G> (exactly G, since U S Vᵀ = A) misses the off-diagonal symmetric part of Uᵀ G V
    inside the cluster, and only that; for a projector onto the cluster it is exact."""
    gen = torch.Generator().manual_seed(seed)
    A = with_spectrum(gen, [2.0, 2.0, 1.0], 3, 3)
    G = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    X = A.clone().requires_grad_()
    U, S, Vh = torch_svdjac.svd(X)
    (g,) = torch.autograd.grad(((U * S) @ Vh * G).sum(), X)
    J = U.detach().mT @ G @ Vh.detach().mT
    split = 0.5 * (J[0, 1] + J[1, 0])
    missed = split * (torch.outer(U[:, 0], Vh[1]) + torch.outer(U[:, 1], Vh[0])).detach()
    torch.testing.assert_close(g, G - missed, atol=1e-12, rtol=0)
    assert abs(float(split)) > 1e-3  # the draw has such a part: the gradient is not G
    def projector(U, S, Vh):
        return (U[:, :2] @ U[:, :2].mT * G).sum()

    (gp,) = torch.autograd.grad(projector(*torch_svdjac.svd(X)), X)
    for dA in (torch.randn(3, 3, generator=gen, dtype=torch.float64), missed / split):  # the split direction too
        fd = aligned_central_difference(projector, torch_svdjac.svd, A, dA)
        torch.testing.assert_close((gp * dA).sum(), fd, atol=1e-7, rtol=0)


def _mp_projector_gradient(A: torch.Tensor, G: torch.Tensor, cluster: int, digits: int = 50) -> torch.Tensor:
    """d⟨G, U_c U_cᵀ⟩/dA (U_c: the first ``cluster`` left singular vectors) by central differences
    at ``digits`` digits (mpmath's SVD): an independent reference, whatever the gap inside the cluster."""
    import mpmath

    with mpmath.workdps(digits):
        M, N = A.shape
        base = [[mpmath.mpf(float(x)) for x in row] for row in A.tolist()]
        h = mpmath.mpf(10) ** (-digits // 2)

        def loss(rows):
            U, _, _ = mpmath.svd_r(mpmath.matrix(rows), full_matrices=False)
            return sum(float(G[a, b]) * sum(U[a, k] * U[b, k] for k in range(cluster)) for a in range(M) for b in range(M))

        grad = torch.zeros(M, N, dtype=torch.float64)
        for i in range(M):
            for j in range(N):
                plus = [row[:] for row in base]
                minus = [row[:] for row in base]
                plus[i][j] += h
                minus[i][j] -= h
                grad[i, j] = float((loss(plus) - loss(minus)) / (2 * h))
    return grad


@pytest.mark.parametrize("gap_over_tol", [3.0, 30.0])
def test_close_pair_projector_gradient_and_a_wider_tolerance(gap_over_tol):
    """A loss invariant inside a close pair (its projector) just above the default tolerance: the
    pair's 1/gap coupling multiplies a numerator that vanishes in exact arithmetic but is rounding
    in practice, so the gradient carries a relative error of order eps·s_max/gap (README: which
    derivatives are exact); torch's does too. A degenerate_tol above the gap truncates that
    coupling, which such a loss does not see, and the gradient is exact. Reference: mpmath."""
    eps = torch.finfo(torch.float64).eps
    tau = 8 * 3 * eps
    gen = torch.Generator().manual_seed(3)
    A = with_spectrum(gen, [1.0, 1.0 - gap_over_tol * tau, 0.4], 3, 3)
    s = torch.linalg.svdvals(A)
    gap = float(s[0] - s[1])
    assert 0.5 * gap_over_tol * tau < gap < 2 * gap_over_tol * tau  # above the default tolerance
    G = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    G = G + G.T
    truth = _mp_projector_gradient(A, G, 2)

    def grad(tol):
        X = A.clone().requires_grad_()
        U, _, _ = torch_svdjac.svd(X, degenerate_tol=tol)
        return torch.autograd.grad((G * (U[:, :2] @ U[:, :2].T)).sum(), X)[0]

    scale = float(truth.abs().max())
    default_error = float((grad(None) - truth).abs().max()) / scale
    assert default_error < 10 * eps * float(s[0]) / gap  # the documented size: up to ~4 eps s_max / gap
    assert float((grad(eps**0.5 * float(s[0])) - truth).abs().max()) < 1e-12 * scale
