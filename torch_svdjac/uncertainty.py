"""First-order covariance propagation (paper Eq. 10) and the chi-square tools to check it.

``Λ_y = J Λ_x Jᵀ`` with ``J = ∂y/∂x`` — from :func:`torch_svdjac.svd_jacobian`, or automatically
through any pipeline that calls :func:`torch_svdjac.svd` via ``torch.func.jacrev``/``jacfwd``
(:func:`covariance_of`). Covariances are over the row-major flattening of the variables.
"""
from __future__ import annotations

import math
import numbers
from typing import Callable, Optional, Tuple

import torch
from torch import Tensor

from .autograd import _nested_jvp
from .linalg import _describe_number

__all__ = ["chi2_radius", "covariance_of", "coverage", "mahalanobis", "propagate_covariance"]


def _split_jacobian(jacobian: Tensor, n_in: int, batch_dims: int) -> Tensor:
    """Reshapes J (*B, *y_shape, *x_shape) to (*B, Y, X) where X = n_in."""
    batch = jacobian.shape[:batch_dims]
    rest = jacobian.shape[batch_dims:]
    zeros = [i for i, d in enumerate(rest) if d == 0]
    if n_in == 0 and zeros:  # no variables: x_shape runs from the last zero-size dim (Λ_y = 0)
        return jacobian.reshape(*batch, math.prod(rest[: zeros[-1]]), 0)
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


def _sandwich(J: Tensor, C: Optional[Tensor] = None) -> Tensor:
    """``J C Jᵀ`` (Eq. 10; ``J Jᵀ`` without C), made exactly symmetric: in floating point the
    product is symmetric only to rounding (float32 pose covariances: up to 6e-4 of their largest
    entry), which checks of symmetry downstream would refuse."""
    X = (J if C is None else J @ C) @ J.mT
    return 0.5 * (X + X.mT)


# What "clearly not a covariance" means, for every function of the package that takes one:
# asymmetric by more than _COVARIANCE_TOL of its largest entry, or with an eigenvalue below
# -_COVARIANCE_TOL * λ_max (a negated or mistyped covariance gives -λ_max). Rounding stays far
# below that but not below 1e-4: a float32 J Λ Jᵀ of ill-conditioned pose Jacobians reaches
# 6e-4 of its largest entry in asymmetry and 1.4e-4 of λ_max in its null-space eigenvalues, also
# once cast to float64 (whose dtype cannot tell). Below the threshold a covariance is symmetrised.
_COVARIANCE_TOL = 1e-2


def _asymmetric(C: Tensor) -> Tensor:
    """Where covariances ``C (*, D, D)`` are asymmetric beyond rounding (a mask over ``*``)."""
    return (C - C.mT).abs().amax((-2, -1)) > _COVARIANCE_TOL * C.abs().amax((-2, -1))


def _indefinite(evals: Tensor) -> Tensor:
    """Where covariances with ascending eigenvalues ``evals (*, D)`` (of any positive scaling)
    are indefinite beyond rounding (a mask over ``*``)."""
    return evals[..., 0] < -_COVARIANCE_TOL * evals[..., -1].clamp_min(0)


def _check_int(value, name: str, op: str, low: int, high: Optional[int] = None) -> int:
    """An integer argument in [low, high]: TypeError for a non-integer type (bool included),
    ValueError outside the range."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{op}(): argument '{name}' must be an int, got {type(value).__name__}")
    if value < low or (high is not None and value > high):
        bounds = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{op}(): argument '{name}' must be {bounds}, got {_describe_number(value)}")
    return int(value)


def _check_tensor(value, name: str, op: str) -> None:
    if not isinstance(value, Tensor):
        raise TypeError(f"{op}(): argument '{name}' must be a torch.Tensor, got {type(value).__name__}")


def _check_points(x, x_name: str, mean, cov, op: str, batched: bool = False) -> None:
    """Floating-point tensors ``x (*, D)`` (``(n, D)`` if ``batched``), ``mean (D,)`` and
    ``cov (D, D)``, finite."""
    for name, t in ((x_name, x), ("mean", mean), ("cov", cov)):
        _check_tensor(t, name, op)
        if not t.is_floating_point():
            raise TypeError(f"{op}(): argument '{name}' must be a floating-point tensor, got {t.dtype}")
    D = mean.shape[-1] if mean.dim() == 1 else -1
    if D < 0 or cov.shape != (D, D) or (x.dim() != 2 if batched else x.dim() < 1) or x.shape[-1] != D:
        raise ValueError(
            f"{op}(): shapes of '{x_name}' {tuple(x.shape)}, 'mean' {tuple(mean.shape)} and 'cov' "
            f"{tuple(cov.shape)} do not match (expected {'(n, D)' if batched else '(*, D)'}, (D,), (D, D))"
        )
    if D == 0:
        raise ValueError(f"{op}(): argument 'cov' is (0, 0): no variables, no ellipse")
    for name, t in ((x_name, x), ("mean", mean), ("cov", cov)):
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{op}(): argument '{name}' has non-finite values")
    # eigh would read one triangle only: an asymmetric cov gave the distances of another matrix.
    # Rounding-level asymmetry is symmetrised in _mahalanobis; clearly asymmetric input is refused.
    if bool(_asymmetric(cov.detach())):
        asymmetry, size = float((cov - cov.mT).detach().abs().max()), float(cov.detach().abs().max())
        raise ValueError(f"{op}(): argument 'cov' is not symmetric (|cov - covᵀ| up to {asymmetry:.3g}, |cov| up to {size:.3g})")


def _numerical_rank(evals: Tensor, dtype: torch.dtype) -> int:
    """Eigenvalues of a covariance above D · eps(dtype) · λ_max (dtype: the covariance's own)."""
    return int((evals > evals.max() * evals.shape[-1] * torch.finfo(dtype).eps).sum())


def propagate_covariance(jacobian: Tensor, cov: Tensor, *, batch_dims: int = 0) -> Tensor:
    r"""Λ_y = J Λ_x Jᵀ (paper Eq. 10).

    Args:
        jacobian: ``(*B, *y_shape, *x_shape)``, e.g. the ``dU`` of :func:`svd_jacobian` or the
            output of ``torch.func.jacrev``.
        cov: ``(*B, X, X)`` covariance of the row-major flattened ``x`` (``X = prod(x_shape)``).
        batch_dims: how many leading dims of both are batch dims.

    Returns:
        ``(*B, Y, Y)`` covariance of the flattened ``y``.

    Only shapes, dtypes and devices are checked: the values of ``cov`` (symmetric, positive
    semi-definite, finite) are taken as given, so that this is plain linear algebra inside
    ``torch.func`` transforms and ``torch.compile``.

    Example:
        >>> import torch
        >>> J = torch.tensor([[2.0, 0.0], [0.0, 3.0]])
        >>> propagate_covariance(J, torch.eye(2))
        tensor([[4., 0.],
                [0., 9.]])
    """
    op = "propagate_covariance"
    _check_tensor(jacobian, "jacobian", op)
    _check_tensor(cov, "cov", op)
    if not jacobian.is_floating_point():
        raise TypeError(f"{op}(): argument 'jacobian' must be a floating-point tensor, got {jacobian.dtype}")
    if cov.dtype != jacobian.dtype:
        raise TypeError(f"{op}(): argument 'cov' must have the dtype of 'jacobian' ({jacobian.dtype}), got {cov.dtype}")
    if cov.device != jacobian.device:
        raise ValueError(f"{op}(): argument 'cov' must be on the device of 'jacobian' ({jacobian.device}), got {cov.device}")
    batch_dims = _check_int(batch_dims, "batch_dims", op, 0)
    if cov.dim() != 2 + batch_dims or cov.shape[-1] != cov.shape[-2]:
        raise ValueError(
            f"{op}(): argument 'cov' must be (*B, X, X) with {batch_dims} batch dims, got shape {tuple(cov.shape)}"
        )
    # (a scalar y of a scalar x has a Jacobian with no dims of its own: jacrev gives 0-dim)
    if jacobian.dim() < batch_dims or jacobian.shape[:batch_dims] != cov.shape[:batch_dims]:
        raise ValueError(
            f"{op}(): the batch dims of 'jacobian' {tuple(jacobian.shape[:batch_dims])} and 'cov' "
            f"{tuple(cov.shape[:batch_dims])} differ (batch_dims = {batch_dims})"
        )
    J = _split_jacobian(jacobian, cov.shape[-1], batch_dims)
    return _sandwich(J, cov)


def covariance_of(
    fn: Callable[[Tensor], Tensor], x: Tensor, cov_x: Tensor, *, mode: str = "rev"
) -> Tuple[Tensor, Tensor]:
    r"""``(y, Λ_y)`` for ``y = fn(x)`` to first order: Eq. 10 with ``J`` from ``torch.func``.

    Args:
        fn: maps ``x`` to a tensor ``y``; may call :func:`torch_svdjac.svd` anywhere.
        x: the point (any shape); ``cov_x``: ``(X, X)`` covariance of ``x.flatten()``.
        mode: ``"rev"`` (``jacrev``: cheaper when y is smaller than x) or ``"fwd"`` (``jacfwd``).

    As in :func:`propagate_covariance`, the values of ``cov_x`` are taken as given (a NaN in it
    gives NaN in ``Λ_y``); shapes, dtypes and devices are checked.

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
    if not callable(fn):
        raise TypeError(f"covariance_of(): argument 'fn' must be callable, got {type(fn).__name__}")
    _check_tensor(x, "x", "covariance_of")
    _check_tensor(cov_x, "cov_x", "covariance_of")
    if not x.is_floating_point():  # (torch.func would say "only Tensors of floating point dtype can require gradients")
        raise TypeError(f"covariance_of(): argument 'x' must be a floating-point tensor, got {x.dtype}")
    if cov_x.dtype != x.dtype:
        raise TypeError(f"covariance_of(): argument 'cov_x' must have the dtype of 'x' ({x.dtype}), got {cov_x.dtype}")
    if cov_x.device != x.device:
        raise ValueError(f"covariance_of(): argument 'cov_x' must be on the device of 'x' ({x.device}), got {cov_x.device}")
    if cov_x.shape != (x.numel(), x.numel()):
        raise ValueError(
            f"covariance_of(): argument 'cov_x' must have shape ({x.numel()}, {x.numel()}) for x of shape "
            f"{tuple(x.shape)}, got {tuple(cov_x.shape)}"
        )
    transform = torch.func.jacrev if mode == "rev" else torch.func.jacfwd
    y = fn(x)
    if not isinstance(y, Tensor):
        raise TypeError(
            f"covariance_of(): argument 'fn' must return one tensor, got {type(y).__name__} "
            "(concatenate several outputs, e.g. torch.cat([a.flatten(), b.flatten()]))"
        )
    if not y.is_floating_point():
        raise TypeError(f"covariance_of(): argument 'fn' must return a floating-point tensor, got {y.dtype}")
    if x.numel() == 0:  # no variables (torch.func.jacfwd fails on an empty x): Λ_y = 0
        return y, y.new_zeros(y.numel(), y.numel(), dtype=cov_x.dtype)
    # under forward mode torch can promote a float32 tangent to float64 (a 0-dim tensor times a
    # Python float): the Jacobian takes x's dtype
    J = transform(fn)(x).reshape(y.numel(), x.numel()).to(cov_x.dtype)
    return y, _sandwich(J, cov_x)


def _check_probability(p, op: str) -> None:
    if isinstance(p, bool) or not isinstance(p, numbers.Real):
        raise TypeError(f"{op}(): argument 'p' must be a float, got {type(p).__name__}")
    if not 0.0 < p < 1.0:  # (also NaN)
        raise ValueError(f"{op}(): argument 'p' must lie in (0, 1), got {p!r}")


def chi2_radius(p: float, dof: int) -> float:
    r"""The radius k with P(χ²_dof ≤ k²) = p: a point at Mahalanobis distance ≤ k lies inside the
    p-ellipse (paper §3.2: k = 1.665 for p = 0.75, dof = 2).

    Accuracy: about 1e-9 relative in k up to dof = 10⁶. Above, in the far lower tail, torch's
    regularised incomplete gamma loses digits: at p = 1e-8, k differs from the Wilson–Hilferty
    approximation (far more accurate there) by 1.5e-7 relative at dof = 10⁷ and 3.6e-6 at 10⁹.

    Example:
        >>> round(chi2_radius(0.75, 2), 3)
        1.665
    """
    _check_probability(p, "chi2_radius")
    if isinstance(dof, numbers.Real) and not isinstance(dof, (bool, numbers.Integral)):
        if not float(dof).is_integer():  # (also inf, NaN)
            raise ValueError(f"chi2_radius(): argument 'dof' must be a positive integer, got {dof!r}")
        if float(dof) > 2**53:
            raise ValueError(f"chi2_radius(): argument 'dof' must be in [1, {2**53}], got {dof!r}")
        dof = int(dof)  # 2.0
    # beyond 2^53 a float no longer holds every integer dof (and 10**400 is no float at all)
    dof = _check_int(dof, "dof", "chi2_radius", 1, 2**53)
    if dof == 2:
        return math.sqrt(-2.0 * math.log1p(-p))
    # Tiny p: P(d/2, x/2) = (x/2)^(d/2) / Γ(d/2 + 1) · (1 + O(x/2)) gives log k² directly, and k
    # even where k² underflows (dof = 1: k = p √(π/2) for p below ~1e-160).
    a = dof / 2.0
    if math.log(p) + math.lgamma(a + 1.0) < -60 * math.log(2.0) * a:  # x/2 < 2^-60: O(x/2) below rounding
        return math.sqrt(2.0) * p ** (0.5 / a) * math.exp(0.5 * math.lgamma(a + 1.0) / a)
    # Bisection for x = k²: P(χ²_d ≤ x) = P(d/2, x/2), the regularised lower incomplete gamma.
    # Above the median on its complement Q = 1 - P, which resolves a tail p near 1 (1 - p is
    # exact there) where P itself is flat in double precision.
    a = torch.tensor(a, dtype=torch.float64)
    upper = p > 0.5
    target = 1.0 - p if upper else p

    def below(x: float) -> bool:  # whether x < k²
        t = torch.tensor(x / 2.0, dtype=torch.float64)
        return float(torch.special.gammaincc(a, t)) > target if upper else float(torch.special.gammainc(a, t)) < target

    # On log x: a tiny p has a tiny k², which halving an interval from [0, hi] 200 times
    # cannot resolve below ~1e-59.
    lo, hi = -1500.0, math.log(max(1.0, 4.0 * dof))  # exp(-1500) is 0.0, where P = 0 < p
    while below(math.exp(hi)):
        hi += math.log(2.0)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if below(math.exp(mid)):
            lo = mid
        else:
            hi = mid
    return math.exp(0.25 * (lo + hi))  # sqrt(x) at log x = (lo + hi) / 2


def mahalanobis(x: Tensor, mean: Tensor, cov: Tensor, *, rank: Optional[int] = None) -> Tensor:
    r"""Mahalanobis distances ``sqrt((x - m)ᵀ Λ⁺ (x - m))`` of samples ``x (*, D)`` from ``mean (D,)``.

    ``Λ⁺`` is the pseudo-inverse truncated to ``rank`` (default: the numerical rank, the
    eigenvalues above D · eps(cov.dtype) · λ_max), because covariances with gauges (a
    fundamental matrix's has rank 7 of 9) are singular. A float32 covariance whose genuine
    eigenvalues spread below float32's resolution of the largest (``cov_F`` of pixel
    coordinates: 1e-9 λ_max) gets a lower default rank: pass ``rank`` (or use float64).

    Differentiable in ``x``, ``mean`` and ``cov``, also where ``cov`` has repeated eigenvalues
    (σ²I), and at ``x = mean`` with derivative 0, as ``torch.linalg.vector_norm``. Where the
    eigenvalues left out are zero to rounding (any full-rank ``cov``; the default rank in
    float64) the derivatives in ``cov`` are those of the pseudo-inverse of constant rank, to any
    order; with a ``rank`` that leaves out non-zero eigenvalues they are those of the truncated
    spectral inverse, first order only, in reverse and forward mode (second derivatives raise). Its checks read values, so it does not run under ``vmap``
    (``x`` takes any batch dims instead); ``torch.func.jacrev`` works.

    Raises:
        TypeError: a non-tensor or non-floating-point argument.
        ValueError: mismatched shapes, non-finite values, a zero, asymmetric (beyond
            1e-2 · max |cov|; below, it is symmetrised) or indefinite ``cov`` (an eigenvalue below -1e-2 λ_max), an
            empty one (D = 0), or a ``rank`` outside [1, D], above the number of positive
            eigenvalues, or splitting equal eigenvalues (``rank=2`` for σ²I: no unique ellipse).

    Example:
        >>> import torch
        >>> mahalanobis(torch.tensor([[2.0, 0.0]]), torch.zeros(2), torch.diag(torch.tensor([4.0, 1.0])))
        tensor([1.])
    """
    _check_points(x, "x", mean, cov, "mahalanobis")
    return _mahalanobis(x, mean, cov, rank, "mahalanobis")[0]


def _mahalanobis(x: Tensor, mean: Tensor, cov: Tensor, rank: Optional[int], op: str) -> Tuple[Tensor, int]:
    """mahalanobis() after its checks, and the rank it used (one eigendecomposition)."""
    # in float64 whatever the dtype: float32 covariances with gauges (cov_F) have eigenvalues
    # far below float32's resolution of the largest one
    cov64 = cov.to(torch.float64)
    size = float(cov64.detach().abs().max())
    if not size > 0:
        raise ValueError(f"{op}(): argument 'cov' is zero: no ellipse")
    # In units u = 4^h near max |cov| (exact scalings): 1/λ of a subnormal covariance overflowed.
    h = math.frexp(size)[1] // 2
    u = math.ldexp(1.0, 2 * h)
    cs = cov64 * math.ldexp(1.0, -h) * math.ldexp(0.5, -h)  # (2^-2h alone overflows for subnormal cov)
    cs = cs + cs.mT
    evals, evecs = torch.linalg.eigh(cs.detach())  # ascending; the checks, the rank and its basis
    scale = float(evals.abs().max())
    # Rounding leaves negative eigenvalues in singular covariances (cov_R: 10-40 eps λ_max; a
    # float32 one: up to 1.4e-4 λ_max); only clearly indefinite ones are refused.
    if bool(_indefinite(evals)):
        raise ValueError(
            f"{op}(): argument 'cov' is not positive semi-definite (eigenvalues from {float(evals[0]) * u:.3g} to "
            f"{float(evals[-1]) * u:.3g})"
        )
    D = evals.shape[-1]
    if rank is None:
        rank = _numerical_rank(evals, cov.dtype)
    else:
        rank = _check_int(rank, "rank", op, 1, mean.shape[-1])
        if not bool(evals[-rank] > 0):
            raise ValueError(
                f"{op}(): argument 'cov' has {int((evals > 0).sum())} positive eigenvalues, fewer than "
                f"rank={rank} (a float32 covariance may not resolve its small eigenvalues: compute it in float64)"
            )
        # equal to cov's own resolution, relative to the pair (a kept eigenvalue and a zero differ)
        kept, dropped = (float(evals[-rank]), float(evals[-rank - 1])) if rank < D else (1.0, 0.0)
        if kept - dropped <= 8 * D * torch.finfo(cov.dtype).eps * max(abs(kept), abs(dropped)):
            raise ValueError(
                f"{op}(): argument 'rank' ({rank}) splits equal eigenvalues of 'cov' ({kept * u:.6g} "
                f"and {dropped * u:.6g}): no unique ellipse"
            )
    d = (x.to(torch.float64) - mean.to(torch.float64)) * math.ldexp(1.0, -h)  # d / √u
    if rank < D and float(evals[:-rank].abs().max()) > 64 * D * torch.finfo(torch.float64).eps * scale:
        # Truncated eigenvalues that are not rounding (a rank below cov's, float32's default):
        # first derivatives by Daleckii-Krein.
        r2 = _TruncatedQuadratic.apply(cs, d, rank, evals, evecs)
    else:
        r2 = _constant_rank_quadratic(cs, d, rank, evecs)
    r2 = r2.clamp_min(0.0)
    # sqrt with derivative 0 at r = 0 (x = mean), as torch.linalg.vector_norm, instead of NaN
    positive = r2 > 0
    r = torch.where(positive, torch.where(positive, r2, 1.0).sqrt(), 0.0)
    return r.to(x.dtype), rank


def _constant_rank_quadratic(cs: Tensor, d: Tensor, rank: int, evecs: Tensor) -> Tensor:
    """dᵀ Λ⁺ d for Λ = cs of rank r to rounding (its other eigenvalues zero), d (*, D)."""
    # Near this Λ, the matrices of rank r are Λ = Z M⁻¹ Zᵀ with Z = Λ V_r and M = V_rᵀ Λ V_r
    # (V_r: the kept eigenvectors, constants), so Λ⁺ = Z⁺ᵀ M Z⁺ = Q R⁻ᵀ (V_rᵀ Q) Qᵀ for Z = QR:
    # products, a QR and a triangular solve, whose derivatives (of all orders) in cov are the
    # constant-rank ones (−Λ⁺ dΛ Λ⁺ + Λ⁺² dΛ N + N dΛ Λ⁺², N the null-space projector), with none
    # of the eigenvalue gaps that torch's eigh backward divides by (NaN at Λ = σ²I). At this Λ,
    # Λ⁺ = V_r diag(1/λ) V_rᵀ.
    Vr = evecs[:, -rank:]
    Q, R = torch.linalg.qr(cs @ Vr)
    c = d @ Q  # (*, r)
    y = torch.linalg.solve_triangular(R.mT, c.reshape(-1, rank), upper=False, left=False).reshape(c.shape)  # R⁻¹ c
    return (y * (c @ (Q.mT @ Vr))).sum(-1)


def _kept_reciprocals(evals: Tensor, rank: int) -> Tensor:
    """1/λ for the top ``rank`` of the ascending ``evals``, 0 for the others."""
    inv = torch.zeros_like(evals)
    inv[-rank:] = 1.0 / evals[-rank:]
    return inv


_SECOND_ORDER = (
    "mahalanobis(): second derivatives with a 'rank' below the covariance's own (truncated non-zero "
    "eigenvalues) are not supported; pass the covariance's rank, or compute in float64"
)


class _FirstOrderOnly(torch.autograd.Function):
    """``value``, a first derivative of _TruncatedQuadratic, whose own derivatives raise:
    differentiating it again — by autograd, any torch.func transform or forward AD, in x or in
    cov — raises instead of treating V and λ as constants. ``cs`` is an input so that a
    derivative in cov reaches this Function even where ``value`` (computed from the detached V
    and λ) does not depend on cov. (Asking which transforms are active missed some: under
    jacrev(jacrev) the inner backward saw [Grad, Vmap].)"""

    generate_vmap_rule = True

    @staticmethod
    def forward(value, cs):
        return value.clone()

    @staticmethod
    def setup_context(ctx, inputs, output):
        pass

    @staticmethod
    def backward(ctx, g):
        raise NotImplementedError(_SECOND_ORDER)

    @staticmethod
    def jvp(ctx, value_t, cs_t):
        raise NotImplementedError(_SECOND_ORDER)


class _TruncatedQuadratic(torch.autograd.Function):
    """Σ_k (v_kᵀ d)² / λ_k over the top ``rank`` eigenpairs (λ, V) of cs, d (*, D), with first
    derivatives: in d, 2 Λ_r⁺ d; in cs, V (G ∘ aaᵀ) Vᵀ with a = Vᵀ d and G the divided
    differences of g(λ) = 1/λ (kept), 0 (dropped) (Daleckii & Krein): −1/(λ_k λ_l) for two kept,
    1/(λ_k (λ_k − λ_j)) for kept k and dropped j (a gap: the rank splits no cluster), 0 for two
    dropped. In reverse and forward mode; second derivatives raise (V and λ are constants here)."""

    generate_vmap_rule = True

    @staticmethod
    def forward(cs, d, rank, evals, evecs):
        a = d @ evecs
        return (a * a * _kept_reciprocals(evals, rank)).sum(-1)

    @staticmethod
    def setup_context(ctx, inputs, output):
        _, d, rank, evals, evecs = inputs
        ctx.rank = rank
        ctx.save_for_backward(inputs[0], d, evals, evecs)
        ctx.save_for_forward(inputs[0], d, evals, evecs)

    @staticmethod
    def _coefficients(ctx):
        """a = Vᵀ d (*, D), the kept 1/λ (D,), the divided differences G (D, D), V and cs."""
        cs, d, evals, evecs = ctx.saved_tensors
        r, D = ctx.rank, evals.shape[-1]
        inv = _kept_reciprocals(evals, r)
        kept = torch.zeros(D, dtype=torch.bool, device=evals.device)
        kept[-r:] = True
        one = kept[:, None] & ~kept[None, :]  # k kept (row), j dropped (column)
        gap = torch.where(one, evals[:, None] - evals[None, :], 1.0)
        C = torch.where(one, inv[:, None] / gap, 0.0)
        G = -inv[:, None] * inv[None, :] + C + C.mT  # (the product is 0 unless both are kept)
        return d @ evecs, inv, G, evecs, cs

    @staticmethod
    def backward(ctx, g):
        a, inv, G, evecs, cs = _TruncatedQuadratic._coefficients(ctx)
        D = evecs.shape[-1]
        ga = a * g.unsqueeze(-1)
        A2 = ga.reshape(-1, D).mT @ a.reshape(-1, D)  # Σ g_i a_i a_iᵀ
        g_cs = evecs @ (G * A2) @ evecs.mT
        g_d = 2 * (ga * inv) @ evecs.mT
        return _FirstOrderOnly.apply(g_cs, cs), _FirstOrderOnly.apply(g_d, cs), None, None, None

    @staticmethod
    def jvp(ctx, cs_t, d_t, rank_t, evals_t, evecs_t):
        if _nested_jvp():  # an outer jvp would not see this rule: zeros, not an error
            raise NotImplementedError(_SECOND_ORDER)
        a, inv, G, evecs, cs = _TruncatedQuadratic._coefficients(ctx)
        out = torch.zeros_like(a[..., 0])
        if cs_t is not None:  # aᵀ (G ∘ Vᵀ dcs V) a
            out = out + ((a @ (G * (evecs.mT @ cs_t @ evecs))) * a).sum(-1)
        if d_t is not None:  # 2 (Λ_r⁺ d) · dd
            out = out + 2 * (a * inv * (d_t @ evecs)).sum(-1)
        return _FirstOrderOnly.apply(out, cs)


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
    _check_points(samples, "samples", mean, cov, "coverage", batched=True)
    _check_probability(p, "coverage")
    if samples.shape[0] == 0:
        raise ValueError("coverage(): argument 'samples' is empty: no fraction to take")
    d, rank = _mahalanobis(samples, mean, cov, rank, "coverage")
    return float((d <= chi2_radius(p, rank)).double().mean())
