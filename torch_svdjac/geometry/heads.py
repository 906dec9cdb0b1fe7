"""``nn.Module`` covariance heads: estimates with first-order covariances, differentiable end to
end (points and per-correspondence weights), e.g. for Gaussian negative-log-likelihood training.

Example:
    >>> import torch
    >>> from torch_svdjac.geometry import make_scene
    >>> s = make_scene(n_points=16)
    >>> head = RelativePoseCovarianceHead(s.K1, s.K2, sigma=0.5)
    >>> pose = head(s.points1[None], s.points2[None])
    >>> pose.R.shape, pose.cov_R.shape, pose.cov_t.shape, pose.cov_Rt.shape
    (torch.Size([1, 3, 3]), torch.Size([1, 9, 9]), torch.Size([1, 3, 3]), torch.Size([1, 9, 3]))
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch  # noqa: F401  (doctests)
from torch import Tensor, nn

from ._checks import check_intrinsics
from .epipolar import Epipoles, _check_sigma, epipoles_with_covariance, fundamental_with_covariance
from .pose import RelativePose, essential_from_fundamental_with_covariance, motion_with_covariance

__all__ = ["EpipoleCovarianceHead", "FundamentalCovarianceHead", "RelativePoseCovarianceHead"]


def _fixed_sigma(sigma, op: str) -> float:
    """A head's sigma: a checked number. A tensor that requires grad is refused (float() would
    detach it silently)."""
    if isinstance(sigma, Tensor) and sigma.requires_grad:
        raise TypeError(f"{op}(): argument 'sigma' must be a number (a fixed noise level), got a tensor that "
                        "requires grad; for a learned sigma call fundamental_with_covariance(sigma=...)")
    return float(_check_sigma(sigma, op))


class FundamentalCovarianceHead(nn.Module):
    """``(points1, points2 (B, N, 2), weights (B, N) | None) -> (F (B, 3, 3), cov_F (B, 9, 9))``
    by the weighted normalised 8-point algorithm (see :func:`fundamental_with_covariance`).

    Args:
        sigma: pixel noise std of the covariance model: a fixed number, like ``nn.Dropout``'s
            ``p`` (not in the ``state_dict``). A tensor that requires grad is refused; for a
            learned noise level pass it to :func:`fundamental_with_covariance` at each call.

    Example:
        >>> from torch_svdjac.geometry import make_scene
        >>> s = make_scene(n_points=12)
        >>> F, cov = FundamentalCovarianceHead(0.5)(s.points1[None], s.points2[None])
        >>> F.shape, cov.shape
        (torch.Size([1, 3, 3]), torch.Size([1, 9, 9]))
    """

    def __init__(self, sigma: float = 1.0):
        super().__init__()
        self.sigma = sigma

    @property
    def sigma(self) -> float:
        """The noise level; assigning a new one checks it (a negative one was found at forward)."""
        return self._sigma

    @sigma.setter
    def sigma(self, value) -> None:
        self._sigma = _fixed_sigma(value, type(self).__name__)

    def forward(self, points1: Tensor, points2: Tensor, weights: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
        return fundamental_with_covariance(points1, points2, sigma=self.sigma, weights=weights)

    def extra_repr(self) -> str:  # as nn.Dropout shows its p (the other heads show this one)
        return f"sigma={self.sigma}"


class _ThroughFundamental(nn.Module):
    """A head built on a :class:`FundamentalCovarianceHead` ``self.fundamental``, whose
    ``sigma`` it reads and sets (an assignment to the outer head had been ignored)."""

    @property
    def sigma(self) -> float:
        return self.fundamental.sigma

    @sigma.setter
    def sigma(self, value) -> None:
        self.fundamental._sigma = _fixed_sigma(value, type(self).__name__)  # checked once, by this head's name


class EpipoleCovarianceHead(_ThroughFundamental):
    """``(points1, points2, weights | None) ->`` :class:`Epipoles` in pixels with covariances.

    Example:
        >>> from torch_svdjac.geometry import make_scene
        >>> s = make_scene(n_points=12)
        >>> EpipoleCovarianceHead(0.5)(s.points1[None], s.points2[None]).cov_e1.shape
        torch.Size([1, 2, 2])
    """

    def __init__(self, sigma: float = 1.0):
        super().__init__()
        self.fundamental = FundamentalCovarianceHead()
        self.sigma = sigma  # checked under this head's name

    def forward(self, points1: Tensor, points2: Tensor, weights: Optional[Tensor] = None) -> Epipoles:
        return epipoles_with_covariance(*self.fundamental(points1, points2, weights))


class RelativePoseCovarianceHead(_ThroughFundamental):
    """``(points1, points2, weights | None) ->`` :class:`RelativePose`
    ``(R, t, cov_R, cov_t, cov_Rt)`` for cameras with intrinsics ``K1``, ``K2`` ``(3, 3)`` or
    ``(B, 3, 3)``, fixed: registered as buffers (a K that requires grad is refused; for learned
    intrinsics call :func:`essential_from_fundamental_with_covariance` and
    :func:`motion_with_covariance`, which differentiate in K). The module docstring has an example."""

    def __init__(self, K1: Tensor, K2: Tensor, sigma: float = 1.0):
        super().__init__()
        op = type(self).__name__
        for name, K in (("K1", K1), ("K2", K2)):
            check_intrinsics(K, name, op)
            if K.requires_grad:  # detaching it silently would leave a learned K without gradients
                raise TypeError(f"{op}(): argument '{name}' requires grad, but the head keeps its intrinsics fixed; "
                                "for learned intrinsics call essential_from_fundamental_with_covariance and "
                                "motion_with_covariance")
        self.fundamental = FundamentalCovarianceHead()
        self.sigma = sigma  # checked under this head's name
        self.register_buffer("K1", K1.clone())  # buffers: the head's own copies
        self.register_buffer("K2", K2.clone())

    def forward(self, points1: Tensor, points2: Tensor, weights: Optional[Tensor] = None) -> RelativePose:
        if isinstance(points1, Tensor) and points1.dtype != self.K1.dtype:
            raise TypeError(
                f"{type(self).__name__}(): argument 'points1' has dtype {points1.dtype} but the head's K1 and K2 "
                f"buffers are {self.K1.dtype}: convert one (e.g. head.to({points1.dtype}))"
            )
        batch = [K.shape[0] for K in (self.K1, self.K2) if K.dim() == 3]
        if isinstance(points1, Tensor) and points1.dim() == 3 and any(b != points1.shape[0] for b in batch):
            raise ValueError(f"{type(self).__name__}(): argument 'points1' has batch size {points1.shape[0]}, but the "
                             f"head's K1 and K2 have shapes {tuple(self.K1.shape)} and {tuple(self.K2.shape)}")
        F, cov_F = self.fundamental(points1, points2, weights)
        E, cov_E = essential_from_fundamental_with_covariance(F, cov_F, self.K1, self.K2)
        return motion_with_covariance(E, cov_E, points1, points2, self.K1, self.K2, weights=weights)


