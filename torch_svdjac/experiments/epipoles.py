"""Paper §3.2 (Figs. 3–4): are the epipoles' analytical covariances right?

640×480 images, epipoles at (458.123, 384.11) in image 1 and (526, 402) in image 2, noisy
correspondences at several σ. For each σ: Monte-Carlo estimates of both epipoles by the
normalised 8-point algorithm (the paper: a non-linear estimator), the statistical covariance
(of those estimates) and the analytical one (Eq. 10 through torch_svdjac.svd, Λ_F from the
8-point algorithm's Jacobian) twice — at the noise-free points (the first-order theory) and,
as the paper does, at the F of one randomly chosen noisy sample — and the fraction of estimates
inside each covariance's 75 % ellipse (k = 1.665; ideally 0.75), centred at the mean estimate.
Over all trials, each with the covariance at its own noisy F (what a user with one image pair
gets): the fraction whose own ellipse, centred at its estimate, holds the true epipole, and the
distribution of the trace ratio.
"""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Sequence

import torch

from ..geometry import add_noise, epipoles_with_covariance, fundamental_8point, fundamental_with_covariance, make_scene
from ..linalg import svd
from ..uncertainty import chi2_radius, coverage
from ._io import level_generator, pyplot, write_rows

QUICK = {"sigmas": [0.1, 0.5, 1.0, 1.5, 2.0], "trials": 200}
FULL = {"sigmas": [round(0.1 * i, 1) for i in range(1, 21)], "trials": 1000}
EPIPOLES = ((458.123, 384.11), (526.0, 402.0))
N_POINTS = 50


def run(sigmas: Sequence[float], trials: int, seed: int, out: Path, progress) -> Dict:
    scene = make_scene(n_points=N_POINTS, epipoles=EPIPOLES, generator=torch.Generator().manual_seed(seed))
    rows: List[Dict] = []
    clouds = {}
    for sigma in progress(list(sigmas), desc="epipoles: noise levels"):
        gen = level_generator("epipoles", seed, sigma)
        pick = level_generator("epipoles-pick", seed, sigma)  # the paper's noisy sample (apart from gen's stream)
        F, cov_F = fundamental_with_covariance(scene.points1[None], scene.points2[None], sigma=sigma)
        analytical = epipoles_with_covariance(F, cov_F)
        p1 = add_noise(scene.points1, sigma, n_samples=trials, generator=gen)
        p2 = add_noise(scene.points2, sigma, n_samples=trials, generator=gen)
        j = int(torch.randint(trials, (1,), generator=pick))
        # the analytical covariance at every trial's own F: the paper's protocol takes draw j;
        # all draws give its distribution, and whether each draw's own ellipse (centred at its
        # estimate) holds the true epipole, which is what a user with one image pair relies on
        every = epipoles_with_covariance(*fundamental_with_covariance(p1, p2, sigma=sigma))
        U, _, Vh = svd(fundamental_8point(p1, p2))
        row = {"sigma": sigma}
        for name, e, cov, cov_every, est, truth in (
            ("e1", Vh[:, 2], analytical.cov_e1[0], every.cov_e1, every.e1, analytical.e1[0]),
            ("e2", U[:, :, 2], analytical.cov_e2[0], every.cov_e2, every.e2, analytical.e2[0]),
        ):
            px = e[:, :2] / e[:, 2:]
            mean, stat = px.mean(0), torch.cov(px.T)  # ellipses centred at the mean estimate (Eq. 14's E[y])
            ratios = cov_every.diagonal(dim1=-2, dim2=-1).sum(-1) / stat.trace()
            d = truth - est
            own = (d[:, None, :] @ torch.linalg.solve(cov_every, d[:, :, None])).flatten() <= chi2_radius(0.75, 2) ** 2
            row[f"{name}_statistical"] = coverage(px, mean, stat)
            row[f"{name}_analytical"] = coverage(px, mean, cov)
            row[f"{name}_trace_ratio"] = float(cov.trace() / stat.trace())
            row[f"{name}_analytical_noisy"] = coverage(px, mean, cov_every[j])
            row[f"{name}_trace_ratio_noisy"] = float(ratios[j])
            row[f"{name}_trace_ratio_draws_median"] = float(ratios.median())
            row[f"{name}_trace_ratio_draws_above_1"] = float((ratios > 1).double().mean())
            row[f"{name}_own_ellipse_coverage"] = float(own.double().mean())
            clouds[(name, sigma)] = (px, mean, stat, cov)
        rows.append(row)
    write_rows(rows, out / "epipoles.csv")
    figures = _figures(rows, clouds, out)
    return {"rows": rows, "figures": figures, "settings": {"trials": trials, "points": N_POINTS, "epipoles": EPIPOLES, "seed": seed}}


def _ellipse(mean, cov, k):
    evals, evecs = torch.linalg.eigh(cov)
    t = torch.linspace(0, 2 * torch.pi, 200, dtype=cov.dtype)
    circle = torch.stack([t.cos(), t.sin()])
    return (mean[:, None] + k * evecs @ (evals.clamp_min(0).sqrt()[:, None] * circle)).numpy()


def _figures(rows, clouds, out: Path) -> List[str]:
    plt = pyplot()

    names = []
    sig = [r["sigma"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, e in zip(axes, ("e1", "e2")):
        ax.plot(sig, [r[f"{e}_statistical"] for r in rows], "o-", label="statistical")
        ax.plot(sig, [r[f"{e}_analytical"] for r in rows], "s-", label="analytical (Eq. 10), noise-free F")
        ax.plot(sig, [r[f"{e}_analytical_noisy"] for r in rows], "^:", label="analytical, one noisy F (the paper's)")
        ax.plot(sig, [r[f"{e}_own_ellipse_coverage"] for r in rows], "d-.", label="truth in each trial's own ellipse")
        ax.axhline(0.75, color="grey", lw=0.8, ls="--")
        ax.set(xlabel="noise σ (pixels)", ylabel="fraction inside the 75 % ellipse", title=e, ylim=(0.4, 1.0))
        ax.legend()
    fig.tight_layout()
    fig.savefig(out / "epipoles_coverage.png", dpi=120)
    plt.close(fig)
    names.append("epipoles_coverage.png")

    k = chi2_radius(0.75, 2)
    levels = [s for s in sig if any(abs(s - x) < 1e-9 for x in (0.1, 1.0, 2.0))] or sig[:1]
    fig, axes = plt.subplots(len(levels), 2, figsize=(10, 4 * len(levels)), squeeze=False)
    for row_axes, s in zip(axes, levels):
        for ax, e in zip(row_axes, ("e1", "e2")):
            px, mean, stat, cov = clouds[(e, s)]
            ax.plot(px[:, 0].numpy(), px[:, 1].numpy(), ".", color="0.7", ms=2)
            for c, style, label in ((stat, "-", "statistical"), (cov, "--", "analytical")):
                xy = _ellipse(mean, c, k)
                ax.plot(xy[0], xy[1], style, label=label)
            ax.set(title=f"{e}, σ = {s:g} px", xlabel="x (pixels)", ylabel="y (pixels)")
            ax.legend()
    fig.tight_layout()
    fig.savefig(out / "epipoles_ellipses.png", dpi=120)
    plt.close(fig)
    names.append("epipoles_ellipses.png")
    return names


def report(result: Dict) -> str:
    s = result["settings"]
    lines = [
        "## Epipole uncertainty (paper §3.2, Figs. 3–4)",
        "",
        f"{s['points']} correspondences, 640×480 images, epipoles at {s['epipoles'][0]} (image 1) and "
        f"{s['epipoles'][1]} (image 2), {s['trials']} Monte-Carlo trials per noise level, seed {s['seed']}. "
        "F by the normalised 8-point algorithm and Λ_F from its Jacobian (the paper: a non-linear "
        "estimator and the covariance of its reference [5]). Fraction of the Monte-Carlo estimates inside "
        "the 75 % ellipse (k = 1.665) of the statistical and of the analytical covariance (ideally 0.75), "
        "and the analytical / statistical trace ratio. The analytical covariance is computed at the "
        "noise-free points, and (\"noisy\") at the F of one randomly chosen noisy sample, as the paper "
        "does (one draw per level: its figures scatter with the draw).",
        "",
        "| σ (px) | e1 statistical | e1 analytical | e1 noisy | e1 trace ratio | e1 noisy trace ratio "
        "| e2 statistical | e2 analytical | e2 noisy | e2 trace ratio | e2 noisy trace ratio |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        cells = [f"{r['sigma']:g}"]
        for e in ("e1", "e2"):
            cells += [f"{r[f'{e}_statistical']:.3f}", f"{r[f'{e}_analytical']:.3f}", f"{r[f'{e}_analytical_noisy']:.3f}",
                      f"{r[f'{e}_trace_ratio']:.2f}", f"{r[f'{e}_trace_ratio_noisy']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Ellipses above are centred at the mean of the estimates (Eq. 14's E[y]). Over all trials, each "
        "with the analytical covariance at its own noisy F: the fraction of trials whose own 75 % ellipse, "
        "centred at its estimate, holds the true epipole (ideally 0.75), and the distribution of the trace "
        "ratio (its median, and the fraction of trials above 1).",
        "",
        "| σ (px) | e1 own ellipse | e1 median trace ratio | e1 ratio > 1 | e2 own ellipse | e2 median trace ratio | e2 ratio > 1 |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        cells = [f"{r['sigma']:g}"]
        for e in ("e1", "e2"):
            cells += [f"{r[f'{e}_own_ellipse_coverage']:.3f}", f"{r[f'{e}_trace_ratio_draws_median']:.2f}",
                      f"{r[f'{e}_trace_ratio_draws_above_1']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [""] + [f"![{name}]({name})" for name in result["figures"]] + [""]
    return "\n".join(lines)
