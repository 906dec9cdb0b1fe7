"""The fundamental matrix and the epipoles with first-order covariances (paper §3.2, Eq. 10).

Conventions as in kornia: points ``(B, N, 2)`` in pixels, ``x2ᵀ F x1 = 0``, ``F e1 = 0``,
``Fᵀ e2 = 0``. Every SVD goes through :func:`torch_svdjac.svd`, so the whole estimator is
differentiable and ``torch.func.jacrev`` gives its Jacobian with respect to the points.
"""
from __future__ import annotations

import math
import sys
import warnings
from typing import NamedTuple, Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from ..autograd import _plain_eager
from ..linalg import svd
from ..uncertainty import _check_int, _sandwich
from ._checks import check_finite as _check_finite
from ._checks import check_covariance, check_float, check_nonzero, check_weights, first_bad, mapped_by_vmap, values, values_of
from ._checks import eager_under_compile as _eager_under_compile
from ._checks import empty as _empty

__all__ = [
    "Epipoles",
    "SphereEpipoles",
    "epipoles_on_sphere_with_covariance",
    "epipoles_with_covariance",
    "fundamental_8point",
    "fundamental_with_covariance",
    "normalize_fundamental",
]


def _check_points(points1, points2, weights, op: str) -> None:
    for name, p in (("points1", points1), ("points2", points2)):
        check_float(p, name, op)
        if p.dim() != 3 or p.shape[-1] != 2:
            raise ValueError(f"{op}(): argument '{name}' must have shape (B, N, 2), got {tuple(p.shape)}")
    if points1.shape != points2.shape:
        raise ValueError(
            f"{op}(): arguments 'points1' {tuple(points1.shape)} and 'points2' {tuple(points2.shape)} differ in shape"
        )
    if points1.shape[1] < 8:
        raise ValueError(f"{op}(): the 8-point algorithm needs at least 8 correspondences, got {points1.shape[1]}")
    if points2.dtype != points1.dtype:
        raise TypeError(f"{op}(): arguments 'points1' ({points1.dtype}) and 'points2' ({points2.dtype}) differ in dtype")
    for name, p in (("points1", points1), ("points2", points2)):
        _check_finite(p, name, op)
    if weights is not None:
        check_weights(weights, points1, op)
    if points1.shape[0] == 0:
        return
    # F is determined only if the design matrix has rank 8: at least 8 correspondences in
    # general position (not fewer distinct ones, not all on a line or in too few with weight)
    p1, p2, w = values_of(points1, points2, weights)  # aligned under vmap: they broadcast
    with torch.no_grad():
        # the Hartley normalisation divides by this spread (of the points with non-zero weight),
        # which for coinciding points is rounding of the weighted centroid
        eps = torch.finfo(p1.dtype).eps
        flat = torch.zeros(p1.shape[:-2], dtype=torch.bool, device=p1.device)
        for p in (p1, p2):
            flat = flat | ~(_hartley_statistics(p, w)[1] > 16 * eps * p.abs().amax((-2, -1)))
        if bool(flat.any()):
            which = "all points" if w is None else "all points with non-zero weight"
            raise ValueError(f"{op}(): {which} of an image coincide at batch index {first_bad(flat)}")
        # structural rank deficiency leaves s_8 at rounding level (about 0.01 eps s_1 here),
        # while genuine minimal float32 samples reach s_8 ~ 70 eps s_1
        S = torch.linalg.svdvals(_design(p1, p2, w)[0])
        low = ~(S[..., 7] > 16 * torch.finfo(S.dtype).eps * S[..., 0])
        if bool(low.any()):
            raise ValueError(
                f"{op}(): the correspondences are degenerate at batch index {first_bad(low)} (the design "
                "matrix has rank below 8: fewer than 8 distinct correspondences with non-zero weight, or a "
                "degenerate configuration): F is not determined"
            )


def _hartley_statistics(points: Tensor, weights: Optional[Tensor]) -> Tuple[Tensor, Tensor]:
    """The centroid (..., 2) and the mean distance from it (...) of points (..., N, 2), each
    point counted with w², the weight of its squared residual in the design matrix (kornia's
    ``normalize_points(weights=w²)``): a zero-weight correspondence has no influence. All
    weights zero: unweighted (the design matrix is then zero, which the rank check refuses)."""
    if weights is None:
        centroid = points.mean(-2)
        return centroid, (points - centroid.unsqueeze(-2)).norm(dim=-1).mean(-1)
    # in units of the largest weight (a constant): for weights ~1e-22 in float32 the backward of
    # w²/Σw² squared an underflowing Σw² and gave NaN, while the forward was fine
    top = weights.detach().abs().amax(-1, keepdim=True)
    w = weights / torch.where(top > 0, top, torch.ones_like(top))
    w2 = w * w
    total = w2.sum(-1, keepdim=True)
    share = torch.where(total > 0, w2 / torch.where(total > 0, total, torch.ones_like(total)), 1.0 / w2.shape[-1])
    centroid = (share.unsqueeze(-1) * points).sum(-2)
    return centroid, (share * (points - centroid.unsqueeze(-2)).norm(dim=-1)).sum(-1)


def _normalizing_transform(points: Tensor, weights: Optional[Tensor] = None) -> Tensor:
    """Hartley's T (..., 3, 3): centroid to the origin, mean distance √2 (both weighted by w²
    with ``weights``, see _hartley_statistics)."""
    centroid, spread = _hartley_statistics(points, weights)
    # √2 as a tensor: under forward mode, torch gives a 0-dim float32 tensor times a Python
    # float a float64 tangent, which then meets float32 tensors (refine=True failed in float32)
    scale = torch.full_like(spread, 2.0**0.5) / spread
    zero, one = torch.zeros_like(scale), torch.ones_like(scale)
    rows = [
        torch.stack([scale, zero, -scale * centroid[..., 0]], -1),
        torch.stack([zero, scale, -scale * centroid[..., 1]], -1),
        torch.stack([zero, zero, one], -1),
    ]
    return torch.stack(rows, -2)


def _homogeneous(points: Tensor) -> Tensor:
    return torch.cat([points, torch.ones_like(points[..., :1])], -1)


def normalize_fundamental(F: Tensor) -> Tensor:
    """The gauge of every F here: ``||F||_F = 1`` and its entry of largest magnitude positive.

    ``F (..., 3, 3)`` (any matrices, in fact). F is defined up to scale, and no rule for the
    sign is continuous everywhere: this one flips the whole matrix where the two entries of
    largest magnitude are equal with opposite signs, which is exactly the case for rectified
    stereo (R = I, t along x: F ∝ [[0, 0, 0], [0, 0, -1], [0, 1, 0]]), where noise decides the
    sign of each estimate. Covariances from this library describe F on the branch of its
    estimate; compare estimates after aligning them, ``F̂ · sign(<F̂, F>)``, or through
    sign-invariant quantities (epipoles, residuals ``x2ᵀ F x1`` up to sign, ``F ⊗ F``).

    Raises:
        TypeError: ``F`` is not a float32 or float64 tensor.
        ValueError: fewer than 2 dims, non-finite values or a zero matrix (the message names the
            batch index).

    Example:
        >>> normalize_fundamental(torch.tensor([[0.0, -4.0], [3.0, 0.0]]))
        tensor([[-0.0000,  0.8000],
                [-0.6000, -0.0000]])
    """
    check_float(F, "F", "normalize_fundamental")
    if F.dim() < 2:
        raise ValueError(f"normalize_fundamental(): argument 'F' must have shape (..., 3, 3), got {tuple(F.shape)}")
    if not torch.compiler.is_compiling():  # (data-dependent: they would break a fullgraph compile)
        _check_finite(F, "F", "normalize_fundamental", F.dim() - 2)
        check_nonzero(F, "F", "normalize_fundamental")
    return _normalize(F)


def _normalize(F: Tensor) -> Tensor:
    """:func:`normalize_fundamental` without the checks. F is first divided by its (detached)
    max-abs entry, which changes neither the result nor its derivatives but keeps the norm's
    squares from under- or overflowing (F ~ 1e-200 gave NaN)."""
    F = F / F.detach().abs().amax((-2, -1), keepdim=True).clamp_min(torch.finfo(F.dtype).tiny)
    F = F / F.flatten(-2).norm(dim=-1)[..., None, None]
    flat = F.flatten(-2)
    sign = torch.sign(torch.gather(flat, -1, flat.detach().abs().argmax(-1, keepdim=True)))
    return F * sign[..., None]


def fundamental_8point(points1: Tensor, points2: Tensor, weights: Optional[Tensor] = None) -> Tensor:
    r"""The normalised (weighted) 8-point fundamental matrix (Hartley 1997), rank 2.

    Hartley normalisation, the null vector of the (weighted) N×9 design matrix, the closest
    rank-2 matrix (zeroing s_3), denormalisation, and the gauge ``||F||_F = 1`` with the entry
    of largest magnitude positive.

    Args:
        points1, points2: ``(B, N, 2)`` pixel correspondences, N ≥ 8.
        weights: optional ``(B, N)`` per-correspondence weights (e.g. from a network). They
            multiply the rows of the design matrix, so the algebraic residuals are weighted
            by w², and the Hartley normalisation counts each point with w² too: kornia's
            ``find_fundamental(weights=w²)``. A zero weight drops a correspondence (padding
            or a mask) exactly, and the sign of a weight does not matter.

    Returns:
        ``F (B, 3, 3)`` with ``x2ᵀ F x1 ≈ 0``.

    Example:
        >>> from torch_svdjac.geometry.scenes import make_scene
        >>> s = make_scene(n_points=12)
        >>> F = fundamental_8point(s.points1[None], s.points2[None])
        >>> bool(torch.allclose(F[0], s.F, atol=1e-9))
        True
    """
    _check_points(points1, points2, weights, "fundamental_8point")
    return _eight_point(points1, points2, weights)


def _design(points1: Tensor, points2: Tensor, weights: Optional[Tensor]) -> Tuple[Tensor, Tensor, Tensor]:
    """The (weighted) design matrix A (..., N, 9) in Hartley-normalised coordinates, and T1, T2."""
    T1, T2 = _normalizing_transform(points1, weights), _normalizing_transform(points2, weights)
    x1 = _homogeneous(points1) @ T1.mT
    x2 = _homogeneous(points2) @ T2.mT
    A = (x2.unsqueeze(-1) * x1.unsqueeze(-2)).flatten(-2)  # rows kron(x2, x1): x2ᵀ F x1 = A vec(F)
    if weights is not None:
        A = A * weights.unsqueeze(-1)
    return A, T1, T2


def _eight_point(points1: Tensor, points2: Tensor, weights: Optional[Tensor]) -> Tensor:
    """fundamental_8point without the argument checks (so that torch.func.vmap can map it)."""
    A, T1, T2 = _design(points1, points2, weights)
    Fn = _rank2(_null_vector(A).reshape(*A.shape[:-2], 3, 3))
    return _normalize(T2.mT @ Fn @ T1)


def _null_vector(A: Tensor) -> Tensor:
    """The right singular vector (..., 9) of the smallest singular value of A (..., N, 9).

    Its value comes from the SVD of A. Its derivatives come from there too, except near
    noise-free points (s_9 s_1 < s_8²), where they come from the SVD of the Gram matrix AᵀA:
    the same vector (its sign aligned here) for every A. As s_9 → 0, second derivatives
    through A's own SVD need all of A's left null directions, of which its SVD holds one (at
    s_9 = 0 the 0·∞ term that S⁺ drops is lost; README, second derivatives). The 9 × 9 Gram
    matrix has a simple smallest singular value and no such directions, so its derivatives
    are exact to every order; it squares the conditioning (error ~ eps (s_1/s_8)²), so it is
    formed and decomposed in float64, from A scaled by a constant to ‖A‖ = 1, and not used when
    s_8 < 1.5e-6 s_1 (F nearly undetermined; there A's SVD gives exact first derivatives).
    """
    # N = 8 leaves the null vector outside the thin SVD: take it from the full V (D6).
    _, S, Vh = svd(A, full_matrices=A.shape[-2] < 9)
    v = Vh[..., 8, :]
    if _plain_eager(A) and not (A.requires_grad and torch.is_grad_enabled()):
        return v  # nothing differentiates it: the Gram matrix's SVD would be unused
    s = S.detach().to(torch.float64)
    s1, s8 = s[..., 0], s[..., 7]
    s9 = s[..., 8] if s.shape[-1] > 8 else torch.zeros_like(s8)
    eps64 = torch.finfo(torch.float64).eps
    gram = (s9 * s1 < s8 * s8) & (s8 * s8 > 1e4 * eps64 * s1 * s1)
    scale = A.detach().flatten(-2).norm(dim=-1).clamp_min(torch.finfo(A.dtype).tiny)[..., None, None]
    B = (A / scale).to(torch.float64)  # the vector does not depend on A's scale
    w = svd(B.mT @ B).Vh[..., 8, :]
    w = w * torch.where((w * v.detach().to(w.dtype)).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(w.dtype)
    step = torch.where(gram[..., None], w - w.detach(), (v - v.detach()).to(w.dtype))
    return v.detach() + step.to(A.dtype)


@_eager_under_compile
def fundamental_with_covariance(
    points1: Tensor,
    points2: Tensor,
    *,
    sigma: float = 1.0,
    weights: Optional[Tensor] = None,
    refine: bool = False,
    iterations: int = 100,
) -> Tuple[Tensor, Tensor]:
    r"""``(F, Λ_F)``: the 8-point F and its covariance under isotropic pixel noise (paper Eq. 10).

    ``Λ_F = σ² J Jᵀ`` with ``J = ∂vec(F)/∂(points1, points2)`` (9 × 4N) through the whole
    pipeline — normalisation, both SVDs, rank-2 projection, denormalisation and gauge — by
    ``torch.func.jacrev``. Weights are held fixed. ``Λ_F`` has rank 7: the scale gauge and the
    rank-2 constraint remove two directions; use pseudo-inverses.

    With ``refine=True`` the 8-point estimate is refined by Levenberg–Marquardt on the (weighted)
    Sampson distances, and ``Λ_F`` comes from the implicit-function theorem at the minimum
    (Csurka et al. 1997): ``dθ/dx = −H⁺ ∂²C/∂θ∂x`` with ``H = ∂²C/∂θ²`` (rank 7, pseudo-inverse),
    all second derivatives by ``torch.func`` through :func:`torch_svdjac.svd`. A limitation of
    the Sampson distance: a noise-free correspondence exactly at both epipoles (a point on the
    baseline) makes its numerator and denominator both vanish, and the 0/0 enters H as a
    spurious, huge term (one such point in the paper's §3.2 scene gave a trace 6× below the
    Monte-Carlo one); at noisy points the covariance is right (1.12e-5 against 1.12e-5).

    Args:
        points1, points2: ``(B, N, 2)`` pixels; sigma: noise std in pixels; weights: ``(B, N)``;
        refine: Sampson refinement; iterations: at most this many of its LM iterations (it stops
            when the gradient vanishes to rounding or no step lowers the cost; a RuntimeWarning
            says when the budget ran out first, since the covariance assumes a minimum).

    Returns:
        ``F (B, 3, 3)`` and ``cov_F (B, 9, 9)`` over the row-major ``vec(F)``.

    Example:
        >>> from torch_svdjac.geometry.scenes import make_scene
        >>> s = make_scene(n_points=20)
        >>> F, cov = fundamental_with_covariance(s.points1[None], s.points2[None], sigma=0.5)
        >>> F.shape, cov.shape
        (torch.Size([1, 3, 3]), torch.Size([1, 9, 9]))
    """
    op = "fundamental_with_covariance"
    _check_points(points1, points2, weights, op)
    sigma = _check_sigma(sigma, op)
    if not isinstance(refine, bool):
        raise TypeError(f"{op}(): argument 'refine' must be a bool, got {type(refine).__name__}")
    iterations = _check_int(iterations, "iterations", op, 0)
    B, N, _ = points1.shape
    if B == 0:  # torch.func.vmap does not map over an empty batch
        return _empty(points1, 0, 3, 3), _empty(points1, 0, 9, 9)

    if refine:  # per problem: the Levenberg–Marquardt loop is data-dependent
        inputs = (points1, points2) + (() if weights is None else (weights,))
        if torch.is_grad_enabled() and any(t.requires_grad for t in inputs):
            raise NotImplementedError(
                "fundamental_with_covariance(): refine=True gives no gradients (its F and cov_F are "
                "computed as constants); use refine=False, or call it under torch.no_grad()"
            )
        if mapped_by_vmap(points1, points2, weights):
            raise NotImplementedError(
                "fundamental_with_covariance(): refine=True does not run under torch.func.vmap (its "
                "Levenberg-Marquardt iteration stops per problem, on data); pass the problems as the batch "
                "dim B instead, or use refine=False"
            )
        ws = weights.unbind(0) if weights is not None else [None] * B
        out = [_refined_with_jacobian(p1, p2, w, iterations) for p1, p2, w in zip(points1, points2, ws)]
        F = torch.stack([o[0] for o in out])
        J = torch.stack([o[1] for o in out])
        return F, _scaled_covariance(sigma, J, op)

    def vec_F(x, w):  # x: (2, N, 2) = both images' points of one problem
        return _eight_point(x[0], x[1], w).flatten()

    x = torch.stack([points1, points2], 1)  # (B, 2, N, 2)
    w_dims = None if weights is None else 0
    F = torch.func.vmap(vec_F, in_dims=(0, w_dims))(x, weights).reshape(B, 3, 3)
    J = torch.func.vmap(torch.func.jacrev(vec_F), in_dims=(0, w_dims))(x, weights).reshape(B, 9, 4 * N)
    return F, _scaled_covariance(sigma, J, op)


def _scaled_covariance(sigma, J: Tensor, op: str) -> Tensor:
    """``σ² J Jᵀ`` (B, 9, 9), as ``(σJ)(σJ)ᵀ``; a ValueError naming ``sigma`` where that
    overflows the dtype (``sigma**2`` of a float raised OverflowError from 1.3e154, and float32
    turned σ = 1e20 into an infinite covariance silently)."""
    cov = _sandwich(sigma * J)
    overflow = ~torch.isfinite(values(cov)).flatten(-2).all(-1)
    if bool(overflow.any()):
        given = float(values(sigma).max()) if isinstance(sigma, Tensor) else sigma
        hint = "float64 or a smaller sigma" if J.dtype != torch.float64 else "a smaller sigma, or pixels in other units"
        raise ValueError(f"{op}(): argument 'sigma' ({given:g}) is too large: the covariance overflows {J.dtype} "
                         f"at batch index {first_bad(overflow)} (use {hint})")
    return cov


def _rank2(F: Tensor) -> Tensor:
    """The closest rank-2 matrix (..., 3, 3) to F: s_3 zeroed."""
    U, S, Vh = svd(F)
    return (U * torch.cat([S[..., :2], torch.zeros_like(S[..., 2:])], -1).unsqueeze(-2)) @ Vh


def _refined_F(theta: Tensor, p1: Tensor, p2: Tensor, w: Optional[Tensor]) -> Tensor:
    """F (9,) from θ, the rank-2 matrix in Hartley-normalised coordinates of (p1, p2)."""
    T1, T2 = _normalizing_transform(p1, w), _normalizing_transform(p2, w)
    return _normalize(T2.mT @ _rank2(theta.reshape(3, 3)) @ T1).flatten()


def _sampson_distances(F: Tensor, p1: Tensor, p2: Tensor) -> Tensor:
    """Signed Sampson distances (N,) in pixels of correspondences (N, 2) to F (3, 3) of any
    scale: x2ᵀFx1 / |(Fx1)₁,₂, (Fᵀx2)₁,₂|."""
    x1, x2 = _homogeneous(p1), _homogeneous(p2)
    Fx1, Ftx2 = x1 @ F.mT, x2 @ F
    return (x2 * Fx1).sum(-1) / (Fx1[:, :2].pow(2).sum(-1) + Ftx2[:, :2].pow(2).sum(-1)).sqrt()


def _sampson(theta: Tensor, p1: Tensor, p2: Tensor, w: Optional[Tensor]) -> Tensor:
    """(Weighted) Sampson distances of the refined F of θ."""
    r = _sampson_distances(_refined_F(theta, p1, p2, w).reshape(3, 3), p1, p2)
    return r if w is None else r * w


def _caller_stacklevel() -> int:
    """The ``stacklevel`` for a warning raised by this function's caller that points at the first
    frame outside torch_svdjac and torch (the compile wrapper adds frames of its own)."""
    level, frame = 2, sys._getframe(2)  # 1: the caller itself
    while frame is not None and frame.f_globals.get("__name__", "").split(".")[0] in ("torch_svdjac", "torch"):
        level, frame = level + 1, frame.f_back
    return level


def _refine_theta(p1: Tensor, p2: Tensor, w: Optional[Tensor], iterations: int) -> Tuple[Tensor, bool]:
    """θ minimising the squared Sampson distances, by LM from the 8-point estimate (|θ| = 1), and
    whether it converged. It stops early where the gradient Jᵀr is at rounding level
    (1e3 eps · |J| |r|), or where no step lowers the cost (a minimum to working precision); when
    the budget runs out first, it counts as converged if the gradient is below 10 √eps · |J| |r|,
    the level to which it is resolvable near a minimum (the cost only to eps · cost): a stricter
    test there gave false warnings.

    The damping follows Nielsen (1999): it falls by up to 3× after a step that did what the
    linear model predicted and doubles, then quadruples, ... after a refused one (dividing by 10
    after each success and multiplying by 10 after each refusal had alternated between the two,
    and 20 iterations had stopped some problems far from the minimum, with covariances up to
    400× too small there). Its floor is relative to H's diagonal (H has two gauge directions)."""
    with torch.no_grad():
        F0 = fundamental_8point(p1[None], p2[None], None if w is None else w[None])[0]
        T1, T2 = _normalizing_transform(p1, w), _normalizing_transform(p2, w)
        theta = torch.linalg.solve(T2.mT, torch.linalg.solve(T1.mT, F0.mT).mT).flatten()  # T2⁻ᵀ F0 T1⁻¹
        theta = theta / theta.norm()
        jac = torch.func.jacfwd(_sampson)
        eps = torch.finfo(theta.dtype).eps
        r = _sampson(theta, p1, p2, w)
        J = jac(theta, p1, p2, w)
        cost = float(r.pow(2).sum())
        lam, nu = 1e-3, 2.0
        for _ in range(iterations):
            H, g = J.mT @ J, J.mT @ r
            if _stationary(g, J, cost, 1e3 * eps):
                return theta, True
            D = H.diagonal() + 1e-12 * H.diagonal().max()
            step = -torch.linalg.solve(H + lam * torch.diag(D), g)
            trial = theta + step
            trial = trial / trial.norm()
            r_new = _sampson(trial, p1, p2, w)
            cost_new = float(r_new.pow(2).sum())
            predicted = float(-2 * g @ step - step @ H @ step)  # the decrease of |r + J step|²
            rho = (cost - cost_new) / predicted if predicted > 0 else -1.0
            if rho > 0:
                theta, r, cost = trial, r_new, cost_new
                J = jac(theta, p1, p2, w)
                lam, nu = lam * max(1 / 3, 1 - (2 * rho - 1) ** 3), 2.0
            else:
                lam, nu = lam * nu, nu * 2
                if lam > 1e16:  # no step lowers the cost: a minimum to working precision
                    return theta, True
        return theta, _stationary(J.mT @ r, J, cost, 10 * eps**0.5)


def _stationary(g: Tensor, J: Tensor, cost: float, tol: float) -> bool:
    """|Jᵀr| at most tol · |J| |r| (False for non-finite values)."""
    return float(g.abs().max()) <= tol * float(J.norm()) * math.sqrt(cost)


def _refined_with_jacobian(p1: Tensor, p2: Tensor, w: Optional[Tensor], iterations: int) -> Tuple[Tensor, Tensor]:
    """Sampson-refined F (3, 3) and J = dvec(F)/d(p1, p2) (9, 4N) by the implicit-function theorem."""
    N = p1.shape[0]
    theta, converged = _refine_theta(p1, p2, w, iterations)
    if not converged:
        warnings.warn(f"fundamental_with_covariance(): the Sampson refinement did not converge in {iterations} "
                      "iterations (the gradient has not vanished); its covariance assumes a minimum and may be far "
                      "off: raise 'iterations'", RuntimeWarning, stacklevel=_caller_stacklevel())

    def cost(th, a, b):
        return 0.5 * _sampson(th, a, b, w).pow(2).sum()

    grad = torch.func.grad(cost)
    H = torch.func.jacfwd(grad)(theta, p1, p2)  # (9, 9), rank 7
    G1, G2 = torch.func.jacfwd(grad, argnums=(1, 2))(theta, p1, p2)  # (9, N, 2) each
    # H has rank 7: its two gauge eigenvalues are rounding, ~1e-7 of the largest in float32
    rtol = 1e-9 if H.dtype == torch.float64 else 1e-5
    dtheta = -torch.linalg.pinv(H, hermitian=True, rtol=rtol) @ torch.cat([G1.reshape(9, -1), G2.reshape(9, -1)], 1)
    JF_theta = torch.func.jacrev(_refined_F)(theta, p1, p2, w)
    JF_1, JF_2 = torch.func.jacrev(_refined_F, argnums=(1, 2))(theta, p1, p2, w)
    J = JF_theta @ dtheta + torch.cat([JF_1.reshape(9, -1), JF_2.reshape(9, -1)], 1)
    return _refined_F(theta, p1, p2, w).reshape(3, 3).detach(), J.reshape(9, 4 * N)


class Epipoles(NamedTuple):
    """Epipoles in pixels with their covariances: ``e1 (B, 2)`` (``F e1 = 0``), ``e2 (B, 2)``."""

    e1: Tensor
    cov_e1: Tensor  # (B, 2, 2)
    e2: Tensor
    cov_e2: Tensor  # (B, 2, 2)


class SphereEpipoles(NamedTuple):
    """Epipoles as unit 3-vectors ``(B, 3)`` with 2×2 covariances in the tangent planes spanned
    by the columns of ``basis1``/``basis2`` ``(B, 3, 2)``: usable at or near infinity."""

    e1: Tensor
    cov_e1: Tensor
    e2: Tensor
    cov_e2: Tensor
    basis1: Tensor
    basis2: Tensor


def _null_vectors(Fflat: Tensor) -> Tuple[Tensor, Tensor]:
    U, _, Vh = svd(Fflat.reshape(3, 3))
    return Vh[2], U[:, 2]


def _check_sigma(sigma, op: str, name: str = "sigma"):
    """sigma: a finite real >= 0: a number, or a one-element tensor or array. Returns it as a
    float, or as a 0-dim tensor (so that it keeps the covariances' shape)."""
    if not isinstance(sigma, Tensor) and hasattr(sigma, "__array__") and not isinstance(sigma, (str, bytes)):
        sigma = torch.as_tensor(np.asarray(sigma))  # numpy arrays and scalars
        if sigma.numel() == 1 and sigma.dtype != torch.bool and not sigma.is_complex():
            sigma = float(sigma.reshape(()))
    if isinstance(sigma, Tensor):
        if sigma.numel() != 1 or sigma.is_complex() or sigma.dtype == torch.bool:
            raise TypeError(f"{op}(): argument '{name}' must be a real number or a one-element real tensor, "
                            f"got a {sigma.dtype} tensor of shape {tuple(sigma.shape)}")
        v = values(sigma)  # under torch.func.vmap: every mapped sigma
        if not bool((torch.isfinite(v) & (v >= 0)).all()):
            bad = v[~(torch.isfinite(v) & (v >= 0))].flatten()[0]
            raise ValueError(f"{op}(): argument '{name}' must be finite and >= 0, got {float(bad)!r}")
        return sigma.reshape(())
    if isinstance(sigma, (bool, str, bytes)) or not hasattr(type(sigma), "__float__"):
        raise TypeError(f"{op}(): argument '{name}' must be a real number, got {type(sigma).__name__}")
    try:
        value = float(sigma)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{op}(): argument '{name}' must be a real number, got {type(sigma).__name__}") from err
    if not (math.isfinite(value) and value >= 0):
        raise ValueError(f"{op}(): argument '{name}' must be finite and >= 0, got {value!r}")
    return value


def _check_F(F: Tensor, cov_F: Tensor, op: str, names=("F", "cov_F")) -> None:
    check_float(F, names[0], op)  # the types first: a list had been refused for its "shape ()"
    check_float(cov_F, names[1], op)
    if F.dim() != 3 or F.shape[-2:] != (3, 3):
        raise ValueError(f"{op}(): argument '{names[0]}' must have shape (B, 3, 3), got {tuple(F.shape)}")
    if cov_F.shape != (F.shape[0], 9, 9):
        raise ValueError(f"{op}(): argument '{names[1]}' must have shape (B, 9, 9), got {tuple(cov_F.shape)}")
    if cov_F.dtype != F.dtype:
        raise TypeError(f"{op}(): argument '{names[1]}' must have the dtype of '{names[0]}' ({F.dtype}), got {cov_F.dtype}")
    _check_finite(F, names[0], op)
    _check_finite(cov_F, names[1], op)
    check_covariance(cov_F, names[1], op)
    check_nonzero(F, names[0], op)


def _check_rank2(F: Tensor, op: str, *, consequence: str = "its epipoles are not defined", ties: bool = True,
                 name: str = "F") -> None:
    """F's rank-2 part must be defined: s_2 well above rounding relative to s_1, and, with
    ``ties`` (the epipoles of an F of full rank are its least-squares null vectors), s_3 apart
    from s_2. ``consequence``: what the error message says is lost."""
    if F.shape[0] == 0:
        return
    # Pixel-coordinate F has s_2 / s_1 down to ~1e-7 (K's scale: 1/f²), a rank-1 F ~eps: the
    # check runs on F with rows, then columns, scaled to max |entry| 1, which keeps its rank
    # and takes K's scale out.
    G = values(F)
    G = G / G.abs().amax(-1, keepdim=True).clamp_min(torch.finfo(G.dtype).tiny)
    G = G / G.abs().amax(-2, keepdim=True).clamp_min(torch.finfo(G.dtype).tiny)
    S = torch.linalg.svdvals(G)
    rounding = 16 * torch.finfo(F.dtype).eps * S[..., 0]
    low = ~(S[..., 1] > rounding)
    if bool(low.any()):
        raise ValueError(f"{op}(): argument '{name}' has rank below 2 at batch index {first_bad(low)} (singular values "
                         f"{[float(x) for x in S[tuple(low.nonzero()[0])]]}): {consequence}")
    tied = ~(S[..., 1] - S[..., 2] > rounding)  # e.g. F = I: no null direction stands out
    if ties and bool(tied.any()):
        raise ValueError(f"{op}(): argument '{name}' has equal second and third singular values at batch index "
                         f"{first_bad(tied)} (singular values {[float(x) for x in S[tuple(tied.nonzero()[0])]]}, of F "
                         "with rows and columns scaled): its epipoles are not defined; a fundamental matrix has rank 2")


@_eager_under_compile
def epipoles_with_covariance(F: Tensor, cov_F: Tensor) -> Epipoles:
    r"""Epipoles in pixels (third coordinate normalised to 1) and their covariances
    ``Λ_e = J Λ_F Jᵀ`` (paper §3.2) with ``J`` through the SVD of F by ``torch.func.jacrev``.
    Epipoles near infinity make these blow up without an error (only an epipole exactly at
    infinity raises): e.g. rectified stereo gave coordinates of 5e17 and 1e18 px, variances of
    1e62 and 1e64.
    Use :func:`epipoles_on_sphere_with_covariance` there.

    Example:
        >>> from torch_svdjac.geometry.scenes import make_scene
        >>> s = make_scene(n_points=20, epipoles=((458.123, 384.11), (526, 402)))
        >>> F, cov = fundamental_with_covariance(s.points1[None], s.points2[None], sigma=0.5)
        >>> ep = epipoles_with_covariance(F, cov)
        >>> [round(v, 1) for v in ep.e1[0].tolist()], [round(v, 1) for v in ep.e2[0].tolist()]
        ([458.1, 384.1], [526.0, 402.0])
    """
    _check_F(F, cov_F, "epipoles_with_covariance")
    _check_rank2(F, "epipoles_with_covariance")
    if F.shape[0] == 0:  # torch.func.vmap does not map over an empty batch
        return Epipoles(_empty(F, 0, 2), _empty(F, 0, 2, 2), _empty(F, 0, 2), _empty(F, 0, 2, 2))

    def pixels(Fflat):
        e1, e2 = _null_vectors(Fflat)
        return torch.cat([e1[:2] / e1[2], e2[:2] / e2[2]])

    Fflat = F.flatten(-2)
    e = torch.func.vmap(pixels)(Fflat)
    at_infinity = ~torch.isfinite(values(e)).all(-1)
    if bool(at_infinity.any()):
        raise ValueError(
            f"epipoles_with_covariance(): an epipole of argument 'F' at batch index {first_bad(at_infinity)} is at "
            "infinity (third coordinate 0: rectified or sideways motion), where pixel coordinates are undefined; "
            "use epipoles_on_sphere_with_covariance"
        )
    J = torch.func.vmap(torch.func.jacrev(pixels))(Fflat)
    cov = _sandwich(J, cov_F)
    return Epipoles(e[:, :2], cov[:, :2, :2], e[:, 2:], cov[:, 2:, 2:])


def _tangent_basis(e: Tensor) -> Tensor:
    """Two orthonormal columns (3, 2) orthogonal to unit e."""
    Q, _ = torch.linalg.qr(torch.cat([e[:, None], torch.eye(3, dtype=e.dtype, device=e.device)], 1), mode="complete")
    return Q[:, 1:3]


@_eager_under_compile
def epipoles_on_sphere_with_covariance(F: Tensor, cov_F: Tensor) -> SphereEpipoles:
    r"""Epipoles as unit vectors (sign: largest-magnitude coordinate positive) with 2×2
    covariances in their tangent planes: finite for epipoles at infinity (rectified stereo,
    sideways motion), where the pixel form is undefined.

    Example:
        >>> from torch_svdjac.geometry.scenes import make_scene
        >>> s = make_scene(n_points=20, R=torch.eye(3, dtype=torch.float64), t=torch.tensor([1.0, 0, 0]).double())
        >>> F, cov = fundamental_with_covariance(s.points1[None], s.points2[None], sigma=0.5)
        >>> ep = epipoles_on_sphere_with_covariance(F, cov)
        >>> [round(abs(v), 6) for v in ep.e1[0].tolist()]
        [1.0, 0.0, 0.0]
    """
    _check_F(F, cov_F, "epipoles_on_sphere_with_covariance")
    _check_rank2(F, "epipoles_on_sphere_with_covariance")

    def unit(Fflat):
        def fix(e):  # sign gauge: the largest-magnitude coordinate positive
            return e * torch.sign(torch.gather(e, 0, e.detach().abs().argmax(0, keepdim=True)))

        e1, e2 = _null_vectors(Fflat)
        return torch.cat([fix(e1), fix(e2)])

    Fflat = F.flatten(-2)
    e = torch.func.vmap(unit)(Fflat)
    C = torch.func.vmap(torch.func.jacrev(unit))(Fflat)
    C = C @ cov_F @ C.mT
    b1, b2 = torch.func.vmap(_tangent_basis)(e[:, :3]), torch.func.vmap(_tangent_basis)(e[:, 3:])
    return SphereEpipoles(e[:, :3], _sandwich(b1.mT, C[:, :3, :3]), e[:, 3:], _sandwich(b2.mT, C[:, 3:, 3:]), b1, b2)
