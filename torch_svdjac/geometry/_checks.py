"""Argument checks shared by the geometry modules (messages name the argument and the batch index).

The checks look at values, which ``torch.func.vmap`` hides from Python control flow: they run on
:func:`values`, the tensor beneath torch.func's wrappers, so that they hold under vmap too (as
torch's own linalg checks do). A batch index then starts with the dims of the enclosing vmaps.
"""
from __future__ import annotations

import functools
from typing import Optional, Tuple

import torch
from torch import Tensor
from torch._C._functorch import (
    get_unwrapped,
    is_batchedtensor,
    is_functorch_wrapped_tensor,
    maybe_get_bdim,
    maybe_get_level,
)

from ..uncertainty import _asymmetric, _indefinite


def values(x: Tensor) -> Tensor:
    """x's values, detached, as a plain tensor: beneath torch.func's wrappers (vmap, grad,
    jvp levels), with the batch dim of each enclosing vmap in front, outermost first."""
    return values_of(x)[0]


def values_of(*tensors: Optional[Tensor]) -> Tuple[Optional[Tensor], ...]:
    """:func:`values` of several tensors at once, aligned: each has one leading dim per
    enclosing vmap level, of size 1 where that vmap does not map it, so that they broadcast
    against each other (a check that combines them sees every mapped combination)."""
    xs = [None if x is None else x.detach() for x in tensors]
    if torch.compiler.is_compiling():
        return tuple(xs)  # Dynamo traces torch.func's transforms itself, and not the calls below
    while True:
        levels = [maybe_get_level(x) for x in xs if x is not None and is_functorch_wrapped_tensor(x)]
        if not levels:
            return tuple(xs)
        level = max(levels)  # the innermost transform first
        at_level = [x is not None and is_functorch_wrapped_tensor(x) and maybe_get_level(x) == level for x in xs]
        mapped = any(on and is_batchedtensor(x) for on, x in zip(at_level, xs))
        for i, (on, x) in enumerate(zip(at_level, xs)):
            if x is None:
                continue
            if on and is_batchedtensor(x):
                xs[i] = get_unwrapped(x).movedim(maybe_get_bdim(x), 0)
            elif on:
                xs[i] = get_unwrapped(x)  # a grad or jvp level: no dim of its own
            elif mapped:
                xs[i] = x.unsqueeze(0)  # not mapped by this vmap: a size-1 dim


def mapped_by_vmap(*tensors: Optional[Tensor]) -> bool:
    """Whether a torch.func.vmap maps any of the tensors (outside torch.compile): a function
    that cannot run per vmap element may still take tensors a vmap captured unmapped."""
    if torch.compiler.is_compiling():
        return False
    for x in tensors:
        while isinstance(x, Tensor) and is_functorch_wrapped_tensor(x):
            if is_batchedtensor(x):
                return True
            x = get_unwrapped(x)
    return False


def first_bad(bad: Tensor) -> str:
    """The first True index of a boolean tensor of batch dims, as a string: '3' or '(1, 2)'."""
    i = tuple(int(j) for j in bad.nonzero()[0])
    return str(i[0]) if len(i) == 1 else f"({', '.join(map(str, i))})"


def _where(bad: Tensor) -> str:
    return f" at batch index {first_bad(bad)}" if bad.dim() else ""


def check_float(x, name: str, op: str) -> None:
    """TypeError unless x is a float32 or float64 tensor (the message names what it is)."""
    if not isinstance(x, Tensor) or x.dtype not in (torch.float32, torch.float64):
        got = x.dtype if isinstance(x, Tensor) else type(x).__name__
        raise TypeError(f"{op}(): argument '{name}' must be a float32 or float64 tensor, got {got}")


def check_intrinsics(K, name: str, op: str) -> None:
    """K: a float32/float64 tensor of shape (3, 3) or (B, 3, 3), finite and invertible."""
    check_float(K, name, op)
    if K.dim() not in (2, 3) or K.shape[-2:] != (3, 3):
        raise ValueError(f"{op}(): argument '{name}' must have shape (3, 3) or (B, 3, 3), got {tuple(K.shape)}")
    check_finite(K, name, op, K.dim() - 2)
    check_invertible(K, name, op)


def check_finite(x: Tensor, name: str, op: str, batch_dims: int = 1) -> None:
    """ValueError naming the first batch index (of the leading ``batch_dims``) with a NaN or Inf."""
    v = values(x)
    batch_dims += v.dim() - x.dim()
    bad = ~torch.isfinite(v).flatten(batch_dims).all(-1) if batch_dims else ~torch.isfinite(v).all()
    if bool(bad.any()):
        raise ValueError(f"{op}(): argument '{name}' has non-finite values{_where(bad)}")


def check_weights(weights, points: Tensor, op: str) -> None:
    """Per-correspondence weights: a tensor of ``points``' dtype and shape ``(B, N)``, finite."""
    if not isinstance(weights, Tensor):
        raise TypeError(f"{op}(): argument 'weights' must be a tensor of dtype {points.dtype}, got {type(weights).__name__}")
    if weights.shape != points.shape[:2]:
        raise ValueError(f"{op}(): argument 'weights' must have shape (B, N) = {tuple(points.shape[:2])}, got {tuple(weights.shape)}")
    if weights.dtype != points.dtype:
        raise TypeError(f"{op}(): argument 'weights' must be a tensor of dtype {points.dtype}, got {weights.dtype}")
    check_finite(weights, "weights", op)


def check_covariance(cov: Tensor, name: str, op: str) -> None:
    """ValueError where a covariance ``(*batch, D, D)`` is clearly not one, by the package's one
    rule (``uncertainty._asymmetric`` and ``_indefinite``; its reasons at ``_COVARIANCE_TOL``):
    asymmetric by more than 1e-2 of its largest entry, or with an eigenvalue below −1e-2 · λ_max.
    Called after the finiteness check."""
    if cov.numel() == 0:
        return
    C = values(cov)
    asymmetric = _asymmetric(C)
    if bool(asymmetric.any()):
        raise ValueError(f"{op}(): argument '{name}' is not symmetric{_where(asymmetric)} "
                         "(beyond rounding; if it is a covariance, symmetrise it: 0.5 * (C + C.mT))")
    indefinite = _indefinite(torch.linalg.eigvalsh(0.5 * C + 0.5 * C.mT))  # (C + Cᵀ overflows near max)
    if bool(indefinite.any()):
        raise ValueError(f"{op}(): argument '{name}' is not positive semi-definite{_where(indefinite)} "
                         "(a covariance has no negative eigenvalues)")


def check_nonzero(x: Tensor, name: str, op: str) -> Tensor:
    """The max-abs scale ``(*batch)`` of the matrices ``x (*batch, m, n)``; ValueError if one is zero."""
    zero = values(x).abs().amax((-2, -1)) == 0
    if bool(zero.any()):
        raise ValueError(f"{op}(): argument '{name}' is zero{_where(zero)}")
    return x.detach().abs().amax((-2, -1))


def check_invertible(K: Tensor, name: str, op: str) -> None:
    """ValueError where K (*batch, 3, 3) is singular to working precision: s_3 <= 16 eps s_1
    (a pinhole K has s_3 / s_1 ~ 1 / f, far above that)."""
    if K.numel() == 0:
        return
    S = torch.linalg.svdvals(values(K))
    singular = ~(S[..., 2] > 16 * torch.finfo(K.dtype).eps * S[..., 0])
    if bool(singular.any()):
        raise ValueError(f"{op}(): argument '{name}' is singular{_where(singular)}")


def empty(like: Tensor, *shape: int) -> Tensor:
    """Zeros of an empty batch, attached to like's graph (so that backward through them runs)."""
    return like.sum() * like.new_zeros(shape)


def eager_under_compile(fn):
    """Runs ``fn`` eagerly inside ``torch.compile`` (a graph break; ``fullgraph=True`` refuses it).
    For the functions that take covariances by ``vmap(jacrev(...))`` through the SVD: Dynamo
    replaces an autograd.Function with its own template, which has no vmap rule, and then
    fails with an internal error instead of falling back (measured with torch 2.15).

    The disabled function sits inside a plain wrapper: ``torch.compile(fn)`` of a disabled
    function itself unwraps it and traces the original, which failed the same way."""
    eager = torch.compiler.disable(fn)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        return eager(*args, **kwargs)

    return wrapper
