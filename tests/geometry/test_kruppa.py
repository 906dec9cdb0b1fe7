"""Simplified Kruppa equations and self-calibration (paper §3.1)."""
import pytest
import torch

from torch_svdjac.geometry import add_noise, fundamental_with_covariance, kruppa_residuals, make_scene, self_calibrate


def scenes(seed, n=3, n_points=40):
    return [make_scene(n_points=n_points, generator=torch.Generator().manual_seed(100 * seed + i)) for i in range(n)]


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
    Fs, covs = [], []
    gen = torch.Generator().manual_seed(5)
    for trial in range(trials):
        F_t, C_t = [], []
        for s in scenes(10 + trial, 3, n_points=60):
            F, C = fundamental_with_covariance(add_noise(s.points1, sigma, generator=gen)[None],
                                               add_noise(s.points2, sigma, generator=gen)[None], sigma=sigma)
            F_t.append(F[0])
            C_t.append(C[0])
        Fs.append(torch.stack(F_t))
        covs.append(torch.stack(C_t))
    Fs, covs = torch.stack(Fs), torch.stack(covs)
    truth = params(make_scene().K1)
    err_w = ((params(self_calibrate(Fs, covs, image_size=(640, 480))) - truth).abs() / truth)
    err_u = ((params(self_calibrate(Fs, image_size=(640, 480))) - truth).abs() / truth)
    assert err_w.shape == err_u.shape == (trials, 4)
    assert bool(torch.isfinite(err_w).all()) and bool(torch.isfinite(err_u).all())
    # both land near the truth at 1 px noise (focal lengths within 15 %)
    assert float(err_w[:, :2].median()) < 0.15 and float(err_u[:, :2].median()) < 0.15


def test_noise_free_recovery_general_intrinsics():
    """fx != fy and an off-centre principal point (make_scene with K), from the default start."""
    K = torch.tensor([[900.0, 0, 310], [0, 860, 250], [0, 0, 1]], dtype=torch.float64)
    gen = torch.Generator().manual_seed(7)
    Fs = torch.stack([make_scene(n_points=12, K=K, generator=gen).F for _ in range(3)])[None]
    got = self_calibrate(Fs, image_size=(640, 480))[0]
    assert float(((params(got) - params(K)).abs() / params(K)).max()) < 1e-6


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
    with pytest.raises(ValueError, match="argument 'K' must be a finite invertible"):
        make_scene(K=torch.zeros(3, 3))
