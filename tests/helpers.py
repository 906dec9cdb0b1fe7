"""Shared inputs and gauge-invariant functions for the tests."""
from __future__ import annotations

import torch

import torch_svdjac
from torch_svdjac._align import align_svd

W = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def random_rotation(gen: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q.to(dtype)


def skew(t: torch.Tensor) -> torch.Tensor:
    z = torch.zeros((), dtype=t.dtype)
    return torch.stack(
        [torch.stack([z, -t[2], t[1]]), torch.stack([t[2], z, -t[0]]), torch.stack([-t[1], t[0], z])]
    )


def essential(gen: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    """E = [t]x R with |t| = 1: singular values exactly (1, 1, 0) in exact arithmetic."""
    R = random_rotation(gen)
    t = torch.randn(3, generator=gen, dtype=torch.float64)
    return (skew(t / t.norm()) @ R).to(dtype)


def with_spectrum(gen: torch.Generator, s, m: int, n: int, dtype=torch.float64) -> torch.Tensor:
    """A random m x n matrix with prescribed singular values s (length min(m, n))."""
    k = min(m, n)
    U, _ = torch.linalg.qr(torch.randn(m, k, generator=gen, dtype=torch.float64))
    V, _ = torch.linalg.qr(torch.randn(n, k, generator=gen, dtype=torch.float64))
    return (U * torch.as_tensor(s, dtype=torch.float64)) @ V.T if k else torch.zeros(m, n, dtype=torch.float64)


def det_fixed(U: torch.Tensor, Vh: torch.Tensor):
    """(U, V) of a 3x3 SVD with det +1, as two-view geometry uses them."""
    V = Vh.mT
    fix_u = torch.ones(3, dtype=U.dtype)
    fix_v = torch.ones(3, dtype=U.dtype)
    fix_u[2] = torch.sign(torch.det(U.detach()))
    fix_v[2] = torch.sign(torch.det(V.detach()))
    return U * fix_u, V * fix_v


def rotation_from_essential(U: torch.Tensor, Vh: torch.Tensor) -> torch.Tensor:
    U, V = det_fixed(U, Vh)
    return U @ W.to(U.dtype) @ V.mT


def essential_losses():
    """Gauge-invariant functions of (U, S, Vh) at an essential matrix (DESIGN.md D2)."""
    return {
        "rotation": lambda U, S, Vh: rotation_from_essential(U, Vh),
        "translation_outer": lambda U, S, Vh: U[:, 2:3] @ U[:, 2:3].T,
        "pair_projector": lambda U, S, Vh: U[:, :2] @ U[:, :2].T + 2 * Vh[:2].T @ Vh[:2],
    }


def aligned_central_difference(fn, svd, A, dA, h=1e-6, ref=None):
    """(f(A + h dA) - f(A - h dA)) / 2h with each perturbed SVD aligned to A's (DESIGN.md D9).

    ``svd`` returns (U, S, Vh); ``fn`` maps them to a tensor. The reference SVD (``ref``, or
    torch_svdjac's, whose branch its gradients follow) is det-fixed first so that ``fn`` is evaluated on one branch throughout:
    U W Vᵀ and U Wᵀ Vᵀ are both rotations, and a reflection inside the repeated pair swaps them.
    """
    U0, S0, Vh0 = torch_svdjac.svd(A) if ref is None else ref
    U0f, V0f = det_fixed(U0, Vh0) if A.shape == (3, 3) else (U0, Vh0.mT)
    Vh0f = V0f.mT
    out = []
    for sign in (1.0, -1.0):
        U, S, Vh = svd(A + sign * h * dA)
        U, S, Vh = align_svd(U, S, Vh, U0f, S0, Vh0f)
        out.append(fn(U, S, Vh))
    return (out[0] - out[1]) / (2 * h)


def torch_svd(A, full_matrices=False):
    """torch.linalg.svd with torch_svdjac's sign convention (differentiable; an independent
    reference): each column of U has its first largest-magnitude entry positive, the matching
    row of Vh flips with it, and extra rows of Vh are normalised on their own."""
    U, S, Vh = torch.linalg.svd(A, full_matrices=full_matrices)
    K = S.shape[-1]
    Ud = U.detach()
    du = torch.sign(torch.gather(Ud, -2, Ud.abs().argmax(-2, keepdim=True)))  # (..., 1, ku)
    Vd = Vh.detach()
    dv = torch.sign(torch.gather(Vd, -1, Vd.abs().argmax(-1, keepdim=True)))  # (..., kv, 1)
    dv = torch.cat([du[..., 0, :K].unsqueeze(-1), dv[..., K:, :]], dim=-2)
    return torch.return_types.linalg_svd((U * du, S, Vh * dv))
