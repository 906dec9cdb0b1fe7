"""Learning per-correspondence weights for relative pose, trained through the SVD.

A small MLP scores each correspondence; its weights enter a weighted normalised 8-point
algorithm in normalised camera coordinates (E directly, K known), E is projected onto the
essential matrices (singular values (1, 1, 0)), and (R, t) are extracted from the projected E
by R = U W Vᵀ / U Wᵀ Vᵀ, t = ±U[:, 2] with cheirality. The loss is the pose error (rotation
geodesic angle + sign-invariant translation direction angle), so every gradient passes
through three SVDs: the null vector of the N×9 design matrix, the essential projection, and
the decomposition of the projected E.

The last SVD is of a matrix whose singular values are (1, 1, 0) up to rounding: the computed
s_1 and s_2 are often exactly equal, and there torch.linalg.svd's backward divides by
s_1² − s_2² = 0. The script trains the same pipeline twice — same seed, same initial MLP,
same batches — once with torch_svdjac.svd and once with torch.linalg.svd, the only
difference being the svd function. (Modular code hits this case: an "essential projection"
followed by a "decompose E" step, as in kornia's motion_from_essential. Reusing the
projection's factors for R would sidestep it for torch, whose backward would then divide by the
noise-sized gap s_1 − s_2 of the unprojected estimate.) torch's gradient is NaN exactly where the
computed s_1 == s_2 (about one decomposition in six here; with three stages, ~40 % of the
problems), and elsewhere it is rounding noise divided by a gap of ~1e-16: the script checks
torch_svdjac's gradient against central differences and reports how far torch's is from it.

Data: synthetic scenes (torch_svdjac.geometry.make_scene: random small rotation, sideways and
forward translation, depths 4–10 baselines, 640×480, f = 800), Gaussian pixel noise with std
drawn in [0.5, 1] px per scene, and a fraction (drawn in [0.3, 0.4] per scene) of outliers
whose second point is replaced by a uniformly random pixel.

Features of a correspondence, all computed from the correspondences alone (no ground truth):
its normalised coordinates in both images, and the sorted distances between its image
motion (x2 − x1, in pixels) and that of its k nearest neighbours in image 1 — inliers move
like their neighbours, random outliers do not. The model then refines its weights twice,
adding as a feature the Sampson distance (pixels) of each correspondence to the previous
stage's essential matrix (iterative reweighting, as in Ranftl & Koltun, ECCV 2018); every
stage's pose is in the loss. The neighbour feature carries the outlier information: with the
coordinates and residuals alone the model does not learn here (it stays near the ~40° of the
uniform-weight 8-point), since iterative reweighting from a 35 %-outlier least-squares start
does not converge.

Run:  python examples/train_relative_pose.py [--epochs E] [--seed S] [--quick]
"""
from __future__ import annotations

import argparse
import copy
import math
import time

import torch
from torch import nn

import torch_svdjac
from torch_svdjac.geometry import add_noise, make_scene

DTYPE = torch.float64
W = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=DTYPE)
K_NEIGHBOURS = 8


# ----------------------------------------------------------------------------------------------
# data
# ----------------------------------------------------------------------------------------------
def make_dataset(n_scenes: int, n_points: int, outliers: tuple, sigma: tuple, gen: torch.Generator) -> dict:
    """``n_scenes`` noisy two-view problems with outliers: pixels, normalised coordinates, truth."""
    p1s, p2s, x1s, x2s, Rs, ts, inl = [], [], [], [], [], [], []
    for _ in range(n_scenes):
        s = make_scene(n_points=n_points, generator=gen, dtype=DTYPE)
        width, height = s.image_size
        u = torch.rand(2, generator=gen, dtype=DTYPE)
        noise = sigma[0] + (sigma[1] - sigma[0]) * float(u[0])
        ratio = outliers[0] + (outliers[1] - outliers[0]) * float(u[1])
        p1 = add_noise(s.points1, noise, generator=gen)
        p2 = add_noise(s.points2, noise, generator=gen)
        is_out = torch.rand(n_points, generator=gen, dtype=DTYPE) < ratio
        random_px = torch.rand(n_points, 2, generator=gen, dtype=DTYPE) * torch.tensor([width, height], dtype=DTYPE)
        p2 = torch.where(is_out[:, None], random_px, p2)
        x1 = _homogeneous(p1) @ torch.linalg.inv(s.K1).mT  # normalised camera coordinates
        x2 = _homogeneous(p2) @ torch.linalg.inv(s.K2).mT
        for store, value in ((p1s, p1), (p2s, p2), (x1s, x1[:, :2]), (x2s, x2[:, :2]), (Rs, s.R), (ts, s.t), (inl, ~is_out)):
            store.append(value)
    focal = float(s.K1[0, 0])
    data = dict(p1=torch.stack(p1s), p2=torch.stack(p2s), x1=torch.stack(x1s), x2=torch.stack(x2s),
                R=torch.stack(Rs), t=torch.stack(ts), inlier=torch.stack(inl), focal=focal)
    data["features"] = correspondence_features(data["p1"], data["p2"], data["x1"], data["x2"])
    return data


def correspondence_features(p1, p2, x1, x2, k: int = K_NEIGHBOURS):
    """(B, N, 4 + k): normalised coordinates and log sorted motion differences to the k nearest
    neighbours in image 1 (pixels). Computable at test time: uses the correspondences only."""
    flow = p2 - p1
    d = torch.cdist(p1, p1)
    d.diagonal(dim1=-2, dim2=-1).fill_(math.inf)
    idx = d.topk(k, dim=-1, largest=False).indices  # (B, N, k)
    B, N = idx.shape[:2]
    neighbour_flow = torch.gather(flow[:, None].expand(B, N, N, 2), 2, idx[..., None].expand(B, N, k, 2))
    diff = (neighbour_flow - flow[:, :, None]).norm(dim=-1).sort(-1).values
    return torch.cat([x1, x2, torch.log1p(diff / 4.0)], -1)


def batches(n: int, batch_size: int, gen: torch.Generator):
    perm = torch.randperm(n, generator=gen)
    return [perm[i:i + batch_size] for i in range(0, n - batch_size + 1, batch_size)]


def subset(data: dict, idx) -> dict:
    return {k: (v[idx] if torch.is_tensor(v) else v) for k, v in data.items()}


# ----------------------------------------------------------------------------------------------
# the geometric pipeline; every SVD goes through `svd`
# ----------------------------------------------------------------------------------------------
def _homogeneous(x):
    return torch.cat([x, torch.ones_like(x[..., :1])], -1)


def _weighted_normalizing_transform(x, w):
    """Hartley's T (B, 3, 3) with weighted centroid and weighted mean distance √2."""
    wn = w / w.sum(-1, keepdim=True)
    c = (wn[..., None] * x).sum(-2)
    scale = 2.0**0.5 / (wn * (x - c[..., None, :]).norm(dim=-1)).sum(-1)
    zero, one = torch.zeros_like(scale), torch.ones_like(scale)
    return torch.stack([torch.stack([scale, zero, -scale * c[..., 0]], -1),
                        torch.stack([zero, scale, -scale * c[..., 1]], -1),
                        torch.stack([zero, zero, one], -1)], -2)


def weighted_essential_8point(x1, x2, w, svd):
    """E (B, 3, 3) from normalised coordinates (B, N, 2) and weights (B, N): the weighted
    normalised 8-point null vector, then the projection onto essential matrices
    E = U diag(1, 1, 0) Vᵀ (the closest one in Frobenius norm, up to scale)."""
    T1, T2 = _weighted_normalizing_transform(x1, w), _weighted_normalizing_transform(x2, w)
    h1, h2 = _homogeneous(x1) @ T1.mT, _homogeneous(x2) @ T2.mT
    A = (h2[..., :, None] * h1[..., None, :]).flatten(-2) * w[..., None]  # x2ᵀ E x1 = A vec(E)
    _, _, Vh = svd(A, full_matrices=A.shape[-2] < 9)
    E0 = T2.mT @ Vh[..., 8, :].reshape(-1, 3, 3) @ T1
    U, _, Vh = svd(E0)
    return (U * torch.tensor([1.0, 1.0, 0.0], dtype=U.dtype)[..., None, :]) @ Vh


def sampson_pixels(E, x1, x2, focal: float):
    """|Sampson distance| (B, N) of each correspondence to E, in pixels (square pixels, focal f)."""
    h1, h2 = _homogeneous(x1), _homogeneous(x2)
    Ex1, Etx2 = h1 @ E.mT, h2 @ E
    num = (h2 * Ex1).sum(-1)
    den = Ex1[..., :2].pow(2).sum(-1) + Etx2[..., :2].pow(2).sum(-1)
    return focal * num.abs() / den.clamp_min(1e-30).sqrt()


def _det3(M):
    """det of (..., 3, 3) by the triple product (cheaper than an LU for tiny batches)."""
    return (torch.linalg.cross(M[..., 0, :], M[..., 1, :]) * M[..., 2, :]).sum(-1)


def pose_from_essential(E, x1, x2, w, svd):
    """(R (B, 3, 3), t (B, 3)) from E by its own SVD: R = U W Vᵀ or U Wᵀ Vᵀ with
    det U = det V = +1, t = ±U[:, 2], the candidate with the largest weight of correspondences
    in front of both cameras (the choice is discrete, the chosen candidate differentiable)."""
    U, _, Vh = svd(E)
    one = torch.ones_like(U[..., 0, 0])
    U = U * torch.stack([one, one, torch.sign(_det3(U.detach()))], -1)[..., None, :]
    V = Vh.mT * torch.stack([one, one, torch.sign(_det3(Vh.detach()))], -1)[..., None, :]
    Wt = W.to(U.dtype)
    RW, RWt, t = U @ Wt @ V.mT, U @ Wt.mT @ V.mT, U[..., 2]
    cand_R = torch.stack([RW, RW, RWt, RWt], 1)  # (B, 4, 3, 3)
    cand_t = torch.stack([t, -t, t, -t], 1)  # (B, 4, 3)
    with torch.no_grad():  # depths z1 x1, z2 x2 with z2 x2 = R (z1 x1) + t, least squares
        h1, h2 = _homogeneous(x1), _homogeneous(x2)
        a = torch.einsum("bcij,bnj->bcni", cand_R, h1)  # R x1 (B, 4, N, 3)
        b = h2[:, None]
        aa, bb, ab = (a * a).sum(-1), (b * b).sum(-1), (a * b).sum(-1)
        at, bt = (a * cand_t[:, :, None]).sum(-1), (b * cand_t[:, :, None]).sum(-1)
        det = aa * bb - ab * ab  # 2×2 normal equations of z1 (R x1) − z2 x2 = −t
        z1, z2 = (ab * bt - bb * at) / det, (aa * bt - ab * at) / det
        front = ((z1 > 0) & (z2 > 0)).to(w.dtype)
        best = (front * w.detach()[:, None]).sum(-1).argmax(1)
    rows = torch.arange(E.shape[0])
    return cand_R[rows, best], cand_t[rows, best]


def rotation_error(R, R_true):
    """Geodesic angle (radians) between rotations, by atan2 (smooth away from 0 and π)."""
    M = R.mT @ R_true
    trace = M.diagonal(dim1=-2, dim2=-1).sum(-1)
    v = torch.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1)
    return torch.atan2(v.norm(dim=-1) / 2, (trace - 1) / 2)


def translation_error(t, t_true):
    """Angle (radians) between translation directions, sign-invariant."""
    return torch.atan2(torch.linalg.cross(t, t_true).norm(dim=-1), (t * t_true).sum(-1).abs())


# ----------------------------------------------------------------------------------------------
# the model
# ----------------------------------------------------------------------------------------------
def mlp(n_in: int, hidden: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, 1))


class WeightNet(nn.Module):
    """Per-correspondence weights: an MLP on the features, then ``refinements`` steps of an MLP
    that also sees the log Sampson distance to the previous stage's E and the previous logit."""

    def __init__(self, n_features: int, hidden: int = 32, refinements: int = 2):
        super().__init__()
        self.initial = mlp(n_features, hidden)
        self.refine = mlp(n_features + 2, hidden)
        self.refinements = refinements

    def forward(self, data: dict, svd, logit=None):
        """The list of per-stage ``(weights, E, R, t)``; ``logit`` replaces the initial MLP's."""
        f, x1, x2 = data["features"], data["x1"], data["x2"]
        logit = self.initial(f).squeeze(-1) if logit is None else logit
        stages = []
        for k in range(self.refinements + 1):
            w = torch.sigmoid(logit)
            E = weighted_essential_8point(x1, x2, w, svd)
            R, t = pose_from_essential(E, x1, x2, w, svd)
            stages.append((w, E, R, t))
            if k < self.refinements:
                r = sampson_pixels(E, x1, x2, data["focal"])
                logit = self.refine(torch.cat([f, torch.log1p(r)[..., None], logit[..., None]], -1)).squeeze(-1)
        return stages


def problem_losses(stages, data):
    """(B,): per problem, the sum over stages of rotation + translation angle (radians)."""
    return sum(rotation_error(R, data["R"]) + translation_error(t, data["t"]) for _, _, R, t in stages)


def pose_loss(stages, data):
    """The training loss: the batch mean of :func:`problem_losses`."""
    return problem_losses(stages, data).mean()


@torch.no_grad()
def evaluate(model, data, svd=torch_svdjac.svd, chunk: int = 128):
    """Median/mean/90th-percentile rotation and median/mean translation errors (degrees) of the
    final stage of ``model``, or of one 8-point with weights "uniform" (all 1) or "oracle" (the
    true inlier mask: the 8-point on the inliers only, what perfect weights would give)."""
    rot, tra = [], []
    for i in range(0, data["x1"].shape[0], chunk):
        d = subset(data, slice(i, i + chunk))
        if isinstance(model, str):
            w = torch.ones(d["x1"].shape[:2], dtype=DTYPE) if model == "uniform" else d["inlier"].to(DTYPE)
            R, t = pose_from_essential(weighted_essential_8point(d["x1"], d["x2"], w, svd), d["x1"], d["x2"], w, svd)
        else:
            _, _, R, t = model(d, svd)[-1]
        rot.append(rotation_error(R, d["R"]).rad2deg())
        tra.append(translation_error(t, d["t"]).rad2deg())
    rot, tra = torch.cat(rot), torch.cat(tra)
    return dict(rot_median=float(rot.median()), rot_mean=float(rot.mean()), rot_p90=float(rot.quantile(0.9)),
                t_median=float(tra.median()), t_mean=float(tra.mean()))


def _format(name, m):
    return (f"  {name:<34} rotation median {m['rot_median']:7.3f}°  mean {m['rot_mean']:7.3f}°  p90 {m['rot_p90']:7.3f}°"
            f" | translation median {m['t_median']:7.3f}°  mean {m['t_mean']:7.3f}°")


def train(model, data, svd, *, epochs: int, batch_size: int, lr: float, seed: int, log, log_every: int = 1,
          stop_after_nan: int = 0):
    """Adam (cosine schedule) on the pose loss; returns the per-step history (loss, gradient finite).
    With ``stop_after_nan`` (the torch.linalg.svd run) the first steps and those around the first
    non-finite gradient are logged, and training stops that many steps after it."""
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs))
    order = torch.Generator().manual_seed(seed + 1)  # the batch order: the same for every svd
    history, step, nan_seen = [], 0, None
    for epoch in range(epochs):
        epoch_losses = []
        for idx in batches(data["x1"].shape[0], batch_size, order):
            step += 1
            batch = subset(data, idx)
            opt.zero_grad()
            try:
                loss = pose_loss(model(batch, svd), batch)
                loss.backward()
                loss_value = float(loss.detach())
            except (RuntimeError, ValueError) as e:  # torch.linalg.svd refuses non-finite input
                loss_value, loss = math.nan, None
                if nan_seen is not None and step == nan_seen + 1:
                    log(f"    step {step}: forward failed: {str(e).splitlines()[0]}")
            grads = [p.grad for p in model.parameters() if p.grad is not None]
            finite = loss is not None and all(bool(torch.isfinite(g).all()) for g in grads)
            history.append(dict(step=step, loss=loss_value, grad_finite=finite))
            epoch_losses.append(loss_value)
            if stop_after_nan and (step <= 3 or nan_seen is not None or not finite):
                log(f"    step {step}: loss {loss_value:.4f}, gradient finite: {finite}")
            if stop_after_nan and not finite and nan_seen is None:
                nan_seen = step
                if loss is not None:
                    bad = sum(int((~torch.isfinite(g)).sum()) for g in grads)
                    log(f"    step {step}: {bad} of {sum(g.numel() for g in grads)} gradient entries are NaN/inf")
            if loss is not None:
                opt.step()
            if nan_seen is not None:
                if step == nan_seen:
                    params_finite = all(bool(torch.isfinite(p).all()) for p in model.parameters())
                    log(f"    after that optimizer step the MLP parameters are finite: {params_finite}")
                if step >= nan_seen + stop_after_nan:
                    log(f"    stopping the torch.linalg.svd run at step {step}: every later step is the same")
                    return history
        sched.step()
        if epoch == 0 or (epoch + 1) % log_every == 0:
            log(f"    epoch {epoch + 1:3d}/{epochs}: mean training loss {sum(epoch_losses) / len(epoch_losses):.4f} rad"
                f"  (steps {step}, lr {sched.get_last_lr()[0]:.2e})")
    return history


def per_problem_gradients(model, data, svd, chunk: int = 128):
    """The gradient of each problem's pose loss with respect to its own initial logits (B, N)
    (problems do not interact, so row b is problem b's), and per problem whether the computed
    s_1 == s_2 exactly in `svd`'s factorisation of some stage's projected E."""
    grads, ties = [], []
    for i in range(0, data["x1"].shape[0], chunk):
        d = subset(data, slice(i, i + chunk))
        logit = model.initial(d["features"]).squeeze(-1).detach().requires_grad_()
        stages = model(d, svd, logit=logit)
        problem_losses(stages, d).sum().backward()
        grads.append(logit.grad)
        with torch.no_grad():
            S = torch.stack([svd(E.detach()).S for _, E, _, _ in stages])  # (stages, B, 3)
        ties.append((S[..., 0] == S[..., 1]).any(0))
    return torch.cat(grads), torch.cat(ties)


def gradient_diagnostic(model, data, log):
    """Where torch.linalg.svd's gradient is NaN, and how far it is from torch_svdjac's elsewhere."""
    g_torch, ties = per_problem_gradients(model, data, torch.linalg.svd)
    g_ours, _ = per_problem_gradients(model, data, torch_svdjac.svd)
    bad = ~torch.isfinite(g_torch).all(-1)
    n = bad.numel()
    log(f"    at the initial MLP, per training problem: computed s1 == s2 exactly in {int(ties.sum())} of {n} "
        f"({float(ties.double().mean()):.0%}); NaN gradient in {int(bad.sum())} ({int((bad & ties).sum())} of them at "
        f"those ties); torch_svdjac's gradient finite in {int(torch.isfinite(g_ours).all(-1).sum())} of {n}")
    ok = ~bad
    rel = (g_torch[ok] - g_ours[ok]).norm(dim=-1) / g_ours[ok].norm(dim=-1).clamp_min(1e-300)
    # torch_svdjac's gradient against central differences of the loss along a random direction
    with torch.no_grad():
        d = subset(data, slice(0, 64))
        logit = model.initial(d["features"]).squeeze(-1)
        v = torch.randn(logit.shape, generator=torch.Generator().manual_seed(0), dtype=logit.dtype)
        h = 1e-6
        fd = (problem_losses(model(d, torch_svdjac.svd, logit=logit + h * v), d)
              - problem_losses(model(d, torch_svdjac.svd, logit=logit - h * v), d)) / (2 * h)
        fd_err = float(((g_ours[:64] * v).sum(-1) - fd).abs().max() / fd.abs().max())
    log(f"    torch_svdjac's directional derivatives vs central differences (first {fd.numel()} problems): "
        f"max error {fd_err:.1e} (relative to the largest)")
    log(f"    where torch's gradient is finite, it differs from torch_svdjac's by (relative norm) median "
        f"{float(rel.median()):.1e}, max {float(rel.max()):.1e}: rounding noise divided by s1 - s2 ~ 1e-16")
    return dict(ties=int(ties.sum()), nan_problems=int(bad.sum()), nan_at_ties=int((bad & ties).sum()), problems=n,
                rel_diff_median=float(rel.median()), rel_diff_max=float(rel.max()), fd_error=fd_err)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[2:]))
    parser.add_argument("--epochs", type=int, default=None, help="training epochs (default 20, --quick 8)")
    parser.add_argument("--train-scenes", type=int, default=None, help="training problems (default 1024, --quick 384)")
    parser.add_argument("--test-scenes", type=int, default=None, help="held-out problems (default 512, --quick 256)")
    parser.add_argument("--points", type=int, default=100, help="correspondences per problem (default 100)")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="a smaller run (well under a minute on 2 cores)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch CPU threads (default 1: the tensors are small, extra threads mostly add overhead)")
    args = parser.parse_args(argv)
    # an explicit 0 is an error, not "the default" (``args.epochs or 20`` had run 20 epochs)
    epochs = args.epochs if args.epochs is not None else (8 if args.quick else 20)
    n_train = args.train_scenes if args.train_scenes is not None else (384 if args.quick else 1024)
    n_test = args.test_scenes if args.test_scenes is not None else (256 if args.quick else 512)
    for flag, value, low in (("--epochs", epochs, 1), ("--train-scenes", n_train, 1), ("--test-scenes", n_test, 1),
                             ("--points", args.points, K_NEIGHBOURS + 1), ("--batch-size", args.batch_size, 1),
                             ("--threads", args.threads, 1)):
        if value < low:
            why = f" (each point's features look at its {K_NEIGHBOURS} nearest neighbours)" if flag == "--points" else ""
            parser.error(f"{flag} must be at least {low}{why}, got {value}")
    if not (math.isfinite(args.lr) and args.lr > 0):
        parser.error(f"--lr must be a positive finite number, got {args.lr}")
    torch.set_num_threads(args.threads)
    outliers, sigma = (0.3, 0.4), (0.5, 1.0)
    start = time.perf_counter()
    log = lambda s: print(s, flush=True)  # noqa: E731

    torch.manual_seed(args.seed)
    train_data = make_dataset(n_train, args.points, outliers, sigma, torch.Generator().manual_seed(args.seed))
    test_data = make_dataset(n_test, args.points, outliers, sigma, torch.Generator().manual_seed(args.seed + 10_000))
    log(f"data: {n_train} training / {n_test} held-out problems, {args.points} correspondences each, "
        f"outliers {outliers[0]:.0%}–{outliers[1]:.0%} (measured {1 - float(test_data['inlier'].double().mean()):.1%} held out), "
        f"pixel noise {sigma[0]}–{sigma[1]} px")
    model = WeightNet(train_data["features"].shape[-1]).to(DTYPE)
    initial_state = copy.deepcopy(model.state_dict())
    n_params = sum(p.numel() for p in model.parameters())
    log(f"model: per-correspondence MLP ({n_params} parameters), {model.refinements} reweighting stages; "
        f"seed {args.seed}, {epochs} epochs of batches of {args.batch_size}")

    results = {"uniform": evaluate("uniform", test_data), "initial": evaluate(model, test_data),
               "oracle": evaluate("oracle", test_data)}
    log("held-out errors before training:")
    log(_format("uniform weights (plain 8-point)", results["uniform"]))
    log(_format("untrained MLP", results["initial"]))
    log(_format("oracle weights (inliers = 1)", results["oracle"]))

    # --- torch.linalg.svd: the same pipeline, seed, initial MLP and batches --------------------
    log("\n[torch.linalg.svd] training the same pipeline with torch.linalg.svd as the svd:")
    diagnostic = gradient_diagnostic(model, train_data, log)
    model.zero_grad(set_to_none=True)
    torch_model = WeightNet(train_data["features"].shape[-1]).to(DTYPE)
    torch_model.load_state_dict(initial_state)
    t0 = time.perf_counter()
    torch_hist = train(torch_model, train_data, torch.linalg.svd, epochs=epochs, batch_size=args.batch_size,
                       lr=args.lr, seed=args.seed, log=log, log_every=max(1, epochs // 10), stop_after_nan=2)
    first_nan = next((h["step"] for h in torch_hist if not h["grad_finite"]), None)
    nan_loss = next((h["step"] for h in torch_hist if math.isnan(h["loss"])), None)
    results["torch"] = dict(first_nan_grad_step=first_nan, first_nan_loss_step=nan_loss, history=torch_hist,
                            diagnostic=diagnostic,
                            params_finite=all(bool(torch.isfinite(p).all()) for p in torch_model.parameters()))
    log(f"    result: first NaN gradient at step {first_nan}, first NaN loss at step {nan_loss}; "
        f"parameters finite: {results['torch']['params_finite']}  ({time.perf_counter() - t0:.1f} s)")

    # --- torch_svdjac.svd -----------------------------------------------------------------------
    log("\n[torch_svdjac.svd] training:")
    t0 = time.perf_counter()
    hist = train(model, train_data, torch_svdjac.svd, epochs=epochs, batch_size=args.batch_size, lr=args.lr,
                 seed=args.seed, log=log, log_every=max(1, epochs // 10))
    n_nonfinite = sum(not h["grad_finite"] for h in hist)
    log(f"    step 1: loss {hist[0]['loss']:.4f} (the torch.linalg.svd run's step 1: {torch_hist[0]['loss']:.4f}: "
        f"same model, same batch, same forward)")
    log(f"    {len(hist)} steps in {time.perf_counter() - t0:.1f} s, non-finite gradients: {n_nonfinite}")
    results["svdjac"] = dict(history=hist, nonfinite_steps=n_nonfinite, epochs=epochs)
    results["trained"] = evaluate(model, test_data)

    log("\nheld-out errors:")
    log(_format("uniform weights (plain 8-point)", results["uniform"]))
    log(_format("untrained MLP", results["initial"]))
    log(_format("trained with torch_svdjac.svd", results["trained"]))
    log(_format("oracle weights (inliers = 1)", results["oracle"]))
    if results["torch"]["params_finite"]:
        results["torch_trained"] = evaluate(torch_model, test_data, svd=torch.linalg.svd)
        log(_format("trained with torch.linalg.svd", results["torch_trained"]))
    else:
        log(f"  {'trained with torch.linalg.svd':<34} NaN: its parameters are NaN from step {first_nan} on")
    ok = results["trained"]["rot_median"] < 2.0
    log(f"\nmedian held-out rotation error with torch_svdjac: {results['trained']['rot_median']:.3f}° "
        f"({'<' if ok else '>='} 2°); torch.linalg.svd: "
        + (f"NaN gradient at step {first_nan}" if first_nan else "no NaN gradient")
        + f".  total {time.perf_counter() - start:.1f} s")
    return results


if __name__ == "__main__":
    main()
