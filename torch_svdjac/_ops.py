"""Typed wrappers of the ``torch.ops.svdjac`` operators, their fake kernels and vmap rules.

The operators themselves are C++ CPU kernels (``csrc/``); importing ``torch_svdjac._C``
registers them. Fake kernels let ``torch.compile`` and ``opcheck`` trace them; vmap rules
let ``torch.func`` transforms call them on batched tensors.
"""
from __future__ import annotations

import math
import os
from typing import Optional, Tuple

import torch
from torch import Tensor

from . import _C  # noqa: F401  (loads the operator library)

_ops = torch.ops.svdjac

_PATHS = {"auto": 0, "lapack": 1}


def set_path(path: str) -> None:
    """Chooses the CPU kernels: ``"auto"`` (default) runs the fused small-matrix kernels for
    matrices up to 8 x 8 and LAPACK (the SVD) and BLAS (its derivatives) above; ``"lapack"``
    runs LAPACK and BLAS everywhere.
    The environment variable ``SVDJAC_PATH`` sets it at import. Both paths return the same
    sign convention (see :func:`torch_svdjac.svd`)."""
    if not isinstance(path, str):
        raise TypeError(f"set_path(): argument 'path' must be a str, got {type(path).__name__}")
    if path not in _PATHS:
        raise ValueError(f"set_path(): argument 'path' must be one of {sorted(_PATHS)}, got {path!r}")
    _ops._set_path(_PATHS[path])


def get_path() -> str:
    """The current kernel path (see :func:`set_path`)."""
    code = _ops._get_path()
    return next(name for name, c in _PATHS.items() if c == code)


def svd(A: Tensor, full_matrices: bool) -> Tuple[Tensor, Tensor, Tensor]:
    """``(U, S, Vh)`` of ``A (..., M, N)`` via LAPACK, parallel over the batch."""
    return _ops.svd.default(A, full_matrices)


def svd_differentiable(A: Tensor, full_matrices: bool, tol: Optional[float]) -> Tuple[Tensor, Tensor, Tensor]:
    """:func:`svd` with reverse mode registered on the operator (``autograd.py``), ``tol`` being
    its derivative's degeneracy tolerance: what ``torch.compile`` runs, so that gradients
    survive where Dynamo inlines an ``autograd.Function``'s forward (under ``vmap``)."""
    return _ops.svd_differentiable.default(A, full_matrices, tol)


def svd_backward(
    gU: Optional[Tensor],
    gS: Optional[Tensor],
    gVh: Optional[Tensor],
    U: Tensor,
    S: Tensor,
    Vh: Tensor,
    full_matrices: bool,
    tol: Optional[float],
) -> Tensor:
    """The VJP gA of docs/math.md D5/D6 for cotangents (gU, gS, gVh); ``None`` means zero."""
    return _ops.svd_backward.default(gU, gS, gVh, U, S, Vh, full_matrices, tol)


def svd_jvp(
    dA: Tensor, U: Tensor, S: Tensor, Vh: Tensor, full_matrices: bool, tol: Optional[float]
) -> Tuple[Tensor, Tensor, Tensor]:
    """The JVP (dU, dS, dVh) of docs/math.md D4/D6 for the tangent dA."""
    return _ops.svd_jvp.default(dA, U, S, Vh, full_matrices, tol)


def svd_jacobian(U: Tensor, S: Tensor, Vh: Tensor, tol: Optional[float]) -> Tuple[Tensor, Tensor, Tensor]:
    """The full Jacobian (dU, dS, dVh) of docs/math.md D7 for a thin SVD."""
    return _ops.svd_jacobian.default(U, S, Vh, tol)


def svd_with_jacobian(A: Tensor, tol: Optional[float]) -> Tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """``(U, S, Vh, dU, dS, dVh)``: :func:`svd` (thin) and :func:`svd_jacobian` in one call."""
    return _ops.svd_with_jacobian.default(A, tol)


# ----------------------------------------------------------------------------- fake kernels
def _factor_shapes(A_shape, full_matrices):
    *batch, M, N = A_shape
    K = min(M, N)
    return (
        (*batch, M, M if full_matrices else K),
        (*batch, K),
        (*batch, N if full_matrices else K, N),
    )


def _check_matrix_fake(t: Tensor, op: str, name: str) -> None:
    """The C++ check_matrix() of csrc/common.cpp, for fake tensors (same messages and types)."""
    torch._check_not_implemented(
        not t.is_complex(), lambda: f"{op}(): argument '{name}' is complex; complex inputs are not supported yet"
    )
    torch._check_type(
        t.dtype in (torch.float32, torch.float64),
        lambda: f"{op}(): argument '{name}' must be float32 or float64, got {t.dtype}",
    )
    torch._check_value(
        t.dim() >= 2, lambda: f"{op}(): argument '{name}' must have at least 2 dimensions (..., M, N), got {t.dim()}"
    )


def _check_like_fake(t: Tensor, ref: Tensor, op: str, name: str, shape) -> None:
    """The C++ check_like() of csrc/common.cpp, for fake tensors (same messages and types)."""
    torch._check_type(
        t.dtype == ref.dtype, lambda: f"{op}(): argument '{name}' must have dtype {ref.dtype}, got {t.dtype}"
    )
    torch._check_value(
        tuple(t.shape) == tuple(shape),
        lambda: f"{op}(): argument '{name}' must have shape {list(shape)}, got {list(t.shape)}",
    )


def _check_tol_fake(tol, op: str) -> None:
    """The C++ check_tol() of csrc/common.cpp, for traced calls (same message: C++ prints the
    double as %g does)."""
    torch._check_value(
        tol is None or 0.0 <= tol < math.inf,
        lambda: f"{op}(): argument 'tol' must be None or a finite number >= 0, got {tol:g}",
    )


def _check_factors_fake(U: Tensor, S: Tensor, Vh: Tensor, full_matrices: bool, op: str):
    """The C++ check_factors() of csrc/svd.cpp for fake tensors: the (M, N, K) of the factors
    of one (..., M, N) input, so that a traced call fails where the kernel would."""
    _check_matrix_fake(U, op, "U")
    _check_matrix_fake(Vh, op, "Vh")
    M, N = U.shape[-2], Vh.shape[-1]
    K = torch.sym_min(M, N)
    batch = tuple(U.shape[:-2])
    _check_like_fake(U, U, op, "U", (*batch, M, M if full_matrices else K))
    _check_like_fake(S, U, op, "S", (*batch, K))
    _check_like_fake(Vh, U, op, "Vh", (*batch, N if full_matrices else K, N))
    return M, N, K


@torch.library.register_fake("svdjac::svd")
def _svd_fake(A, full_matrices):
    _check_matrix_fake(A, "svd", "A")
    u, s, vh = _factor_shapes(A.shape, full_matrices)
    return A.new_empty(u), A.new_empty(s), A.new_empty(vh)


@torch.library.register_fake("svdjac::svd_differentiable")
def _svd_differentiable_fake(A, full_matrices, tol):
    out = _svd_fake(A, full_matrices)
    _check_tol_fake(tol, "svd_differentiable")
    return out


@torch.library.register_fake("svdjac::svd_backward")
def _svd_backward_fake(gU, gS, gVh, U, S, Vh, full_matrices, tol):
    _check_factors_fake(U, S, Vh, full_matrices, "svd_backward")
    _check_tol_fake(tol, "svd_backward")
    for name, g, like in (("gU", gU, U), ("gS", gS, S), ("gVh", gVh, Vh)):
        if g is not None:
            _check_like_fake(g, U, "svd_backward", name, like.shape)
    return U.new_empty((*U.shape[:-1], Vh.shape[-1]))


@torch.library.register_fake("svdjac::svd_jvp")
def _svd_jvp_fake(dA, U, S, Vh, full_matrices, tol):
    M, N, _ = _check_factors_fake(U, S, Vh, full_matrices, "svd_jvp")
    _check_tol_fake(tol, "svd_jvp")
    _check_like_fake(dA, U, "svd_jvp", "dA", (*U.shape[:-2], M, N))
    return U.new_empty(U.shape), S.new_empty(S.shape), Vh.new_empty(Vh.shape)


@torch.library.register_fake("svdjac::svd_jacobian")
def _svd_jacobian_fake(U, S, Vh, tol):
    M, N, K = _check_factors_fake(U, S, Vh, False, "svd_jacobian")
    _check_tol_fake(tol, "svd_jacobian")
    batch = U.shape[:-2]
    return U.new_empty((*batch, M, K, M, N)), U.new_empty((*batch, K, M, N)), U.new_empty((*batch, K, N, M, N))


@torch.library.register_fake("svdjac::svd_with_jacobian")
def _svd_with_jacobian_fake(A, tol):
    _check_matrix_fake(A, "svd_jacobian", "A")  # the C++ operator names the public function
    _check_tol_fake(tol, "svd_jacobian")
    U, S, Vh = _svd_fake(A, False)
    return (U, S, Vh, *_svd_jacobian_fake(U, S, Vh, tol))


# ----------------------------------------------------------------------------- vmap rules
def _to_front(x: Optional[Tensor], bdim: Optional[int], size: int) -> Optional[Tensor]:
    """Moves the vmapped dim to the front, materialising it for unbatched arguments.

    The operators batch over all leading dims, so a vmapped call is one call on a
    tensor with one more leading dim.
    """
    if x is None:
        return None
    if bdim is None:
        return x.unsqueeze(0).expand(size, *x.shape).contiguous()
    return x.movedim(bdim, 0)


@torch.library.register_vmap("svdjac::svd")
def _svd_vmap(info, in_dims, A, full_matrices):
    out = svd(_to_front(A, in_dims[0], info.batch_size), full_matrices)
    return out, (0, 0, 0)


@torch.library.register_vmap("svdjac::svd_differentiable")
def _svd_differentiable_vmap(info, in_dims, A, full_matrices, tol):
    return svd_differentiable(_to_front(A, in_dims[0], info.batch_size), full_matrices, tol), (0, 0, 0)


@torch.library.register_vmap("svdjac::svd_backward")
def _svd_backward_vmap(info, in_dims, gU, gS, gVh, U, S, Vh, full_matrices, tol):
    args = [_to_front(x, d, info.batch_size) for x, d in zip((gU, gS, gVh, U, S, Vh), in_dims)]
    return svd_backward(*args, full_matrices, tol), 0


@torch.library.register_vmap("svdjac::svd_jvp")
def _svd_jvp_vmap(info, in_dims, dA, U, S, Vh, full_matrices, tol):
    args = [_to_front(x, d, info.batch_size) for x, d in zip((dA, U, S, Vh), in_dims)]
    return svd_jvp(*args, full_matrices, tol), (0, 0, 0)


@torch.library.register_vmap("svdjac::svd_jacobian")
def _svd_jacobian_vmap(info, in_dims, U, S, Vh, tol):
    args = [_to_front(x, d, info.batch_size) for x, d in zip((U, S, Vh), in_dims)]
    return svd_jacobian(*args, tol), (0, 0, 0)


@torch.library.register_vmap("svdjac::svd_with_jacobian")
def _svd_with_jacobian_vmap(info, in_dims, A, tol):
    return svd_with_jacobian(_to_front(A, in_dims[0], info.batch_size), tol), (0,) * 6


def _path_from_environment() -> str:
    path = os.environ.get("SVDJAC_PATH") or "auto"  # set but empty (SVDJAC_PATH= python ...) counts as unset
    if path not in _PATHS:
        raise ValueError(f"the environment variable SVDJAC_PATH must be one of {sorted(_PATHS)} (or unset or empty), got {path!r}")
    return path


set_path(_path_from_environment())
