"""Paper §3.3: are the analytical covariances of the rigid motion (R, t) right?

A synthetic scene (640×480, f = 800, a random pose), noisy correspondences at several σ. For
each σ: Monte-Carlo estimates of (R, t) — normalised 8-point F, E = Kᵀ F K, R = U W Vᵀ or U Wᵀ Vᵀ
and t = ±U[:, 2] chosen by cheirality — and the analytical covariances (Eq. 10 through the SVD of
the essential matrix, whose two equal singular values torch.linalg.svd cannot differentiate)
at the noise-free points. Compared: fractions of the Monte-Carlo estimates inside the 75 %
ellipsoids (R as a rotation vector, 3 dof; t on the unit sphere, 2 dof) and trace ratios.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Sequence

import torch

from ..geometry import (
    add_noise,
    essential_from_fundamental_with_covariance,
    fundamental_8point,
    fundamental_with_covariance,
    make_scene,
    motion_with_covariance,
    relative_pose,
    rotation_vector,
    rotation_vector_covariance,
)
from ..uncertainty import coverage
from ._io import SettingsError, level_generator, pyplot, write_rows

QUICK = {"sigmas": [0.1, 0.5, 1.0, 1.5, 2.0], "trials": 200}
FULL = {"sigmas": [round(0.1 * i, 1) for i in range(1, 21)], "trials": 1000}
N_POINTS = 50
MIN_KEPT = 4  # trials kept per noise level and statistic: a 3 × 3 covariance needs 4
FEW_KEPT = 0.9  # the report warns where a statistic keeps fewer than this fraction of the trials


def run(sigmas: Sequence[float], trials: int, seed: int, out: Path, progress) -> Dict:
    scene = make_scene(n_points=N_POINTS, generator=torch.Generator().manual_seed(seed))
    K1, K2 = scene.K1, scene.K2
    rows: List[Dict] = []
    for sigma in progress(list(sigmas), desc="motion: noise levels"):
        gen = level_generator("motion", seed, sigma)
        F, cov_F = fundamental_with_covariance(scene.points1[None], scene.points2[None], sigma=sigma)
        E, cov_E = essential_from_fundamental_with_covariance(F, cov_F, K1, K2)
        pose = motion_with_covariance(E, cov_E, scene.points1[None], scene.points2[None], K1, K2)
        cov_w = rotation_vector_covariance(pose.R, pose.cov_R)[0]

        p1 = add_noise(scene.points1, sigma, n_samples=trials, generator=gen)
        p2 = add_noise(scene.points2, sigma, n_samples=trials, generator=gen)
        Rs, ts = relative_pose(K2.T @ fundamental_8point(p1, p2) @ K1, p1, p2, K1, K2)
        omega = rotation_vector(Rs, pose.R[0])
        # At large σ a few trials land on the wrong side of a gross error: R off by more than
        # 0.5 rad (the twisted pair) or t in the wrong hemisphere (t flipped), outside any
        # first-order model. Each statistic leaves out its own: a flipped t with a right R (most
        # of them, cheirality ties or near-ties) counts for R.
        kept = {"R": omega.norm(dim=-1) < 0.5, "t": (ts @ pose.t[0]) > 0}
        row: Dict = {"sigma": sigma, "R_left_out": int((~kept["R"]).sum()), "t_left_out": int((~kept["t"]).sum())}
        for name, x, cov in (("R", omega, cov_w), ("t", ts, pose.cov_t[0])):
            ok = kept[name]
            if int(ok.sum()) < MIN_KEPT:
                raise SettingsError(
                    f"motion: at σ = {sigma:g} px only {int(ok.sum())} of {trials} trials have {name} within the "
                    f"first-order range, fewer than the {MIN_KEPT} a covariance needs: use smaller --sigmas or more --trials"
                )
            x = x[ok]
            mean, stat = x.mean(0), torch.cov(x.T)
            rank = 3 if name == "R" else 2  # t lives on the unit sphere
            row[f"{name}_statistical"] = coverage(x, mean, stat, rank=rank)
            row[f"{name}_analytical"] = coverage(x, mean, cov, rank=rank)
            row[f"{name}_trace_ratio"] = float(cov.trace() / stat.trace())
        row["R_rms_deg"] = float(omega[kept["R"]].norm(dim=-1).pow(2).mean().sqrt().rad2deg())
        row["t_rms_deg"] = float(torch.acos((ts[kept["t"]] @ pose.t[0]).clamp(-1, 1)).pow(2).mean().sqrt().rad2deg())
        rows.append(row)
    write_rows(rows, out / "motion.csv")
    figures = _figures(rows, out)
    return {"rows": rows, "figures": figures, "settings": {"trials": trials, "points": N_POINTS, "seed": seed}}


def _figures(rows, out: Path) -> List[str]:
    plt = pyplot()

    sig = [r["sigma"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for ax, name, title in ((axes[0], "R", "rotation (rotation vector, 3 dof)"), (axes[1], "t", "translation (sphere, 2 dof)")):
        ax.plot(sig, [r[f"{name}_statistical"] for r in rows], "o-", label="statistical")
        ax.plot(sig, [r[f"{name}_analytical"] for r in rows], "s-", label="analytical (Eq. 10)")
        ax.axhline(0.75, color="grey", lw=0.8, ls="--")
        ax.set(xlabel="noise σ (pixels)", ylabel="fraction inside the 75 % ellipsoid", title=title, ylim=(0.4, 1.0))
        ax.legend()
    for name, style in (("R", "o-"), ("t", "s-")):
        axes[2].plot(sig, [r[f"{name}_trace_ratio"] for r in rows], style, label=name)
    axes[2].axhline(1.0, color="grey", lw=0.8, ls="--")
    axes[2].set(xlabel="noise σ (pixels)", ylabel="trace analytical / Monte-Carlo", title="covariance size", ylim=(0.0, 1.5))
    axes[2].legend()
    fig.tight_layout()
    fig.savefig(out / "motion_coverage.png", dpi=120)
    plt.close(fig)
    return ["motion_coverage.png"]


def report(result: Dict) -> str:
    s = result["settings"]
    lines = [
        "## Rigid-motion uncertainty (paper §3.3)",
        "",
        f"{s['points']} correspondences, 640×480, f = 800, {s['trials']} Monte-Carlo trials per noise level, "
        f"seed {s['seed']}. Fractions of the Monte-Carlo (R, t) inside the 75 % ellipsoid of the statistical and of "
        "the analytical covariance (R as a rotation vector, 3 dof; t on the unit sphere, 2 dof), the analytical / "
        "Monte-Carlo trace ratio, and the RMS angular errors. Both ellipsoids are centred at the Monte-Carlo "
        "mean (the analytical one is taken at the noise-free points). Gross errors are counted and left "
        "out, each from its own statistic: rotations more than 0.5 rad off (the twisted pair) from R's, "
        "translations in the wrong hemisphere (t flipped) from t's.",
        "",
        "| σ (px) | R statistical | R analytical | R trace ratio | R RMS (°) | R left out | t statistical | t analytical | t trace ratio | t RMS (°) | t left out |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    few = []
    for r in result["rows"]:
        lines.append(
            f"| {r['sigma']:g} | {r['R_statistical']:.3f} | {r['R_analytical']:.3f} | {r['R_trace_ratio']:.2f} | "
            f"{r['R_rms_deg']:.3f} | {r['R_left_out']} | {r['t_statistical']:.3f} | {r['t_analytical']:.3f} | "
            f"{r['t_trace_ratio']:.2f} | {r['t_rms_deg']:.3f} | {r['t_left_out']} |"
        )
        few += [f"{name} at σ = {r['sigma']:g} px ({s['trials'] - r[f'{name}_left_out']} of {s['trials']})"
                for name in ("R", "t") if r[f"{name}_left_out"] > (1 - FEW_KEPT) * s["trials"]]
    if few:
        lines += ["", f"**Few trials kept**, below {FEW_KEPT:.0%}: {', '.join(few)}. There the noise is beyond the "
                  "first-order regime, and the statistics describe only the trials that stayed near the truth."]
    lines += [""] + [f"![{name}]({name})" for name in result["figures"]] + [""]
    return "\n".join(lines)
