"""Every covariance the geometry returns is exactly symmetric (J Λ Jᵀ is only to rounding), and
the pipeline's float32 covariances pass its own checks."""
import pytest
import torch

from torch_svdjac.geometry import (RelativePoseCovarianceHead, add_noise, epipoles_on_sphere_with_covariance,
                                   epipoles_with_covariance, essential_from_fundamental_with_covariance,
                                   fundamental_with_covariance, make_scene, motion_with_covariance, pose_covariance,
                                   rotation_vector_covariance)
from torch_svdjac.uncertainty import covariance_of, propagate_covariance

# A float32 problem (a property-based hunt found it: 12 weighted points, K1 != K2, non-square
# pixels) whose cov_E = J Λ_F Jᵀ came out asymmetric by 1.7e-4 of its largest entry, which
# motion_with_covariance, and so RelativePoseCovarianceHead, then refused as "not symmetric".
p1 = torch.tensor([[[74.00879669189453, 156.62786865234375], [36.82819366455078, 219.217529296875], [491.3336486816406, 208.79046630859375], [570.516357421875, 5.23044490814209], [474.5490417480469, 292.1532287597656], [68.85078430175781, 34.412742614746094], [140.33876037597656, 388.36566162109375], [325.6890563964844, 141.43243408203125], [265.5258483886719, 80.18824768066406], [18.390098571777344, 138.07266235351562], [403.80731201171875, 311.78985595703125], [114.75003814697266, 431.13055419921875]]], dtype=torch.float32)
p2 = torch.tensor([[[131.5443572998047, 169.57113647460938], [105.48328399658203, 211.35137939453125], [450.31512451171875, 199.7466278076172], [503.92730712890625, 66.95701599121094], [434.3445129394531, 253.37246704101562], [128.8445281982422, 85.44160461425781], [187.9752197265625, 344.9286193847656], [336.2723083496094, 157.33529663085938], [293.2734375, 112.35266876220703], [86.9241714477539, 156.67922973632812], [393.23797607421875, 272.6629333496094], [166.50421142578125, 368.5812072753906]]], dtype=torch.float32)
w = torch.tensor([[0.3015744388103485, 1.4535073041915894, 1.5004703998565674, 0.4283939599990845, 0.7618175745010376, 1.4579546451568604, 0.7944391965866089, 1.4514260292053223, 1.6223881244659424, 0.47703540325164795, 0.37727591395378113, 0.5885966420173645]], dtype=torch.float32)
K1 = torch.tensor([[857.4561767578125, 0.0, 341.2775573730469], [0.0, 1096.6390380859375, 184.98170471191406], [0.0, 0.0, 1.0]], dtype=torch.float32)
K2 = torch.tensor([[560.2669677734375, 0.0, 378.51788330078125], [0.0, 643.0819091796875, 178.90464782714844], [0.0, 0.0, 1.0]], dtype=torch.float32)


def test_float32_pipeline_accepts_its_own_covariances():
    F, cov_F = fundamental_with_covariance(p1, p2, sigma=0.2, weights=w)
    E, cov_E = essential_from_fundamental_with_covariance(F, cov_F, K1, K2)
    pose = motion_with_covariance(E, cov_E, p1, p2, K1, K2, weights=w)
    head = RelativePoseCovarianceHead(K1, K2, sigma=0.2)(p1, p2, w)
    torch.testing.assert_close(head.R, pose.R)
    assert bool(torch.isfinite(pose.cov_R).all())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_covariances_are_exactly_symmetric(dtype):
    gen = torch.Generator().manual_seed(4)
    s = make_scene(n_points=30, generator=gen, dtype=dtype)
    x1, x2 = add_noise(s.points1, 0.5, generator=gen)[None], add_noise(s.points2, 0.5, generator=gen)[None]
    F, cov_F = fundamental_with_covariance(x1, x2, sigma=0.5)
    Fr, cov_Fr = fundamental_with_covariance(x1, x2, sigma=0.5, refine=True)
    E, cov_E = essential_from_fundamental_with_covariance(F, cov_F, s.K1, s.K2)
    pose = motion_with_covariance(E, cov_E, x1, x2, s.K1, s.K2)
    ep, sph = epipoles_with_covariance(F, cov_F), epipoles_on_sphere_with_covariance(F, cov_F)
    J = torch.randn(5, 9, generator=gen, dtype=dtype)
    covs = {"cov_F": cov_F, "refined cov_F": cov_Fr, "cov_E": cov_E, "cov_R": pose.cov_R, "cov_t": pose.cov_t,
            "pose_covariance": pose_covariance(pose), "rotation_vector_covariance": rotation_vector_covariance(pose.R, pose.cov_R),
            "cov_e1": ep.cov_e1, "cov_e2": ep.cov_e2, "sphere cov_e1": sph.cov_e1, "sphere cov_e2": sph.cov_e2,
            "propagate_covariance": propagate_covariance(J, cov_F[0]),
            "covariance_of": covariance_of(lambda f: J @ f, F[0].flatten(), cov_F[0])[1]}
    for name, C in covs.items():
        assert torch.equal(C, C.mT), name


def test_float32_and_cast_covariances_pass_the_checks_across_problems():
    """The checks refuse only what is clearly not a covariance: over jittered copies of the
    problem above, its own float32 covariances (whose null-space eigenvalues are rounding of up
    to ~7e-4 of the largest: a -sqrt(eps) bound had refused 2 in 400), and the same computed in
    float32 and cast to float64 (~1e-7: a -sqrt(eps) bound in float64 refused 18 of 50)."""
    gen = torch.Generator().manual_seed(0)
    for _ in range(40):
        a = p1 + 0.3 * torch.randn(p1.shape, generator=gen)
        b = p2 + 0.3 * torch.randn(p2.shape, generator=gen)
        F, cov_F = fundamental_with_covariance(a, b, sigma=0.2, weights=w)
        E, cov_E = essential_from_fundamental_with_covariance(F, cov_F, K1, K2)
        motion_with_covariance(E, cov_E, a, b, K1, K2, weights=w)
        motion_with_covariance(E.double(), cov_E.double(), a.double(), b.double(), K1.double(), K2.double(), weights=w.double())
        epipoles_with_covariance(F.double(), cov_F.double())
    with pytest.raises(ValueError, match="is not positive semi-definite"):  # while a negated one is refused
        motion_with_covariance(E, -cov_E, a, b, K1, K2, weights=w)


def test_uncertainty_and_geometry_draw_one_line_between_rounding_and_bad_covariances():
    """mahalanobis and coverage refused at 1e-4 what the geometry accepts up to 1e-2 (asymmetry
    of the largest entry, negative eigenvalues of λ_max): the pipeline's float32 cov_E, whose
    null-space eigenvalues reach about 1e-4 of λ_max (several 1e-4 on one machine, 5e-5 to 1e-4 on
    another), could not be tested by mahalanobis. Now both sides accept the same and refuse the
    same."""
    from torch_svdjac.uncertainty import coverage, mahalanobis

    gen = torch.Generator().manual_seed(0)
    worst = 0.0
    for _ in range(40):
        a = p1 + 0.3 * torch.randn(p1.shape, generator=gen)
        b = p2 + 0.3 * torch.randn(p2.shape, generator=gen)
        F, cov_F = fundamental_with_covariance(a, b, sigma=0.2, weights=w)
        E, cov_E = essential_from_fundamental_with_covariance(F, cov_F, K1, K2)
        evals = torch.linalg.eigvalsh(cov_E[0].double())
        worst = max(worst, float(-evals[0] / evals[-1]))
        e = E[0].flatten()
        assert bool(torch.isfinite(mahalanobis(e[None] + 1e-3, e, cov_E[0], rank=5)).all())
    # Rounding-level indefiniteness of the order of the old 1e-4 bound, which refused it: several
    # 1e-4 with the Intel machine's LAPACK, 5e-5 to 1e-4 with MKL's generic paths on an AMD EPYC
    assert worst > 1e-5

    C = cov_E[0].double()
    lam = float(torch.linalg.eigvalsh(C)[-1])
    size = float(C.abs().max())
    anti = torch.zeros(9, 9, dtype=torch.float64)
    anti[0, 1], anti[1, 0] = 1.0, -1.0
    v = torch.linalg.eigh(C)[1][:, 0:1]  # a null-space direction (E's gauge)
    x, m = E[0].double().flatten()[None], E[0].double().flatten()
    for scale, accepted in ((3e-3, True), (3e-2, False)):
        for bad, message in ((C + 0.5 * scale * size * anti, "is not symmetric"),
                             (C - scale * lam * (v @ v.T), "is not positive semi-definite")):
            calls = (lambda: mahalanobis(x, m, bad, rank=5), lambda: coverage(x, m, bad, rank=5),
                     lambda: motion_with_covariance(E.double(), bad[None], a.double(), b.double(), K1.double(),
                                                   K2.double(), weights=w.double()))
            for call in calls:
                if accepted:
                    call()
                else:
                    with pytest.raises(ValueError, match=message):
                        call()
