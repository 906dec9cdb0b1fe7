"""A real image pair: where does the ground truth fall relative to the analytical covariances?

scikit-image's ``stereo_motorcycle`` (Middlebury 2014 "Motorcycle", rectified, downscaled ×4, known
intrinsics). OpenCV SIFT, Lowe's ratio test and RANSAC give the inliers; from them F with its covariance
(normalised 8-point, and Sampson-refined with the implicit-function covariance), the epipoles on the unit
sphere (at infinity along x), E = K2ᵀ F K1 and (R, t) with covariances (paper §3.2–3.3), all through
:func:`torch_svdjac.svd`. The ground truth of a rectified pair is R = I, t ∝ (−1, 0, 0) (camera 2 =
[R | t], to the right), both epipoles ∝ (1, 0, 0). Reported: its Mahalanobis distances and χ² p-values, a
bootstrap over the inliers as a model-free check of the covariance's size, and the data's own evidence on
the rectification (mean vertical disparity; how much worse the rectified F fits than the estimate).

:func:`run` ignores ``sigmas``: the point noise σ is estimated from the inliers' Sampson distances.
``trials`` is the number of bootstrap resamples (at least 10).
"""
from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Dict, List, Sequence, Tuple

import torch
from torch import Tensor

from ..geometry import (epipoles_on_sphere_with_covariance, essential_from_fundamental_with_covariance, fundamental_8point,
                        fundamental_with_covariance, motion_with_covariance, pose_covariance, relative_pose, rotation_vector,
                        rotation_vector_covariance)
from ..geometry.epipolar import _sampson_distances
from ..geometry.scenes import intrinsics as _K, skew
from ..linalg import svd
from ..uncertainty import chi2_radius, coverage, mahalanobis
from .epipoles import _ellipse
from ._io import pyplot

QUICK = {"sigmas": [1.0], "trials": 100}
FULL = {"sigmas": [1.0], "trials": 1000}
# Middlebury 2014 Motorcycle calib.txt (full resolution): cam0 = [f 0 cx0; 0 f cy; 0 0 1], cam1 likewise
# with cx1. scikit-image block-averages 4×4 pixels (downscale_local_mean); with pixel centres at integer
# coordinates (OpenCV's, the keypoints') x_small = (x_full − 1.5) / 4. (For a rectified pair the
# principal points barely matter: scikit-image's docstring K, c / 4, moves R by 3e-5° and t by 4e-4°.)
MIDDLEBURY = {"f": 3979.911, "cx0": 1244.772, "cx1": 1369.115, "cy": 1019.507}
SCALE = 4
RATIO = 0.8  # Lowe's ratio test
RANSAC = (1.0, 0.999, 10000)  # OpenCV FM_RANSAC: threshold (px), confidence, iterations
CHEIRALITY_POINTS = 100  # per bootstrap resample
P_ELLIPSE = 0.75
SIZE_BINS = (0.0, 3.0, 5.0, 10.0, math.inf)  # SIFT keypoint diameters (px)
ESTIMATORS = {"8point": "8-point F", "refined": "Sampson-refined F"}
COLORS = {"8point": "tab:blue", "refined": "tab:red"}
X = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)  # ground truth: e1, e2 ∝ +x, t ∝ −x, R = I


def intrinsics() -> Tuple[Tensor, Tensor]:
    """``(K1, K2)`` (float64) of the downscaled left and right images."""
    m, shift = MIDDLEBURY, (SCALE - 1) / 2
    return tuple(_K(m["f"] / SCALE, ((cx - shift) / SCALE, (m["cy"] - shift) / SCALE)) for cx in (m["cx0"], m["cx1"]))


def _match(seed: int):
    """The images, the RANSAC inliers ``P1, P2`` (N, 2), their SIFT keypoint sizes in image 1 (N,), the counts."""
    import cv2
    import numpy as np
    from skimage import data

    left, right, _ = data.stereo_motorcycle()
    sift = cv2.SIFT_create()
    (k1, d1), (k2, d2) = (sift.detectAndCompute(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), None) for im in (left, right))
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < RATIO * m[1].distance]
    p1, p2 = np.float64([k1[m.queryIdx].pt for m in good]), np.float64([k2[m.trainIdx].pt for m in good])
    cv2.setRNGSeed(seed)
    _, mask = cv2.findFundamentalMat(p1, p2, cv2.FM_RANSAC, *RANSAC)
    if mask is None:
        raise RuntimeError("realpair: RANSAC found no fundamental matrix")
    keep, sizes = mask.ravel().astype(bool), np.float64([k1[m.queryIdx].size for m in good])
    counts = {"keypoints1": len(k1), "keypoints2": len(k2), "matches": len(good), "inliers": int(keep.sum())}
    return left, right, *(torch.from_numpy(a[keep]) for a in (p1, p2, sizes)), counts


def _rms(r: Tensor) -> float:
    return float(r.pow(2).mean().sqrt())


def _angle_deg(a: Tensor, b: Tensor) -> float:
    return math.degrees(float(torch.atan2(torch.linalg.cross(a, b).norm(), a @ b)))


def _std_deg(cov: Tensor, rank: int) -> List[float]:
    """The ``rank`` principal standard deviations (major first) of ``cov``, in degrees."""
    return [math.degrees(v) for v in torch.linalg.eigvalsh(cov)[-rank:].clamp_min(0).sqrt().flip(0).tolist()]


def _pvalue(d: float, dof: int) -> float:
    """P(χ²_dof > d²): the chance of the truth lying further out than it does."""
    return float(torch.special.gammaincc(*torch.tensor([dof / 2.0, d * d / 2.0], dtype=torch.float64)))


def _test(truth: Tensor, estimate: Tensor, cov: Tensor, dof: int) -> Tuple[float, float]:
    """Mahalanobis distance of the truth from the estimate under ``cov`` (rank ``dof``), and its p-value."""
    d = float(mahalanobis(truth[None], estimate, cov, rank=dof)[0])
    return d, _pvalue(d, dof)


def _analyse(F: Tensor, cov_F: Tensor, P1: Tensor, P2: Tensor, K1: Tensor, K2: Tensor) -> Dict:
    """The library pipeline from (F (1, 3, 3), Λ_F): epipoles, E and (R, t) with covariances, and
    where the ground truth falls. ω: rotation vectors, R = exp([ω]ₓ) R̂; t and the epipoles: unit
    3-vectors with rank-2 covariances."""
    sph = epipoles_on_sphere_with_covariance(F, cov_F)
    E, cov_E = essential_from_fundamental_with_covariance(F, cov_F, K1, K2)
    pose = motion_with_covariance(E, cov_E, P1[None], P2[None], K1, K2)
    R, t, cov_t = pose.R[0], pose.t[0], pose.cov_t[0]
    cov_w = rotation_vector_covariance(pose.R, pose.cov_R)[0]
    cov_joint = pose_covariance(pose)[0]  # of (ω, t), with the R–t cross-covariance (large for sideways motion)
    eye, zero = torch.eye(3, dtype=R.dtype), R.new_zeros(3)
    w_true = rotation_vector(eye, R)  # R_true = I = exp([w_true]ₓ) R̂
    out = {
        "F": F[0], "cov_F": cov_F[0], "R": R, "t": t, "cov_R": pose.cov_R[0], "cov_t": cov_t, "cov_omega": cov_w,
        "cov_joint": cov_joint, "omega": rotation_vector(R, eye), "rotation_deg": math.degrees(float(w_true.norm())),
        "omega_std_deg": [math.degrees(v) for v in cov_w.diagonal().sqrt().tolist()],
        "t_angle_deg": _angle_deg(t, -X), "t_std_deg": _std_deg(cov_t, 2),
        "rms_F": _rms(_sampson_distances(F[0], P1, P2)),
        "rms_pose": _rms(_sampson_distances(K2.inverse().T @ skew(t) @ R @ K1.inverse(), P1, P2)),
    }
    out["d_R"], out["p_R"] = _test(w_true, zero, cov_w, 3)
    out["d_t"], out["p_t"] = _test(-X, t, cov_t, 2)
    out["d_joint"], out["p_joint"] = _test(torch.cat([w_true, -X]), torch.cat([zero, t]), cov_joint, 5)
    for name, e, cov2, B in (("e1", sph.e1[0], sph.cov_e1[0], sph.basis1[0]), ("e2", sph.e2[0], sph.cov_e2[0], sph.basis2[0])):
        cov = B @ cov2 @ B.T
        d, p = _test(X, e, cov, 2)
        out[name] = {"dir": e, "cov": cov, "angle_deg": _angle_deg(e, X), "std_deg": _std_deg(cov, 2), "d": d, "p": p}
    return out


def _bootstrap(ref: Dict, P1: Tensor, P2: Tensor, K1: Tensor, K2: Tensor, n: int, gen: torch.Generator):
    """8-point estimates on ``n`` resamples (with replacement) of the inliers, against ``ref``'s covariances."""
    N, idx = P1.shape[0], torch.randint(P1.shape[0], (n, P1.shape[0]), generator=gen)
    q1, q2 = P1[idx], P2[idx]
    F = fundamental_8point(q1, q2)
    m = min(N, CHEIRALITY_POINTS)  # the cheirality vote needs few points (the resample is random)
    Rb, tb = relative_pose(K2.T @ F @ K1, q1[:, :m].contiguous(), q2[:, :m].contiguous(), K1, K2)
    U, _, Vh = svd(F)
    cloud = {"omega": rotation_vector(Rb, torch.eye(3, dtype=F.dtype)), "t": tb, "e1": Vh[:, 2], "e2": U[:, :, 2]}
    w = rotation_vector(Rb, ref["R"])  # the coordinates of cov_omega
    stats = {"n": n, "omega_trace_ratio": float(ref["cov_omega"].trace() / torch.cov(w.T).trace()),
             "t_trace_ratio": float(ref["cov_t"].trace() / torch.cov(tb.T).trace()),
             "omega_coverage": coverage(w, w.mean(0), ref["cov_omega"], P_ELLIPSE),
             "t_coverage": coverage(tb, tb.mean(0), ref["cov_t"], P_ELLIPSE, rank=2)}
    for name in ("e1", "e2"):
        cloud[name] = cloud[name] * torch.sign(cloud[name] @ X)[:, None]
        stats[f"{name}_trace_ratio"] = float(ref[name]["cov"].trace() / torch.cov(cloud[name].T).trace())
    return cloud, stats


def run(sigmas: Sequence[float], trials: int, seed: int, out: Path, progress) -> Dict:
    import numpy as np

    left, right, P1, P2, sizes, counts = _match(seed)
    K1, K2 = intrinsics()
    res: Dict[str, Dict] = {}
    for key in progress(list(ESTIMATORS), desc="realpair: estimators"):
        F, cov1 = fundamental_with_covariance(P1[None], P2[None], sigma=1.0, refine=key == "refined")
        r = _sampson_distances(F[0], P1, P2)
        sigma = math.sqrt(float(r.pow(2).sum()) / (r.numel() - 7))  # σ̂² = Σr² / (N − 7): F has 7 dof
        res[key] = {"sigma": sigma, "residuals": r, **_analyse(F, sigma**2 * cov1, P1, P2, K1, K2)}
    n_boot = max(10, int(trials))
    cloud, bstats = _bootstrap(res["8point"], P1, P2, K1, K2, n_boot, torch.Generator().manual_seed(seed))

    r, sigma = res["refined"]["residuals"], res["refined"]["sigma"]
    r_gt = _sampson_distances(K2.inverse().T @ skew(-X) @ K1.inverse(), P1, P2)  # the rectified F: y1 = y2, whatever K
    lr = float(r_gt.pow(2).sum() - r.pow(2).sum()) / sigma**2  # likelihood ratio, ~χ²_7 if the truth holds
    dy = P1[:, 1] - P2[:, 1]
    summary = {
        "seed": seed, **counts, "sigma_robust_px": 1.4826 * float((r - r.median()).abs().median()),
        "frac_beyond_3sigma": float((r.abs() > 3 * sigma).double().mean()),
        "rms_ground_truth_px": _rms(r_gt), "lr_ground_truth": lr, "lr_p": _pvalue(math.sqrt(max(lr, 0.0)), 7),
        "dy_mean_px": float(dy.mean()), "dy_sem_px": float(dy.std() / math.sqrt(dy.numel())),
    }
    for lo, hi in zip(SIZE_BINS[:-1], SIZE_BINS[1:]):  # is the noise homoscedastic?
        m = (sizes >= lo) & (sizes < hi)
        summary[f"n_size_{lo:g}_{hi:g}"], summary[f"rms_size_{lo:g}_{hi:g}_px"] = int(m.sum()), _rms(r[m])
    for key, a in res.items():
        summary.update({f"{key}_{k}": v for k, v in a.items() if isinstance(v, float)})
        summary.update({f"{key}_{e}_{k}": a[e][k] for e in ("e1", "e2") for k in ("angle_deg", "d", "p")})
    summary.update({f"bootstrap_{k}": v for k, v in bstats.items()})

    out.mkdir(parents=True, exist_ok=True)
    with open(out / "realpair.csv", "w", newline="") as f:
        csv.writer(f).writerows([("quantity", "value"), *summary.items()])
    figures = _figures(left, right, P1.numpy(), P2.numpy(), res, cloud, summary, out, np.random.default_rng(seed))
    return {"summary": summary, "analysis": res, "bootstrap": bstats, "figures": figures, "K": (K1, K2)}


def _figures(left, right, p1, p2, res, cloud, summary, out: Path, rng) -> List[str]:
    plt = pyplot()
    import numpy as np

    h, w = left.shape[:2]
    n, F = len(p1), res["refined"]["F"].numpy()
    fig, ax = plt.subplots(figsize=(15, 5.4))
    ax.imshow(np.concatenate([left, right], 1))
    ax.plot(np.r_[p1[:, 0], p2[:, 0] + w], np.r_[p1[:, 1], p2[:, 1]], ".", color="yellow", ms=2)
    for i in rng.choice(n, size=min(80, n), replace=False):
        ax.plot([p1[i, 0], p2[i, 0] + w], [p1[i, 1], p2[i, 1]], "-", lw=0.6, color="cyan", alpha=0.8)
    xs = np.array([0.0, w - 1.0])
    for c, i in zip(plt.cm.autumn(np.linspace(0, 1, 8)), np.argsort(p1[:, 1])[np.linspace(0, n - 1, 8).round().astype(int)]):
        for (a, b, d), dx in ((F @ np.r_[p1[i], 1.0], w), (F.T @ np.r_[p2[i], 1.0], 0)):  # lines a x + b y + d = 0
            ax.plot(xs + dx, -(a * xs + d) / b, "--", color=c, lw=1)
        ax.plot([p1[i, 0], p2[i, 0] + w], [p1[i, 1], p2[i, 1]], "o", color=c, ms=5, mfc="none")
    ax.set(xlim=(0, 2 * w), ylim=(h, 0), xticks=[], yticks=[],
           title=f"stereo_motorcycle: {summary['inliers']} RANSAC inliers of {summary['matches']} ratio-test matches "
                 "(80 drawn); dashed: epipolar lines of the Sampson-refined F through 8 matches")
    fig.tight_layout()
    fig.savefig(out / "realpair_matches.png", dpi=80)
    plt.close(fig)

    deg, k = 180 / math.pi, chi2_radius(P_ELLIPSE, 2)
    fig, axes = plt.subplots(2, 3, figsize=(16, 10))

    def panel(ax, ij, boot, get, title, labels):
        """Coordinates ``ij`` in degrees: bootstrap cloud, estimates (+) with 75 % ellipses, truth at 0."""
        ax.plot(*(boot[:, ij] * deg).T.numpy(), ".", color="0.7", ms=2, label="bootstrap, 8-point")
        for key, col in COLORS.items():
            m, C = get(res[key])
            xy = _ellipse(m[ij] * deg, C[ij][:, ij] * deg**2, k)
            ax.plot(xy[0], xy[1], "-", color=col, label=f"{ESTIMATORS[key]}, 75 %")
            ax.plot(*(m[ij] * deg).tolist(), "+", color=col, ms=8)
        ax.plot([0], [0], "kx", ms=10, mew=2, label="ground truth")
        ax.set(title=title, xlabel=labels[0], ylabel=labels[1])
        ax.legend(fontsize=7)

    panel(axes[0, 0], [1, 2], cloud["t"], lambda a: (a["t"], a["cov_t"]), "direction of t (ground truth −x)",
          ("t_y (≈ deg toward +y)", "t_z (≈ deg toward +z)"))
    for ax, ij in zip(axes[0, 1:], ([0, 1], [2, 1])):
        panel(ax, ij, cloud["omega"], lambda a: (a["omega"], a["cov_omega"]), "rotation vector of R (ground truth 0)",
              [f"ω_{'xyz'[i]} (deg)" for i in ij])
    for ax, e in zip(axes[1, :2], ("e1", "e2")):
        panel(ax, [1, 2], cloud[e], lambda a, e=e: (a[e]["dir"], a[e]["cov"]), f"{e}, homogeneous (x, y, w) (ground truth +x)",
              ("y (≈ deg)", "w (≈ deg)"))
    ax, r = axes[1, 2], res["refined"]["residuals"].numpy()
    ax.hist(r, bins=80, density=True, color="0.6", label="Sampson distances, refined F")
    xs = np.linspace(r.min(), r.max(), 400)
    for s, style, label in ((res["refined"]["sigma"], "r-", "σ̂ (RMS)"), (summary["sigma_robust_px"], "b--", "1.4826·MAD")):
        ax.plot(xs, np.exp(-0.5 * (xs / s) ** 2) / (s * math.sqrt(2 * math.pi)), style, label=f"N(0, σ²), σ = {label} = {s:.3f} px")
    ax.set(title="residuals of the inliers", xlabel="Sampson distance (px)", ylabel="density")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "realpair_uncertainty.png", dpi=80)
    plt.close(fig)
    return ["realpair_matches.png", "realpair_uncertainty.png"]


def report(result: Dict) -> str:
    s, res, b = result["summary"], result["analysis"], result["bootstrap"]
    K1, K2 = result["K"]
    k = {dof: chi2_radius(P_ELLIPSE, dof) for dof in (2, 3, 5)}

    def row(label, fn):
        return f"| {label} | " + " | ".join(fn(res[c]) for c in ESTIMATORS) + " |"

    def vec(v, fmt="{:.6f}"):
        return "(" + ", ".join(fmt.format(float(x)) for x in v) + ")"

    def unit(u, angle, std):  # direction; angle to the truth; principal angular stds
        return f"{vec(u)}; {angle:.3g}; {std[0]:.3g} / {std[1]:.3g}"

    lines = [
        "## A real image pair: Middlebury 2014 Motorcycle (scikit-image `stereo_motorcycle`)",
        "",
        f"The rectified 741×500 pair (Middlebury 2014 Motorcycle downscaled ×4), intrinsics from Middlebury's calib.txt "
        f"mapped to the small images by x_small = (x_full − 1.5)/4: f = {float(K1[0, 0]):.3f} px, c1 = "
        f"({float(K1[0, 2]):.3f}, {float(K1[1, 2]):.3f}), c2 = ({float(K2[0, 2]):.3f}, {float(K2[1, 2]):.3f}). OpenCV SIFT "
        f"({s['keypoints1']} / {s['keypoints2']} keypoints), Lowe's ratio test {RATIO} → {s['matches']} matches, RANSAC "
        f"({RANSAC[0]:g} px, `cv2.setRNGSeed({s['seed']})`) → **{s['inliers']} inliers**. From them F and Λ_F (normalised "
        "8-point; Sampson-refined with the implicit-function covariance), the epipoles on the unit sphere, E = K2ᵀ F K1 "
        "and (R, t) by cheirality, every covariance by Eq. 10 through `torch_svdjac.svd`.",
        "",
        f"**Noise level.** σ̂² = Σ r² / (N − 7) over the inliers' Sampson distances r: **{res['refined']['sigma']:.3f} px** "
        f"for the refined F ({res['8point']['sigma']:.3f} px for the 8-point F); `--sigmas` is not used. The residuals are "
        f"heavy-tailed (1.4826·MAD = {s['sigma_robust_px']:.3f} px; {100 * s['frac_beyond_3sigma']:.1f} % beyond 3σ̂, "
        "0.3 % if Gaussian) and heteroscedastic: the RMS distance grows with the SIFT keypoint size, "
        + ", ".join(f"{s[f'rms_size_{lo:g}_{hi:g}_px']:.3f} px ({s[f'n_size_{lo:g}_{hi:g}']} matches, size "
                    + (f"≥ {lo:g} px)" if hi == math.inf else f"{lo:g}–{hi:g} px)") for lo, hi in zip(SIZE_BINS[:-1], SIZE_BINS[1:]))
        + ".",
        "",
        "**Ground truth** (camera 2 = [R | t], to the right of camera 1): R = I, t ∝ (−1, 0, 0), both epipoles ∝ (1, 0, 0) "
        "(at infinity). Its offset is taken in each estimate's tangent space — the rotation vector ω of R_true = "
        "exp([ω]ₓ) R̂, the unit sphere for t and the epipoles — and jointly for (R, t) with the R–t cross-covariance "
        "(`pose_covariance`: Λ_E through the chosen pose candidate). d: Mahalanobis distance; p = P(χ² > d²); the "
        f"75 % region is d ≤ {k[2]:.3f} / {k[3]:.3f} / {k[5]:.3f} for 2 / 3 / 5 dof.",
        "",
        "| quantity | " + " | ".join(ESTIMATORS.values()) + " |",
        "|---|" + "---|" * len(ESTIMATORS),
        row("RMS Sampson distance of F; of K2⁻ᵀ[t]ₓR K1⁻¹ from the motion (px)", lambda a: f"{a['rms_F']:.3f}; {a['rms_pose']:.3f}"),
    ]
    for e in ("e1", "e2"):
        lines += [row(f"{e}; angle to +x; angular std major / minor (deg)", lambda a, e=e: unit(a[e]["dir"], a[e]["angle_deg"], a[e]["std_deg"])),
                  row(f"{e}: d (p), 2 dof", lambda a, e=e: f"{a[e]['d']:.2f} ({a[e]['p']:.2g})")]
    lines += [
        row("ω = log R; its std (deg)", lambda a: vec(a["omega"] * 180 / math.pi, "{:.3f}") + "; " + vec(a["omega_std_deg"], "{:.3f}")),
        row("R: rotation angle (deg); d (p), 3 dof", lambda a: f"{a['rotation_deg']:.3f}; {a['d_R']:.2f} ({a['p_R']:.2g})"),
        row("t; angle to −x; angular std major / minor (deg)", lambda a: unit(a["t"], a["t_angle_deg"], a["t_std_deg"])),
        row("t: d (p), 2 dof", lambda a: f"{a['d_t']:.2f} ({a['p_t']:.2g})"),
        row("(R, t) jointly: d (p), 5 dof", lambda a: f"{a['d_joint']:.2f} ({a['p_joint']:.2g})"),
        "",
        f"**Bootstrap** ({b['n']} resamples of the inliers with replacement, 8-point F): analytical / bootstrap trace ratio "
        f"{b['omega_trace_ratio']:.2f} (ω), {b['t_trace_ratio']:.2f} (t), {b['e1_trace_ratio']:.2f} (e1), "
        f"{b['e2_trace_ratio']:.2f} (e2); fraction of the bootstrap estimates inside the analytical 75 % region "
        f"{b['omega_coverage']:.2f} (ω), {b['t_coverage']:.2f} (t).",
        "",
        _verdict(result, k),
        "",
    ]
    return "\n".join(lines + [f"![{name}]({name})" for name in result["figures"]] + [""])


def _size_word(b: Dict) -> str:
    """How the analytical covariance compares with the bootstrap's, from the trace ratios
    (analytical / bootstrap) of ω and t."""
    lo, hi = sorted((b["omega_trace_ratio"], b["t_trace_ratio"]))
    if hi < 0.7:
        return "too small"
    if lo > 1.3:
        return "too large"
    if hi < 1.0:
        return "about the right size, if anything small"
    if lo > 1.0:
        return "about the right size, if anything large"
    return "about the right size"


def _verdict(result: Dict, k: Dict[int, float]) -> str:
    a, b, s = result["analysis"]["refined"], result["bootstrap"], result["summary"]
    ratio = min(b["omega_trace_ratio"], b["t_trace_ratio"], 1.0)
    d_boot = a["d_joint"] * math.sqrt(ratio)  # with the covariance scaled up to the bootstrap's size
    inside = [n for n, d, dof in (("e1", a["e1"]["d"], 2), ("e2", a["e2"]["d"], 2), ("R", a["d_R"], 3), ("t", a["d_t"], 2),
                                  ("(R, t)", a["d_joint"], 5)) if d <= k[dof]]
    return (
        f"**Where the ground truth falls.** For the Sampson-refined F it lies at d = {a['e1']['d']:.2f} (p = {a['e1']['p']:.2g}) "
        f"for e1, {a['e2']['d']:.2f} ({a['e2']['p']:.2g}) for e2, {a['d_R']:.2f} ({a['p_R']:.2g}) for R, {a['d_t']:.2f} "
        f"({a['p_t']:.2g}) for t and **{a['d_joint']:.2f} (p = {a['p_joint']:.2g}) for (R, t) jointly**: "
        + (f"inside the 75 % region only for {', '.join(inside)}. " if inside else "outside every 75 % region. ")
        + f"Not bad luck: the bootstrap (of the 8-point estimator; the refined F's analytical covariance is of "
        f"nearly the same size) finds the first-order covariance {_size_word(b)} (trace "
        f"ratios {b['omega_trace_ratio']:.2f} for ω, {b['t_trace_ratio']:.2f} for t; the noise is heavy-tailed and "
        f"heteroscedastic), "
        + (f"and scaled up to the bootstrap's size it still puts the truth at d = {d_boot:.2f} (p = {_pvalue(d_boot, 5):.2g}). "
           if ratio < 1 else "so the distance of the truth is not that of a covariance too small. ")
        + "The 'ground truth' is itself off by more than the covariance, because the pair "
        f"is not perfectly rectified: the inliers' mean vertical disparity y1 − y2 is {s['dy_mean_px']:.3f} ± "
        f"{s['dy_sem_px']:.3f} px (mean ± standard error), {abs(s['dy_mean_px']) / s['dy_sem_px']:.0f} standard errors from "
        f"the 0 of exact rectification, and the rectified F (y1 = y2, which is R = I, t ∥ x whatever K) fits them worse "
        f"than the estimate, RMS {s['rms_ground_truth_px']:.3f} vs {a['rms_F']:.3f} px: Σ r² grows by "
        f"{s['lr_ground_truth']:.0f} σ̂², a χ²₇ variable if the ground truth held (p = {s['lr_p']:.1g}). The covariance "
        f"describes the matching noise only; the rectification is good to a fraction of a pixel, which {s['inliers']} "
        "matches resolve."
    )
