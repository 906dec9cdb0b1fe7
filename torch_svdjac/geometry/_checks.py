"""Argument checks shared by the geometry modules (messages name the argument and the batch index)."""
from __future__ import annotations

import torch
from torch import Tensor


def first_bad(bad: Tensor) -> str:
    """The first True index of a boolean tensor of batch dims, as a string: '3' or '(1, 2)'."""
    i = tuple(int(j) for j in bad.nonzero()[0])
    return str(i[0]) if len(i) == 1 else f"({', '.join(map(str, i))})"


def _where(bad: Tensor) -> str:
    return f" at batch index {first_bad(bad)}" if bad.dim() else ""


def check_finite(x: Tensor, name: str, op: str, batch_dims: int = 1) -> None:
    """ValueError naming the first batch index (of the leading ``batch_dims``) with a NaN or Inf."""
    bad = ~torch.isfinite(x).flatten(batch_dims).all(-1) if batch_dims else ~torch.isfinite(x).all()
    if bool(bad.any()):
        raise ValueError(f"{op}(): argument '{name}' has non-finite values{_where(bad)}")


def check_nonzero(x: Tensor, name: str, op: str) -> Tensor:
    """The max-abs scale ``(*batch)`` of the matrices ``x (*batch, m, n)``; ValueError if one is zero."""
    scale = x.detach().abs().amax((-2, -1))
    if bool((scale == 0).any()):
        raise ValueError(f"{op}(): argument '{name}' is zero{_where(scale == 0)}")
    return scale


def check_invertible(K: Tensor, name: str, op: str) -> None:
    """ValueError where K (*batch, 3, 3) is singular to working precision: s_3 <= 16 eps s_1
    (a pinhole K has s_3 / s_1 ~ 1 / f, far above that)."""
    if K.numel() == 0:
        return
    S = torch.linalg.svdvals(K.detach())
    singular = ~(S[..., 2] > 16 * torch.finfo(K.dtype).eps * S[..., 0])
    if bool(singular.any()):
        raise ValueError(f"{op}(): argument '{name}' is singular{_where(singular)}")


def empty(like: Tensor, *shape: int) -> Tensor:
    """Zeros of an empty batch, attached to like's graph (so that backward through them runs)."""
    return like.sum() * like.new_zeros(shape)
