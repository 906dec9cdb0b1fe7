"""Essential matrix and relative pose (R, t) with first-order covariances (paper §3.3).

E = K2ᵀ F K1 = [t]ₓ R (kornia's convention): t = ±U[:, 2] and R = U W Vᵀ or U Wᵀ Vᵀ of the
SVD of E with det(U) = det(V) = +1, the candidate chosen by cheirality, all batched. E has
s_1 = s_2, where torch.linalg.svd's derivatives are inf/NaN; here R and t are computed from the
null vectors and a closed-form orthogonal factor (:func:`_candidates`), so their first and
second derivatives are exact there.
"""
from __future__ import annotations

from typing import NamedTuple, Optional, Tuple

import torch
from torch import Tensor

from ..linalg import svd
from ..uncertainty import _sandwich
from ._checks import check_finite as _check_finite
from ._checks import check_float, check_invertible, check_weights, first_bad, values
from ._checks import eager_under_compile as _eager_under_compile
from ._checks import empty as _empty
from .epipolar import _check_F, _check_rank2, _normalize
from .scenes import skew

__all__ = [
    "RelativePose",
    "essential_from_fundamental_with_covariance",
    "motion_with_covariance",
    "pose_covariance",
    "relative_pose",
    "rotation_vector",
    "rotation_vector_covariance",
]


class RelativePose(NamedTuple):
    """``R (B, 3, 3)``, unit ``t (B, 3)`` (camera 2 = [R | t]), the covariances of the row-major
    ``vec(R)`` ``(B, 9, 9)`` and of ``t`` ``(B, 3, 3)`` (rank 2: t lives on the unit sphere), and
    their cross-covariance ``Cov(vec R, t)`` ``(B, 9, 3)`` (large for sideways motion);
    :func:`pose_covariance` assembles them in the tangent coordinates ``(ω, t)``."""

    R: Tensor
    t: Tensor
    cov_R: Tensor
    cov_t: Tensor
    cov_Rt: Tensor


def _essential(Fflat: Tensor, K1: Tensor, K2: Tensor) -> Tensor:
    # scale gauge: ||E||_F = √2 (s_1 = s_2 = 1 for an exact essential matrix), largest entry positive
    return (2.0**0.5) * _normalize(K2.mT @ Fflat.reshape(3, 3) @ K1).flatten()


def essential_from_fundamental_with_covariance(F: Tensor, cov_F: Tensor, K1: Tensor, K2: Tensor) -> Tuple[Tensor, Tensor]:
    r"""``E = K2ᵀ F K1`` in the gauge ``||E||_F = √2`` (largest entry positive) and
    ``Λ_E = J Λ_F Jᵀ`` (Eq. 10).

    Args:
        F: ``(B, 3, 3)``; cov_F: ``(B, 9, 9)``; K1, K2: ``(B, 3, 3)`` or ``(3, 3)`` intrinsics.

    Returns:
        ``E (B, 3, 3)`` and ``cov_E (B, 9, 9)``.

    Raises:
        ValueError: wrong shapes, non-finite or zero F, a cov_F that is not symmetric positive
            semi-definite, an F of rank below 2, singular K1 or K2
            (the message names the argument and the batch index).

    Example:
        >>> from torch_svdjac.geometry import make_scene, fundamental_with_covariance
        >>> s = make_scene(n_points=20)
        >>> F, cov = fundamental_with_covariance(s.points1[None], s.points2[None], sigma=0.5)
        >>> E, cov_E = essential_from_fundamental_with_covariance(F, cov, s.K1, s.K2)
        >>> [round(v, 6) for v in torch.linalg.svdvals(E[0]).tolist()]
        [1.0, 1.0, 0.0]
    """
    _check_F(F, cov_F, "essential_from_fundamental_with_covariance")
    _check_rank2(F, "essential_from_fundamental_with_covariance", ties=False,
                 consequence="E = K2ᵀ F K1 then has rank below 2, which no relative pose gives")
    K1, K2 = (_check_K(K, name, F, "essential_from_fundamental_with_covariance") for name, K in (("K1", K1), ("K2", K2)))
    Fflat = F.flatten(-2)
    E = torch.func.vmap(_essential)(Fflat, K1, K2)
    J = torch.func.vmap(torch.func.jacrev(_essential))(Fflat, K1, K2)
    return E.reshape(-1, 3, 3), _sandwich(J, cov_F)


def _check_K(K, name: str, like: Tensor, op: str) -> Tensor:
    """K (3, 3) or (B, 3, 3) with B = like.shape[0], like's dtype, finite and invertible;
    returns it expanded to (B, 3, 3)."""
    if not isinstance(K, Tensor):
        raise TypeError(f"{op}(): argument '{name}' must be a tensor, got {type(K).__name__}")
    B = like.shape[0]
    if K.dim() not in (2, 3) or K.shape[-2:] != (3, 3) or (K.dim() == 3 and K.shape[0] not in (1, B)):
        raise ValueError(f"{op}(): argument '{name}' must have shape (3, 3), (1, 3, 3) or (B, 3, 3) with B = {B}, "
                         f"got {tuple(K.shape)}")
    if K.dtype != like.dtype:
        raise TypeError(f"{op}(): argument '{name}' must have dtype {like.dtype}, got {K.dtype}")
    K = K.expand(B, 3, 3)
    _check_finite(K, name, op)
    check_invertible(K, name, op)
    return K


def _cofactor(E: Tensor) -> Tensor:
    """cof(E) = det(E) E⁻ᵀ, by cross products of columns (a polynomial: smooth for any E)."""
    c0, c1, c2 = E.unbind(-1)
    return torch.stack([torch.linalg.cross(c1, c2), torch.linalg.cross(c2, c0), torch.linalg.cross(c0, c1)], -1)


def _unit(x: Tensor) -> Tensor:
    # scaled by a constant first, so that the squares in the norm neither overflow nor underflow
    x = x / x.detach().abs().amax().clamp_min(torch.finfo(x.dtype).tiny)
    return x / x.norm().clamp_min(torch.finfo(x.dtype).tiny)


def _candidates(Eflat: Tensor) -> Tensor:
    """The four decompositions of E, rows ``(vec R, t)`` ``(4, 12)``: ``(U W Vᵀ, t)``,
    ``(U W Vᵀ, −t)``, ``(U Wᵀ Vᵀ, t)``, ``(U Wᵀ Vᵀ, −t)``, each a smooth function of E.

    R = U W Vᵀ with det U = det V = 1 equals [t]ₓ O + t v₃ᵀ, where t = u₃, v₃ are the null
    vectors and O = u₁v₁ᵀ + u₂v₂ᵀ is the orthogonal factor of the rank-2 part; O is computed
    in closed form as the normalised (I − ttᵀ)(E + [t]ₓ E [v₃]ₓᵀ) (the 2×2 identity
    M + cof(M) ∝ polar(M), lifted to 3-D), so no individual vector of the repeated pair is ever
    used; U Wᵀ Vᵀ = −[t]ₓ O + t v₃ᵀ. t = cof(E) v / |·| and v₃ = cof(E)ᵀ t / |·|
    (cof(E) = σ₁σ₂ u₃v₃ᵀ + O(σ₃)) make the pair (t, v₃) consistently oriented; v comes from
    the SVD, but at a rank-2 E its error in second order is annihilated (cof(E) maps every
    perturbation of v onto t, which the normalisation removes). So first and second
    derivatives are exact at exact essential matrices (s₁ = s₂), where those of u₁, u₂, v₁, v₂
    are not (docs/math.md D2).
    """
    E = Eflat.reshape(3, 3)
    U, _, Vh = svd(E)
    C = _cofactor(E)
    t = _unit(C @ Vh[2])
    # at rank 2 the SVD's relative sign of u₃ and v₃ flips with the sign of u₃ᵀ dE v₃: take t's
    # sign from u₃ alone (fixed by the SVD's sign convention) so that t, and R, are continuous
    t = t * torch.sign(t.detach() @ U[:, 2].detach())
    v3 = _unit(C.mT @ t)
    tx = skew(t)
    M = E + tx @ E @ skew(v3).mT
    M = M - torch.outer(t, t @ M)  # drop the σ₃ u₃v₃ᵀ part of a full-rank E
    M = M / M.detach().abs().amax().clamp_min(torch.finfo(M.dtype).tiny)  # a constant scale, as in _unit
    Rw = ((2.0**0.5) * (tx @ M) / M.norm().clamp_min(torch.finfo(M.dtype).tiny)).flatten()
    tv = torch.outer(t, v3).flatten()
    return torch.stack([torch.cat([Rw + tv, t]), torch.cat([Rw + tv, -t]),
                        torch.cat([tv - Rw, t]), torch.cat([tv - Rw, -t])])


def _candidates_twice(Eflat: Tensor) -> Tuple[Tensor, Tensor]:
    """The candidates as output and aux of ``jacrev(..., has_aux=True)``: their Jacobian and
    values from one evaluation."""
    c = _candidates(Eflat)
    return c, c


def _cheirality(candidates: Tensor, x1: Tensor, x2: Tensor, weights: Optional[Tensor] = None) -> Tensor:
    """``(B,)`` index of the candidate (of ``(B, 4, 12)``) with the most normalised rays
    ``x1, x2 (B, N, 3)`` triangulated in front of both cameras (the first, on ties); with
    ``weights (B, N)`` each ray counts with w², as in the 8-point F (a zero weight: no vote).

    Which of U W Vᵀ and U Wᵀ Vᵀ is right depends on the basis the SVD picked for the repeated
    pair (a reflection there swaps them), so the choice is made again for every E.
    """
    R, t = candidates[..., :9].unflatten(-1, (3, 3)), candidates[..., 9:, None]  # (B, 4, 3, 3), (B, 4, 3, 1)
    a = R @ x1.mT.unsqueeze(1)  # R x1: (B, 4, 3, N)
    b = x2.mT.unsqueeze(1)  # (B, 1, 3, N)
    # z2 x2 = z1 R x1 + t in least squares: the normal equations' 2×2 system has a determinant
    # >= 0, so the depths' signs are those of the numerators of Cramer's rule
    aa, ab, bb = (a * a).sum(-2), (a * b).sum(-2), (b * b).sum(-2)
    at, bt = (a * t).sum(-2), (b * t).sum(-2)
    z1, z2 = ab * bt - bb * at, aa * bt - ab * at
    front = (z1 > 0) & (z2 > 0)  # (B, 4, N)
    if weights is None:
        return front.sum(-1).argmax(-1)
    return (front * (weights * weights).unsqueeze(-2)).sum(-1).argmax(-1)


def _rays(points: Tensor, K: Tensor) -> Tensor:
    """Normalised camera rays ``(B, N, 3)`` of pixels ``(B, N, 2)`` for ``K (B, 3, 3)``."""
    return torch.cat([points, torch.ones_like(points[..., :1])], -1) @ torch.linalg.inv(K).mT


def _chosen(candidates: Tensor, points1: Tensor, points2: Tensor, K1: Tensor, K2: Tensor,
            weights: Optional[Tensor] = None) -> Tensor:
    """The index ``(B,)`` of the candidate (of ``(B, 4, 12)``) that cheirality picks."""
    with torch.no_grad():
        w = None if weights is None else weights.detach()
        return _cheirality(candidates.detach(), _rays(points1, K1), _rays(points2, K2), w)


def relative_pose(E: Tensor, points1: Tensor, points2: Tensor, K1: Tensor, K2: Tensor, *,
                  weights: Optional[Tensor] = None) -> Tuple[Tensor, Tensor]:
    r"""``(R (B, 3, 3), t (B, 3))`` from essential matrices ``(B, 3, 3)``, chosen by cheirality
    on the correspondences ``(B, N, 2)``; differentiable (the choice itself is discrete) and
    finite at exact essential matrices. ``weights (B, N)``: each correspondence votes with w²,
    as it counts in :func:`fundamental_8point` (a zero weight, padding or a mask, not at all).

    Example:
        >>> from torch_svdjac.geometry import make_scene, fundamental_8point
        >>> s = make_scene(n_points=20)
        >>> F = fundamental_8point(s.points1[None], s.points2[None])
        >>> E = s.K2.T @ F @ s.K1
        >>> R, t = relative_pose(E, s.points1[None], s.points2[None], s.K1, s.K2)
        >>> bool(torch.allclose(R[0], s.R, atol=1e-8)), bool(torch.allclose(t[0], s.t, atol=1e-8))
        (True, True)
    """
    _check_pose_inputs(E, points1, points2, "relative_pose", weights)
    K1, K2 = (_check_K(K, name, E, "relative_pose") for name, K in (("K1", K1), ("K2", K2)))
    if E.shape[0] == 0:  # torch.func.vmap does not map over an empty batch
        return _empty(E, 0, 3, 3), _empty(E, 0, 3)
    Eflat = E.flatten(-2)
    Eflat = Eflat / Eflat.detach().abs().amax(-1, keepdim=True)  # a constant scale: the norm cannot overflow
    Eflat = (2.0**0.5) * Eflat / Eflat.norm(dim=-1, keepdim=True)
    candidates = torch.func.vmap(_candidates)(Eflat)
    y = candidates[torch.arange(E.shape[0]), _chosen(candidates, points1, points2, K1, K2, weights)]
    return y[:, :9].reshape(-1, 3, 3), y[:, 9:]


def _check_pose_inputs(E, points1, points2, op, weights=None):
    for name, t in (("E", E), ("points1", points1), ("points2", points2)):
        check_float(t, name, op)
    for name, t in (("points1", points1), ("points2", points2)):
        if t.dtype != E.dtype:
            raise TypeError(f"{op}(): argument '{name}' must have the dtype of 'E' ({E.dtype}), got {t.dtype}")
    if E.dim() != 3 or E.shape[-2:] != (3, 3):
        raise ValueError(f"{op}(): argument 'E' must have shape (B, 3, 3), got {tuple(E.shape)}")
    if points1.dim() != 3 or points1.shape != points2.shape or points1.shape[0] != E.shape[0] or points1.shape[-1] != 2:
        raise ValueError(
            f"{op}(): 'points1' and 'points2' must both have shape (B, N, 2) with B = {E.shape[0]}, "
            f"got {tuple(points1.shape)} and {tuple(points2.shape)}"
        )
    if points1.shape[1] < 1:
        raise ValueError(f"{op}(): cheirality needs at least one correspondence")
    for name, t in (("E", E), ("points1", points1), ("points2", points2)):
        _check_finite(t, name, op)
    if weights is not None:
        check_weights(weights, points1, op)  # (points1 has E's dtype, checked above)
    if E.shape[0] == 0:
        return
    if weights is not None:
        none = ~(values(weights) != 0).any(-1)
        if bool(none.any()):
            raise ValueError(f"{op}(): argument 'weights' is zero for every correspondence at batch index {first_bad(none)}: no vote")
    # the pose needs the rank-2 part of E: s_2 well above rounding relative to s_1
    S = torch.linalg.svdvals(values(E))
    low = S[..., 1] <= 1e3 * torch.finfo(E.dtype).eps * S[..., 0]
    if bool(low.any()):
        raise ValueError(
            f"{op}(): argument 'E' has rank below 2 at batch index {first_bad(low)} (singular values "
            f"{[round(float(x), 6) for x in S[tuple(low.nonzero()[0])]]}): no relative pose"
        )
    # and its null direction: s_3 apart from s_2 (E = I gave an arbitrary t with a small cov_t)
    tied = ~(S[..., 1] - S[..., 2] > 16 * torch.finfo(E.dtype).eps * S[..., 0])
    if bool(tied.any()):
        raise ValueError(
            f"{op}(): argument 'E' has equal second and third singular values at batch index {first_bad(tied)} "
            f"(singular values {[float(x) for x in S[tuple(tied.nonzero()[0])]]}): its null direction, the "
            "translation, is not defined; an essential matrix has rank 2"
        )


@_eager_under_compile
def motion_with_covariance(E: Tensor, cov_E: Tensor, points1: Tensor, points2: Tensor, K1: Tensor, K2: Tensor, *,
                           weights: Optional[Tensor] = None) -> RelativePose:
    r"""Relative pose from an essential matrix, with first-order covariances (paper §3.3).

    The four candidates (U W Vᵀ or U Wᵀ Vᵀ, ±U[:, 2]) are scored by cheirality — the number of
    correspondences triangulated in front of both cameras, each with w² if ``weights (B, N)``
    are given (as in :func:`fundamental_8point`: a zero weight does not vote) — and the covariances propagate
    ``Λ_E`` through the chosen candidate, written with E's null vectors and a closed-form
    orthogonal factor (module docstring; the same first derivatives as ``U W Vᵀ`` through
    :func:`torch_svdjac.svd`, second ones exact too). Finite at exact essential matrices.
    ``E`` may have any scale (the pose does not depend on it; ``cov_E`` is the covariance of
    this ``E``), e.g. the gauge of :func:`essential_from_fundamental_with_covariance`.

    Args:
        E: ``(B, 3, 3)``; cov_E: ``(B, 9, 9)``; points1, points2: ``(B, N, 2)`` pixels;
        K1, K2: ``(B, 3, 3)`` or ``(3, 3)``.

    Returns:
        :class:`RelativePose` ``(R, t, cov_R, cov_t, cov_Rt)``.

    Example:
        >>> from torch_svdjac.geometry import make_scene, fundamental_with_covariance
        >>> s = make_scene(n_points=20)
        >>> F, cov = fundamental_with_covariance(s.points1[None], s.points2[None], sigma=0.5)
        >>> E, cov_E = essential_from_fundamental_with_covariance(F, cov, s.K1, s.K2)
        >>> pose = motion_with_covariance(E, cov_E, s.points1[None], s.points2[None], s.K1, s.K2)
        >>> bool(torch.allclose(pose.R[0], s.R, atol=1e-8)), bool(torch.allclose(pose.t[0], s.t, atol=1e-8))
        (True, True)
    """
    _check_F(E, cov_E, "motion_with_covariance", names=("E", "cov_E"))
    _check_pose_inputs(E, points1, points2, "motion_with_covariance", weights)
    K1, K2 = (_check_K(K, name, E, "motion_with_covariance") for name, K in (("K1", K1), ("K2", K2)))
    B = E.shape[0]
    if B == 0:  # torch.func.vmap does not map over an empty batch
        return RelativePose(_empty(E, 0, 3, 3), _empty(E, 0, 3), _empty(E, 0, 9, 9), _empty(E, 0, 3, 3), _empty(E, 0, 9, 3))
    # The candidates do not depend on E's scale: E / c for a constant c = max |E| keeps their
    # intermediate squares in range, and their Jacobian with respect to E is J / c.
    c = E.detach().abs().amax((-2, -1)).reshape(B, 1)
    Eflat = E.flatten(-2) / c
    # one evaluation of the candidates gives their values (as jacrev's aux) and Jacobians
    J, candidates = torch.func.vmap(torch.func.jacrev(_candidates_twice, has_aux=True))(Eflat)
    idx = _chosen(candidates, points1, points2, K1, K2, weights)
    rows = torch.arange(B)
    y = candidates[rows, idx]
    J = J[rows, idx] / c[..., None]  # (B, 12, 9)
    C = _sandwich(J, cov_E)
    return RelativePose(y[:, :9].reshape(-1, 3, 3), y[:, 9:], C[:, :9, :9], C[:, 9:, 9:], C[:, :9, 9:])


def _vee(M: Tensor) -> Tensor:
    """The axial vector of the antisymmetric part of M (..., 3, 3)."""
    return torch.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1) / 2


def rotation_vector(R: Tensor, R_ref: Tensor) -> Tensor:
    r"""The rotation vectors ``ω (*, 3)`` with ``R = exp([ω]ₓ) R_ref``: ``log(R R_refᵀ)`` as axis × angle.

    The tangent coordinates in which :func:`rotation_vector_covariance` expresses ``Λ_R``, e.g.
    to compare Monte-Carlo rotations with it. Angles in [0, π]; at π exactly, where ±ω are the
    same rotation, the sign is the one rounding gives.

    Example:
        >>> from torch_svdjac.geometry.scenes import skew
        >>> w = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
        >>> rotation_vector(torch.linalg.matrix_exp(skew(w)), torch.eye(3, dtype=torch.float64))
        tensor([ 0.1000, -0.2000,  0.3000], dtype=torch.float64)
    """
    for name, t in (("R", R), ("R_ref", R_ref)):
        check_float(t, name, "rotation_vector")
    if R.shape[-2:] != (3, 3) or R_ref.shape[-2:] != (3, 3):
        raise ValueError(
            f"rotation_vector(): arguments 'R' and 'R_ref' must have shapes (*, 3, 3), got {tuple(R.shape)} and {tuple(R_ref.shape)}"
        )
    D = R @ R_ref.mT
    v = _vee(D)  # sin θ · axis
    sin = v.norm(dim=-1)
    cos = (D.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    angle = torch.atan2(sin, cos)  # accurate at every angle (acos loses half the digits near 0 and π)
    # Away from π: ω = θ v / |v| (θ / sin θ -> 1 as θ -> 0).
    small = sin < 1e-8
    factor = torch.where(small, torch.ones_like(angle), angle / torch.where(small, torch.ones_like(sin), sin))
    omega = factor.unsqueeze(-1) * v
    # Towards π, v ~ sin θ loses its direction: the axis a comes from the symmetric part,
    # (D + Dᵀ)/2 = cos θ I + (1 - cos θ) a aᵀ, its column of largest diagonal entry, with the sign of v.
    # (No data-dependent branch, so that torch.func.vmap maps it; denominators are 1 where unused.)
    near_pi = cos < 0  # θ > π/2: v / |v| amplifies rounding by 1 / sin θ, the symmetric part does not
    eye = torch.eye(3, dtype=D.dtype, device=D.device)
    aat = ((D + D.mT) / 2 - cos[..., None, None] * eye) / torch.where(near_pi, 1 - cos, 1.0)[..., None, None]
    i = aat.diagonal(dim1=-2, dim2=-1).argmax(-1, keepdim=True)
    col = torch.gather(aat, -1, i.unsqueeze(-2).expand(*aat.shape[:-1], 1)).squeeze(-1)
    axis = col / torch.where(near_pi[..., None], torch.gather(col, -1, i), 1.0).clamp_min(torch.finfo(D.dtype).tiny).sqrt()
    axis = axis * torch.where((axis * v).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(D.dtype)
    return torch.where(near_pi.unsqueeze(-1), angle.unsqueeze(-1) * axis, omega)


def rotation_vector_covariance(R: Tensor, cov_R: Tensor) -> Tensor:
    r"""``Λ_ω (B, 3, 3)``: the covariance ``cov_R (B, 9, 9)`` of the row-major ``vec(R)`` expressed in
    the rotation vector ``ω`` of ``R + δR = exp([ω]ₓ) R`` (to first order ``ω = vee(δR Rᵀ)``).

    Example:
        >>> R = torch.eye(3, dtype=torch.float64)[None]
        >>> rotation_vector_covariance(R, torch.eye(9, dtype=torch.float64)[None]).diagonal(dim1=-2, dim2=-1)
        tensor([[0.5000, 0.5000, 0.5000]], dtype=torch.float64)
    """
    for name, t in (("R", R), ("cov_R", cov_R)):
        check_float(t, name, "rotation_vector_covariance")
    if R.dim() != 3 or R.shape[-2:] != (3, 3) or cov_R.shape != (R.shape[0], 9, 9):
        raise ValueError(
            f"rotation_vector_covariance(): arguments 'R' and 'cov_R' must have shapes (B, 3, 3) and (B, 9, 9), "
            f"got {tuple(R.shape)} and {tuple(cov_R.shape)}"
        )
    L = _rotation_vector_map(R)
    return _sandwich(L, cov_R)


def _rotation_vector_map(R: Tensor) -> Tensor:
    """``L (B, 3, 9)`` with ``ω = L vec(δR) = vee(δR Rᵀ)`` for ``R (B, 3, 3)``: one column per
    entry of the row-major ``vec(R)``."""
    basis = torch.eye(9, dtype=R.dtype, device=R.device).reshape(9, 3, 3)
    return _vee(basis.unsqueeze(0) @ R.mT.unsqueeze(1)).mT


def pose_covariance(pose: RelativePose) -> Tensor:
    r"""``Λ (B, 6, 6)``: the joint covariance of ``(ω, t)``, with ``ω`` the rotation vector of
    ``R + δR = exp([ω]ₓ) R`` (the coordinates of :func:`rotation_vector_covariance`) and ``t`` the
    unit translation, from ``pose.cov_R``, ``pose.cov_t`` and the cross-covariance ``pose.cov_Rt``.

    ``Λ = G C Gᵀ`` with ``G = blockdiag(L, I₃)``, ``L vec(δR) = vee(δR Rᵀ)`` and ``C`` the
    ``12×12`` covariance of ``(vec R, t)``. Rank 5: ``t`` lives on the unit sphere.

    Example:
        >>> from torch_svdjac.geometry import make_scene, RelativePoseCovarianceHead
        >>> s = make_scene(n_points=20)
        >>> cov = pose_covariance(RelativePoseCovarianceHead(s.K1, s.K2, sigma=0.5)(s.points1[None], s.points2[None]))
        >>> cov.shape, int(torch.linalg.matrix_rank(cov[0], rtol=1e-9))
        (torch.Size([1, 6, 6]), 5)
    """
    if not isinstance(pose, RelativePose):
        raise TypeError(f"pose_covariance(): argument 'pose' must be a RelativePose, got {type(pose).__name__}")
    R, cov_R, cov_t, cov_Rt = pose.R, pose.cov_R, pose.cov_t, pose.cov_Rt
    if R.dim() != 3 or R.shape[-2:] != (3, 3):
        raise ValueError(f"pose_covariance(): argument 'pose.R' must have shape (B, 3, 3), got {tuple(R.shape)}")
    B = R.shape[0]
    for name, x, shape in (("cov_R", cov_R, (B, 9, 9)), ("cov_t", cov_t, (B, 3, 3)), ("cov_Rt", cov_Rt, (B, 9, 3))):
        if x.shape != shape:
            raise ValueError(f"pose_covariance(): argument 'pose.{name}' must have shape {shape} with B = {B}, got {tuple(x.shape)}")
    C = torch.cat([torch.cat([cov_R, cov_Rt], -1), torch.cat([cov_Rt.mT, cov_t], -1)], -2)  # (B, 12, 12)
    G = torch.zeros(B, 6, 12, dtype=R.dtype, device=R.device)
    G[:, :3, :9] = _rotation_vector_map(R)
    G[:, 3:, 9:] = torch.eye(3, dtype=R.dtype, device=R.device)
    return _sandwich(G, C)
