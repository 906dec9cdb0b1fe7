"""Covariance propagation (Eq. 10) and chi-square tools, against Monte-Carlo and mpmath."""
import math

import mpmath
import pytest
import torch

import torch_svdjac
from torch_svdjac.uncertainty import _mahalanobis, chi2_radius, covariance_of, coverage, mahalanobis, propagate_covariance


def test_propagate_covariance_shapes_and_values(gen):
    J = torch.randn(2, 3, 4, 5, generator=gen, dtype=torch.float64)  # y (2, 3), x (4, 5)
    cov = torch.randn(20, 20, generator=gen, dtype=torch.float64)
    cov = cov @ cov.T
    out = propagate_covariance(J, cov)
    Jf = J.reshape(6, 20)
    torch.testing.assert_close(out, Jf @ cov @ Jf.T)
    batched = propagate_covariance(torch.stack([J, 2 * J]), torch.stack([cov, cov]), batch_dims=1)
    torch.testing.assert_close(batched[1], 4 * out)
    with pytest.raises(ValueError, match="do not multiply"):
        propagate_covariance(J, torch.eye(7, dtype=torch.float64))
    with pytest.raises(ValueError, match="argument 'cov'"):
        propagate_covariance(J, torch.ones(20, 3, dtype=torch.float64))


def test_svd_jacobian_covariance_matches_monte_carlo(gen):
    """Λ_S from dS of svd_jacobian vs the sample covariance of S under small iid noise."""
    A = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    sigma = 1e-4
    J = torch_svdjac.svd_jacobian(A)
    cov_S = propagate_covariance(J.dS, sigma**2 * torch.eye(12, dtype=torch.float64))
    samples = torch.linalg.svdvals(A + sigma * torch.randn(20000, 4, 3, generator=gen, dtype=torch.float64))
    mc = torch.cov(samples.T)
    assert abs(float(cov_S.trace() / mc.trace()) - 1) < 0.05
    torch.testing.assert_close(cov_S, mc, atol=0.1 * float(mc.diagonal().max()), rtol=0)


@pytest.mark.parametrize("mode", ["rev", "fwd"])
def test_covariance_of_through_svd(gen, mode):
    """Covariance of the projector onto the top singular pair of a noisy matrix, by torch.func."""
    A = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    sigma = 1e-4

    def fn(A):
        U = torch_svdjac.svd(A).U
        return U[:, :2] @ U[:, :2].T

    y, cov = covariance_of(fn, A, sigma**2 * torch.eye(9, dtype=torch.float64), mode=mode)
    assert y.shape == (3, 3) and cov.shape == (9, 9)
    noisy = A + sigma * torch.randn(5000, 3, 3, generator=gen, dtype=torch.float64)
    U = torch.linalg.svd(noisy).U[..., :2]
    mc = torch.cov((U @ U.mT).reshape(5000, 9).T)
    assert abs(float(cov.trace() / mc.trace()) - 1) < 0.08


@pytest.mark.parametrize("mode", ["rev", "fwd"])
def test_covariance_of_is_exactly_j_cov_jt(gen, mode):
    """Against J Λ Jᵀ with J from an explicit reference Jacobian (torch.linalg.svd through
    torch.autograd.functional.jacobian), for a non-square output and a non-isotropic Λ: the
    trace comparison above cannot tell J from a permutation of its entries."""
    A = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    L = torch.randn(12, 12, generator=gen, dtype=torch.float64)
    cov_x = L @ L.T

    def fn(A, svd=torch_svdjac.svd):
        U, S, Vh = svd(A)
        return torch.cat([(U[:, :1] @ U[:, :1].T).flatten(), S[:2] * S[1:]])  # (18,), sign-free

    y, cov = covariance_of(fn, A, cov_x, mode=mode)
    J = torch.autograd.functional.jacobian(lambda a: fn(a, svd=lambda m: torch.linalg.svd(m, full_matrices=False)), A)
    J = J.reshape(18, 12)
    assert y.shape == (18,) and cov.shape == (18, 18)
    torch.testing.assert_close(cov, J @ cov_x @ J.T, rtol=1e-10, atol=1e-12)


def test_covariance_of_checks_arguments():
    with pytest.raises(ValueError, match="mode"):
        covariance_of(torch.sin, torch.zeros(2), torch.eye(2), mode="central")
    with pytest.raises(ValueError, match="cov_x"):
        covariance_of(torch.sin, torch.zeros(2), torch.eye(3))
    for mode in ("rev", "fwd"):  # torch.func's own errors named no argument
        with pytest.raises(TypeError, match="argument 'x' must be a floating-point tensor, got torch.int64"):
            covariance_of(lambda t: 2 * t.double(), torch.ones(3, dtype=torch.long), torch.eye(3, dtype=torch.long), mode=mode)


@pytest.mark.parametrize("dof", [1, 2, 3, 7])
@pytest.mark.parametrize("p", [0.5, 0.75, 0.99])
def test_chi2_radius_against_mpmath(dof, p):
    k = chi2_radius(p, dof)
    assert abs(float(mpmath.gammainc(dof / 2, 0, k * k / 2, regularized=True)) - p) < 1e-10


@pytest.mark.parametrize("dof", [1, 3, 5])
@pytest.mark.parametrize("q", [1e-6, 1e-10, 1e-12])
def test_chi2_radius_far_tail(dof, q):
    """p = 1 - q near 1: the radius is right to ~1e-12 relative (bisection on the complement;
    on P itself it was 1e-8 at q = 1e-10 and 9e-7 at q = 1e-12). mpmath solves
    Q(d/2, k²/2) = q at 40 digits as the reference."""
    p = 1.0 - q  # the double nearest; its exact complement is the target
    with mpmath.workdps(40):
        target = 1 - mpmath.mpf(p)
        lo, hi = mpmath.mpf(0), mpmath.mpf(100)  # Q(d/2, x) decreases in x
        for _ in range(160):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if mpmath.gammainc(dof / 2, mid, mpmath.inf, regularized=True) > target else (lo, mid)
        ref = float(mpmath.sqrt(lo + hi))  # sqrt(2 x) at x = (lo + hi) / 2
    assert abs(chi2_radius(p, dof) / ref - 1) < 1e-11


@pytest.mark.parametrize("dof, p", [(1, 1e-150), (1, 1e-20), (1, 1e-5), (3, 1e-300), (3, 1e-20), (7, 1e-300), (7, 1e-5)])
def test_chi2_radius_tiny_p(dof, p):
    """A tiny p has a tiny radius (P(χ²_d ≤ k²) ~ k^d): right to 1e-12 relative (bisection on
    log k²; on k² itself it bottomed out near 1e-30 for p = 1e-300). mpmath at 40 digits."""
    with mpmath.workdps(40):
        lo, hi = mpmath.mpf(-1500), mpmath.mpf(10)  # log x; P(d/2, x/2) increases in x
        for _ in range(200):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if mpmath.gammainc(dof / 2, 0, mpmath.exp(mid) / 2, regularized=True) < p else (lo, mid)
        ref = float(mpmath.exp((lo + hi) / 4))
    assert abs(chi2_radius(p, dof) / ref - 1) < 1e-12


@pytest.mark.parametrize(
    "args, error, match",
    [
        ((0.5, float("inf")), ValueError, "'dof' must be"),
        ((0.5, float("nan")), ValueError, "'dof' must be"),
        ((0.5, 2.5), ValueError, "'dof' must be"),
        ((0.5, "2"), TypeError, "'dof' must be an int"),
        ((0.5, True), TypeError, "'dof' must be an int"),
        ((float("nan"), 2), ValueError, "'p' must lie"),
        (("0.5", 2), TypeError, "'p' must be a float"),
    ],
)
def test_chi2_radius_refuses(args, error, match):
    with pytest.raises(error, match=match):
        chi2_radius(*args)
    assert chi2_radius(0.75, 3.0) == chi2_radius(0.75, 3)  # an integral float is an int


def test_argument_checks(gen):
    x, m, C = torch.randn(5, 3, generator=gen), torch.zeros(3), torch.eye(3)
    for rank, error in ((5, ValueError), (0, ValueError), (-1, ValueError), (2.0, TypeError), (True, TypeError)):
        with pytest.raises(error, match="argument 'rank'"):
            mahalanobis(x, m, C, rank=rank)
    with pytest.raises(ValueError, match="'cov' is zero"):
        coverage(x, m, torch.zeros(3, 3))
    for rank, error in ((0, ValueError), (7, ValueError), (False, TypeError)):
        with pytest.raises(error, match=r"coverage\(\): argument 'rank'"):
            coverage(x, m, C, rank=rank)
    with pytest.raises(TypeError, match=r"coverage\(\): argument 'samples'"):
        coverage(x.tolist(), m, C)
    with pytest.raises(ValueError, match=r"coverage\(\): shapes"):
        coverage(x[0], m, C)
    J, cov = torch.randn(2, 4, 3, generator=gen), torch.eye(3).expand(2, 3, 3)
    assert propagate_covariance(J, cov, batch_dims=1).shape == (2, 4, 4)
    for batch_dims, error in ((-1, ValueError), (1.0, TypeError), (True, TypeError), (2, ValueError)):
        with pytest.raises(error, match="batch_dims|argument 'cov'"):
            propagate_covariance(J, cov, batch_dims=batch_dims)
    with pytest.raises(ValueError, match="batch dims of 'jacobian'"):
        propagate_covariance(J, torch.eye(3).expand(3, 3, 3), batch_dims=1)
    with pytest.raises(TypeError, match="argument 'cov_x' must be a torch.Tensor"):
        covariance_of(torch.sin, torch.zeros(2), [[1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(TypeError, match="must return one tensor"):
        covariance_of(lambda v: (v, v), torch.zeros(2), torch.eye(2))


def test_chi2_radius_paper_value_and_errors():
    assert abs(chi2_radius(0.75, 2) - 1.665) < 5e-4
    with pytest.raises(ValueError, match="'p'"):
        chi2_radius(1.0, 2)
    with pytest.raises(ValueError, match="'dof'"):
        chi2_radius(0.5, 0)


def test_mahalanobis_and_coverage_rank_deficient(gen):
    """A covariance of rank 2 in 3-D (like F's rank 7 in 9-D): pseudo-inverse, 2 dof."""
    L = torch.randn(3, 2, generator=gen, dtype=torch.float64)
    cov = L @ L.T
    mean = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    samples = mean + torch.randn(40000, 2, generator=gen, dtype=torch.float64) @ L.T
    assert abs(coverage(samples, mean, cov, 0.75) - 0.75) < 0.01
    assert abs(coverage(samples, mean, cov, 0.5) - 0.5) < 0.01
    d = mahalanobis(samples[:5], mean, cov)
    z = torch.linalg.lstsq(L, (samples[:5] - mean).T).solution.T
    torch.testing.assert_close(d, z.norm(dim=-1))
    with pytest.raises(ValueError, match="do not match"):
        mahalanobis(samples, mean[:2], cov)
    assert math.isfinite(float(d.sum()))


def test_float32_covariances():
    """Mixed dtypes are TypeErrors naming the argument (torch's matmul error named none); a
    float32 covariance with eigenvalues below its resolution gives no NaN distances: an explicit
    rank above its positive eigenvalues is refused (sqrt of a negative was NaN), and the
    eigendecomposition runs in float64."""
    J, cov = torch.randn(3, 4, dtype=torch.float32), torch.eye(4, dtype=torch.float64)
    with pytest.raises(TypeError, match="'cov' must have the dtype of 'jacobian'"):
        propagate_covariance(J, cov)
    with pytest.raises(TypeError, match="'cov_x' must have the dtype of 'x'"):
        covariance_of(lambda x: 2.0 * x.sum(), torch.ones(4), cov)
    y, c = covariance_of(lambda x: x.sum() * 2.0, torch.ones(4), cov.float(), mode="fwd")
    assert c.dtype == torch.float32 and float(c) == 16.0
    g = torch.Generator().manual_seed(0)
    Q = torch.linalg.qr(torch.randn(5, 5, generator=g, dtype=torch.float64))[0]
    C64 = Q @ torch.diag(torch.tensor([1.0, 1e-2, 1e-4, 1e-9, 0.0], dtype=torch.float64)) @ Q.T
    C32 = C64.float()
    x = torch.randn(100, 5, generator=g, dtype=torch.float64) @ torch.linalg.cholesky(C64 + 1e-12 * torch.eye(5, dtype=torch.float64)).T
    d = mahalanobis(x.float(), torch.zeros(5), C32, rank=3)
    assert d.dtype == torch.float32 and bool(torch.isfinite(d).all())
    torch.testing.assert_close(d.double(), mahalanobis(x, torch.zeros(5, dtype=torch.float64), C64, rank=3), rtol=1e-3, atol=1e-3)
    positive = int((torch.linalg.eigvalsh(C32.double()) > 0).sum())
    with pytest.raises(ValueError, match="positive eigenvalues, fewer than rank=5"):
        mahalanobis(x.float(), torch.zeros(5), C32, rank=5)
    assert positive < 5


def test_mahalanobis_and_coverage_check_their_values():
    """NaN/inf or indefinite covariances gave NaN or 0 distances silently (coverage named them
    all 'zero'), and integer samples came back truncated (0.5 -> 0)."""
    x, m = torch.tensor([[1.0, 0.0]]), torch.zeros(2)
    for cov in (torch.full((2, 2), float("nan")), torch.diag(torch.tensor([1.0, float("inf")]))):
        for fn in (mahalanobis, coverage):
            with pytest.raises(ValueError, match="argument 'cov' has non-finite values"):
                fn(x, m, cov)
    with pytest.raises(ValueError, match="argument 'x' has non-finite values"):
        mahalanobis(torch.tensor([[float("nan"), 0.0]]), m, torch.eye(2))
    with pytest.raises(ValueError, match="argument 'mean' has non-finite values"):
        coverage(x, torch.tensor([0.0, float("inf")]), torch.eye(2))
    for fn in (mahalanobis, coverage):
        with pytest.raises(ValueError, match="argument 'cov' is not positive semi-definite"):
            fn(x, m, -torch.eye(2))
        with pytest.raises(ValueError, match="argument 'cov' is zero"):
            fn(x, m, torch.zeros(2, 2))
    with pytest.raises(TypeError, match="argument 'x' must be a floating-point tensor, got torch.int64"):
        mahalanobis(torch.tensor([[1, 0]]), m, 4 * torch.eye(2))
    # rounding-level negative eigenvalues of a singular covariance are a gauge, not an error
    torch.testing.assert_close(mahalanobis(x, m, torch.diag(torch.tensor([4.0, -1e-20]))), torch.tensor([0.5]))


def test_empty_samples_asymmetric_cov_integer_jacobian_and_no_variables():
    """coverage of no samples was NaN, its p error named chi2_radius(); an asymmetric cov was read
    through one triangle by eigh; integer Jacobians passed; no variables (X = 0) raised a
    self-contradictory shape error instead of giving Λ_y = 0."""
    x, m = torch.tensor([[1.0, 0.0]]), torch.zeros(2)
    with pytest.raises(ValueError, match="coverage\\(\\): argument 'samples' is empty"):
        coverage(torch.zeros(0, 2), m, torch.eye(2))
    with pytest.raises(ValueError, match="coverage\\(\\): argument 'p' must lie in \\(0, 1\\), got 1.5"):
        coverage(x, m, torch.eye(2), p=1.5)
    upper = torch.tensor([[1.0, 1.0], [0.0, 1.0]])
    for fn in (mahalanobis, coverage):
        with pytest.raises(ValueError, match="argument 'cov' is not symmetric"):
            fn(x, m, upper)
    # rounding-level asymmetry (J C Jᵀ in float32, also cast to float64) is accepted, symmetrised
    g = torch.Generator().manual_seed(0)
    for seed in range(20):
        J = torch.randn(5, 3, generator=g)
        cov = J @ torch.diag(torch.rand(3, generator=g) + 0.1) @ J.mT + 1e-3 * torch.eye(5)
        exact = mahalanobis(torch.zeros(1, 5, dtype=torch.float64), torch.ones(5, dtype=torch.float64),
                            0.5 * (cov.double() + cov.double().mT))
        for c in (cov, cov.double()):
            d = mahalanobis(torch.zeros(1, 5, dtype=c.dtype), torch.ones(5, dtype=c.dtype), c)
            torch.testing.assert_close(d.double(), exact, rtol=1e-3, atol=0)
    with pytest.raises(TypeError, match="argument 'jacobian' must be a floating-point tensor, got torch.int64"):
        propagate_covariance(torch.eye(2, dtype=torch.int64), torch.eye(2, dtype=torch.int64))
    assert torch.equal(propagate_covariance(torch.zeros(2, 3, 0), torch.zeros(0, 0)), torch.zeros(6, 6))


def test_mahalanobis_takes_rounding_level_negative_eigenvalues():
    """Singular covariances carry negative eigenvalues at rounding level: cov_R of the pose (9x9,
    rank 3) at 10-40 eps λ_max, a float32 covariance cast to float64 at ~1e-7 λ_max. A check at
    9 eps λ_max refused 10 of 120 poses; only clearly indefinite covariances are refused."""
    from torch_svdjac.geometry import add_noise, essential_from_fundamental_with_covariance
    from torch_svdjac.geometry import fundamental_with_covariance, make_scene, motion_with_covariance

    refused = 0
    for seed in range(12):
        s = make_scene(n_points=30, generator=torch.Generator().manual_seed(seed))
        p1 = add_noise(s.points1, 0.5, generator=torch.Generator().manual_seed(seed))[None]
        F, cov_F = fundamental_with_covariance(p1, s.points2[None], sigma=0.5)
        E, cov_E = essential_from_fundamental_with_covariance(F, cov_F, s.K1, s.K2)
        pose = motion_with_covariance(E, cov_E, p1, s.points2[None], s.K1, s.K2)
        for cov, r in ((pose.cov_R[0], 3), (cov_F[0].float().double(), 7)):
            d = mahalanobis(pose.R[0].flatten()[None] if r == 3 else F[0].flatten()[None],
                            (pose.R if r == 3 else F)[0].flatten(), cov, rank=r)
            refused += int(not bool(torch.isfinite(d).all()))
    assert refused == 0
    evals = torch.linalg.eigvalsh(torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=torch.float64))
    assert float(evals[0]) < 0  # eigenvalues 3 and -1: indefinite
    with pytest.raises(ValueError, match="not positive semi-definite"):
        mahalanobis(torch.zeros(1, 2, dtype=torch.float64), torch.zeros(2, dtype=torch.float64),
                    torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=torch.float64))


def test_propagate_covariance_of_a_scalar_and_devices():
    """jacrev of a scalar function of a scalar is 0-dim: it was refused with a message saying
    the batch dims () and () differ. A cov on another device gave garbage (meta)."""
    J = torch.func.jacrev(lambda t: 3 * t)(torch.tensor(2.0))
    assert J.dim() == 0
    assert torch.equal(propagate_covariance(J, torch.eye(1)), torch.tensor([[9.0]]))
    Jb = torch.func.vmap(torch.func.jacrev(lambda t: 3 * t))(torch.tensor([2.0, 1.0]))
    assert torch.equal(propagate_covariance(Jb, torch.ones(2, 1, 1), batch_dims=1), torch.full((2, 1, 1), 9.0))
    with pytest.raises(ValueError, match="trailing dims"):
        propagate_covariance(J, torch.eye(2))  # no dims left for two variables
    with pytest.raises(ValueError, match="argument 'cov' must be on the device of 'jacobian' \\(cpu\\), got meta"):
        propagate_covariance(torch.ones(2, 3), torch.eye(3, device="meta"))
    with pytest.raises(ValueError, match="argument 'cov_x' must be on the device of 'x' \\(cpu\\), got meta"):
        covariance_of(torch.sin, torch.zeros(3), torch.eye(3, device="meta"))


@pytest.mark.parametrize("mode", ["rev", "fwd"])
def test_covariance_of_no_variables_and_integer_outputs(mode):
    """X = 0 raised IndexError under jacfwd (torch.func on an empty x) and gave 0 under jacrev;
    an integer-valued fn gave a silent zero covariance under jacfwd."""
    y, cov = covariance_of(lambda v: v.sum() + torch.ones(3), torch.zeros(0), torch.zeros(0, 0), mode=mode)
    assert torch.equal(y, torch.ones(3)) and torch.equal(cov, torch.zeros(3, 3))
    with pytest.raises(TypeError, match="'fn' must return a floating-point tensor, got torch.int64"):
        covariance_of(lambda v: (v > 0).long(), torch.ones(2), torch.eye(2), mode=mode)


def test_mahalanobis_gradients_in_cov_at_repeated_eigenvalues(gen):
    """Through torch's eigh the gradient in cov was NaN wherever cov had a repeated eigenvalue
    (σ²I above all); and in x NaN at x = mean. Now: the closed form −Λ⁻¹ddᵀΛ⁻¹/(2r) at full
    rank, the constant-rank pseudo-inverse's (Golub & Pereyra) below it, twice differentiable."""
    d = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    for C0 in (2 * torch.eye(3, dtype=torch.float64), torch.diag(torch.tensor([3.0, 1.0, 1.0], dtype=torch.float64))):
        C = C0.clone().requires_grad_()
        r = mahalanobis(d[None], torch.zeros(3, dtype=torch.float64), C)
        (g,) = torch.autograd.grad(r.sum(), C)
        a = torch.linalg.solve(C0, d)
        torch.testing.assert_close(g, -torch.outer(a, a) / (2 * r.detach()), rtol=1e-13, atol=1e-15)
    # rank 3 of 5 with a repeated eigenvalue, through C = L Lᵀ (the rank is kept along L)
    Q = torch.linalg.qr(torch.randn(5, 5, generator=gen, dtype=torch.float64))[0]
    L = (Q[:, :3] * torch.tensor([2.0, 2.0, 1.0], dtype=torch.float64)).requires_grad_()
    x = torch.randn(4, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    m = torch.randn(5, generator=gen, dtype=torch.float64, requires_grad=True)
    fn = lambda L, x, m: mahalanobis(x, m, L @ L.mT)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (L, x, m))
    assert torch.autograd.gradgradcheck(fn, (L, x, m))
    # in cov itself: the constant-rank derivative −aaᵀ + bnᵀ + nbᵀ of dᵀΛ⁺d
    B = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    C = (B @ B.mT).requires_grad_()
    r = mahalanobis(x[:1].detach(), m.detach(), C)
    (g,) = torch.autograd.grad(r.pow(2).sum(), C)
    P = torch.linalg.pinv(C.detach(), hermitian=True, atol=1e-8)
    dd = (x[0] - m).detach()
    a = P @ dd
    b, n = P @ a, dd - P @ (C.detach() @ dd)
    torch.testing.assert_close(g, -torch.outer(a, a) + torch.outer(b, n) + torch.outer(n, b), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(r.detach().pow(2), (dd @ P @ dd)[None], rtol=1e-12, atol=0)
    # x = mean: distance 0 with gradient 0 (torch.linalg.vector_norm's choice), not NaN
    x0 = torch.zeros(1, 3, dtype=torch.float64, requires_grad=True)
    (gx,) = torch.autograd.grad(mahalanobis(x0, torch.zeros(3, dtype=torch.float64), torch.eye(3, dtype=torch.float64)).sum(), x0)
    assert torch.equal(gx, torch.zeros(1, 3, dtype=torch.float64))


@pytest.mark.parametrize("k", [-537, -300, 0, 300, 510])
def test_mahalanobis_is_scale_invariant_to_the_ends_of_the_range(k):
    """A subnormal covariance gave NaN (1/λ overflowed, then 0·inf). With entries that stay
    exact under scaling, mahalanobis(2^k x, 0, 4^k Λ) is bit for bit mahalanobis(x, 0, Λ)."""
    x = torch.tensor([[2.0, 0.0, 0.0], [1.0, 1.0, -1.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    for C, rank in ((torch.tensor([[4.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64), None),
                    (torch.diag(torch.tensor([4.0, 1.0, 0.0], dtype=torch.float64)), 2)):
        ref = mahalanobis(x, torch.zeros(3, dtype=torch.float64), C, rank=rank)
        got = mahalanobis(x * 2.0**k, torch.zeros(3, dtype=torch.float64), C * 2.0**k * 2.0**k, rank=rank)
        assert torch.isfinite(ref).all() and torch.equal(got, ref)
    assert float(mahalanobis(x[:1] * 2.0**-537, torch.zeros(3, dtype=torch.float64),
                             torch.diag(torch.tensor([4.0, 1.0, 1.0], dtype=torch.float64)) * 2.0**-1074)) > 0


def test_mahalanobis_refuses_no_variables_and_a_rank_inside_a_cluster():
    """D = 0 crashed in torch's max() with a message naming no argument; a rank that splits equal
    eigenvalues picked whatever subspace eigh returned."""
    for fn in (mahalanobis, coverage):
        with pytest.raises(ValueError, match="argument 'cov' is \\(0, 0\\): no variables"):
            fn(torch.zeros(3, 0), torch.zeros(0), torch.zeros(0, 0))
    with pytest.raises(ValueError, match="argument 'rank' \\(2\\) splits equal eigenvalues of 'cov' \\(2 and 2\\)"):
        mahalanobis(torch.ones(1, 3), torch.zeros(3), 2 * torch.eye(3), rank=2)
    cov = torch.diag(torch.tensor([3.0, 2.0, 2.0]))
    assert torch.isfinite(mahalanobis(torch.ones(1, 3), torch.zeros(3), cov, rank=1)).all()  # splits 3 | 2, 2


@pytest.mark.parametrize("p", [1e-170, 1e-250, 1e-300, 5e-324])
def test_chi2_radius_below_underflow_of_k_squared(p):
    """For dof = 1, k² underflows below p ~ 1e-160, and the bisection on log k² returned its
    floor exp(-375) = 2.7e-162 for every such p. P(χ²₁ ≤ k²) = erf(k/√2) = k √(2/π) (1 + O(k²))."""
    assert chi2_radius(p, 1) == pytest.approx(p * math.sqrt(math.pi / 2), rel=1e-14)


def test_huge_integers_are_described_not_printed():
    """10**400 printed its 401 digits (finite_difference_jacobian's step) or raised a bare
    OverflowError (chi2_radius's dof)."""
    with pytest.raises(ValueError, match="'dof' must be in \\[1, 9007199254740992\\], got an integer of 401 digits"):
        chi2_radius(0.5, 10**400)
    assert chi2_radius(0.5, 2**53) > 0
    with pytest.raises(ValueError, match="'step' must be a positive finite number, got an integer of 401 digits"):
        torch_svdjac.finite_difference_jacobian(torch.eye(2, dtype=torch.float64), step=10**400)


def _symmetric_fd_gradient(f, C, h=1e-6):
    """Central differences of f along the symmetric unit perturbations of C."""
    G = torch.zeros_like(C)
    for i in range(C.shape[0]):
        for j in range(C.shape[1]):
            E = torch.zeros_like(C)
            E[i, j] += h / 2
            E[j, i] += h / 2
            G[i, j] = (f(C + E) - f(C - E)) / (2 * h)
    return G


def test_mahalanobis_gradient_with_a_rank_below_the_covariances(gen):
    """With a rank that leaves out non-zero eigenvalues the distance is that of the truncated
    spectral inverse, whose derivative in cov couples kept and dropped eigenvalues by
    1/(λ_k (λ_k − λ_j)): the constant-rank formula gave 1/λ_k² (0.25 instead of 0.5 at diag(2, 1)).
    Against central differences, also with a repeated kept eigenvalue; second derivatives
    refuse rather than come out incomplete; jacrev agrees with autograd."""
    m = torch.zeros(4, dtype=torch.float64)
    B = torch.randn(4, 4, generator=gen, dtype=torch.float64)
    Q = torch.linalg.qr(torch.randn(4, 4, generator=gen, dtype=torch.float64))[0]
    x = torch.randn(3, 4, generator=gen, dtype=torch.float64)
    for C0, rank in ((B @ B.T, 2), (Q @ torch.diag(torch.tensor([3.0, 2.0, 2.0, 0.5], dtype=torch.float64)) @ Q.T, 3),
                     (torch.diag(torch.tensor([2.0, 1.0, 1.0, 1.0], dtype=torch.float64)), 1)):
        f = lambda c: mahalanobis(x, m, c, rank=rank).sum()  # noqa: E731
        C = C0.clone().requires_grad_()
        (g,) = torch.autograd.grad(f(C), C)
        want = _symmetric_fd_gradient(f, C0)
        torch.testing.assert_close(0.5 * (g + g.T), want, rtol=0, atol=1e-8 * float(want.abs().max()))
        xg = x.clone().requires_grad_()
        (gx,) = torch.autograd.grad(mahalanobis(xg, m, C0, rank=rank).sum(), xg)
        assert float(gx.abs().max()) > 0.01
        for i in range(x.shape[0]):  # directional derivatives in x
            e = torch.zeros_like(x)
            e[i] = torch.randn(4, generator=gen, dtype=torch.float64)
            fd = (mahalanobis(x + 1e-6 * e, m, C0, rank=rank).sum() - mahalanobis(x - 1e-6 * e, m, C0, rank=rank).sum()) / 2e-6
            assert abs(float((gx * e).sum()) - float(fd)) < 1e-7
    J = torch.func.jacrev(lambda c: mahalanobis(x, m, c, rank=2))(B @ B.T)
    C = (B @ B.T).requires_grad_()
    r = mahalanobis(x, m, C, rank=2)
    torch.testing.assert_close(J, torch.stack([torch.autograd.grad(r[i], C, retain_graph=True)[0] for i in range(3)]))
    (g,) = torch.autograd.grad(mahalanobis(x, m, C, rank=2).sum(), C, create_graph=True)
    with pytest.raises(NotImplementedError, match="second derivatives with a 'rank' below the covariance's own"):
        torch.autograd.grad(g.sum(), C)
    # at the covariance's own rank (dropped eigenvalues zero), twice differentiable: above


def test_truncated_mahalanobis_in_forward_mode_and_second_order_refused(gen):
    """The truncated path (a rank below cov's; float32's default rank reaches it too) had no
    jvp or vmap rule, so jacfwd and forward AD failed inside torch; and second derivatives were
    refused by asking which transforms were active, which missed jacrev(jacrev) (its inner
    backward saw one Grad level): it returned a Hessian 0.12 off. Now forward mode gives
    reverse mode's numbers, and every second-order composition raises."""
    m = torch.zeros(3, dtype=torch.float64)
    L = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    C = L @ L.T + 0.5 * torch.eye(3, dtype=torch.float64)
    x = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    in_cov = lambda c: mahalanobis(x, m, c, rank=2)  # noqa: E731
    in_x = lambda y: mahalanobis(y, m, C, rank=2)  # noqa: E731
    for f, arg in ((in_cov, C), (in_x, x)):
        J = torch.func.jacrev(f)(arg)
        assert float(J.abs().max()) > 0.05
        torch.testing.assert_close(torch.func.jacfwd(f)(arg), J, rtol=0, atol=1e-14)
        t = torch.randn(arg.shape, generator=gen, dtype=torch.float64)
        _, jvp = torch.func.jvp(f, (arg,), (t,))
        torch.testing.assert_close(jvp, (J * t).flatten(1).sum(1), rtol=0, atol=1e-14)
    with torch.autograd.forward_ad.dual_level():
        tangent = torch.randn(3, 3, generator=gen, dtype=torch.float64)
        r = in_cov(torch.autograd.forward_ad.make_dual(C, tangent))
        J = torch.func.jacrev(in_cov)(C)
        torch.testing.assert_close(torch.autograd.forward_ad.unpack_dual(r).tangent, (J * tangent).sum((1, 2)))
    # float32 with eigenvalues below its resolution: the default rank truncates them
    small = torch.diag(torch.tensor([1.0, 1e-9, 5e-10]))
    assert torch.func.jacfwd(lambda y: mahalanobis(y, torch.zeros(3), small))(x.float()).shape == (4, 4, 3)
    second_order = {
        "jacrev(jacrev)": lambda f: torch.func.jacrev(torch.func.jacrev(f)),
        "jacfwd(jacfwd)": lambda f: torch.func.jacfwd(torch.func.jacfwd(f)),
        "jacfwd(jacrev)": lambda f: torch.func.jacfwd(torch.func.jacrev(f)),
        "jacrev(jacfwd)": lambda f: torch.func.jacrev(torch.func.jacfwd(f)),
        "hessian": torch.func.hessian,
    }
    for name, transform in second_order.items():
        for f, arg in ((in_cov, C), (in_x, x)):
            with pytest.raises(NotImplementedError, match="second derivatives with a 'rank' below"):
                transform(lambda a: f(a).sum())(arg)


def test_rank_split_check_uses_the_dtype_and_the_pair():
    """The split check used float64's resolution for float32 covariances (a float32 tie passed,
    picking an arbitrary vector of the cluster) and λ_max as its scale (a kept 3e-15 against a
    zero counted as equal, refusing the default rank passed explicitly)."""
    Q = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64))[0]
    tie = (Q @ torch.diag(torch.tensor([2.0, 2.0, 1.0], dtype=torch.float64)) @ Q.T).float()
    with pytest.raises(ValueError, match="argument 'rank' \\(1\\) splits equal eigenvalues"):
        mahalanobis(torch.ones(1, 3), torch.zeros(3), tie, rank=1)
    small = Q @ torch.diag(torch.tensor([1.0, 3e-15, 0.0], dtype=torch.float64)) @ Q.T
    x, m = torch.ones(1, 3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    _, default_rank = _mahalanobis(x, m, small, None, "mahalanobis")
    assert default_rank == 2
    torch.testing.assert_close(mahalanobis(x, m, small, rank=2), mahalanobis(x, m, small))
