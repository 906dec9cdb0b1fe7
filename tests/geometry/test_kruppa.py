"""Simplified Kruppa equations and self-calibration (paper §3.1)."""
import pytest
import torch

from torch_svdjac.geometry import add_noise, fundamental_with_covariance, kruppa_residuals, make_scene, self_calibrate


def scenes(seed, n=3, n_points=40):
    return [make_scene(n_points=n_points, generator=torch.Generator().manual_seed(100 * seed + i)) for i in range(n)]


def noisy_problem(seed, sigma, gen, n=3, n_points=60):
    """The 8-point Fs ``(n, 3, 3)`` and covariances ``(n, 9, 9)`` of ``scenes(seed, n)`` at noise sigma."""
    Fs, covs = [], []
    for s in scenes(seed, n, n_points=n_points):
        F, C = fundamental_with_covariance(add_noise(s.points1, sigma, generator=gen)[None],
                                           add_noise(s.points2, sigma, generator=gen)[None], sigma=sigma)
        Fs.append(F[0])
        covs.append(C[0])
    return torch.stack(Fs), torch.stack(covs)


def params(K):
    return torch.stack([K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]], -1)


def test_true_intrinsics_zero_the_residuals():
    ss = scenes(0, 5)
    F = torch.stack([s.F for s in ss])
    exact = float(kruppa_residuals(F, ss[0].K1).abs().max())
    wrong = ss[0].K1.clone()
    wrong[0, 0] *= 1.2
    off = float(kruppa_residuals(F, wrong).abs().max())
    assert exact < 1e-14 and off > 1e6 * exact  # the ratios themselves are ~1e-4 here
    # invariant to the scale and sign of F
    torch.testing.assert_close(kruppa_residuals(-3.0 * F, ss[0].K1), kruppa_residuals(F, ss[0].K1), atol=1e-12, rtol=0)


def test_noise_free_recovery_batched():
    """Three displacements per problem, four problems in one call, recovered to 1e-6."""
    problems = [scenes(seed) for seed in range(4)]
    Fs = torch.stack([torch.stack([s.F for s in ss]) for ss in problems])
    K = self_calibrate(Fs, image_size=(640, 480))
    truth = params(problems[0][0].K1)
    assert float(((params(K) - truth).abs() / truth).max()) < 1e-6


def test_noisy_weighted_and_unweighted_in_one_call_each():
    sigma, trials = 1.0, 6
    gen = torch.Generator().manual_seed(5)
    problems = [noisy_problem(10 + trial, sigma, gen) for trial in range(trials)]
    Fs, covs = torch.stack([p[0] for p in problems]), torch.stack([p[1] for p in problems])
    truth = params(make_scene().K1)
    err_w = ((params(self_calibrate(Fs, covs, image_size=(640, 480))) - truth).abs() / truth)
    err_u = ((params(self_calibrate(Fs, image_size=(640, 480))) - truth).abs() / truth)
    assert err_w.shape == err_u.shape == (trials, 4)
    assert bool(torch.isfinite(err_w).all()) and bool(torch.isfinite(err_u).all())
    # both land near the truth at 1 px noise (focal lengths within 15 %)
    assert float(err_w[:, :2].median()) < 0.15 and float(err_u[:, :2].median()) < 0.15


def test_weights_follow_the_covariances():
    """Eq. 12's weighting does what it says: with one of three noisy Fs given a 1e8 times larger
    covariance, the weighted estimate is the one from the other two alone (two Fs determine K:
    their residuals vanish there), while the unweighted estimate from all three differs.
    (The tests above would pass with cov_Fs ignored.)"""
    Fs, covs = noisy_problem(10, 1.0, torch.Generator().manual_seed(5))
    Fs, covs = Fs[None], covs[None]
    down = covs.clone()
    down[:, 2] *= 1e8
    weighted = params(self_calibrate(Fs, down, image_size=(640, 480), iterations=100))
    two = params(self_calibrate(Fs[:, :2], covs[:, :2], image_size=(640, 480), iterations=100))
    unweighted = params(self_calibrate(Fs, image_size=(640, 480), iterations=100))
    torch.testing.assert_close(weighted, two, rtol=1e-6, atol=0)
    assert float(((unweighted - two).abs() / two).max()) > 0.01


def test_noise_free_recovery_general_intrinsics():
    """fx != fy and an off-centre principal point (make_scene with K), from the default start."""
    K = torch.tensor([[900.0, 0, 310], [0, 860, 250], [0, 0, 1]], dtype=torch.float64)
    gen = torch.Generator().manual_seed(7)
    Fs = torch.stack([make_scene(n_points=12, K=K, generator=gen).F for _ in range(3)])[None]
    got = self_calibrate(Fs, image_size=(640, 480))[0]
    assert float(((params(got) - params(K)).abs() / params(K)).max()) < 1e-6


@pytest.mark.filterwarnings("ignore:self_calibrate:RuntimeWarning")  # some are still moving after 100 iterations
def test_noisy_problems_stay_plausible():
    """15 points per displacement at σ = 4 px: without the box of plausible intrinsics some
    problems run off to |K| ~ 1e10 (the residuals flatten out as K grows); with it every
    estimate stays finite, inside the box, in both modes."""
    from torch_svdjac.experiments import selfcalib as sc

    gen = torch.Generator().manual_seed(5)
    F_t, C_t = [], []
    for R, t in sc._motions():
        ss = [make_scene(n_points=15, R=R, t=t, K=sc._intrinsics(), generator=gen) for _ in range(60)]
        F, C = fundamental_with_covariance(torch.stack([add_noise(s.points1, 4.0, generator=gen) for s in ss]),
                                           torch.stack([add_noise(s.points2, 4.0, generator=gen) for s in ss]), sigma=4.0)
        F_t.append(F)
        C_t.append(C)
    Fs, covs = torch.stack(F_t, 1), torch.stack(C_t, 1)
    for cov in (covs, None):
        p = params(self_calibrate(Fs, cov, image_size=(640, 480)))
        assert bool(torch.isfinite(p).all())
        assert bool(((p[:, :2] > 0.05 * 640) & (p[:, :2] < 20 * 640)).all())
        assert bool(((p[:, 2] > -640) & (p[:, 2] < 1280) & (p[:, 3] > -480) & (p[:, 3] < 960)).all())


def test_bad_input():
    F = torch.eye(3, dtype=torch.float64)[None]
    with pytest.raises(ValueError, match="'Fs' must have shape"):
        self_calibrate(F, image_size=(640, 480))
    with pytest.raises(ValueError, match="'cov_Fs'"):
        self_calibrate(F.expand(1, 3, 3)[None].expand(1, 3, 3, 3), torch.zeros(1, 3, 8, 8), image_size=(640, 480))
    with pytest.raises(ValueError, match="'F' must have shape"):
        kruppa_residuals(torch.eye(3), torch.eye(3))
    with pytest.raises(ValueError, match="'K'"):
        kruppa_residuals(F, torch.eye(4))
    rank1 = torch.outer(torch.tensor([1.0, 2, 3]), torch.tensor([0.5, -1, 2])).double()
    with pytest.raises(ValueError, match="'F' has rank below 2 at batch index 1"):  # it had given finite residuals
        kruppa_residuals(torch.stack([three_fs()[0], rank1]), make_scene().K1)
    with pytest.raises(ValueError, match=r"'Fs' has rank below 2 at batch index \(0, 1\)"):
        self_calibrate(torch.stack([three_fs()[0], rank1])[None], image_size=(640, 480))
    with pytest.raises(ValueError, match="argument 'K' must be finite and invertible"):
        make_scene(K=torch.zeros(3, 3))
    with pytest.raises(ValueError, match="argument 'K' must be finite and invertible"):
        make_scene(K=torch.full((3, 3), float("nan")))
    with pytest.raises(ValueError, match=r"argument 'K' must have shape \(3, 3\)"):
        make_scene(K=torch.eye(4))
    with pytest.raises(TypeError, match="argument 'K' must be a floating-point tensor, got list"):
        make_scene(K=[[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])


def three_fs(seed=0):
    return torch.stack([make_scene(n_points=12, generator=torch.Generator().manual_seed(10 * seed + i)).F for i in range(3)])


NAN33 = torch.full((3, 3), float("nan"), dtype=torch.float64)
K800 = make_scene().K1
BAD_KRUPPA = {  # name -> (F from the three F's, K, exception, message)
    "F zero": (lambda F: torch.stack([F[0], torch.zeros_like(F[0]), F[2]]), K800, ValueError,
               "argument 'F' is zero at batch index 1"),
    "F NaN": (lambda F: torch.stack([F[0], F[1], NAN33]), K800, ValueError,
              "argument 'F' has non-finite values at batch index 2"),
    "K NaN": (lambda F: F, NAN33, ValueError, "argument 'K' has non-finite values"),
    "K NaN batched": (lambda F: F, torch.stack([K800, NAN33, K800]), ValueError,
                      "argument 'K' has non-finite values at batch index 1"),
    "K zero": (lambda F: F, torch.zeros(3, 3, dtype=torch.float64), ValueError, "argument 'K' is zero"),
    "K singular": (lambda F: F, torch.diag(torch.tensor([800.0, 0.0, 1.0], dtype=torch.float64)), ValueError,
                   "argument 'K' is singular"),
    "K singular batched": (lambda F: F, torch.stack([K800, K800, torch.tensor([[800.0, 0, 320], [1600, 0, 640], [0, 0, 1]],
                                                                              dtype=torch.float64)]),
                           ValueError, "argument 'K' is singular at batch index 2"),
    "dtypes differ": (lambda F: F, K800.float(), TypeError, "arguments 'F' .* and 'K' .* must have the same dtype"),
    "F int": (lambda F: F.int(), K800.int(), TypeError, "argument 'F' must be a float32 or float64 tensor"),
    "K list": (lambda F: F, K800.tolist(), TypeError, "argument 'K' must be a float32 or float64 tensor, got list"),
}


@pytest.mark.parametrize("case", sorted(BAD_KRUPPA))
def test_kruppa_residuals_rejects_bad_f_and_k(case):
    make_F, K, error, message = BAD_KRUPPA[case]
    with pytest.raises(error, match=message):
        kruppa_residuals(make_F(three_fs()), K)


def test_kruppa_residuals_extreme_scales():
    """Invariant to the scales of F and K, also where |F|² underflows or K Kᵀ overflows."""
    F = three_fs(1)
    wrong = K800.clone()
    wrong[0, 0] *= 1.1
    ref = kruppa_residuals(F, wrong)
    assert float(ref.abs().max()) > 1e-6
    for f, k in ((1e-300, 1.0), (1e300, 1e250), (1.0, 1e-200)):
        got = kruppa_residuals(f * F, k * wrong)
        torch.testing.assert_close(got, ref, atol=1e-12, rtol=1e-9)


def _nan_cov():
    cov = torch.zeros(1, 3, 9, 9, dtype=torch.float64)
    cov[0, 1, 4, 4] = float("nan")
    return cov


BAD_SELFCAL = {  # name -> (keyword arguments over Fs = three F's, cov_Fs = None, image_size = (640, 480); exception; message)
    "cov_Fs NaN": (dict(cov_Fs=_nan_cov()), ValueError, r"argument 'cov_Fs' has non-finite values at batch index \(0, 1\)"),
    "cov_Fs float32": (dict(cov_Fs=torch.zeros(1, 3, 9, 9)), TypeError, "arguments 'Fs' .* and 'cov_Fs' .* must have the same dtype"),
    "Fs zero": (dict(Fs=lambda Fs: torch.cat([Fs[:, :2], torch.zeros(1, 1, 3, 3, dtype=torch.float64)], 1)), ValueError,
                r"argument 'Fs' is zero at batch index \(0, 2\)"),
    "Fs int": (dict(Fs=lambda Fs: Fs.int()), TypeError, "argument 'Fs' must be a float32 or float64 tensor"),
    # half precision passed the check and failed in torch's SVD ("not implemented for 'Half'")
    "Fs float16": (dict(Fs=lambda Fs: Fs.half()), TypeError, "argument 'Fs' must be a float32 or float64 tensor, got torch.float16"),
    "init bfloat16": (dict(init=K800.bfloat16()), TypeError, "argument 'init' must be a float32 or float64 tensor"),
    # K came out detached, silently
    "Fs requires grad": (dict(Fs=lambda Fs: Fs.clone().requires_grad_()), NotImplementedError, "self_calibrate\\(\\): gives no gradients"),
    "init NaN": (dict(init=NAN33), ValueError, "argument 'init' has non-finite values"),
    "init (4, 4)": (dict(init=torch.eye(4, dtype=torch.float64)), ValueError, r"argument 'init' must have shape \(3, 3\) or \(B, 3, 3\)"),
    "init wrong B": (dict(init=torch.eye(3, dtype=torch.float64).expand(2, 3, 3)), ValueError, r"argument 'init' must have shape"),
    "init negative f": (dict(init=K800 * torch.tensor([-1.0, 1, 1], dtype=torch.float64)), ValueError,
                        r"argument 'init' must have K\[..., 2, 2\] != 0 and focal lengths"),
    # a list had given AttributeError ('requires_grad'), a K with K[2, 2] = 0 was read as it stood
    "init list": (dict(init=K800.tolist()), TypeError, "argument 'init' must be a float32 or float64 tensor, got list"),
    "init singular": (dict(init=K800 * torch.tensor([1.0, 1, 0], dtype=torch.float64)), ValueError, "argument 'init' is singular"),
    # a negated covariance weighed its residuals by 1/√tiny; an asymmetric one was read as it stood
    "cov_Fs not PSD": (dict(cov_Fs=-torch.eye(9, dtype=torch.float64).expand(1, 3, 9, 9)), ValueError,
                       r"argument 'cov_Fs' is not positive semi-definite at batch index \(0, 0\)"),
    "cov_Fs asymmetric": (dict(cov_Fs=torch.eye(9, dtype=torch.float64).expand(1, 3, 9, 9) + torch.eye(9, dtype=torch.float64).roll(1, 1)),
                          ValueError, r"argument 'cov_Fs' is not symmetric at batch index \(0, 0\)"),
    "width zero": (dict(image_size=(0, 480)), ValueError, "argument 'image_size' must be two finite positive numbers"),
    "width negative": (dict(image_size=(-640, 480)), ValueError, "argument 'image_size' must be two finite positive numbers"),
    "height inf": (dict(image_size=(640, float("inf"))), ValueError, "argument 'image_size' must be two finite positive numbers"),
    "height NaN": (dict(image_size=(640, float("nan"))), ValueError, "argument 'image_size' must be two finite positive numbers"),
    "image_size scalar": (dict(image_size=640), TypeError, "argument 'image_size' must be a pair"),
    "iterations negative": (dict(iterations=-1), ValueError, "argument 'iterations' must be >= 0, got -1"),
    "iterations bool": (dict(iterations=True), TypeError, "argument 'iterations' must be an int, got bool"),
    "iterations float": (dict(iterations=2.0), TypeError, "argument 'iterations' must be an int, got float"),
}


@pytest.mark.parametrize("case", sorted(BAD_SELFCAL))
def test_self_calibrate_rejects_bad_input(case):
    kwargs, error, message = BAD_SELFCAL[case]
    kwargs = {"cov_Fs": None, "image_size": (640, 480), **kwargs}
    Fs = three_fs()[None]
    Fs = kwargs.pop("Fs", lambda F: F)(Fs)
    with pytest.raises(error, match=message):
        self_calibrate(Fs, kwargs.pop("cov_Fs"), **kwargs)


def test_self_calibrate_zero_iterations_float32_init():
    """Zero iterations: the start comes back; a float32 init is taken in Fs's dtype."""
    K0 = self_calibrate(three_fs()[None], image_size=(640, 480), init=K800.float(), iterations=0)
    assert K0.dtype == torch.float64 and float(K0[0, 0, 0]) == 800.0


def test_self_calibrate_refuses_a_non_finite_start():
    """F = diag(1, 1, 0) with K = I: ρ2 is 0/0, every step would be refused and the start returned."""
    from torch_svdjac.geometry.scenes import skew

    Fs = torch.stack([skew(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)), three_fs()[0]])[None]
    with pytest.raises(ValueError, match="the Kruppa residuals of problem 0 are not finite at the starting intrinsics"):
        self_calibrate(Fs, image_size=(640, 480), init=torch.eye(3, dtype=torch.float64))


def test_kruppa_residuals_of_an_empty_batch():
    """B = 0 gives (0, 3), attached to F's graph, as the other geometry functions do (it raised
    IndexError: torch.func.vmap does not map over an empty batch)."""
    K = make_scene(n_points=10).K1
    F = torch.zeros(0, 3, 3, dtype=torch.float64, requires_grad=True)
    r = kruppa_residuals(F, K)
    assert r.shape == (0, 3)
    r.sum().backward()
    assert F.grad.shape == (0, 3, 3)


def test_self_calibrate_refuses_fs_that_do_not_determine_k():
    """Pure translations (residuals ~1e-16 for every K) and a repeated F returned the start as
    the answer; the message of the non-finite check named them but they never raised."""
    K = torch.tensor([[900.0, 0, 310], [0, 860, 250], [0, 0, 1]], dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)
    translations = torch.stack([make_scene(n_points=10, K=K, R=eye, t=torch.tensor(t, dtype=torch.float64)).F
                                for t in ([1.0, 0.2, 0.3], [0.1, 1.0, 0.2])])
    s = make_scene(n_points=10)
    good = torch.stack([x.F for x in scenes(0)])
    repeated = torch.stack([s.F, s.F])
    for batch, i in ((torch.stack([translations, good[:2]]), 0), (torch.stack([good[:2], repeated]), 1)):
        for iterations in (100, 0):  # with none, the checks had been skipped (they ran inside the loop)
            with pytest.raises(ValueError, match=rf"problem {i} do not determine the intrinsics at the start"):
                self_calibrate(batch, image_size=(640, 480), iterations=iterations)
    self_calibrate(good[None, :2], image_size=(640, 480))  # two independent motions suffice


def test_self_calibrate_is_invariant_to_the_scales_of_fs_and_covariances():
    """K is defined by the Fs up to their scales, and Eq. 12's minimiser does not change when a
    problem's covariances share a factor. Raw |F| had under/overflowed (ValueError, or the start
    returned silently in float32), and an absolute damping floor had stopped the iteration at
    its start for covariances ~1e50 (float32: 1e25)."""
    Fs, covs = noisy_problem(3, 1.0, torch.Generator().manual_seed(7))
    Fs, covs = Fs[None], covs[None]
    # (f_scales: of the Fs alone; fc_scales: of the Fs and, by f², their covariances; c_scales: of these)
    for dtype, rtol, f_scales, fc_scales, c_scales in (
            (torch.float64, 1e-8, (1e-200, 1e160), (1e-100, 1e100), (1e-40, 1e50)),
            (torch.float32, 2e-3, (1e-25, 1e30), (1e-8, 1e8), (1e-20, 1e25))):
        F, C = Fs.to(dtype), covs.to(dtype)
        ref_w = params(self_calibrate(F, C, image_size=(640, 480)))
        ref_u = params(self_calibrate(F, image_size=(640, 480)))
        start = torch.tensor([640.0, 640, 320, 240], dtype=dtype)
        assert float((ref_w - start).abs().min()) > 1.0 and float((ref_u - start).abs().min()) > 1.0  # it moved
        for f in f_scales:
            torch.testing.assert_close(params(self_calibrate(F * f, image_size=(640, 480))), ref_u, rtol=rtol, atol=0)
        for f in fc_scales:  # each F's covariance scales with f²
            torch.testing.assert_close(params(self_calibrate(F * f, C * (f * f), image_size=(640, 480))), ref_w, rtol=rtol, atol=0)
        for c in c_scales:
            torch.testing.assert_close(params(self_calibrate(F, C * c, image_size=(640, 480))), ref_w, rtol=rtol, atol=0)


def test_self_calibrate_reads_init_up_to_scale():
    """ω = A Aᵀ enters the residuals as a ratio: 2K is the camera K, and is read as K."""
    Fs = three_fs()[None]
    K = K800 * torch.tensor([1.1, 0.9, 1.0], dtype=torch.float64)[:, None]
    for c in (2.0, -3.0):
        got = self_calibrate(Fs, image_size=(640, 480), init=c * K, iterations=0)
        torch.testing.assert_close(got[0], K, rtol=1e-15, atol=0)


def test_critical_motions_refused_at_the_solution():
    """Rotations all about one axis leave fy undetermined (the residuals are below 1e-19 for
    every fy from 500 to 2000): the Jacobian is regular at the start (s_4 = 2.9e-6) but not at
    the solution (1e-21), and a wrong K (fy = 980 for 860) came back without an error."""
    import math

    from torch_svdjac.geometry.scenes import skew

    axis = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)
    K = torch.tensor([[900.0, 0, 310], [0, 860, 250], [0, 0, 1]], dtype=torch.float64)
    R = torch.linalg.matrix_exp(skew(axis * math.radians(30)))
    ts = [torch.tensor(v, dtype=torch.float64) for v in ((1.0, 0.1, 0.2), (0.1, 1.0, 0.3), (0.7, -0.5, 0.5))]
    Fs = torch.stack([make_scene(R=R, t=t, K=K).F for t in ts])[None]
    with pytest.raises(ValueError, match="do not determine the intrinsics at the solution"):
        self_calibrate(Fs, image_size=(640, 480))


def test_iteration_budget_warns_when_it_runs_out():
    Fs = torch.stack([s.F for s in scenes(0)])[None]
    with pytest.warns(RuntimeWarning, match="1 of 1 problems \\(the first: 0\\) was still moving after 2 iterations"):
        self_calibrate(Fs, image_size=(640, 480), iterations=2)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        self_calibrate(Fs, image_size=(640, 480))  # converges: no warning


def test_weights_invariant_to_extreme_scales_of_F():
    """The covariances were divided by |F|², which over- or underflows at |F| ~ 1e±160: Fs ·
    1e160 silently lost its weights (the unweighted answer), Fs · 1e-160 raised."""
    gen = torch.Generator().manual_seed(2)
    Fs, covs = [], []
    for seed in range(3):
        F, C = noisy_problem(seed, 1.0, gen)
        Fs.append(F)
        covs.append(C)
    Fs, covs = torch.stack(Fs), torch.stack(covs)
    weighted = params(self_calibrate(Fs, covs, image_size=(640, 480)))
    assert float((weighted - params(self_calibrate(Fs, None, image_size=(640, 480)))).abs().max()) > 0.1
    for c, cc in ((1e160, 1.0), (1e-160, 1.0), (1e200, 1e300), (1e-200, 1e50)):
        # (to the iteration's stopping rule, up to 2e-5 px here; the bug moved the answer by 3.5-51 px)
        torch.testing.assert_close(params(self_calibrate(Fs * c, covs * cc, image_size=(640, 480))), weighted,
                                   rtol=0, atol=1e-3)
