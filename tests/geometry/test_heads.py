"""Covariance heads: outputs differentiable to points and weights (gradcheck, also at exact
essential matrices), and torch.linalg.svd's NaN in the same pipeline."""
import pytest
import torch

from torch_svdjac.geometry import (
    EpipoleCovarianceHead,
    FundamentalCovarianceHead,
    RelativePoseCovarianceHead,
    add_noise,
    fundamental_with_covariance,
    make_scene,
)


@pytest.fixture
def data():
    s = make_scene(n_points=10, generator=torch.Generator().manual_seed(2))
    noisy1 = add_noise(s.points1, 0.5, generator=torch.Generator().manual_seed(3))
    w = torch.rand(1, 10, generator=torch.Generator().manual_seed(4), dtype=torch.float64) + 0.5
    return s, noisy1, w


def gradcheck(head, p1, p2, w, outputs=slice(None), atol=1e-8, rtol=1e-6):
    # eps = 1e-4: pixel epipoles (5000-10000 px in this scene) amplify rounding in a smaller step beyond atol
    fn = lambda a, b, c: tuple(head(a, b, c))[outputs]  # noqa: E731
    return torch.autograd.gradcheck(fn, (p1, p2, w), eps=1e-4, atol=atol, rtol=rtol)


def inputs(s, noisy1, w, exact):
    p1 = (s.points1 if exact else noisy1)[None].clone().requires_grad_()
    return p1, s.points2[None].clone().requires_grad_(), w.clone().requires_grad_()


def test_heads_gradcheck_noisy(data):
    """Every output, covariances included, to the points and the weights."""
    s, noisy1, w = data
    args = inputs(s, noisy1, w, exact=False)
    assert gradcheck(FundamentalCovarianceHead(0.5), *args)
    assert gradcheck(RelativePoseCovarianceHead(s.K1, s.K2, 0.5), *args)
    # epipoles of ~10000 px here: differences of such values carry rounding of ~1e-4
    assert gradcheck(EpipoleCovarianceHead(0.5), *args, atol=1e-5, rtol=1e-3)


def test_heads_gradcheck_at_exact_essential(data):
    """Noise-free points make E = K2ᵀ F K1 exactly essential (s_1 = s_2) and the design matrix
    exactly singular (s_9 = 0): every output passes gradcheck, cov_R and cov_t included —
    second derivatives through the repeated pair, exact because the pose is computed from the
    null vectors and the closed-form orthogonal factor (pose._candidates), never from the
    pair's individual singular vectors; and through s_9 = 0, exact because the derivatives of
    F's null vector come from the Gram matrix (epipolar._null_vector). The tolerances
    (atol 1e-8, rtol 1e-6) fail the pose head when they came from the tall design matrix's SVD."""
    s, noisy1, w = data
    args = inputs(s, noisy1, w, exact=True)
    assert gradcheck(FundamentalCovarianceHead(0.5), *args)
    # exact data: the epipoles do not depend on the weights, and the differences of ~5000 px
    # values are rounding noise of ~1e-5: a relative 2e-7 tolerance
    assert gradcheck(EpipoleCovarianceHead(0.5), *args, atol=1e-4, rtol=1e-3)
    assert gradcheck(RelativePoseCovarianceHead(s.K1, s.K2, 0.5), *args)


def test_nll_training_step_is_finite(data):
    """A Gaussian NLL on the translation, through the pose head, at exact data."""
    s, _, w = data
    head = RelativePoseCovarianceHead(s.K1, s.K2, 0.5)
    w = w.clone().requires_grad_()
    pose = head(s.points1[None], s.points2[None], w)
    cov = pose.cov_t[0] + 1e-6 * torch.eye(3, dtype=torch.float64)
    r = (pose.t[0] - s.t)[:, None]
    nll = 0.5 * (r.T @ torch.linalg.solve(cov, r)).squeeze() + 0.5 * torch.logdet(cov)
    nll.backward()
    assert bool(torch.isfinite(w.grad).all()) and float(w.grad.abs().sum()) > 0


@pytest.mark.parametrize("exact", [True, False])
def test_heads_in_float32_match_float64(data, exact):
    """The whole pipeline in float32 (module.float(), float32 points and weights): every output
    close to float64's (measured: 1.2e-3 relative at worst, the epipole covariances on the LAPACK path). The input
    checks (degeneracy, rank, singular K) accept such data."""
    s, noisy1, w = data
    p1 = (s.points1 if exact else noisy1)[None]
    for head in (FundamentalCovarianceHead(0.5), EpipoleCovarianceHead(0.5), RelativePoseCovarianceHead(s.K1, s.K2, 0.5)):
        ref = tuple(head(p1, s.points2[None], w))
        got = tuple(head.float()(p1.float(), s.points2[None].float(), w.float()))
        for a, b in zip(got, ref):
            assert a.dtype == torch.float32
            assert float((a.double() - b).abs().max()) <= 5e-3 * float(b.abs().max()), type(head).__name__


@pytest.mark.parametrize("make_head", [lambda s: FundamentalCovarianceHead(0.5), lambda s: EpipoleCovarianceHead(0.5),
                                       lambda s: RelativePoseCovarianceHead(s.K1, s.K2, 0.5)], ids=["F", "epipoles", "pose"])
def test_heads_inside_torch_compile(data, make_head):
    """A model that holds a head compiles (the covariances run eagerly inside it: Dynamo failed
    with an internal error on their vmap(jacrev(.)) through the SVD), with eager's values and
    gradients."""
    s, noisy1, w = data
    head = make_head(s)
    model = lambda a, b, c: [x.square().sum() for x in head(a * 1.0, b, c)]  # noqa: E731
    compiled = torch.compile(model, backend="aot_eager")
    p1, p2, wt = inputs(s, noisy1, w, exact=False)
    ref = model(p1, p2, wt)
    out = compiled(p1, p2, wt)
    for r, o in zip(ref, out):
        torch.testing.assert_close(o, r, rtol=1e-12, atol=0)
    g_ref = torch.autograd.grad(sum(ref), (p1, wt))
    g_out = torch.autograd.grad(sum(out), (p1, wt))
    for r, o in zip(g_ref, g_out):
        torch.testing.assert_close(o, r, rtol=1e-10, atol=1e-12)


def test_covariance_functions_compiled_directly(data):
    """torch.compile of a covariance function itself (not of a caller) unwrapped its
    torch.compiler.disable and traced it: Dynamo's internal "vmap over ApplyTemplate" error."""
    import torch_svdjac.geometry as G

    s, noisy1, _ = data
    p1, p2 = noisy1[None], s.points2[None]
    F, cov_F = torch.compile(G.fundamental_with_covariance, backend="eager")(p1, p2, sigma=0.5)
    F0, cov_F0 = G.fundamental_with_covariance(p1, p2, sigma=0.5)
    assert torch.equal(F, F0) and torch.equal(cov_F, cov_F0)
    ep = torch.compile(G.epipoles_with_covariance, backend="aot_eager")(F0, cov_F0)
    for a, b in zip(ep, G.epipoles_with_covariance(F0, cov_F0)):
        assert torch.equal(a, b)


def test_head_constructors_check_their_arguments():
    """K1/K2 were taken unchecked (None: AttributeError on .clone; a 4x4 K failed only in
    forward), and EpipoleCovarianceHead's sigma error named FundamentalCovarianceHead."""
    K = make_scene(n_points=10).K1
    with pytest.raises(TypeError, match=r"RelativePoseCovarianceHead\(\): argument 'K1' must be a float32 or float64 tensor, got NoneType"):
        RelativePoseCovarianceHead(None, K)
    with pytest.raises(ValueError, match=r"argument 'K2' must have shape \(3, 3\) or \(B, 3, 3\), got \(4, 4\)"):
        RelativePoseCovarianceHead(K, torch.eye(4, dtype=K.dtype))
    with pytest.raises(ValueError, match="argument 'K1' is singular"):
        RelativePoseCovarianceHead(torch.zeros(3, 3, dtype=K.dtype).index_fill_(0, torch.tensor([0]), 1.0), K)
    with pytest.raises(ValueError, match="argument 'K2' has non-finite values"):
        RelativePoseCovarianceHead(K, K * float("nan"))
    with pytest.raises(ValueError, match=r"EpipoleCovarianceHead\(\): argument 'sigma' must be finite and >= 0, got -1.0"):
        EpipoleCovarianceHead(-1.0)
    for make in (FundamentalCovarianceHead, EpipoleCovarianceHead, lambda sigma: RelativePoseCovarianceHead(K, K, sigma)):
        with pytest.raises(TypeError, match=r"argument 'sigma' must be a number \(a fixed noise level\), got a tensor that requires grad"):
            make(torch.tensor(0.5, requires_grad=True))  # float() had detached it with a warning only
    with pytest.raises(ValueError, match=r"RelativePoseCovarianceHead\(\): argument 'sigma'"):
        RelativePoseCovarianceHead(K, K, sigma=float("inf"))


def test_tiny_weights_and_intrinsics_requiring_grad():
    """All weights ~1e-22 in float32 (sigmoid(-50)) gave a NaN gradient in the weights through
    the Hartley normalisation's w²/Σw², whose Σw² underflowed in backward (F itself was fine);
    a head built from K that requires grad kept a graph in its buffers, which deepcopy refused,
    and then detached it silently (a learned K got no gradients): it is refused now."""
    import copy

    from torch_svdjac.geometry import fundamental_8point, make_scene

    s = make_scene(n_points=12, generator=torch.Generator().manual_seed(3), dtype=torch.float32)
    w = torch.full((1, 12), 1e-22).requires_grad_()
    F = fundamental_8point(s.points1[None], s.points2[None], w)
    torch.testing.assert_close(F, fundamental_8point(s.points1[None], s.points2[None]), atol=1e-5, rtol=0)
    (g,) = torch.autograd.grad((F * torch.arange(9.0).reshape(3, 3)).sum(), w)
    assert bool(torch.isfinite(g).all())
    K = s.K1.clone().requires_grad_()
    with pytest.raises(TypeError, match="argument 'K1' requires grad, but the head keeps its intrinsics fixed"):
        RelativePoseCovarianceHead(K, s.K2, 0.5)
    with pytest.raises(TypeError, match="argument 'K2' requires grad"):
        RelativePoseCovarianceHead(s.K1, torch.nn.Parameter(s.K2.clone()), 0.5)
    head = RelativePoseCovarianceHead(K.detach(), K.detach(), 0.5)
    copy.deepcopy(head)
    assert "sigma=0.5" in repr(head) and "sigma=0.25" in repr(EpipoleCovarianceHead(0.25))
    # a float32 head fed float64 points: the message named an internal function
    with pytest.raises(TypeError, match="RelativePoseCovarianceHead\\(\\): argument 'points1' has dtype torch.float64 but the head's K1"):
        head(s.points1[None].double(), s.points2[None].double())


def test_sigma_assignment_reaches_every_head_and_is_checked(data):
    """head.sigma = x changed FundamentalCovarianceHead's covariance but was ignored by the
    epipole and pose heads (their sigma lives in the inner head), and a bad value was only found
    at forward."""
    s, noisy1, w = data
    p1, p2 = noisy1[None], s.points2[None]
    covariance = {FundamentalCovarianceHead: lambda out: out[1], EpipoleCovarianceHead: lambda out: out.cov_e1,
                  RelativePoseCovarianceHead: lambda out: out.cov_t}
    for head in (FundamentalCovarianceHead(0.5), EpipoleCovarianceHead(0.5), RelativePoseCovarianceHead(s.K1, s.K2, 0.5)):
        before = covariance[type(head)](head(p1, p2, w))
        head.sigma = 1.5
        assert head.sigma == 1.5 and "sigma=1.5" in repr(head)
        torch.testing.assert_close(covariance[type(head)](head(p1, p2, w)), 9 * before, rtol=1e-12, atol=0)
        with pytest.raises(ValueError, match=rf"{type(head).__name__}\(\): argument 'sigma' must be finite and >= 0, got -1.0"):
            head.sigma = -1.0
        with pytest.raises(TypeError, match="argument 'sigma' must be a number"):
            head.sigma = torch.tensor(0.5, requires_grad=True)
        assert head.sigma == 1.5


def test_pose_head_names_itself_for_a_batch_of_intrinsics(data):
    """A head with (B, 3, 3) intrinsics called with another batch size: the message named
    essential_from_fundamental_with_covariance() and an argument the user never passed."""
    s, noisy1, w = data
    head = RelativePoseCovarianceHead(s.K1.expand(3, 3, 3), s.K2, 0.5)
    with pytest.raises(ValueError, match=r"RelativePoseCovarianceHead\(\): argument 'points1' has batch size 1, but the head's K1"):
        head(noisy1[None], s.points2[None])
    pose = head(noisy1[None].expand(3, -1, -1), s.points2[None].expand(3, -1, -1))
    torch.testing.assert_close(pose.cov_t[1], RelativePoseCovarianceHead(s.K1, s.K2, 0.5)(noisy1[None], s.points2[None]).cov_t[0])


def test_huge_sigma_is_refused_not_overflowed(data):
    """sigma ~1e200 raised a raw OverflowError (Python's sigma**2), and a float32 sigma = 1e30
    gave an infinite covariance silently."""
    s, noisy1, w = data
    for sigma, dtype in ((1e200, torch.float64), (torch.tensor(1e200, dtype=torch.float64), torch.float64), (1e30, torch.float32)):
        for refine in (False, True):
            with pytest.raises(ValueError, match=r"fundamental_with_covariance\(\): argument 'sigma' \(1e\+(200|30)\) is too large"):
                fundamental_with_covariance(noisy1[None].to(dtype), s.points2[None].to(dtype), sigma=sigma, refine=refine)
    with pytest.raises(ValueError, match="argument 'sigma' .* is too large"):
        FundamentalCovarianceHead(1e200)(noisy1[None], s.points2[None])
    _, cov = fundamental_with_covariance(noisy1[None], s.points2[None], sigma=1e150)  # large but representable
    assert bool(torch.isfinite(cov).all())
