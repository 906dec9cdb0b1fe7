"""Essential matrix and relative pose with covariances (paper §3.3): exactness, finite
gradients at exact essential matrices, Monte-Carlo coverage of t (sphere), R (rotation vector)
and (ω, t) jointly."""
import pytest
import torch

import torch_svdjac
from torch_svdjac.geometry import (
    add_noise,
    essential_from_fundamental_with_covariance,
    fundamental_8point,
    fundamental_with_covariance,
    make_scene,
    motion_with_covariance,
    pose_covariance,
    relative_pose,
    rotation_vector,
    rotation_vector_covariance,
)
from torch_svdjac.geometry import pose as pose_module
from torch_svdjac.uncertainty import covariance_of, coverage
from helpers import torch_svd


def scene(seed=0, **kw):
    return make_scene(n_points=40, generator=torch.Generator().manual_seed(seed), **kw)


def estimate(s, p1, p2, sigma=1.0):
    F, cov_F = fundamental_with_covariance(p1[None], p2[None], sigma=sigma)
    E, cov_E = essential_from_fundamental_with_covariance(F, cov_F, s.K1, s.K2)
    return E, cov_E, motion_with_covariance(E, cov_E, p1[None], p2[None], s.K1, s.K2)


@pytest.mark.parametrize("seed", range(4))
def test_noise_free_pose(seed):
    s = scene(seed)
    E, _, pose = estimate(s, s.points1, s.points2)
    torch.testing.assert_close(torch.linalg.svdvals(E[0]), torch.tensor([1.0, 1.0, 0.0], dtype=E.dtype), atol=1e-9, rtol=0)
    torch.testing.assert_close(pose.R[0], s.R, atol=1e-8, rtol=0)
    torch.testing.assert_close(pose.t[0], s.t, atol=1e-8, rtol=0)
    assert bool(torch.isfinite(pose.cov_R).all()) and bool(torch.isfinite(pose.cov_t).all())


def pipeline(s):
    def fn(p1, p2):
        F = fundamental_8point(p1[None], p2[None])
        R, t = relative_pose(s.K2.T @ F @ s.K1, p1[None], p2[None], s.K1, s.K2)
        return R, t

    return fn


def test_gradcheck_at_exact_essential():
    """Noise-free points: E is exactly essential (s_1 = s_2); gradients of (R, t) with respect
    to the points are finite and pass gradcheck."""
    s = scene(1)
    p1, p2 = s.points1[:12].clone().requires_grad_(), s.points2[:12].clone().requires_grad_()
    assert torch.autograd.gradcheck(pipeline(s), (p1, p2))


@pytest.mark.parametrize("transpose_w", [False, True])
def test_pose_second_derivatives_exact_at_exact_essential(transpose_w):
    """gradgradcheck of E -> (vec R, t) at E = [t]x R (s_1 = s_2 exactly): the pose comes from the
    null vectors and the closed-form orthogonal factor, so its Hessian is exact there (the
    pair's own singular vectors would not give it: DESIGN.md D2 truncates their 0/0 limits)."""
    from torch_svdjac.geometry.scenes import skew

    g = torch.Generator().manual_seed(11)
    R = torch.linalg.matrix_exp(skew(torch.randn(3, generator=g, dtype=torch.float64)))
    t = torch.randn(3, generator=g, dtype=torch.float64)
    E = (skew(t / t.norm()) @ R).flatten().requires_grad_()
    assert float(torch.linalg.svdvals(E.detach().reshape(3, 3)).diff()[0].abs()) < 1e-14
    fn = lambda e: pose_module._candidates(e)[2 * int(transpose_w)]  # noqa: E731
    # the other candidate is the twisted pair: R turned by π about t, (2 t tᵀ − I) R
    tn = t / t.norm()
    twisted = (2 * torch.outer(tn, tn) - torch.eye(3, dtype=torch.float64)) @ R
    torch.testing.assert_close(fn(E)[:9].reshape(3, 3), twisted if transpose_w else R)
    assert torch.autograd.gradcheck(fn, (E,))
    assert torch.autograd.gradgradcheck(fn, (E,))


def test_torch_svd_gives_nan_where_we_do_not(monkeypatch):
    """The same pipeline with torch.linalg.svd: inf/NaN (or wrong) gradients at the exact essential matrix."""
    c, si = torch.cos(torch.tensor(0.5, dtype=torch.float64)), torch.sin(torch.tensor(0.5, dtype=torch.float64))
    R = torch.tensor([[1.0, 0, 0], [0, c, -si], [0, si, c]], dtype=torch.float64)
    E = (torch_svdjac.geometry.scenes.skew(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)) @ R).flatten().requires_grad_()
    (ours,) = torch.autograd.grad(pose_module._candidates(E)[0].sum(), E)
    monkeypatch.setattr(pose_module, "svd", lambda A: torch_svd(A))
    (theirs,) = torch.autograd.grad(pose_module._candidates(E)[0].sum(), E)
    assert bool(torch.isfinite(ours).all())
    assert not bool(torch.isfinite(theirs).all())


def test_motion_is_relative_pose_with_its_propagated_covariance():
    """motion_with_covariance returns relative_pose's (R, t), and Λ = J Λ_E Jᵀ with J the
    Jacobian of relative_pose itself (jacrev through the whole function, cheirality included),
    for a noisy batch of two scenes."""
    gen = torch.Generator().manual_seed(11)
    Es, covs, p1s, p2s = [], [], [], []
    s = scene(2)
    for _ in range(2):
        p1, p2 = add_noise(s.points1, 0.5, generator=gen), add_noise(s.points2, 0.5, generator=gen)
        E, cov_E, _ = estimate(s, p1, p2, sigma=0.5)
        Es.append(E), covs.append(cov_E), p1s.append(p1), p2s.append(p2)
    E, cov_E, p1, p2 = torch.cat(Es), torch.cat(covs), torch.stack(p1s), torch.stack(p2s)
    pose = motion_with_covariance(E, cov_E, p1, p2, s.K1, s.K2)
    R, t = relative_pose(E, p1, p2, s.K1, s.K2)  # renormalises E to ||E|| = √2: rounding apart
    torch.testing.assert_close(pose.R, R, atol=1e-13, rtol=0)
    torch.testing.assert_close(pose.t, t, atol=1e-13, rtol=0)
    for b in range(2):
        J = torch.func.jacrev(lambda e: torch.cat([x.flatten() for x in relative_pose(e, p1[b : b + 1], p2[b : b + 1], s.K1, s.K2)]))(E[b : b + 1])
        J = J.reshape(12, 9)
        C = J @ cov_E[b] @ J.T
        torch.testing.assert_close(pose.cov_R[b], C[:9, :9], atol=1e-12, rtol=1e-9)
        torch.testing.assert_close(pose.cov_t[b], C[9:, 9:], atol=1e-12, rtol=1e-9)
        torch.testing.assert_close(pose.cov_Rt[b], C[:9, 9:], atol=1e-12, rtol=1e-9)


def monte_carlo_pose(s, sigma, n, seed):
    gen = torch.Generator().manual_seed(seed)
    p1 = add_noise(s.points1, sigma, n_samples=n, generator=gen)
    p2 = add_noise(s.points2, sigma, n_samples=n, generator=gen)
    F = fundamental_8point(p1, p2)
    return relative_pose(s.K2.T @ F @ s.K1, p1, p2, s.K1, s.K2)


@pytest.mark.parametrize("sigma", [0.1, 0.5, 1.0])
def test_pose_covariance_monte_carlo(sigma):
    s = scene(3)
    _, _, pose = estimate(s, s.points1, s.points2, sigma=sigma)
    Rs, ts = monte_carlo_pose(s, sigma, 400, seed=int(10 * sigma))
    # t on the unit sphere: rank-2 covariance, 2 dof
    frac_t = coverage(ts, ts.mean(0), pose.cov_t[0], 0.75)
    ratio_t = float(pose.cov_t[0].trace() / torch.cov(ts.T).trace())
    # R as a rotation vector about the estimate: R = exp([ω]ₓ) R̂
    omega = rotation_vector(Rs, pose.R[0])
    cov_w = rotation_vector_covariance(pose.R, pose.cov_R)[0]
    frac_R = coverage(omega, omega.mean(0), cov_w, 0.75)
    ratio_R = float(cov_w.trace() / torch.cov(omega.T).trace())
    assert 0.65 <= frac_t <= 0.85 and 1 / 1.5 <= ratio_t <= 1.5, (frac_t, ratio_t)
    assert 0.65 <= frac_R <= 0.85 and 1 / 1.5 <= ratio_R <= 1.5, (frac_R, ratio_R)


SIDEWAYS = torch.tensor([1.0, 0.0, 0.3], dtype=torch.float64)  # mostly sideways: R and t strongly correlated


def test_pose_covariance_is_the_covariance_of_omega_and_t():
    """pose_covariance equals Λ_E propagated by jacrev through the whole pipeline E -> (ω, t),
    ω = rotation_vector(R(E), R̂) (cheirality included), and its diagonal blocks are
    rotation_vector_covariance and cov_t; batch of two scenes."""
    gen = torch.Generator().manual_seed(5)
    poses, refs = [], []
    for seed, t in ((4, None), (3, SIDEWAYS)):
        s = scene(seed, t=t)
        p1, p2 = add_noise(s.points1, 0.5, generator=gen), add_noise(s.points2, 0.5, generator=gen)
        E, cov_E, pose = estimate(s, p1, p2, sigma=0.5)

        def omega_t(e, p1=p1, p2=p2, s=s, R_hat=pose.R[0]):
            R, t = relative_pose(e[None], p1[None], p2[None], s.K1, s.K2)
            return torch.cat([rotation_vector(R[0], R_hat), t[0]])

        poses.append(pose), refs.append(covariance_of(omega_t, E[0], cov_E[0])[1])
    pose = pose_module.RelativePose(*(torch.cat(x) for x in zip(*poses)))
    got = pose_covariance(pose)
    assert got.shape == (2, 6, 6)
    for b, ref in enumerate(refs):
        assert bool(torch.isfinite(ref).all())
        torch.testing.assert_close(got[b], ref, atol=1e-12 * float(ref.norm()), rtol=0)
    torch.testing.assert_close(got[:, :3, :3], rotation_vector_covariance(pose.R, pose.cov_R), atol=1e-15, rtol=1e-12)
    torch.testing.assert_close(got[:, 3:, 3:], pose.cov_t, atol=1e-15, rtol=1e-12)
    assert int(torch.linalg.matrix_rank(got, rtol=1e-9).min()) == 5 == int(torch.linalg.matrix_rank(got, rtol=1e-9).max())


@pytest.mark.parametrize("sigma", [0.5, 1.0])
def test_joint_pose_covariance_monte_carlo(sigma):
    """(ω, t) jointly (5 dof) for sideways motion: 75 % ellipse coverage, trace ratio, and the
    Monte-Carlo correlations of ω with t, which are large here, match pose_covariance's (a zero
    cross block would miss them by ~0.5)."""
    s = scene(3, t=SIDEWAYS)
    _, _, pose = estimate(s, s.points1, s.points2, sigma=sigma)
    Rs, ts = monte_carlo_pose(s, sigma, 400, seed=int(10 * sigma))
    x = torch.cat([rotation_vector(Rs, pose.R[0]), ts], -1)
    cov = pose_covariance(pose)[0]
    frac = coverage(x, x.mean(0), cov, 0.75, rank=5)
    ratio = float(cov.trace() / torch.cov(x.T).trace())
    std = cov.diagonal().sqrt()
    corr = (cov / std[:, None] / std[None])[:3, 3:]
    corr_mc = torch.corrcoef(x.T)[:3, 3:]
    assert 0.65 <= frac <= 0.85 and 1 / 1.5 <= ratio <= 1.5, (frac, ratio)
    assert float(corr.abs().max()) > 0.3, corr  # the cross block matters in this scene
    assert float((corr - corr_mc).abs().max()) < 0.15, (corr, corr_mc)


def test_pose_covariance_bad_input():
    s = scene(0)
    _, _, pose = estimate(s, s.points1, s.points2)
    with pytest.raises(ValueError, match="argument 'pose.cov_Rt' must have shape"):
        pose_covariance(pose._replace(cov_Rt=pose.cov_Rt.mT))
    with pytest.raises(ValueError, match="argument 'pose.cov_R' must have shape"):
        pose_covariance(pose._replace(cov_R=pose.cov_R[0]))
    with pytest.raises(ValueError, match="argument 'pose.cov_t' must have shape"):
        pose_covariance(pose._replace(cov_t=pose.cov_t.expand(2, 3, 3)))
    with pytest.raises(ValueError, match="argument 'pose.R' must have shape"):
        pose_covariance(pose._replace(R=pose.R[0]))
    with pytest.raises(TypeError, match="argument 'pose' must be a RelativePose"):
        pose_covariance(tuple(pose))


def test_rotation_vector_round_trip_and_covariance(gen):
    """rotation_vector inverts exp([ω]ₓ) R_ref up to angles near π, and rotation_vector_covariance
    is the covariance of ω for small random perturbations of vec(R) (first order)."""
    from torch_svdjac.geometry.scenes import skew

    R_ref = torch.linalg.matrix_exp(skew(torch.randn(3, generator=gen, dtype=torch.float64)))
    for angle in (0.0, 1e-9, 0.3, 2.0, 3.0):
        axis = torch.randn(3, generator=gen, dtype=torch.float64)
        w = angle * axis / axis.norm()
        torch.testing.assert_close(rotation_vector(torch.linalg.matrix_exp(skew(w)) @ R_ref, R_ref), w, atol=1e-9, rtol=0)
    # Monte-Carlo: δω = ε J with ε ~ N(0, I) in a random 3-dim tangent basis, vec(δR) = vec([δω]ₓ R)
    A = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    cov_w = 1e-8 * A @ A.T
    L = torch.stack([(skew(e) @ R_ref).flatten() for e in torch.eye(3, dtype=torch.float64)], -1)  # (9, 3)
    got = rotation_vector_covariance(R_ref[None], (L @ cov_w @ L.T)[None])[0]
    torch.testing.assert_close(got, cov_w, atol=1e-20, rtol=1e-10)
    with pytest.raises(ValueError, match="'R' and 'cov_R'"):
        rotation_vector_covariance(R_ref, torch.eye(9))
    with pytest.raises(ValueError, match="'R' and 'R_ref'"):
        rotation_vector(R_ref, torch.eye(2))


@pytest.mark.parametrize("gap", [1e-3, 1e-6, 1e-9, 0.0])
def test_rotation_vector_near_pi(gap):
    """Angles up to π: the acos form gave |ω| = 0.149 at π - 1e-9 and 0 at π (a rotation by π
    returned about zero), 5.6e-4 off at π - 1e-6. Also under vmap and against kornia's convention
    at π exactly (the sign of ω is free there)."""
    from torch_svdjac.geometry.scenes import skew

    I = torch.eye(3, dtype=torch.float64)
    w = (torch.pi - gap) * torch.tensor([1.0, 2.0, 2.0], dtype=torch.float64) / 3
    R = torch.linalg.matrix_exp(skew(w))
    got = rotation_vector(R, I)
    if gap == 0.0:
        got = got * torch.sign(got[0])  # ±ω: the same rotation
    torch.testing.assert_close(got, w, atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.func.vmap(lambda r: rotation_vector(r, I))(R[None]), rotation_vector(R, I)[None])
    half_turn = rotation_vector(torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)), I)
    torch.testing.assert_close(half_turn.abs(), torch.tensor([torch.pi, 0.0, 0.0], dtype=torch.float64))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rotation_vector_accurate_at_every_angle(dtype):
    """Between π/2 and π the axis comes from the symmetric part: v / |v| amplified rounding by
    1 / sin θ (float32: 2.6e-5 rad at π - 1.1e-3 with a switch at sin θ = 1e-3)."""
    from torch_svdjac.geometry.scenes import skew

    axis = torch.tensor([1.0, 2.0, 2.0], dtype=torch.float64) / 3
    worst = 0.0
    for angle in (0.0, 1e-6, 0.5, 1.5, torch.pi / 2 + 1e-3, 2.5, torch.pi - 1.1e-3, torch.pi - 1e-6):
        R = torch.linalg.matrix_exp(skew(angle * axis))
        w = rotation_vector(R.to(dtype), torch.eye(3, dtype=dtype)).double()
        worst = max(worst, float((w - angle * axis).norm()))
    assert worst < (1e-6 if dtype == torch.float32 else 1e-14), worst


def test_rotation_vector_gradients_finite_under_anomaly_mode():
    """At R = R_ref (e.g. a noise-free pose against the truth) acos's backward gave NaN, which the
    clamp hid unless anomaly detection was on; ∂ω/∂R there is the vee map."""
    I = torch.eye(3, dtype=torch.float64)
    R = I.clone().requires_grad_()
    with torch.autograd.detect_anomaly(check_nan=True):
        J = torch.autograd.functional.jacobian(lambda r: rotation_vector(r, I), R)
    vee = torch.zeros(3, 3, 3, dtype=torch.float64)
    vee[0, 2, 1], vee[0, 1, 2], vee[1, 0, 2], vee[1, 2, 0], vee[2, 1, 0], vee[2, 0, 1] = 0.5, -0.5, 0.5, -0.5, 0.5, -0.5
    torch.testing.assert_close(J, vee)


def test_points_dtype_is_checked():
    """float32 or integer points with a float64 E raised torch's 'expected scalar type' deep inside."""
    s = scene(0)
    E = (s.K2.T @ s.F @ s.K1)[None]
    p1, p2 = s.points1[None], s.points2[None]
    C = torch.zeros(1, 9, 9, dtype=torch.float64)
    with pytest.raises(TypeError, match=r"relative_pose\(\): argument 'points1' must have the dtype of 'E'"):
        relative_pose(E, p1.float(), p2.float(), s.K1, s.K2)
    with pytest.raises(TypeError, match="argument 'points2' must be a float32 or float64 tensor, got torch.int64"):
        motion_with_covariance(E, C, p1, p2.long(), s.K1, s.K2)
    with pytest.raises(TypeError, match="argument 'points1' must be a float32 or float64 tensor, got list"):
        relative_pose(E, [[0.0, 0.0]], p2, s.K1, s.K2)


def test_bad_input():
    s = scene(0)
    E = torch.eye(3, dtype=torch.float64)[None]
    C = torch.zeros(1, 9, 9, dtype=torch.float64)
    p = s.points1[None]
    with pytest.raises(ValueError, match="'E' must have shape"):
        motion_with_covariance(E[0], C, p, p, s.K1, s.K2)
    with pytest.raises(ValueError, match="'cov_E'"):
        motion_with_covariance(E, C[:, :8], p, p, s.K1, s.K2)
    bad = p.clone()
    bad[0, 2, 1] = float("inf")
    with pytest.raises(ValueError, match="'points2' has non-finite values at batch index 0"):
        motion_with_covariance(E, C, p, bad, s.K1, s.K2)
    rank1 = torch.outer(torch.tensor([1.0, 2, 3]), torch.tensor([0.5, -1, 2])).double()[None]
    with pytest.raises(ValueError, match="'E' has rank below 2 at batch index 0"):
        relative_pose(rank1, p, p, s.K1, s.K2)
    with pytest.raises(ValueError, match="'points1' and 'points2'"):
        relative_pose(E, p, p[:, :5], s.K1, s.K2)
    with pytest.raises(ValueError, match="'K2'"):
        essential_from_fundamental_with_covariance(E, C, s.K1, torch.eye(4))
    with pytest.raises(ValueError, match="'cov_F' has non-finite"):
        essential_from_fundamental_with_covariance(E, C * float("nan"), s.K1, s.K2)
    with pytest.raises(ValueError, match="'F' has rank below 2 at batch index 0"):  # it had given a rank-1 E
        essential_from_fundamental_with_covariance(rank1, C, s.K1, s.K2)


def test_intrinsics_are_checked():
    """A NaN in K used to give a wrong pose silently (cheirality counted no point for any
    candidate and took the first); a singular K NaN E and cov_E."""
    s = scene(0)
    p1, p2 = s.points1[None], s.points2[None]
    E = (s.K2.T @ fundamental_8point(p1, p2) @ s.K1)
    C = torch.zeros(1, 9, 9, dtype=torch.float64)
    nan = s.K1.clone()
    nan[0, 0] = float("nan")
    singular = s.K1.clone()
    singular[2] = 0
    for call in (lambda K: relative_pose(E, p1, p2, K, s.K2), lambda K: motion_with_covariance(E, C, p1, p2, K, s.K2),
                 lambda K: essential_from_fundamental_with_covariance(E, C, K, s.K2)):
        with pytest.raises(ValueError, match="'K1' has non-finite values"):
            call(nan)
        with pytest.raises(ValueError, match="'K1' is singular at batch index 0"):
            call(singular)
        with pytest.raises(TypeError, match="'K1' must have dtype torch.float64, got torch.float32"):
            call(s.K1.float())
        with pytest.raises(ValueError, match=r"'K1' must have shape \(3, 3\), \(1, 3, 3\) or \(B, 3, 3\) with B = 1"):
            call(s.K1.expand(2, 3, 3))


@pytest.mark.parametrize("scale", [1e-12, 1e12])
def test_pose_at_any_scale_of_E_in_float32(scale):
    """The candidates do not depend on E's scale; their squares used to overflow or underflow in
    float32 (R off by 0.99 at 1e12, not a rotation at 1e-12). cov_E scales with E², and the
    pose's covariances come out the same."""
    s = scene(0)
    p1, p2 = s.points1[None].float(), s.points2[None].float()
    F, cov_F = fundamental_with_covariance(p1, p2, sigma=0.5)
    E, cov_E = essential_from_fundamental_with_covariance(F, cov_F, s.K1.float(), s.K2.float())
    K1, K2 = s.K1.float(), s.K2.float()
    ref = motion_with_covariance(E, cov_E, p1, p2, K1, K2)
    pose = motion_with_covariance(scale * E, scale**2 * cov_E, p1, p2, K1, K2)
    torch.testing.assert_close(pose.R[0], s.R.float(), atol=1e-5, rtol=0)
    for a, b in zip(pose, ref):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * float(b.abs().max()))
    R, t = relative_pose(1e20 * E, p1, p2, K1, K2)
    torch.testing.assert_close(R[0], s.R.float(), atol=1e-5, rtol=0)


def test_empty_batch():
    """B = 0 gives empty results (torch.func.vmap cannot map over it: this used to raise IndexError)."""
    s = scene(0)
    E, C, p = torch.zeros(0, 3, 3, dtype=torch.float64), torch.zeros(0, 9, 9, dtype=torch.float64), torch.zeros(0, 5, 2, dtype=torch.float64)
    R, t = relative_pose(E, p, p, s.K1, s.K2)
    assert R.shape == (0, 3, 3) and t.shape == (0, 3)
    pose = motion_with_covariance(E, C, p, p, s.K1, s.K2)
    assert [tuple(x.shape) for x in pose] == [(0, 3, 3), (0, 3), (0, 9, 9), (0, 3, 3), (0, 9, 3)]


def test_intrinsics_batch_of_one_broadcasts():
    """K (1, 3, 3) with B > 1 problems, as expand allowed before the checks."""
    s = scene(0)
    p1, p2 = s.points1[None].expand(2, -1, -1), s.points2[None].expand(2, -1, -1)
    E = (s.K2.T @ fundamental_8point(p1, p2) @ s.K1)
    R, t = relative_pose(E, p1, p2, s.K1[None], s.K2[None])
    torch.testing.assert_close(R, s.R.expand(2, 3, 3), atol=1e-8, rtol=0)


def test_essential_covariance_is_exactly_j_cov_jt():
    """cov_E against J Λ_F Jᵀ with J of an independent E(F) = √2 unit(K2ᵀ F K1) (sign of the
    largest entry) by torch.autograd.functional.jacobian: the Monte-Carlo bands let a 15 % error
    through."""
    s = scene(3)
    p1 = add_noise(s.points1, 0.5, generator=torch.Generator().manual_seed(1))
    F, cov_F = fundamental_with_covariance(p1[None], s.points2[None], sigma=0.5)

    def E_of(f):
        M = s.K2.T @ f.reshape(3, 3) @ s.K1
        flat = M.flatten()
        return (2.0**0.5) * flat / flat.norm() * torch.sign(flat[flat.abs().argmax()])

    E, cov_E = essential_from_fundamental_with_covariance(F, cov_F, s.K1, s.K2)
    J = torch.autograd.functional.jacobian(E_of, F[0].flatten())
    torch.testing.assert_close(E[0].flatten(), E_of(F[0].flatten()), rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(cov_E[0], J @ cov_F[0] @ J.T, rtol=1e-9, atol=1e-15)


def test_zero_weights_do_not_vote_in_cheirality():
    """Weight-0 correspondences (padding, a mask) dropped out of F but still voted in the
    cheirality choice: 30 masked points of the scene mirrored through −t flipped t of the pose
    head. Now each votes with w², as it counts in F; all-zero weights are refused."""
    from torch_svdjac.geometry import RelativePoseCovarianceHead

    g = torch.Generator().manual_seed(0)
    s = make_scene(n_points=16, generator=g)
    mirror = make_scene(n_points=30, R=s.R, t=-s.t, generator=g)  # the same E up to sign
    p1, p2 = torch.cat([s.points1, mirror.points1])[None], torch.cat([s.points2, mirror.points2])[None]
    w = torch.cat([torch.ones(16), torch.zeros(30)]).double()[None]
    F, cov_F = fundamental_with_covariance(p1, p2, weights=w, sigma=0.5)
    E, cov_E = essential_from_fundamental_with_covariance(F, cov_F, s.K1, s.K2)
    unweighted_R, unweighted_t = relative_pose(E, p1, p2, s.K1, s.K2)
    assert float((unweighted_t[0] + s.t).abs().max()) < 1e-6  # the 30 mirrored points outvote the 16
    for R, t in (relative_pose(E, p1, p2, s.K1, s.K2, weights=w),
                 motion_with_covariance(E, cov_E, p1, p2, s.K1, s.K2, weights=w)[:2],
                 RelativePoseCovarianceHead(s.K1, s.K2, 0.5)(p1, p2, w)[:2]):
        torch.testing.assert_close(R[0], s.R, atol=1e-9, rtol=0)
        torch.testing.assert_close(t[0], s.t, atol=1e-9, rtol=0)
    with pytest.raises(ValueError, match="argument 'weights' is zero for every correspondence at batch index 0"):
        relative_pose(E, p1, p2, s.K1, s.K2, weights=torch.zeros_like(w))
    with pytest.raises(ValueError, match="argument 'weights' must have shape"):
        motion_with_covariance(E, cov_E, p1, p2, s.K1, s.K2, weights=w[:, :5])
    with pytest.raises(TypeError, match="argument 'weights' must be a tensor of dtype torch.float64"):
        relative_pose(E, p1, p2, s.K1, s.K2, weights=w.float())


def test_essential_without_a_null_direction_and_non_tensors_are_refused():
    """E = I (s_2 = s_3: no null direction, so no translation) gave t = [0, 0, -1] with a small
    cov_t, as if it were known; E with s_3 just below s_2 keeps its honest, huge cov_t. A list E
    was refused for its 'shape ()', and rotation_vector of a list raised AttributeError."""
    s = scene(0)
    p = s.points1[None]
    C = torch.zeros(1, 9, 9, dtype=torch.float64)
    for E in (torch.eye(3, dtype=torch.float64)[None], torch.diag(torch.tensor([2.0, 1.0, 1.0], dtype=torch.float64))[None]):
        with pytest.raises(ValueError, match="argument 'E' has equal second and third singular values at batch index 0"):
            motion_with_covariance(E, C + torch.eye(9, dtype=torch.float64), p, s.points2[None], s.K1, s.K2)
        with pytest.raises(ValueError, match="argument 'E' has equal second and third singular values"):
            relative_pose(E, p, s.points2[None], s.K1, s.K2)
    near = torch.diag(torch.tensor([1.0, 1.0, 1.0 - 1e-9], dtype=torch.float64))[None]
    pose = motion_with_covariance(near, torch.eye(9, dtype=torch.float64)[None], p, s.points2[None], s.K1, s.K2)
    assert float(pose.cov_t.diagonal(dim1=-2, dim2=-1).max()) > 1e12  # t is all but unknown, and says so
    with pytest.raises(TypeError, match=r"motion_with_covariance\(\): argument 'E' must be a float32 or float64 tensor, got list"):
        motion_with_covariance(near.tolist(), C, p, p, s.K1, s.K2)
    with pytest.raises(TypeError, match=r"essential_from_fundamental_with_covariance\(\): argument 'cov_F' must be a float32 or float64 tensor, got list"):
        essential_from_fundamental_with_covariance(near, C.tolist(), s.K1, s.K2)
    with pytest.raises(TypeError, match=r"rotation_vector\(\): argument 'R' must be a float32 or float64 tensor, got list"):
        rotation_vector(torch.eye(3).tolist(), torch.eye(3))
    with pytest.raises(TypeError, match=r"rotation_vector_covariance\(\): argument 'cov_R' must be a float32 or float64 tensor, got list"):
        rotation_vector_covariance(torch.eye(3)[None], torch.eye(9)[None].tolist())
