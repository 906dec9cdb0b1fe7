"""Camera self-calibration from the simplified Kruppa equations, weighted by their variances
(paper §3.1, Eq. 12; Hartley 1997, Lourakis & Deriche).

With F = U diag(r, s, 0) Vᵀ and ω = A Aᵀ for the (common) intrinsic matrix A,

    ρ1 = r² v1ᵀωv1 / (u2ᵀωu2),   ρ2 = r s v1ᵀωv2 / (−u1ᵀωu2),   ρ3 = s² v2ᵀωv2 / (u1ᵀωu1)

are equal; the residuals are their differences (ρ1 − ρ2, ρ2 − ρ3, ρ1 − ρ3). The SVD of F goes
through :func:`torch_svdjac.svd`, so ∂ρ/∂F — the paper's use of its Jacobian — comes from
``torch.func.jacrev`` and gives each residual's variance from Λ_F (Eq. 10).
"""
from __future__ import annotations

import math
import numbers
import warnings
from typing import Optional, Tuple

import torch
from torch import Tensor

from ..linalg import svd
from ..uncertainty import _check_int
from ._checks import check_finite as _check_finite
from ._checks import check_float as _check_float
from ._checks import check_covariance, check_invertible
from ._checks import empty as _empty
from ._checks import check_nonzero as _check_nonzero
from ._checks import first_bad as _first_bad
from ._checks import mapped_by_vmap
from .epipolar import _caller_stacklevel, _check_rank2

__all__ = ["kruppa_residuals", "self_calibrate"]


def _intrinsics(theta: Tensor, scale: float) -> Tensor:
    """A (3, 3) from theta = (fx, fy, cx, cy) / scale (zero skew)."""
    fx, fy, cx, cy = (theta * scale).unbind(-1)
    z, o = torch.zeros_like(fx), torch.ones_like(fx)
    return torch.stack([torch.stack([fx, z, cx], -1), torch.stack([z, fy, cy], -1), torch.stack([z, z, o], -1)], -2)


def _residuals_one(Fflat: Tensor, A: Tensor) -> Tensor:
    U, S, Vh = svd(Fflat.reshape(3, 3) / Fflat.norm())
    w = A @ A.mT
    u1, u2, v1, v2 = U[:, 0], U[:, 1], Vh[0], Vh[1]
    r, s = S[0], S[1]
    rho1 = r * r * (v1 @ w @ v1) / (u2 @ w @ u2)
    rho2 = r * s * (v1 @ w @ v2) / (-(u1 @ w @ u2))
    rho3 = s * s * (v2 @ w @ v2) / (u1 @ w @ u1)
    return torch.stack([rho1 - rho2, rho2 - rho3, rho1 - rho3])


def _plausible(theta: Tensor, aspect: float) -> Tensor:
    """(B,) whether theta = (fx, fy, cx, cy) / width has focal lengths of 0.05–20 image widths and
    the principal point within one image size of the image."""
    f, c = theta[:, :2], theta[:, 2:]
    lo = torch.tensor([-1.0, -aspect], dtype=theta.dtype, device=theta.device)
    return ((f > 0.05) & (f < 20)).all(-1) & ((c > lo) & (c < 2 * -lo)).all(-1) & torch.isfinite(theta).all(-1)


def kruppa_residuals(F: Tensor, K: Tensor) -> Tensor:
    r"""The simplified Kruppa residuals ``(B, 3)`` of fundamental matrices ``F (B, 3, 3)`` for
    intrinsics ``K (B, 3, 3)`` or ``(3, 3)`` (the same camera in both views). Zero for the true
    K and a noise-free F; invariant to the scales of F and K.

    The ratios are 0/0 where u1ᵀωu2 = v1ᵀωv2 = 0: for ω = c·I, i.e. K a multiple of the
    identity, whatever F (the singular vectors are orthogonal), and for F with r = s, where the
    SVD's split of the pair is arbitrary. The residuals are meaningless there (inf, NaN or
    rounding); evaluate them at a K of pixel coordinates (f ≠ 1 or a principal point off 0).

    Raises:
        TypeError: ``F`` or ``K`` is not a float32 or float64 tensor, or their dtypes differ.
        ValueError: a wrong shape; non-finite entries; an F or K that is zero, an F of rank
            below 2, or a K that is singular (the message names the argument and the batch index).

    Example:
        >>> from torch_svdjac.geometry import make_scene
        >>> s = make_scene(n_points=10)
        >>> bool(kruppa_residuals(s.F[None], s.K1).abs().max() < 1e-12)
        True
    """
    op = "kruppa_residuals"
    _check_float(F, "F", op)
    _check_float(K, "K", op)
    if F.dim() != 3 or F.shape[-2:] != (3, 3):
        raise ValueError(f"kruppa_residuals(): argument 'F' must have shape (B, 3, 3), got {tuple(F.shape)}")
    if K.shape[-2:] != (3, 3) or (K.dim() == 3 and K.shape[0] != F.shape[0]) or K.dim() not in (2, 3):
        raise ValueError(f"kruppa_residuals(): argument 'K' must have shape (3, 3) or (B, 3, 3), got {tuple(K.shape)}")
    if F.dtype != K.dtype:
        raise TypeError(f"{op}(): arguments 'F' ({F.dtype}) and 'K' ({K.dtype}) must have the same dtype")
    _check_finite(F, "F", op, 1)
    _check_finite(K, "K", op, K.dim() - 2)
    F_scale = _check_nonzero(F, "F", op)
    K_scale = _check_nonzero(K, "K", op)
    _check_rank2(F, op, ties=False, consequence="the Kruppa equations need its two non-zero singular values")
    # The residuals are invariant to the scales of F and K: dividing by the (detached) max-abs
    # entries changes neither them nor their derivatives, and keeps |F| and K Kᵀ from under- or
    # overflowing (F ~ 1e-300, K ~ 1e200).
    K = K / K_scale[..., None, None]
    check_invertible(K, "K", op)
    if F.shape[0] == 0:  # torch.func.vmap does not map over an empty batch
        return _empty(F, 0, 3) + _empty(K, 0, 3)
    return torch.func.vmap(_residuals_one)((F / F_scale[:, None, None]).flatten(-2), K.expand(F.shape[0], 3, 3))


def self_calibrate(
    Fs: Tensor,
    cov_Fs: Optional[Tensor] = None,
    *,
    image_size: Tuple[int, int],
    init: Optional[Tensor] = None,
    iterations: int = 100,
) -> Tensor:
    r"""Intrinsics ``K (B, 3, 3)`` (zero skew: fx, fy, cx, cy) from P ≥ 2 fundamental matrices
    per problem, minimising the Kruppa residuals — weighted by their inverse variances
    ``1 / (∂π/∂F Λ_F ∂π/∂Fᵀ)`` (Eq. 12) when ``cov_Fs`` is given, unweighted otherwise — by a
    Levenberg–Marquardt iteration run on all B problems at once (as iteratively reweighted least
    squares: each iteration evaluates the variances at the current K and holds them fixed for
    its step, so Eq. 12's derivative through them is not followed). Steps are confined to plausible
    intrinsics (focal lengths 0.05–20 image widths, principal point within one image size of the
    image): the residuals flatten out as K grows, and noisy problems would otherwise diverge.

    Args:
        Fs: ``(B, P, 3, 3)`` fundamental matrices of P displacements of one camera.
        cov_Fs: ``(B, P, 9, 9)`` their covariances, or None.
        image_size: ``(width, height)``; parameters are scaled by the width, and the default
            start is f = width, principal point at the centre.
        init: ``(B, 3, 3)`` or ``(3, 3)`` starting intrinsics, read as ``K / K[2, 2]`` (K is
            defined up to scale; finite and invertible, with positive focal lengths after that
            division). Its skew and the other entries below the diagonal are not read.
        iterations: at most this many Levenberg–Marquardt steps (an int >= 0); a RuntimeWarning
            says when a problem was still moving after them.

    Raises:
        TypeError: a tensor argument that is not a float32 or float64 tensor, ``cov_Fs`` of another
            dtype than ``Fs``, ``image_size`` not a pair of numbers, ``iterations`` not an int.
        ValueError: a wrong shape, non-finite ``Fs``, ``cov_Fs`` or ``init``, a zero F or one of rank below 2, a
            ``cov_Fs`` that is not symmetric positive semi-definite, a singular ``init``, a
            non-positive ``image_size`` or starting focal length, negative ``iterations``,
            residuals that are not finite at the start (a degenerate F), or (float64) Fs whose
            residuals do not determine K at the start (pure translations, a repeated F) or at the
            solution (critical motions, e.g. rotations all about one axis).
        NotImplementedError: an input that requires grad while grad mode is on (K is computed
            as a constant: the iteration runs without autograd), or a call under torch.func.vmap.

    Example:
        >>> from torch_svdjac.geometry import make_scene
        >>> scenes = [make_scene(n_points=10, generator=torch.Generator().manual_seed(i)) for i in range(3)]
        >>> K = self_calibrate(torch.stack([s.F for s in scenes])[None], image_size=(640, 480))
        >>> [round(v, 3) for v in (K[0, 0, 0].item(), K[0, 1, 1].item(), K[0, 0, 2].item(), K[0, 1, 2].item())]
        [800.0, 800.0, 320.0, 240.0]
    """
    K, moving = _self_calibrate(Fs, cov_Fs, image_size, init, iterations)
    if bool(moving.any()):
        warnings.warn(
            f"self_calibrate(): the Levenberg-Marquardt iteration of {int(moving.sum())} of {moving.numel()} "
            f"problems (the first: {_first_bad(moving)}) was still moving after {iterations} iterations, and their "
            "estimates are where it stopped: raise 'iterations'",
            RuntimeWarning, stacklevel=_caller_stacklevel())
    return K


def _check_determined(J: Tensor, where: str, causes: str) -> None:
    """ValueError naming the first problem whose residuals' Jacobian ``J (B, 3P, 4)`` (float64,
    parameters in image widths) has rank below 4 to rounding: K is not determined there."""
    flat = ~(torch.linalg.svdvals(J)[:, -1] > 1e3 * torch.finfo(J.dtype).eps)
    if bool(flat.any()):
        raise ValueError(
            f"self_calibrate(): the fundamental matrices of problem {_first_bad(flat)} do not determine the "
            f"intrinsics {where} (the residuals' Jacobian has rank below 4 there): {causes}"
        )


def _self_calibrate(Fs: Tensor, cov_Fs: Optional[Tensor], image_size, init: Optional[Tensor],
                    iterations: int) -> Tuple[Tensor, Tensor]:
    """self_calibrate() without its warning: K, and the (B,) mask of the problems still moving
    when the iterations ran out."""
    op = "self_calibrate"
    if mapped_by_vmap(Fs, cov_Fs, init):
        raise NotImplementedError(
            "self_calibrate(): does not run under torch.func.vmap (its Levenberg-Marquardt iteration stops on "
            "data); pass the problems as the batch dim B instead"
        )
    _check_float(Fs, "Fs", op)
    if Fs.dim() != 4 or Fs.shape[-2:] != (3, 3) or Fs.shape[1] < 2:
        raise ValueError(f"self_calibrate(): argument 'Fs' must have shape (B, P, 3, 3) with P >= 2, got {tuple(Fs.shape)}")
    if cov_Fs is not None:
        _check_float(cov_Fs, "cov_Fs", op)
        if cov_Fs.shape != (*Fs.shape[:2], 9, 9):
            raise ValueError(f"self_calibrate(): argument 'cov_Fs' must have shape {(*Fs.shape[:2], 9, 9)}, got {tuple(cov_Fs.shape)}")
        if cov_Fs.dtype != Fs.dtype:
            raise TypeError(f"{op}(): arguments 'Fs' ({Fs.dtype}) and 'cov_Fs' ({cov_Fs.dtype}) must have the same dtype")
    _check_finite(Fs, "Fs", op, 2)
    F_scale = _check_nonzero(Fs, "Fs", op)
    _check_rank2(Fs, op, ties=False, name="Fs", consequence="the Kruppa equations need its two non-zero singular values")
    if cov_Fs is not None:
        _check_finite(cov_Fs, "cov_Fs", op, 2)
        check_covariance(cov_Fs, "cov_Fs", op)
    if (not isinstance(image_size, (tuple, list)) or len(image_size) != 2
            or not all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in image_size)):
        raise TypeError(f"{op}(): argument 'image_size' must be a pair (width, height) of numbers, got {image_size!r}")
    if not all(0 < v < math.inf for v in image_size):
        raise ValueError(f"{op}(): argument 'image_size' must be two finite positive numbers, got {image_size!r}")
    iterations = _check_int(iterations, "iterations", op, 0)
    B, P = Fs.shape[:2]
    if init is not None:
        _check_float(init, "init", op)
        if init.shape not in ((3, 3), (B, 3, 3)):
            raise ValueError(f"{op}(): argument 'init' must have shape (3, 3) or (B, 3, 3) = {(B, 3, 3)}, got {tuple(init.shape)}")
        _check_finite(init, "init", op, init.dim() - 2)
        check_invertible(init, "init", op)
    inputs = [t for t in (Fs, cov_Fs, init) if t is not None]
    if torch.is_grad_enabled() and any(t.requires_grad for t in inputs):
        raise NotImplementedError(
            "self_calibrate(): gives no gradients (its iteration runs without autograd, so K would come out "
            "as a constant); call it under torch.no_grad(), or on detached Fs"
        )
    width, height = image_size
    scale = float(width)
    if init is None:
        theta = torch.tensor([width, width, width / 2, height / 2], dtype=Fs.dtype, device=Fs.device).expand(B, 4) / scale
    else:
        # K is defined up to scale (ω = A Aᵀ enters the residuals as a ratio): read it as K / K[2, 2]
        A0 = init.to(dtype=Fs.dtype, device=Fs.device).expand(B, 3, 3)
        A0 = A0 / A0[:, 2:, 2:]
        theta = torch.stack([A0[:, 0, 0], A0[:, 1, 1], A0[:, 0, 2], A0[:, 1, 2]], -1) / scale
        if not bool((theta[:, :2] > 0).all() and torch.isfinite(theta).all()):
            raise ValueError(f"{op}(): argument 'init' must have K[..., 2, 2] != 0 and focal lengths K[..., 0, 0] and "
                             "K[..., 1, 1] of the sign of K[..., 2, 2]")
    theta = theta.clone()
    # The minimiser is invariant to the scale of each F and to a common scale of each problem's
    # covariances: both are taken out (as constants), so that neither |F| nor the weights
    # under- or overflow (Fs ~ 1e-200, covariances ~ 1e50 had stopped the iteration at its start).
    Fs = Fs / F_scale[..., None, None]
    if cov_Fs is not None:
        # cov_p / |F_p|², then divided by the problem's largest: in logarithms, since |F_p|²
        # alone under- or overflows (|F| ~ 1e±160)
        size = cov_Fs.abs().amax((-2, -1)).clamp_min(torch.finfo(Fs.dtype).tiny)  # (B, P)
        log_w = size.log() - 2 * F_scale.log()
        log_w = log_w - log_w.amax(1, keepdim=True)
        cov_Fs = cov_Fs / size[..., None, None] * log_w.exp()[..., None, None]
    aspect = height / width
    Fflat = Fs.flatten(-2)  # (B, P, 9)

    def residuals(th: Tensor, Fb: Tensor) -> Tensor:  # (4,), (P, 9) -> (3P,)
        return torch.func.vmap(_residuals_one, in_dims=(0, None))(Fb, _intrinsics(th, scale)).flatten()

    def weights(th: Tensor, Fb: Tensor, Cb: Tensor) -> Tensor:
        """1/σ per residual from Eq. 10 with ∂π/∂F by jacrev through the SVD."""
        J = torch.func.vmap(torch.func.jacrev(_residuals_one), in_dims=(0, None))(Fb, _intrinsics(th, scale))  # (P, 3, 9)
        var = (J @ Cb @ J.mT).diagonal(dim1=-2, dim2=-1).flatten()
        # a residual of (rounding-level) zero variance weighs 1/√eps more than the largest one,
        # not 1/√tiny (the rounding of J Λ Jᵀ is ~eps · max)
        floor = (torch.finfo(Fs.dtype).eps * var.amax()).clamp_min(torch.finfo(Fs.dtype).tiny)
        w = var.clamp_min(floor).rsqrt()
        return w / w.amax()  # a common factor changes nothing but keeps r · w from overflowing

    batched_r = torch.func.vmap(residuals)
    batched_J = torch.func.vmap(torch.func.jacfwd(residuals))
    lam = torch.full((B,), 1e-3, dtype=Fs.dtype, device=Fs.device)
    first, stalled = True, None
    with torch.no_grad():
        for _ in range(max(iterations, 1)):  # with iterations = 0, the start's checks only
            w = (torch.func.vmap(weights)(theta, Fflat, cov_Fs)
                 if cov_Fs is not None else torch.ones(B, 3 * P, dtype=Fs.dtype, device=Fs.device))
            r = batched_r(theta, Fflat) * w
            J_plain = batched_J(theta, Fflat)
            J = J_plain * w.unsqueeze(-1)
            if first:  # NaN residuals would refuse every step and return the start as the answer
                bad = ~(torch.isfinite(r).all(-1) & torch.isfinite(J).flatten(1).all(-1))
                if bool(bad.any()):
                    raise ValueError(
                        f"{op}(): the Kruppa residuals of problem {_first_bad(bad)} are not finite at the starting "
                        "intrinsics: degenerate 'Fs' (e.g. equal singular values) or 'init'"
                    )
                # Fs that leave K undetermined (pure translations, whose residuals vanish for
                # every K; repeated Fs): the residuals' Jacobian has rank < 4 to rounding. (In
                # float64, from float64 Fs; well-posed problems here have s_4 >= 1e-9.)
                if Fs.dtype == torch.float64:
                    _check_determined(J_plain, "at the start", "pure translations, repeated or too few independent "
                                      "motions, or an 'init' far from plausible intrinsics")
                first = False
            if iterations == 0:
                break
            H, g = J.mT @ J, J.mT @ r.unsqueeze(-1)
            cost = (r * r).sum(-1)
            Hd = H.diagonal(dim1=-2, dim2=-1)
            Hd = Hd + 1e-12 * Hd.amax(-1, keepdim=True)  # a relative floor: the step is invariant to the weights' scale
            step = torch.linalg.solve(H + lam[:, None, None] * torch.diag_embed(Hd), -g).squeeze(-1)
            trial = theta + step
            r_new = batched_r(trial, Fflat) * w
            # The residuals tend to a limit as K grows (they are ratios of quadratic forms in
            # ω = A Aᵀ), so a noisy problem can run off to infinity: steps that leave the box
            # of plausible intrinsics are rejected like steps that do not lower the cost.
            better = ((r_new * r_new).sum(-1) < cost) & (_plausible(trial, aspect) | ~_plausible(theta, aspect))
            theta = torch.where(better[:, None], trial, theta)
            lam = torch.where(better, lam / 10, lam * 10).clamp(1e-12, 1e12)
            # done when every problem has stopped moving (relative step) or stopped improving
            stalled = (step.abs().max(-1).values < 1e-12 * (1 + theta.abs().max(-1).values)) | (lam >= 1e12)
            if bool(stalled.all()):
                break
        if Fs.dtype == torch.float64 and iterations > 0:
            # Critical motions (e.g. rotations about one axis) leave K undetermined along a curve
            # through the solution: the Jacobian is regular at the start but not there.
            _check_determined(batched_J(theta, Fflat), "at the solution", "critical motions, e.g. rotations all "
                              "about one axis")
    moving = ~stalled if stalled is not None else torch.zeros(B, dtype=torch.bool, device=Fs.device)
    return _intrinsics(theta, scale), moving
