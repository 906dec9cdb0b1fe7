"""The geometry functions under torch.func.vmap: the same results as one call per mapped
element, per-sample Jacobians by vmap(jacrev(.)), and the argument checks still raising.

Before the checks looked beneath torch.func's wrappers (geometry/_checks.values), every
function with a data-dependent check raised vmap's "data-dependent control flow" error.
"""
import warnings

import pytest
import torch
from torch.func import jacrev, vmap

from torch_svdjac.geometry import (
    add_noise,
    epipoles_on_sphere_with_covariance,
    epipoles_with_covariance,
    essential_from_fundamental_with_covariance,
    fundamental_8point,
    fundamental_with_covariance,
    kruppa_residuals,
    make_scene,
    motion_with_covariance,
    relative_pose,
    self_calibrate,
)

S, B, N = 2, 2, 16  # vmap's size, the functions' own batch, correspondences


def problems():
    """Points (S, B, N, 2), noisy, and the scenes' intrinsics (shared by all)."""
    scenes = [make_scene(n_points=N, generator=torch.Generator().manual_seed(i)) for i in range(S * B)]
    gen = torch.Generator().manual_seed(0)
    p1 = torch.stack([add_noise(s.points1, 0.3, generator=gen) for s in scenes]).reshape(S, B, N, 2)
    p2 = torch.stack([add_noise(s.points2, 0.3, generator=gen) for s in scenes]).reshape(S, B, N, 2)
    return p1, p2, scenes[0].K1


def fundamentals():
    p1, p2, K = problems()
    F, cov_F = vmap(lambda a, b: fundamental_with_covariance(a, b, sigma=0.5))(p1, p2)
    return F, cov_F, p1, p2, K


def essentials():
    F, cov_F, p1, p2, K = fundamentals()
    E, cov_E = vmap(lambda f, c: essential_from_fundamental_with_covariance(f, c, K, K))(F, cov_F)
    return E, cov_E, p1, p2, K


NAMES = ["fundamental_8point", "fundamental_8point_weighted", "fundamental_with_covariance", "epipoles_with_covariance",
         "epipoles_on_sphere_with_covariance", "essential_from_fundamental_with_covariance", "relative_pose",
         "motion_with_covariance", "kruppa_residuals"]


def cases():
    """name -> (function of mapped tensors, its mapped arguments)."""
    p1, p2, K = problems()
    F, cov_F, _, _, _ = fundamentals()
    E, cov_E, _, _, _ = essentials()
    weights = torch.rand(S, B, N, generator=torch.Generator().manual_seed(1), dtype=torch.float64) + 0.5
    table = [
        ("fundamental_8point", lambda a, b: fundamental_8point(a, b), (p1, p2)),
        ("fundamental_8point_weighted", lambda a, b, w: fundamental_8point(a, b, w), (p1, p2, weights)),
        ("fundamental_with_covariance", lambda a, b: fundamental_with_covariance(a, b, sigma=0.5), (p1, p2)),
        ("epipoles_with_covariance", epipoles_with_covariance, (F, cov_F)),
        ("epipoles_on_sphere_with_covariance", epipoles_on_sphere_with_covariance, (F, cov_F)),
        ("essential_from_fundamental_with_covariance",
         lambda f, c: essential_from_fundamental_with_covariance(f, c, K, K), (F, cov_F)),
        ("relative_pose", lambda e, a, b: relative_pose(e, a, b, K, K), (E, p1, p2)),
        ("motion_with_covariance", lambda e, c, a, b: motion_with_covariance(e, c, a, b, K, K), (E, cov_E, p1, p2)),
        ("kruppa_residuals", lambda f: kruppa_residuals(f, K), (F,)),
    ]
    return {name: (fn, args) for name, fn, args in table}


@pytest.mark.parametrize("name", NAMES)
def test_vmap_matches_a_call_per_element(name):
    fn, args = cases()[name]
    mapped = vmap(fn)(*args)
    for i in range(S):
        one = fn(*(a[i] for a in args))
        torch.testing.assert_close(tuple(m[i] for m in mapped) if isinstance(one, tuple) else mapped[i], one,
                                   atol=1e-12, rtol=1e-9)


def test_vmap_over_a_later_dim():
    """in_dims=1: the checks see vmap's dim wherever it lies."""
    F, cov_F, _, _, K = fundamentals()
    bad = _bad(F)
    with pytest.raises(ValueError, match=r"argument 'F' has non-finite values at batch index \(1, 0\)"):
        vmap(lambda f: kruppa_residuals(f, K), in_dims=1)(bad.movedim(0, 1))
    r = vmap(lambda f: kruppa_residuals(f, K), in_dims=1)(F.movedim(0, 1).contiguous())
    torch.testing.assert_close(r, vmap(lambda f: kruppa_residuals(f, K))(F))


def test_per_sample_jacobians():
    """vmap(jacrev(.)): the Jacobian of each mapped element, as jacrev of each element alone."""
    p1, p2, _ = problems()
    f = lambda a: fundamental_8point(a, p2[0])  # noqa: E731
    J = vmap(jacrev(f))(p1)
    for i in range(S):
        torch.testing.assert_close(J[i], jacrev(f)(p1[i]), atol=1e-12, rtol=1e-9)
    F, _, _, _, K = fundamentals()
    g = lambda k: kruppa_residuals(F[0], k)  # noqa: E731
    Ks = torch.stack([K, K * torch.tensor([1.1, 1.0, 1.0], dtype=K.dtype)[:, None]])
    J = vmap(jacrev(g))(Ks)
    for i in range(2):
        torch.testing.assert_close(J[i], jacrev(g)(Ks[i]), atol=1e-12, rtol=1e-9)


def _bad(x, value=float("nan")):
    """x with one entry of its last mapped element set to value."""
    x = x.clone()
    x[-1].view(-1)[0] = value
    return x


def test_checks_still_raise_under_vmap():
    p1, p2, K = problems()
    F, cov_F, _, _, _ = fundamentals()
    E, cov_E, _, _, _ = essentials()
    with pytest.raises(ValueError, match=r"argument 'points1' has non-finite values at batch index \(1, 0\)"):
        vmap(fundamental_8point)(_bad(p1), p2)
    same = p1.clone()
    same[1, 1] = 3.0  # every point of one image at one place
    with pytest.raises(ValueError, match=r"all points of an image coincide at batch index \(1, 1\)"):
        vmap(lambda a, b: fundamental_with_covariance(a, b, sigma=0.5))(same, p2)
    few = p1.clone()
    few[1, 0, 4:] = few[1, 0, :1]  # 5 distinct points
    with pytest.raises(ValueError, match=r"degenerate at batch index \(1, 0\)"):
        vmap(fundamental_8point)(few, p2)
    with pytest.raises(ValueError, match="argument 'sigma' must be finite and >= 0, got -1.0"):
        vmap(lambda s: fundamental_with_covariance(p1[0], p2[0], sigma=s))(torch.tensor([0.5, -1.0], dtype=torch.float64))
    with pytest.raises(NotImplementedError, match=r"self_calibrate\(\): does not run under torch.func.vmap"):
        vmap(lambda f: self_calibrate(f, image_size=(640, 480)))(F[:, None])
    with pytest.raises(NotImplementedError, match=r"refine=True does not run under torch.func.vmap"):
        vmap(lambda a, b: fundamental_with_covariance(a, b, sigma=0.5, refine=True))(p1, p2)
    rank1 = F.clone()
    rank1[1, 0] = torch.outer(F[1, 0, 0], F[1, 0, 1])
    with pytest.raises(ValueError, match=r"argument 'F' has rank below 2 at batch index \(1, 0\)"):
        vmap(epipoles_with_covariance)(rank1, cov_F)
    with pytest.raises(ValueError, match=r"argument 'F' is zero at batch index \(1, 1\)"):
        vmap(epipoles_on_sphere_with_covariance)(torch.cat([F[:1], torch.stack([F[1, 0], 0 * F[1, 1]])[None]]), cov_F)
    with pytest.raises(ValueError, match=r"argument 'K' is singular at batch index 1"):
        vmap(lambda k: kruppa_residuals(F[0], k))(torch.stack([K, torch.diag(torch.tensor([1.0, 1.0, 0.0], dtype=K.dtype))]))
    with pytest.raises(ValueError, match=r"argument 'K1' has non-finite values at batch index \(1, 0\)"):
        vmap(lambda f, c, k: essential_from_fundamental_with_covariance(f, c, k, K))(F, cov_F, _bad(K.expand(S, 3, 3)))
    low = E.clone()
    low[0, 1] = torch.outer(E[0, 1, 0], E[0, 1, 1])
    with pytest.raises(ValueError, match=r"argument 'E' has rank below 2 at batch index \(0, 1\)"):
        vmap(lambda e, c, a, b: motion_with_covariance(e, c, a, b, K, K))(low, cov_E, p1, p2)
    with pytest.raises(ValueError, match=r"argument 'cov_E' has non-finite values at batch index \(1, 0\)"):
        vmap(lambda e, c, a, b: motion_with_covariance(e, c, a, b, K, K))(E, _bad(cov_E), p1, p2)


def test_vmap_over_some_of_the_arguments():
    """in_dims with None and nested vmaps that map different arguments: the checks see every
    mapped combination (before, weights mapped alone raised expand's size error, and nested
    vmaps over points1 and points2 checked only the diagonal pairs)."""
    p1, p2, _ = problems()
    w = torch.rand(S, B, N, generator=torch.Generator().manual_seed(1), dtype=torch.float64) + 0.5
    F = vmap(fundamental_8point, in_dims=(None, None, 0))(p1[0], p2[0], w)
    for i in range(S):
        torch.testing.assert_close(F[i], fundamental_8point(p1[0], p2[0], w[i]), atol=1e-12, rtol=0)
    F = vmap(lambda b, ww: fundamental_with_covariance(p1[0], b, sigma=0.5, weights=ww)[1])(p2, w)
    torch.testing.assert_close(F[1], fundamental_with_covariance(p1[0], p2[1], sigma=0.5, weights=w[1])[1])
    F = vmap(vmap(fundamental_8point, in_dims=(None, 0)), in_dims=(0, None))(p1, p2)
    torch.testing.assert_close(F[0, 1], fundamental_8point(p1[0], p2[1]), atol=1e-12, rtol=0)


def test_nested_vmap_checks_every_pair():
    """The pair (outer 0, inner 1) is related by a homography, so its F is not determined: a
    direct call raises, and so must the nested vmap (it returned an F silently)."""
    gen = torch.Generator().manual_seed(0)
    p1 = torch.rand(2, 1, N, 2, generator=gen, dtype=torch.float64) * 500
    H = torch.tensor([[1.1, 0.05, 20], [0.02, 0.9, -10], [1e-4, 2e-4, 1]], dtype=torch.float64)

    def apply(p, H):
        q = torch.cat([p, torch.ones_like(p[..., :1])], -1) @ H.mT
        return q[..., :2] / q[..., 2:]

    p2 = torch.stack([apply(p1[1], torch.linalg.inv(H)), apply(p1[0], H)])
    with pytest.raises(ValueError, match="degenerate"):
        fundamental_8point(p1[0], p2[1])
    with pytest.raises(ValueError, match=r"degenerate at batch index \(0, 1, 0\)"):
        vmap(vmap(fundamental_8point, in_dims=(None, 0)), in_dims=(0, None))(p1, p2)


def test_iterations_run_under_vmap_on_unmapped_inputs():
    """The refusals of refine=True and self_calibrate under vmap apply to mapped inputs only:
    with the points or Fs captured unmapped (vmap over something else) they run, as before."""
    p1, p2, _ = problems()
    F, _, _, _, _ = fundamentals()
    scales = torch.tensor([1.0, 2.0], dtype=torch.float64)
    a, b = p1[0], p2[0]
    with warnings.catch_warnings():  # a short budget on purpose: whether it converged is not the point here
        warnings.simplefilter("ignore", RuntimeWarning)
        refined = vmap(lambda c: c * fundamental_with_covariance(a, b, sigma=0.5, refine=True, iterations=2)[0])(scales)
        direct = fundamental_with_covariance(a, b, sigma=0.5, refine=True, iterations=2)[0]
    torch.testing.assert_close(refined, scales[:, None, None, None] * direct, rtol=1e-12, atol=0)
    Fs = F[:1]  # (1, B, 3, 3): one problem of B = 2 displacements
    K = vmap(lambda c: c * self_calibrate(Fs, image_size=(640, 480), iterations=2))(scales)
    torch.testing.assert_close(K, scales[:, None, None, None] * self_calibrate(Fs, image_size=(640, 480), iterations=2))
