"""Fundamental matrix and epipoles with covariances: exactness, Monte-Carlo coverage (§3.2)."""
import warnings

import pytest
import torch

from torch_svdjac.geometry import (
    FundamentalCovarianceHead,
    add_noise,
    epipoles_on_sphere_with_covariance,
    epipoles_with_covariance,
    fundamental_8point,
    fundamental_with_covariance,
    make_scene,
    normalize_fundamental,
)
from torch_svdjac.geometry.epipolar import _null_vectors
from torch_svdjac.geometry.scenes import intrinsics
from torch_svdjac.uncertainty import coverage

PAPER_EPIPOLES = ((458.123, 384.11), (526.0, 402.0))


def scene(n_points=50, seed=0, **kw):
    return make_scene(n_points=n_points, generator=torch.Generator().manual_seed(seed), **kw)


class TestFundamental8Point:
    @pytest.mark.parametrize("n_points", [8, 9, 30])
    def test_noise_free_recovers_F(self, n_points):
        s = scene(n_points)
        F = fundamental_8point(s.points1[None], s.points2[None])
        torch.testing.assert_close(F[0], s.F, atol=1e-9, rtol=0)

    def test_batched_and_weighted(self):
        scenes = [scene(20, seed) for seed in range(3)]
        p1 = torch.stack([s.points1 for s in scenes])
        p2 = torch.stack([s.points2 for s in scenes])
        w = torch.rand(3, 20, generator=torch.Generator().manual_seed(0), dtype=torch.float64) + 0.5
        F = fundamental_8point(p1, p2, w)
        for Fb, s in zip(F, scenes):
            torch.testing.assert_close(Fb, s.F, atol=1e-9, rtol=0)

    def test_gradcheck(self):
        s = scene(10)
        p1 = add_noise(s.points1, 0.5, generator=torch.Generator().manual_seed(1))[None].requires_grad_()
        p2 = s.points2[None].clone().requires_grad_()
        w = torch.ones(1, 10, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda a, b, w: fundamental_8point(a, b, w), (p1, p2, w))

    @pytest.mark.parametrize("n_points", [8, 16])
    def test_covariance_gradient_at_noise_free_points(self, n_points):
        """At noise-free points the design matrix has s_9 = 0; d(cov_F)/d(points) is a second
        derivative through its null vector, and matches central differences (it was 0.7 % off
        when taken through the tall matrix's own SVD, whose S+ drops a 0·∞ term)."""
        s = scene(n_points, seed=1)
        p1, p2 = s.points1[None], s.points2[None]

        def cov(x):
            return fundamental_with_covariance(x, p2, sigma=0.5)[1].flatten()

        J = torch.func.jacrev(cov)(p1).reshape(81, -1)
        h = 1e-5
        steps = torch.eye(p1.numel(), dtype=p1.dtype).reshape(-1, *p1.shape)
        D = torch.stack([(cov(p1 + h * e) - cov(p1 - h * e)) / (2 * h) for e in steps], -1)
        assert float((J - D).abs().max() / D.abs().max()) < 1e-6

    def test_bad_input(self):
        p = torch.zeros(1, 10, 2, dtype=torch.float64)
        with pytest.raises(ValueError, match=r"'points1' must have shape \(B, N, 2\)"):
            fundamental_8point(p[0], p[0])
        with pytest.raises(ValueError, match="at least 8 correspondences"):
            fundamental_8point(p[:, :7], p[:, :7])
        with pytest.raises(ValueError, match="differ in shape"):
            fundamental_8point(p, p[:, :9])
        bad = torch.zeros(2, 10, 2, dtype=torch.float64)
        bad[1, 3, 0] = float("nan")
        with pytest.raises(ValueError, match="'points2' has non-finite values at batch index 1"):
            fundamental_8point(torch.zeros_like(bad), bad)
        with pytest.raises(ValueError, match="'weights'"):
            fundamental_8point(p, p, torch.ones(1, 9))
        with pytest.raises(TypeError, match="'points1'"):
            fundamental_8point(p.long(), p)


def monte_carlo(s, sigma, n, seed):
    gen = torch.Generator().manual_seed(seed)
    return fundamental_8point(add_noise(s.points1, sigma, n_samples=n, generator=gen),
                              add_noise(s.points2, sigma, n_samples=n, generator=gen))


@pytest.mark.parametrize("sigma", [0.1, 0.5, 1.0])
def test_epipole_covariance_monte_carlo(sigma):
    """Fraction of Monte-Carlo epipoles inside the analytical 75% ellipse (k = 1.665) and the
    ratio of covariance traces, paper §3.2's setting (640 x 480, epipoles inside the image)."""
    s = scene(50, epipoles=PAPER_EPIPOLES)
    F, cov_F = fundamental_with_covariance(s.points1[None], s.points2[None], sigma=sigma)
    ep = epipoles_with_covariance(F, cov_F)
    Fs = monte_carlo(s, sigma, 600, seed=int(sigma * 10))
    e1, e2 = zip(*[_null_vectors(f.flatten()) for f in Fs])
    for est, mean_cov in ((torch.stack(e1), ep.cov_e1[0]), (torch.stack(e2), ep.cov_e2[0])):
        px = est[:, :2] / est[:, 2:]
        frac = coverage(px, px.mean(0), mean_cov, 0.75)
        ratio = float(mean_cov.trace() / torch.cov(px.T).trace())
        assert 0.65 <= frac <= 0.85, frac
        assert 1 / 1.5 <= ratio <= 1.5, ratio


@pytest.mark.parametrize("sigma", [0.1, 0.5, 1.0])
def test_fundamental_covariance_monte_carlo(sigma):
    """vec(F) in its gauge: 7 degrees of freedom; whitened by the diagonal (F's entries span
    nine orders of magnitude in pixel coordinates)."""
    s = scene(50, epipoles=PAPER_EPIPOLES)
    F, cov_F = fundamental_with_covariance(s.points1[None], s.points2[None], sigma=sigma)
    samples = monte_carlo(s, sigma, 600, seed=1 + int(sigma * 10)).flatten(1)
    d = cov_F[0].diagonal().sqrt()
    frac = coverage((samples - samples.mean(0)) / d, torch.zeros(9, dtype=F.dtype), cov_F[0] / d / d[:, None], 0.75, rank=7)
    ratio = float(cov_F[0].trace() / torch.cov(samples.T).trace())
    assert 0.65 <= frac <= 0.85, frac
    assert 1 / 1.5 <= ratio <= 1.5, ratio


def test_epipoles_at_infinity_on_the_sphere():
    """Sideways motion (rectified stereo): the pixel epipole is at infinity, the unit-vector
    form and its tangent-plane covariance are finite and match Monte-Carlo."""
    s = scene(50, R=torch.eye(3, dtype=torch.float64), t=torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    sigma = 0.5
    F, cov_F = fundamental_with_covariance(s.points1[None], s.points2[None], sigma=sigma)
    sph = epipoles_on_sphere_with_covariance(F, cov_F)
    assert bool(torch.isfinite(sph.cov_e1).all()) and bool(torch.isfinite(sph.cov_e2).all())
    torch.testing.assert_close(sph.e1[0].abs(), torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64), atol=1e-9, rtol=0)
    Fs = monte_carlo(s, sigma, 600, seed=7)
    e1 = torch.stack([_null_vectors(f.flatten())[0] for f in Fs])
    e1 = e1 * torch.sign((e1 * sph.e1[0]).sum(-1, keepdim=True))
    tangent = e1 @ sph.basis1[0]  # first-order coordinates in the tangent plane
    frac = coverage(tangent, tangent.mean(0), sph.cov_e1[0], 0.75)
    assert 0.65 <= frac <= 0.85, frac


def test_refined_covariance_monte_carlo():
    """Sampson refinement with the implicit-function covariance (Csurka et al. 1997): coverage of
    the refined estimates and a covariance no larger than the 8-point one."""
    from torch_svdjac.geometry.epipolar import _refine_theta, _refined_F

    s = scene(30, epipoles=PAPER_EPIPOLES)
    sigma = 0.5
    F, cov = fundamental_with_covariance(s.points1[None], s.points2[None], sigma=sigma, refine=True)
    _, cov8 = fundamental_with_covariance(s.points1[None], s.points2[None], sigma=sigma)
    torch.testing.assert_close(F[0], s.F, atol=1e-9, rtol=0)
    assert float(cov[0].trace()) <= float(cov8[0].trace()) * 1.001
    gen = torch.Generator().manual_seed(11)
    samples = []
    for _ in range(120):
        p1, p2 = add_noise(s.points1, sigma, generator=gen), add_noise(s.points2, sigma, generator=gen)
        theta, converged = _refine_theta(p1, p2, None, 100)
        assert converged
        samples.append(_refined_F(theta, p1, p2, None))
    samples = torch.stack(samples)
    d = cov[0].diagonal().sqrt()
    frac = coverage((samples - samples.mean(0)) / d, torch.zeros(9, dtype=F.dtype), cov[0] / d / d[:, None], 0.75, rank=7)
    ratio = float(cov[0].trace() / torch.cov(samples.T).trace())
    assert 0.6 <= frac <= 0.9, frac  # 120 samples: a wider band than the 600-sample tests
    assert 1 / 1.5 <= ratio <= 1.5, ratio


def test_bad_covariance_arguments():
    """sigma, zero and rank-1 F, refine=True with gradients: clear errors (they gave NaN
    covariances, e = (0, 0) with zero covariance, inf epipoles, and a silently detached F)."""
    s = scene(12)
    p1, p2 = s.points1[None], s.points2[None]
    for sigma in (float("nan"), float("inf"), -1.0):
        with pytest.raises(ValueError, match="'sigma' must be finite and >= 0"):
            fundamental_with_covariance(p1, p2, sigma=sigma)
    with pytest.raises(TypeError, match="'sigma' must be a real number, got str"):
        fundamental_with_covariance(p1, p2, sigma="a")
    with pytest.raises(ValueError, match="'sigma' must be finite and >= 0"):
        FundamentalCovarianceHead(float("inf"))
    C = torch.eye(9, dtype=torch.float64)[None]
    zero = torch.zeros(1, 3, 3, dtype=torch.float64)
    rank1 = torch.outer(torch.tensor([1.0, 2, 3]), torch.tensor([1.0, 0, 1])).double()[None]
    for fn in (epipoles_with_covariance, epipoles_on_sphere_with_covariance):
        with pytest.raises(ValueError, match="'F' is zero at batch index 0"):
            fn(zero, C)
        with pytest.raises(ValueError, match="'F' has rank below 2 at batch index 0"):
            fn(rank1, C)
        # full rank with no smallest singular value apart: the epipoles were arbitrary vectors
        with pytest.raises(ValueError, match="'F' has equal second and third singular values at batch index 1"):
            fn(torch.stack([s.F, torch.eye(3, dtype=torch.float64)]), C.expand(2, 9, 9))
    # an exactly rectified F: the pixel epipoles came out (inf, nan) with NaN covariances
    rectified = torch.tensor([[0.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=torch.float64)
    with pytest.raises(ValueError, match="epipole of argument 'F' at batch index 1 is at infinity.*epipoles_on_sphere"):
        epipoles_with_covariance(torch.stack([s.F, rectified]), C.expand(2, 9, 9))
    assert bool(torch.isfinite(epipoles_on_sphere_with_covariance(rectified[None], C).cov_e1).all())
    # a full-rank F with a distinct smallest singular value: the least-squares epipoles
    noisy = s.F + 1e-3 * s.F.abs().max() * torch.randn(3, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    ep = epipoles_with_covariance(noisy[None], C)
    e1 = torch.linalg.svd(noisy).Vh[-1]
    torch.testing.assert_close(ep.e1[0], e1[:2] / e1[2], rtol=1e-12, atol=0)
    with pytest.raises(TypeError, match="'cov_F' must have the dtype of 'F' \\(torch.float64\\), got torch.float32"):
        epipoles_with_covariance(s.F[None], C.float())
    with pytest.raises(TypeError, match="'F' must be a float32 or float64 tensor, got torch.int64"):
        epipoles_with_covariance(s.F[None].long(), C)
    with pytest.raises(NotImplementedError, match="refine=True gives no gradients"):
        fundamental_with_covariance(p1.clone().requires_grad_(), p2, refine=True)
    with torch.no_grad(), warnings.catch_warnings():  # (a short budget: convergence is not the point)
        warnings.simplefilter("ignore", RuntimeWarning)
        F, cov = fundamental_with_covariance(p1.clone().requires_grad_(), p2, refine=True, iterations=2)
    assert F.shape == (1, 3, 3) and cov.shape == (1, 9, 9)


def test_empty_batch():
    """B = 0 gives empty results (torch.func.vmap cannot map over it: this used to raise IndexError)."""
    p = torch.zeros(0, 10, 2, dtype=torch.float64)
    F, cov = fundamental_with_covariance(p, p)
    assert F.shape == (0, 3, 3) and cov.shape == (0, 9, 9)
    ep = epipoles_with_covariance(F, cov)
    assert [tuple(x.shape) for x in ep] == [(0, 2), (0, 2, 2), (0, 2), (0, 2, 2)]
    sp = epipoles_on_sphere_with_covariance(F, cov)
    assert sp.e1.shape == (0, 3) and sp.cov_e1.shape == (0, 2, 2)


@pytest.mark.parametrize("refine", [False, True])
def test_zero_weights_drop_correspondences(refine):
    """Padding with zero weight, at the origin or far away, gives the inliers' own F and cov_F:
    the Hartley statistics count each point with w² (they had moved F by 2e-3 and R by 3.5°)."""
    s = scene(30, seed=3)
    g = torch.Generator().manual_seed(3)
    p1, p2 = add_noise(s.points1, 1.0, generator=g)[None], add_noise(s.points2, 1.0, generator=g)[None]
    w = 0.5 + torch.rand(1, 30, generator=g, dtype=torch.float64)
    F0, C0 = fundamental_with_covariance(p1, p2, weights=w, refine=refine)
    for pad in (torch.zeros(1, 10, 2, dtype=torch.float64), 1e4 + torch.randn(1, 10, 2, generator=g, dtype=torch.float64)):
        q1, q2 = torch.cat([p1, pad], 1), torch.cat([p2, pad.flip(-1)], 1)
        wq = torch.cat([w, torch.zeros(1, 10, dtype=torch.float64)], 1)
        F, C = fundamental_with_covariance(q1, q2, weights=wq, refine=refine)
        torch.testing.assert_close(F, F0, atol=1e-9 if refine else 1e-12, rtol=0)  # LM: to its convergence
        # the padded points do not move F: their columns of dF/d(points) vanish
        torch.testing.assert_close(C, C0, atol=(1e-7 if refine else 1e-10) * float(C0.abs().max()), rtol=0)
        torch.testing.assert_close(fundamental_8point(q1, q2, wq), fundamental_8point(p1, p2, w), atol=1e-12, rtol=0)


def test_degenerate_correspondences_are_refused():
    """Fewer than 8 distinct correspondences, too few non-zero weights, or coinciding points
    leave F undetermined: a clear error (they gave an arbitrary F with a tiny covariance)."""
    s = scene(20)
    p1, p2 = s.points1[None], s.points2[None]
    repeated = torch.tensor([0, 1, 2, 3, 4, 5, 6, 6, 6, 6])
    weights = torch.ones(1, 20, dtype=torch.float64)
    weights[0, 7:] = 0
    for call in (lambda: fundamental_8point(p1[:, repeated], p2[:, repeated]),
                 lambda: fundamental_with_covariance(p1[:, repeated], p2[:, repeated]),
                 lambda: fundamental_8point(p1, p2, weights),
                 lambda: fundamental_8point(p1, p2, torch.zeros_like(weights))):
        with pytest.raises(ValueError, match="degenerate at batch index 0"):
            call()
    with pytest.raises(ValueError, match="all points of an image coincide at batch index 0"):
        fundamental_8point(p1, torch.ones_like(p2))
    same = p2.clone()
    same[0, :8] = 0.1  # the eight points with weight coincide; the others do not count
    # the second weights leave the weighted centroid 4e-17 off the points (rounding): still coinciding
    for w in (torch.ones(1, 8), torch.rand(1, 8, generator=torch.Generator().manual_seed(0), dtype=torch.float64) + 0.2):
        with pytest.raises(ValueError, match="all points with non-zero weight of an image coincide at batch index 0"):
            fundamental_8point(p1, same, torch.cat([w.double(), torch.zeros(1, 12, dtype=torch.float64)], 1))
    weights[0, 7] = 1  # eight non-zero weights suffice
    torch.testing.assert_close(fundamental_8point(p1, p2, weights)[0], s.F, atol=1e-9, rtol=0)
    with pytest.raises(TypeError, match="'weights' must be a tensor of dtype torch.float64, got list"):
        fundamental_8point(p1, p2, [1.0] * 20)
    with pytest.raises(TypeError, match="differ in dtype"):
        fundamental_8point(p1, p2.float())
    with pytest.raises(TypeError, match="'points1' must be a float32 or float64 tensor, got torch.float16"):
        fundamental_8point(p1.half(), p2.half())


def test_float32_covariance_at_eight_points():
    """float32 with the minimal 8 points: cov_F within 1e-2 of float64's on every scene (the Gram
    matrix behind the derivatives, formed in float32, had s_8/s_1 below the default tolerance
    and gave 97-100 % errors on 5 of 6 scenes). Genuine minimal float32 samples pass the
    degeneracy check (s_8 / s_1 reaches ~70 eps), and float32 pixel F passes the epipoles'
    rank check (s_2 / s_1 ~ 1e-5)."""
    worst = 0.0
    for seed in range(6):
        s = scene(8, seed=seed)
        _, c64 = fundamental_with_covariance(s.points1[None], s.points2[None], sigma=1.0)
        F32, c32 = fundamental_with_covariance(s.points1[None].float(), s.points2[None].float(), sigma=1.0)
        worst = max(worst, float((c32.double() - c64).abs().max() / c64.abs().max()))
        epipoles_with_covariance(F32, c32)
    assert worst < 1e-2


@pytest.mark.parametrize("sigma", [0.5, torch.tensor(0.5, dtype=torch.float64), torch.tensor([0.5], dtype=torch.float64), torch.tensor(1)])
def test_sigma_forms(sigma):
    """Numbers and one-element tensors (as before the checks); a batched sigma under vmap."""
    s = scene(12)
    _, cov = fundamental_with_covariance(s.points1[None], s.points2[None], sigma=sigma)
    _, ref = fundamental_with_covariance(s.points1[None], s.points2[None], sigma=float(sigma))
    torch.testing.assert_close(cov, ref)


def test_sigma_shapes_and_arrays():
    """A one-element sigma of any shape leaves cov_F (B, 9, 9) (a (1, 1, 1, 1) tensor made it
    (1, 1, 9, 9)); numpy arrays and scalars are taken (a 1-element array was refused)."""
    import numpy as np

    s = scene(12)
    _, ref = fundamental_with_covariance(s.points1[None], s.points2[None], sigma=0.5)
    for sigma in (torch.full((1, 1, 1, 1), 0.5, dtype=torch.float64), np.array([0.5]), np.float32(0.5), np.array(0.5)):
        _, cov = fundamental_with_covariance(s.points1[None], s.points2[None], sigma=sigma)
        torch.testing.assert_close(cov, ref)
    with pytest.raises(TypeError, match="argument 'sigma' must be a real number or a one-element real tensor"):
        fundamental_with_covariance(s.points1[None], s.points2[None], sigma=np.array([0.5, 1.0]))


def test_refine_and_iterations_are_checked():
    """iterations = -1 ran silently, True was taken, 2.5 raised range()'s TypeError; refine="no"
    (truthy) refined."""
    s = scene(12)
    p1, p2 = s.points1[None], s.points2[None]
    with pytest.raises(ValueError, match="argument 'iterations' must be >= 0, got -1"):
        fundamental_with_covariance(p1, p2, refine=True, iterations=-1)
    for bad in (True, 2.5):
        with pytest.raises(TypeError, match="argument 'iterations' must be an int"):
            fundamental_with_covariance(p1, p2, refine=True, iterations=bad)
    with pytest.raises(TypeError, match="argument 'refine' must be a bool, got str"):
        fundamental_with_covariance(p1, p2, refine="no")


def test_sigma_under_vmap():
    s = scene(12)
    f = lambda sg: fundamental_with_covariance(s.points1[None], s.points2[None], sigma=sg)[1]  # noqa: E731
    covs = torch.func.vmap(f)(torch.tensor([0.5, 1.0], dtype=torch.float64))
    torch.testing.assert_close(covs[1], 4 * covs[0])


def test_float32_refined_and_long_focal_epipoles():
    """refine=True in float32 (it raised 'expected scalar type Double': torch gives a 0-dim
    float32 tensor times a Python float a float64 tangent under forward mode), with cov_F close
    to float64's (the pseudo-inverse's cut-off now suits float32's rounding); and the epipoles of
    a float32 F at f = 10000 px (s_2 / s_1 ~ 6e-7: refused as rank below 2 before)."""
    s = scene(50, seed=3)
    p1, p2 = add_noise(s.points1, 0.5, generator=torch.Generator().manual_seed(0))[None], s.points2[None]
    with torch.no_grad():
        F64, C64 = fundamental_with_covariance(p1, p2, sigma=0.5, refine=True)
        F32, C32 = fundamental_with_covariance(p1.float(), p2.float(), sigma=0.5, refine=True)
    assert F32.dtype == torch.float32
    assert float((F32.double() - F64).abs().max()) < 1e-4
    assert float((C32.double() - C64).abs().max() / C64.abs().max()) < 1e-2
    K = intrinsics(10000.0, (2000.0, 1500.0))
    for seed in range(4):
        sc = make_scene(n_points=50, K=K, image_size=(4000, 3000), generator=torch.Generator().manual_seed(seed))
        F, C = fundamental_with_covariance(sc.points1[None].float(), sc.points2[None].float(), sigma=0.5)
        e = epipoles_with_covariance(F, C).e1
        e_ref = epipoles_with_covariance(*fundamental_with_covariance(sc.points1[None], sc.points2[None], sigma=0.5)).e1
        assert float((e.double() - e_ref).abs().max() / e_ref.abs().max()) < 1e-2  # float32 conditioning: 1.2e-3 seen


def test_epipole_covariances_are_exactly_j_cov_jt():
    """cov_e1, cov_e2 against J Λ_F Jᵀ with J of the pixel epipoles through torch.linalg.svd (F's
    singular values are distinct) by torch.autograd.functional.jacobian: they were checked only by
    Monte-Carlo bands and gradcheck."""
    s = scene(30, seed=4)
    p1 = s.points1 + 0.5 * torch.randn(s.points1.shape, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    F, cov_F = fundamental_with_covariance(p1[None], s.points2[None], sigma=0.5)

    def epipoles(f):
        U, _, Vh = torch.linalg.svd(f.reshape(3, 3))
        e1, e2 = Vh[2], U[:, 2]  # F e1 = 0, e2ᵀ F = 0
        return torch.cat([e1[:2] / e1[2], e2[:2] / e2[2]])

    ep = epipoles_with_covariance(F, cov_F)
    J = torch.autograd.functional.jacobian(epipoles, F[0].flatten())
    cov = J @ cov_F[0] @ J.T
    torch.testing.assert_close(torch.cat([ep.e1[0], ep.e2[0]]), epipoles(F[0].flatten()), rtol=1e-10, atol=0)
    torch.testing.assert_close(ep.cov_e1[0], cov[:2, :2], rtol=1e-8, atol=0)
    torch.testing.assert_close(ep.cov_e2[0], cov[2:, 2:], rtol=1e-8, atol=0)


@pytest.mark.parametrize("sideways", [False, True])
def test_sphere_epipole_covariances_are_exactly_j_cov_jt(sideways):
    """cov_e1, cov_e2 of the unit-vector epipoles against Bᵀ J Λ_F Jᵀ B, J of the unit null
    vectors by sign-aligned central differences of torch.linalg.svd (independent of autograd),
    B the returned tangent bases (checked orthonormal and orthogonal to e): they were checked by
    coverage only (cov_e1) and for finiteness (cov_e2)."""
    kw = {"R": torch.eye(3, dtype=torch.float64), "t": torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)} if sideways else {}
    s = scene(30, seed=4, **kw)
    p1 = s.points1 + 0.5 * torch.randn(s.points1.shape, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    F, cov_F = fundamental_with_covariance(p1[None], s.points2[None], sigma=0.5)
    sph = epipoles_on_sphere_with_covariance(F, cov_F)
    e_ref = (sph.e1[0], sph.e2[0])

    def unit_null_vectors(f):
        U, _, Vh = torch.linalg.svd(f.reshape(3, 3))
        return [v * torch.sign(v @ r) for v, r in zip((Vh[2], U[:, 2]), e_ref)]  # aligned to the answer

    h, f0 = 1e-7, F[0].flatten()
    J = torch.zeros(6, 9, dtype=torch.float64)
    for i in range(9):
        d = torch.zeros(9, dtype=torch.float64)
        d[i] = h
        J[:, i] = (torch.cat(unit_null_vectors(f0 + d)) - torch.cat(unit_null_vectors(f0 - d))) / (2 * h)
    cov = J @ cov_F[0] @ J.T
    sides = ((sph.e1[0], sph.basis1[0], sph.cov_e1[0], cov[:3, :3]), (sph.e2[0], sph.basis2[0], sph.cov_e2[0], cov[3:, 3:]))
    for (e, B, C, block), e_svd in zip(sides, unit_null_vectors(f0)):
        torch.testing.assert_close(e, e_svd, rtol=0, atol=1e-12)
        torch.testing.assert_close(B.T @ B, torch.eye(2, dtype=torch.float64), rtol=0, atol=1e-12)
        assert float((e @ B).abs().max()) < 1e-12
        torch.testing.assert_close(C, B.T @ block @ B, rtol=1e-6, atol=1e-6 * float(C.abs().max()))


@pytest.mark.parametrize("weighted", [False, True])
def test_fundamental_covariance_is_exactly_sigma2_j_jt(weighted):
    """cov_F = σ² J Jᵀ, J = ∂vec(F)/∂(points1, points2) by central differences of
    fundamental_8point (independent of autograd): it was checked by Monte-Carlo bands only,
    which a 10 % error of the variance passed."""
    s = scene(20, seed=5)
    g = torch.Generator().manual_seed(3)
    p1 = s.points1 + 0.5 * torch.randn(s.points1.shape, generator=g, dtype=torch.float64)
    p2 = s.points2 + 0.5 * torch.randn(s.points2.shape, generator=g, dtype=torch.float64)
    w = (0.5 + torch.rand(20, generator=g, dtype=torch.float64))[None] if weighted else None
    F, cov_F = fundamental_with_covariance(p1[None], p2[None], weights=w, sigma=0.7)
    x0, h = torch.cat([p1.flatten(), p2.flatten()]), 1e-5
    J = torch.zeros(9, 80, dtype=torch.float64)
    for i in range(80):
        d = torch.zeros(80, dtype=torch.float64)
        d[i] = h
        Fs = [fundamental_8point((x0 + sgn * d)[:40].reshape(1, 20, 2), (x0 + sgn * d)[40:].reshape(1, 20, 2), w)[0]
              for sgn in (1.0, -1.0)]
        J[:, i] = (Fs[0] - Fs[1]).flatten() / (2 * h)
    torch.testing.assert_close(F[0], fundamental_8point(p1[None], p2[None], w)[0], rtol=0, atol=1e-14)
    torch.testing.assert_close(cov_F[0], 0.7**2 * J @ J.T, rtol=1e-6, atol=1e-7 * float(cov_F[0].abs().max()))


def test_covariances_that_are_not_covariances_are_refused():
    """A negated or asymmetric Λ_F gave negative or asymmetric epipole and pose covariances,
    silently; rounding-level asymmetry and negative eigenvalues (J Λ Jᵀ) stay accepted."""
    from torch_svdjac.geometry import essential_from_fundamental_with_covariance, motion_with_covariance

    s = scene(20)
    F, C = fundamental_with_covariance(s.points1[None], s.points2[None], sigma=0.5)
    E, _ = essential_from_fundamental_with_covariance(F, C, s.K1, s.K2)
    evals = torch.linalg.eigvalsh(C[0])
    assert abs(float(evals[0])) < 1e-12 * float(evals[-1])  # rank 7: two eigenvalues at rounding level
    calls = {
        "epipoles_with_covariance": lambda c: epipoles_with_covariance(F, c),
        "epipoles_on_sphere_with_covariance": lambda c: epipoles_on_sphere_with_covariance(F, c),
        "essential_from_fundamental_with_covariance": lambda c: essential_from_fundamental_with_covariance(F, c, s.K1, s.K2),
        # (any (1, 9, 9) covariance will do as cov_E)
        "motion_with_covariance": lambda c: motion_with_covariance(E, c, s.points1[None], s.points2[None], s.K1, s.K2),
    }
    for op, call in calls.items():
        call(C)  # accepted as computed (in float32 too, where its rounding is larger)
        name = "cov_E" if op == "motion_with_covariance" else "cov_F"
        with pytest.raises(ValueError, match=rf"{op}\(\): argument '{name}' is not positive semi-definite at batch index 0"):
            call(-C)
        lopsided = C.clone()
        lopsided[0, 0, 8] += 0.1 * float(C.abs().max())
        with pytest.raises(ValueError, match=rf"{op}\(\): argument '{name}' is not symmetric at batch index 0"):
            call(lopsided)
    Ff, Cf = fundamental_with_covariance(s.points1[None].float(), s.points2[None].float(), sigma=0.5)
    epipoles_on_sphere_with_covariance(Ff, Cf)


def test_normalize_fundamental_checks_and_scales():
    """The public gauge: zero or non-finite F raised nothing and gave NaN; an F ~1e-200 gave NaN
    (|F|² underflowed); an int F failed inside torch."""
    F = scene(10).F
    for c in (1e-200, 1e200, -3.0):
        torch.testing.assert_close(normalize_fundamental(c * F), F, rtol=1e-15, atol=1e-16)
    torch.testing.assert_close(normalize_fundamental(1e-30 * F.float()), F.float(), rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match=r"normalize_fundamental\(\): argument 'F' is zero at batch index 1"):
        normalize_fundamental(torch.stack([F, torch.zeros(3, 3, dtype=torch.float64)]))
    with pytest.raises(ValueError, match="argument 'F' has non-finite values"):
        normalize_fundamental(torch.full((3, 3), float("nan")))
    with pytest.raises(TypeError, match="argument 'F' must be a float32 or float64 tensor, got torch.int64"):
        normalize_fundamental(torch.ones(3, 3, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"argument 'F' must have shape \(..., 3, 3\)"):
        normalize_fundamental(torch.ones(3))


def test_refinement_converges_or_says_so():
    """Forward motion to a distant scene: the Levenberg-Marquardt refinement had alternated between
    accepted and refused steps, and its default 20 iterations stopped far from the minimum, with
    a covariance too small (seeds 0 and 10 here: 0.26 and 0.04 of the converged trace) and no
    warning. Now it converges within the default, and a too-small budget warns."""
    for seed in (0, 10):
        s = make_scene(n_points=40, epipoles=PAPER_EPIPOLES, depth=(40.0, 100.0), generator=torch.Generator().manual_seed(seed))
        g = torch.Generator().manual_seed(100 + seed)
        x1, x2 = add_noise(s.points1, 0.2, generator=g)[None], add_noise(s.points2, 0.2, generator=g)[None]
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no warning with the default budget
            F, cov = fundamental_with_covariance(x1, x2, sigma=0.2, refine=True)
        F_long, cov_long = fundamental_with_covariance(x1, x2, sigma=0.2, refine=True, iterations=1000)
        torch.testing.assert_close(F, F_long, rtol=0, atol=1e-9)
        torch.testing.assert_close(cov, cov_long, rtol=1e-6, atol=0)
        with pytest.warns(RuntimeWarning, match="the Sampson refinement did not converge in 5 iterations") as record:
            fundamental_with_covariance(x1, x2, sigma=0.2, refine=True, iterations=5)
        assert record[0].filename == __file__  # it points at the caller, past the compile wrapper
