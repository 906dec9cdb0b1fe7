"""First-order covariance propagation (paper Eq. 10) and the chi-square tools to check it.

``Λ_y = J Λ_x Jᵀ`` with ``J = ∂y/∂x`` — from :func:`torch_svdjac.svd_jacobian`, or automatically
through any pipeline that calls :func:`torch_svdjac.svd` via ``torch.func.jacrev``/``jacfwd``
(:func:`covariance_of`). Covariances are over the row-major flattening of the variables.
"""
from __future__ import annotations

import math
from typing import Callable, Optional, Tuple

import torch
from torch import Tensor

__all__ = ["chi2_radius", "covariance_of", "coverage", "mahalanobis", "propagate_covariance"]


def _split_jacobian(jacobian: Tensor, n_in: int, batch_dims: int) -> Tensor:
    """Reshapes J (*B, *y_shape, *x_shape) to (*B, Y, X) where X = n_in."""
    batch = jacobian.shape[:batch_dims]
    rest = jacobian.shape[batch_dims:]
    size, split = 1, len(rest)
    while split > 0 and size < n_in:
        split -= 1
        size *= rest[split]
    if size != n_in:
        raise ValueError(
            f"propagate_covariance(): the trailing dims of argument 'jacobian' {tuple(rest)} do not "
            f"multiply to the {n_in} variables of argument 'cov'"
        )
    return jacobian.reshape(*batch, math.prod(rest[:split]), n_in)


def _numerical_rank(evals: Tensor) -> int:
    """Eigenvalues of a covariance above D · eps · λ_max."""
    return int((evals > evals.max() * evals.shape[-1] * torch.finfo(evals.dtype).eps).sum())


def propagate_covariance(jacobian: Tensor, cov: Tensor, *, batch_dims: int = 0) -> Tensor:
    r"""Λ_y = J Λ_x Jᵀ (paper Eq. 10).

    Args:
        jacobian: ``(*B, *y_shape, *x_shape)``, e.g. the ``dU`` of :func:`svd_jacobian` or the
            output of ``torch.func.jacrev``.
        cov: ``(*B, X, X)`` covariance of the row-major flattened ``x`` (``X = prod(x_shape)``).
        batch_dims: how many leading dims of both are batch dims.

    Returns:
        ``(*B, Y, Y)`` covariance of the flattened ``y``.

    Example:
        >>> import torch
        >>> J = torch.tensor([[2.0, 0.0], [0.0, 3.0]])
        >>> propagate_covariance(J, torch.eye(2))
        tensor([[4., 0.],
                [0., 9.]])
    """
    if cov.dim() < 2 + batch_dims or cov.shape[-1] != cov.shape[-2]:
        raise ValueError(f"propagate_covariance(): argument 'cov' must be (*B, X, X), got shape {tuple(cov.shape)}")
    J = _split_jacobian(jacobian, cov.shape[-1], batch_dims)
    return J @ cov @ J.mT


def covariance_of(
    fn: Callable[[Tensor], Tensor], x: Tensor, cov_x: Tensor, *, mode: str = "rev"
) -> Tuple[Tensor, Tensor]:
    r"""``(y, Λ_y)`` for ``y = fn(x)`` to first order: Eq. 10 with ``J`` from ``torch.func``.

    Args:
        fn: maps ``x`` to a tensor ``y``; may call :func:`torch_svdjac.svd` anywhere.
        x: the point (any shape); ``cov_x``: ``(X, X)`` covariance of ``x.flatten()``.
        mode: ``"rev"`` (``jacrev``: cheaper when y is smaller than x) or ``"fwd"`` (``jacfwd``).

    Returns:
        ``y`` and the ``(Y, Y)`` covariance of ``y.flatten()``.

    Example:
        >>> import torch, torch_svdjac
        >>> A = torch.diag(torch.tensor([3.0, 1.0], dtype=torch.float64))
        >>> s, cov = covariance_of(torch_svdjac.svdvals, A, 0.01 * torch.eye(4, dtype=torch.float64))
        >>> cov.diagonal()  # each singular value of a diagonal matrix sees one entry's noise
        tensor([0.0100, 0.0100], dtype=torch.float64)
    """
    if mode not in ("rev", "fwd"):
        raise ValueError(f"covariance_of(): argument 'mode' must be 'rev' or 'fwd', got {mode!r}")
    if cov_x.shape != (x.numel(), x.numel()):
        raise ValueError(
            f"covariance_of(): argument 'cov_x' must have shape ({x.numel()}, {x.numel()}) for x of shape "
            f"{tuple(x.shape)}, got {tuple(cov_x.shape)}"
        )
    transform = torch.func.jacrev if mode == "rev" else torch.func.jacfwd
    y = fn(x)
    J = transform(fn)(x).reshape(y.numel(), x.numel())
    return y, J @ cov_x @ J.mT


def chi2_radius(p: float, dof: int) -> float:
    r"""The radius k with P(χ²_dof ≤ k²) = p: a point at Mahalanobis distance ≤ k lies inside the
    p-ellipse (paper §3.2: k = 1.665 for p = 0.75, dof = 2).

    Example:
        >>> round(chi2_radius(0.75, 2), 3)
        1.665
    """
    if not 0.0 < p < 1.0:
        raise ValueError(f"chi2_radius(): argument 'p' must lie in (0, 1), got {p!r}")
    if int(dof) != dof or dof < 1:
        raise ValueError(f"chi2_radius(): argument 'dof' must be a positive integer, got {dof!r}")
    if dof == 2:
        return math.sqrt(-2.0 * math.log1p(-p))
    # Bisection on the regularised lower incomplete gamma: P(χ²_d ≤ x) = P(d/2, x/2).
    a = torch.tensor(dof / 2.0, dtype=torch.float64)
    lo, hi = 0.0, max(1.0, 4.0 * dof)
    while float(torch.special.gammainc(a, torch.tensor(hi / 2.0, dtype=torch.float64))) < p:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if float(torch.special.gammainc(a, torch.tensor(mid / 2.0, dtype=torch.float64))) < p:
            lo = mid
        else:
            hi = mid
    return math.sqrt(0.5 * (lo + hi))


def mahalanobis(x: Tensor, mean: Tensor, cov: Tensor, *, rank: Optional[int] = None) -> Tensor:
    r"""Mahalanobis distances ``sqrt((x - m)ᵀ Λ⁺ (x - m))`` of samples ``x (*, D)`` from ``mean (D,)``.

    ``Λ⁺`` is the pseudo-inverse truncated to ``rank`` (default: the numerical rank), because
    covariances with gauges (a fundamental matrix's has rank 7 of 9) are singular.

    Example:
        >>> import torch
        >>> mahalanobis(torch.tensor([[2.0, 0.0]]), torch.zeros(2), torch.diag(torch.tensor([4.0, 1.0])))
        tensor([1.])
    """
    if cov.shape != (mean.shape[-1], mean.shape[-1]) or x.shape[-1] != mean.shape[-1]:
        raise ValueError(
            f"mahalanobis(): shapes of 'x' {tuple(x.shape)}, 'mean' {tuple(mean.shape)} and 'cov' "
            f"{tuple(cov.shape)} do not match (expected (*, D), (D,), (D, D))"
        )
    evals, evecs = torch.linalg.eigh(cov)  # ascending
    rank = _numerical_rank(evals) if rank is None else rank
    inv = torch.zeros_like(evals)
    if rank > 0:
        inv[-rank:] = 1.0 / evals[-rank:]
    d = (x - mean) @ evecs
    return (d.pow(2) * inv).sum(-1).sqrt()


def coverage(samples: Tensor, mean: Tensor, cov: Tensor, p: float = 0.75, *, rank: Optional[int] = None) -> float:
    r"""Fraction of ``samples (n, D)`` inside the p-ellipse of ``(mean, cov)`` (paper §3.2).

    The ellipse is the set at Mahalanobis distance ≤ :func:`chi2_radius` (p, rank); if ``cov``
    is right the fraction is ≈ p.

    Example:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> x = torch.randn(20000, 2, generator=g, dtype=torch.float64)
        >>> abs(coverage(x, torch.zeros(2, dtype=torch.float64), torch.eye(2, dtype=torch.float64)) - 0.75) < 0.01
        True
    """
    rank = _numerical_rank(torch.linalg.eigvalsh(cov)) if rank is None else rank
    d = mahalanobis(samples, mean, cov, rank=rank)
    return float((d <= chi2_radius(p, rank)).double().mean())
