"""Paper §3.1 (Figs. 1–2): does weighting the Kruppa equations by their variances help?

One camera (640×480, fx = 900, fy = 860, principal point (310, 250), zero skew) makes three
rigid displacements (30° rotations about three different axes). In every trial each
displacement sees a fresh random set of 3D points; the pixels get Gaussian noise of std σ; the
normalised 8-point algorithm gives each F with its covariance Λ_F (Eq. 10 through
torch_svdjac.svd), and :func:`~torch_svdjac.geometry.self_calibrate` recovers the four
intrinsics twice — with the residuals weighted by their variances from ∂π/∂F Λ_F ∂π/∂Fᵀ (Eq. 12)
and unweighted — each as one batched call over all the trials of a noise level. Reported: mean
and standard deviation (and median) of the absolute relative errors |p̂ − p| / p of fx, fy, cx, cy.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Dict, List, Sequence

import torch

from ..geometry import add_noise, fundamental_with_covariance, make_scene
from ..geometry.kruppa import _self_calibrate
from ..geometry.scenes import skew
from ._io import level_generator, pyplot, write_rows

QUICK = {"sigmas": [0.0, 0.5, 1.0, 2.0, 4.0], "trials": 30}
FULL = {"sigmas": [round(0.1 * i, 1) for i in range(41)], "trials": 100}
IMAGE_SIZE = (640, 480)
TRUE_PARAMS = (900.0, 860.0, 310.0, 250.0)  # fx, fy, cx, cy
PARAM_NAMES = ("fx", "fy", "cx", "cy")
ROTATION_DEG = 30.0
MOTIONS = (  # (rotation axis, translation direction) of the three displacements
    ((0.1, 1.0, 0.2), (1.0, 0.1, 0.2)),
    ((1.0, 0.1, 0.3), (0.1, 1.0, 0.3)),
    ((0.5, 0.5, 1.0), (0.7, -0.5, 0.5)),
)
N_POINTS = 100
ITERATIONS = 100  # self_calibrate's default budget


def _intrinsics() -> torch.Tensor:
    fx, fy, cx, cy = TRUE_PARAMS
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _motions():
    for axis, t in MOTIONS:
        a = torch.tensor(axis, dtype=torch.float64)
        R = torch.linalg.matrix_exp(skew(a / a.norm() * math.radians(ROTATION_DEG)))
        yield R, torch.tensor(t, dtype=torch.float64)


def _params(K: torch.Tensor) -> torch.Tensor:
    return torch.stack([K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]], -1)


def _fundamentals(sigma: float, trials: int, gen: torch.Generator):
    """(trials, 3, 3, 3) F's and (trials, 3, 9, 9) covariances, one random point set each."""
    K = _intrinsics()
    Fs, covs = [], []
    for R, t in _motions():
        scenes = [make_scene(n_points=N_POINTS, image_size=IMAGE_SIZE, R=R, t=t, K=K, generator=gen) for _ in range(trials)]
        p1 = torch.stack([add_noise(s.points1, sigma, generator=gen) for s in scenes])
        p2 = torch.stack([add_noise(s.points2, sigma, generator=gen) for s in scenes])
        # at σ = 0 the covariance is zero; a tiny σ keeps the weights defined (they are relative)
        F, cov = fundamental_with_covariance(p1, p2, sigma=max(sigma, 1e-3))
        Fs.append(F)
        covs.append(cov)
    return torch.stack(Fs, 1), torch.stack(covs, 1)


def run(sigmas: Sequence[float], trials: int, seed: int, out: Path, progress) -> Dict:
    truth = torch.tensor(TRUE_PARAMS, dtype=torch.float64)
    rows: List[Dict] = []
    for sigma in progress(list(sigmas), desc="selfcalib: noise levels"):
        Fs, covs = _fundamentals(sigma, trials, level_generator("selfcalib", seed, sigma))
        row: Dict = {"sigma": sigma}
        for mode, cov in (("weighted", covs), ("unweighted", None)):
            K, moving = _self_calibrate(Fs, cov, IMAGE_SIZE, None, ITERATIONS)
            err = (_params(K) - truth).abs() / truth  # (trials, 4)
            row[f"moving_{mode}"] = int(moving.sum())  # self_calibrate() would warn of them
            for j, name in enumerate(PARAM_NAMES):
                row[f"{name}_{mode}_mean"] = float(err[:, j].mean())
                row[f"{name}_{mode}_std"] = float(err[:, j].std())
                row[f"{name}_{mode}_median"] = float(err[:, j].median())
        rows.append(row)
    write_rows(rows, out / "selfcalib.csv")
    figures = _figures(rows, out)
    settings = {"trials": trials, "points": N_POINTS, "rotation_deg": ROTATION_DEG, "seed": seed,
                "iterations": ITERATIONS}
    return {"rows": rows, "figures": figures, "settings": settings}


def _figures(rows, out: Path) -> List[str]:
    plt = pyplot()

    names = []
    sig = [r["sigma"] for r in rows]
    for fname, params, title in (("selfcalib_focal.png", ("fx", "fy"), "focal lengths (Fig. 1)"),
                                 ("selfcalib_principal.png", ("cx", "cy"), "principal point (Fig. 2)")):
        fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
        for col, p in enumerate(params):
            for row_i, stat in enumerate(("mean", "std")):
                ax = axes[row_i, col]
                for mode, style in (("weighted", "o-"), ("unweighted", "s--")):
                    ax.plot(sig, [r[f"{p}_{mode}_{stat}"] for r in rows], style, ms=3, label=f"{mode}")
                ax.set(title=f"{p}: {stat} of the absolute relative error", xlabel="noise σ (pixels)")
                ax.legend()
        fig.suptitle(f"Self-calibration, {title}: with vs without the covariances")
        fig.tight_layout()
        fig.savefig(out / fname, dpi=120)
        plt.close(fig)
        names.append(fname)
    return names


def report(result: Dict) -> str:
    s = result["settings"]
    fx, fy, cx, cy = TRUE_PARAMS
    lines = [
        "## Self-calibration weighted by the covariances (paper §3.1, Figs. 1–2)",
        "",
        f"Camera fx = {fx:g}, fy = {fy:g}, (cx, cy) = ({cx:g}, {cy:g}), {IMAGE_SIZE[0]}×{IMAGE_SIZE[1]}; three "
        f"displacements with {s['rotation_deg']:g}° rotations about different axes; {s['points']} random points "
        f"per displacement and trial; {s['trials']} trials per noise level; seed {s['seed']}. F by the normalised "
        "8-point algorithm with Λ_F from Eq. 10; intrinsics from the simplified Kruppa equations by batched "
        "Levenberg–Marquardt from f = 640, principal point at the image centre. Mean absolute relative error |p̂ − p| / p "
        "weighted / unweighted (ratio < 1: the covariances help):",
        "",
        "| σ (px) | fx w / u | fy w / u | cx w / u | cy w / u |",
        "|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        cells = []
        for p in PARAM_NAMES:
            w, u = r[f"{p}_weighted_mean"], r[f"{p}_unweighted_mean"]
            # below 1e-9 both are exact up to rounding: a ratio would be noise
            cells.append(f"{w:.4f} / {u:.4f} ({w / u:.2f})" if max(w, u) > 1e-9 else f"{w:.0e} / {u:.0e}")
        lines.append(f"| {r['sigma']:g} | " + " | ".join(cells) + " |")
    rows = result["rows"]
    moving = {mode: sum(r[f"moving_{mode}"] for r in rows) for mode in ("weighted", "unweighted")}
    levels = [f"{r['sigma']:g}" for r in rows if r["moving_weighted"] + r["moving_unweighted"]]
    lines += ["", f"Problems whose Levenberg–Marquardt iteration was still moving after its {s['iterations']} "
              f"iterations (their estimates count where it stopped; `self_calibrate` warns of them): "
              f"{moving['weighted']} weighted and {moving['unweighted']} unweighted of {s['trials'] * len(rows)} each"
              + (f", at σ = {', '.join(levels)} px." if levels else ".")]
    lines += [""] + [f"![{name}]({name})" for name in result["figures"]] + [""]
    return "\n".join(lines)
