"""Synthetic two-view scenes for tests, examples and experiments.

Conventions (kornia's): camera 1 is [I | 0], camera 2 is [R | t] (a point X in camera-1
coordinates is R X + t in camera 2), pixels x = K X / z, and F = K2⁻ᵀ [t]ₓ R K1⁻¹ so that
x2ᵀ F x1 = 0. The epipoles are e1 = K1 (-Rᵀ t) (camera 2's centre seen by camera 1) and
e2 = K2 t.
"""
from __future__ import annotations

import math
import numbers
from typing import NamedTuple, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

__all__ = ["TwoViewScene", "add_noise", "intrinsics", "make_scene", "skew"]

# make_scene draws 4 * n_points candidate points per round and keeps those visible in both
# images; a pose that leaves (almost) no common field of view gives up after this many rounds.
MAX_ROUNDS = 100


class TwoViewScene(NamedTuple):
    K1: Tensor  # (3, 3)
    K2: Tensor  # (3, 3)
    R: Tensor  # (3, 3) rotation camera 1 -> camera 2
    t: Tensor  # (3,) unit translation
    X: Tensor  # (N, 3) points in camera-1 coordinates
    points1: Tensor  # (N, 2) noise-free pixels in image 1
    points2: Tensor  # (N, 2) noise-free pixels in image 2
    F: Tensor  # (3, 3) fundamental matrix in the gauge of normalize_fundamental
    image_size: Tuple[int, int]  # (width, height)


def skew(v: Tensor) -> Tensor:
    """[v]ₓ (..., 3, 3) with [v]ₓ w = v × w for v (..., 3).

    Example:
        >>> skew(torch.tensor([0.0, 0.0, 1.0]))
        tensor([[ 0., -1.,  0.],
                [ 1.,  0., -0.],
                [-0.,  0.,  0.]])
    """
    z = torch.zeros_like(v[..., 0])
    return torch.stack(
        [torch.stack([z, -v[..., 2], v[..., 1]], -1), torch.stack([v[..., 2], z, -v[..., 0]], -1),
         torch.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def intrinsics(focal: float, principal_point: Sequence[float], *, dtype=torch.float64) -> Tensor:
    """K = [[f, 0, cx], [0, f, cy], [0, 0, 1]] (zero skew, unit aspect ratio).

    Example:
        >>> intrinsics(800.0, (320.0, 240.0))[0]
        tensor([800.,   0., 320.], dtype=torch.float64)
    """
    cx, cy = principal_point
    return torch.tensor([[focal, 0.0, cx], [0.0, focal, cy], [0.0, 0.0, 1.0]], dtype=dtype)


def _rotation_between(a: Tensor, b: Tensor) -> Tensor:
    """The smallest rotation taking unit vector a to unit vector b (Rodrigues)."""
    v = torch.linalg.cross(a, b)
    c = torch.dot(a, b)
    s = v.norm()
    if s < 1e-12:
        return torch.eye(3, dtype=a.dtype) if c > 0 else -torch.eye(3, dtype=a.dtype) + 2 * torch.outer(a, a)
    vx = skew(v)
    return torch.eye(3, dtype=a.dtype) + vx + vx @ vx * ((1 - c) / s**2)


def _is_real(x) -> bool:
    """A real number: a Python or numpy number, or a one-element real tensor or array."""
    if isinstance(x, (Tensor, np.ndarray, np.generic)):
        x = torch.as_tensor(x)
        return x.numel() == 1 and not x.is_complex() and x.dtype != torch.bool
    return isinstance(x, numbers.Real) and not isinstance(x, bool)


def _check_pair(value, name: str, what: str) -> Tuple[float, float]:
    """A pair of finite numbers (a list or tuple of two); TypeError otherwise, ValueError if not finite."""
    if isinstance(value, (Tensor, np.ndarray)) and value.ndim == 1:
        value = value.tolist()
    if not isinstance(value, (tuple, list)) or len(value) != 2 or not all(_is_real(v) for v in value):
        raise TypeError(f"make_scene(): argument '{name}' must be a pair {what} of numbers, got {value!r}")
    if not all(math.isfinite(v) for v in value):
        raise ValueError(f"make_scene(): argument '{name}' must be finite, got {value!r}")
    return float(value[0]), float(value[1])


def _check_rotation(R) -> None:
    if not isinstance(R, Tensor):
        raise TypeError(f"make_scene(): argument 'R' must be a torch.Tensor, got {type(R).__name__}")
    if R.shape != (3, 3):
        raise ValueError(f"make_scene(): argument 'R' must have shape (3, 3), got {tuple(R.shape)}")
    if not bool(torch.isfinite(R).all()):
        raise ValueError("make_scene(): argument 'R' has non-finite values")
    Rd = R.detach().to(torch.float64)
    tol = max(1e-6, 100 * torch.finfo(R.dtype).eps) if R.is_floating_point() else 1e-6
    if float((Rd.T @ Rd - torch.eye(3, dtype=torch.float64)).abs().max()) > tol or float(torch.linalg.det(Rd)) < 0:
        raise ValueError(f"make_scene(): argument 'R' must be a rotation matrix (RᵀR = I, det R = +1), got {R.tolist()}")


def _unit_translation(t, dtype: torch.dtype) -> Tensor:
    if not isinstance(t, Tensor):
        raise TypeError(f"make_scene(): argument 't' must be a torch.Tensor, got {type(t).__name__}")
    if t.shape != (3,):
        raise ValueError(f"make_scene(): argument 't' must have shape (3,), got {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"make_scene(): argument 't' has non-finite values, got {t.tolist()}")
    if not t.is_floating_point():
        t = t.to(dtype)
    scale = t.abs().max()
    if scale == 0:
        raise ValueError("make_scene(): argument 't' is zero: it has no direction to normalise")
    finfo = torch.finfo(dtype)
    if not 4 * finfo.tiny**0.5 < t.norm() < finfo.max**0.5 / 4:
        t = t / scale  # |t| would underflow to 0 (t = (0, 0, 1e-300)) or overflow: to a max-norm of 1 first
    t = t.to(dtype)
    return t / t.norm()


def make_scene(
    *,
    n_points: int = 50,
    image_size: Tuple[int, int] = (640, 480),
    focal: float = 800.0,
    epipoles: Optional[Tuple[Sequence[float], Sequence[float]]] = None,
    R: Optional[Tensor] = None,
    t: Optional[Tensor] = None,
    depth: Tuple[float, float] = (4.0, 10.0),
    K: Optional[Tensor] = None,
    generator: Optional[torch.Generator] = None,
    dtype: torch.dtype = torch.float64,
) -> TwoViewScene:
    """A random scene whose points are in front of both cameras and inside both images, drawn
    from ``generator`` (without one, from a generator seeded with 0: the same scene every call).

    Args:
        epipoles: pixel positions ``(e1, e2)`` to place the epipoles at (forward motion, as in
            the paper's §3.2: ``((458.123, 384.11), (526, 402))``); the pose is derived from them,
            so ``R`` and ``t`` may not be given with them.
        R, t: the pose instead (``t`` is normalised). Default: a random small rotation and a
            random sideways-and-forward translation.
        depth: range of the points' depth in camera 1 (the baseline is 1).
        K: ``(3, 3)`` intrinsics of both cameras instead of ``focal`` with the principal point at
            the image centre.

    Example:
        >>> s = make_scene(n_points=20, generator=torch.Generator().manual_seed(0))
        >>> s.points1.shape, s.F.shape
        (torch.Size([20, 2]), torch.Size([3, 3]))
    """
    if isinstance(n_points, bool) or not isinstance(n_points, numbers.Integral):
        raise TypeError(f"make_scene(): argument 'n_points' must be an int, got {type(n_points).__name__}")
    if n_points < 1:
        raise ValueError(f"make_scene(): argument 'n_points' must be positive, got {n_points}")
    if not all(v > 0 for v in _check_pair(image_size, "image_size", "(width, height)")):
        raise ValueError(f"make_scene(): argument 'image_size' must be positive, got {image_size!r}")
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"make_scene(): argument 'dtype' must be torch.float32 or torch.float64, got {dtype!r}")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"make_scene(): argument 'generator' must be a torch.Generator or None, got {type(generator).__name__}")
    if epipoles is not None:
        if isinstance(epipoles, (Tensor, np.ndarray)):
            epipoles = epipoles.tolist()  # a (2, 2) tensor or array
        if not isinstance(epipoles, (tuple, list)) or len(epipoles) != 2:
            raise TypeError(f"make_scene(): argument 'epipoles' must be a pair (e1, e2) of pixel positions, got {epipoles!r}")
        epipoles = tuple(_check_pair(e, "epipoles", "(x, y)") for e in epipoles)
        if R is not None or t is not None:
            raise ValueError("make_scene(): argument 'epipoles' fixes the pose: pass either 'epipoles' or 'R' and 't', not both")
    near, far = _check_pair(depth, "depth", "(near, far)")
    if not 0 < near < far:
        raise ValueError(f"make_scene(): argument 'depth' must satisfy 0 < near < far, got {depth!r}")
    gen = generator if generator is not None else torch.Generator().manual_seed(0)
    # numbers as given (ints stay ints), tensors and numpy numbers as Python numbers
    width, height = (v.item() if isinstance(v, (Tensor, np.ndarray, np.generic)) else v for v in image_size)
    if K is None:
        if not _is_real(focal):
            raise TypeError(f"make_scene(): argument 'focal' must be a number, got {type(focal).__name__}")
        if not 0 < focal < math.inf:
            raise ValueError(f"make_scene(): argument 'focal' must be finite and positive, got {focal!r}")
        K = intrinsics(focal, (width / 2.0, height / 2.0), dtype=dtype)
    elif not isinstance(K, Tensor) or not K.is_floating_point():
        got = K.dtype if isinstance(K, Tensor) else type(K).__name__
        raise TypeError(f"make_scene(): argument 'K' must be a floating-point tensor, got {got}")
    elif K.shape != (3, 3):
        raise ValueError(f"make_scene(): argument 'K' must have shape (3, 3), got {tuple(K.shape)}")
    elif not bool(torch.isfinite(K).all()) or float(torch.linalg.det(K.detach().double())) == 0:
        raise ValueError(f"make_scene(): argument 'K' must be finite and invertible, got {K.tolist()}")
    else:
        K = K.to(dtype)
    Kinv = torch.linalg.inv(K)
    if epipoles is not None:
        e1, e2 = (torch.tensor([e[0], e[1], 1.0], dtype=dtype) for e in epipoles)
        t = Kinv @ e2
        t = t / t.norm()  # forward motion: e2 = K t
        d1 = Kinv @ e1
        R = _rotation_between(d1 / d1.norm(), t)  # R d1 ∥ t  <=>  e1 ~ K Rᵀ t
    else:
        if R is None:
            w = 0.1 * torch.randn(3, generator=gen, dtype=dtype)
            R = torch.linalg.matrix_exp(skew(w))
        else:
            _check_rotation(R)
            R = R.to(dtype)
        if t is None:
            t = torch.randn(3, generator=gen, dtype=dtype)
            t[2] = t[2].abs() * 0.3
            t = t / t.norm()
        else:
            t = _unit_translation(t, dtype)
    X, found = [], 0
    for _ in range(MAX_ROUNDS):
        z = torch.empty(4 * n_points, dtype=dtype).uniform_(near, far, generator=gen)
        uv = torch.stack(
            [torch.empty(4 * n_points, dtype=dtype).uniform_(0, width, generator=gen),
             torch.empty(4 * n_points, dtype=dtype).uniform_(0, height, generator=gen),
             torch.ones(4 * n_points, dtype=dtype)], -1)
        rays = uv @ Kinv.T
        Xc = rays / rays[:, 2:] * z[:, None]  # depth z whatever K's scale (K ~ K / K[2, 2])
        X2 = Xc @ R.T + t
        p2 = X2 @ K.T
        p2 = p2[:, :2] / p2[:, 2:]
        ok = (X2[:, 2] > 0.1) & (p2[:, 0] >= 0) & (p2[:, 0] < width) & (p2[:, 1] >= 0) & (p2[:, 1] < height)
        X.append(Xc[ok])
        found += int(ok.sum())
        if found >= n_points:
            break
    else:
        raise ValueError(
            f"make_scene(): only {found} of {MAX_ROUNDS * 4 * n_points} random points were in front of both cameras "
            f"and inside both images, {n_points} needed: the pose ('R', 't' or 'epipoles'), 'depth', 'K' and "
            "'image_size' leave (almost) no common field of view"
        )
    X = torch.cat(X)[:n_points]
    p1, p2 = X @ K.T, (X @ R.T + t) @ K.T
    from .epipolar import normalize_fundamental  # the gauge every estimate here uses

    F = normalize_fundamental(Kinv.T @ skew(t) @ R @ Kinv)
    return TwoViewScene(K, K.clone(), R, t, X, p1[:, :2] / p1[:, 2:], p2[:, :2] / p2[:, 2:], F, (width, height))


def add_noise(points: Tensor, sigma: float, *, n_samples: Optional[int] = None,
              generator: Optional[torch.Generator] = None) -> Tensor:
    """``points`` plus isotropic Gaussian pixel noise of std ``sigma``; with ``n_samples``, a
    leading dim of that many independent draws. The result is on the points' device; the
    noise is drawn on the generator's device (so a CPU generator gives the same draws for
    points on any device), or on the points' device from its default generator.

    Example:
        >>> add_noise(torch.zeros(5, 2, dtype=torch.float64), 1.0, n_samples=3).shape
        torch.Size([3, 5, 2])
    """
    op = "add_noise"
    if not isinstance(points, Tensor) or not points.is_floating_point():
        got = points.dtype if isinstance(points, Tensor) else type(points).__name__
        raise TypeError(f"{op}(): argument 'points' must be a floating-point tensor, got {got}")
    if not _is_real(sigma):
        raise TypeError(f"{op}(): argument 'sigma' must be a number, got {type(sigma).__name__}")
    sigma = float(sigma)
    if not 0 <= sigma < math.inf:
        raise ValueError(f"{op}(): argument 'sigma' must be finite and >= 0, got {sigma!r}")
    if n_samples is not None:
        if isinstance(n_samples, bool) or not isinstance(n_samples, numbers.Integral):
            raise TypeError(f"{op}(): argument 'n_samples' must be an int or None, got {type(n_samples).__name__}")
        if n_samples < 0:
            raise ValueError(f"{op}(): argument 'n_samples' must be >= 0, got {n_samples}")
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"{op}(): argument 'generator' must be a torch.Generator or None, got {type(generator).__name__}")
    shape = points.shape if n_samples is None else (int(n_samples), *points.shape)
    # drawn where the generator lives, then moved to the points
    where = generator.device if generator is not None else points.device
    noise = torch.randn(shape, generator=generator, dtype=points.dtype, device=where)
    return points + sigma * noise.to(points.device)


