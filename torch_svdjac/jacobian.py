"""The full SVD Jacobian: closed form in O(N⁴) (docs/math.md D7) and aligned finite differences (D9)."""
from __future__ import annotations

import math
import numbers
from typing import NamedTuple, Optional

import torch
import torch.autograd.forward_ad as forward_ad
from torch import Tensor
from torch._C._functorch import get_interpreter_stack, is_batchedtensor

from . import _ops, reference
from ._align import align_svd
from .autograd import _nothing_differentiates_primals, _refuse_forward_mode_when_compiling, _use_kernels
from .linalg import _REAL_DTYPES, _as_float, _as_op, _check_matrix, _check_tol, _describe_number, svd

__all__ = ["DEFAULT_MAX_BYTES", "SVDJacobian", "finite_difference_jacobian", "svd_jacobian"]

#: Default memory budget of :func:`svd_jacobian`'s output (2 GiB).
DEFAULT_MAX_BYTES = 2 * 1024**3


class SVDJacobian(NamedTuple):
    """The thin SVD of ``A (*, M, N)`` and its Jacobian, in the layout of ``torch.func.jacrev``.

    ``dU[..., a, k, i, j] = ∂U[a, k]/∂A[i, j]`` (``(*, M, K, M, N)``),
    ``dS[..., k, i, j] = ∂S[k]/∂A[i, j]`` (``(*, K, M, N)``),
    ``dVh[..., k, b, i, j] = ∂Vh[k, b]/∂A[i, j]`` (``(*, K, N, M, N)``).
    """

    U: Tensor
    S: Tensor
    Vh: Tensor
    dU: Tensor
    dS: Tensor
    dVh: Tensor


def _size(n) -> str:
    """A byte count for messages: exact, with GB for large ones; no format specifications,
    which a symbolic size under torch.compile (dynamic shapes) refuses."""
    return f"{n} bytes" + (f" ({n / 1e9} GB)" if n >= 10**6 else "")


def jacobian_nbytes(shape, dtype: torch.dtype) -> int:
    """Bytes of the (dU, dS, dVh) of :func:`svd_jacobian` for an input of ``shape``."""
    *batch, M, N = shape
    K = min(M, N)
    return math.prod(batch) * K * M * N * (M + 1 + N) * dtype.itemsize


def svd_jacobian(
    A: Tensor, *, degenerate_tol: Optional[float] = None, max_bytes: int = DEFAULT_MAX_BYTES
) -> SVDJacobian:
    r"""The thin SVD of ``A`` and its full Jacobian in closed form (paper Eqs. 7–9).

    The O(N⁴) factorisation of docs/math.md D7 — the size of the answer — instead of the O(N⁵) of
    solving the paper's 2×2 systems for every entry or of ``torch.func.jacfwd``. At repeated
    or zero singular values it is the minimum-norm Jacobian (docs/math.md D2): finite, and exact
    when contracted with the gauge-invariant functions that :func:`torch_svdjac.svd` lists.

    Args:
        A: ``(*, M, N)`` float32/float64 tensor.
        degenerate_tol: absolute degeneracy tolerance (default: docs/math.md D8, per matrix).
        max_bytes: refuse, before allocating, an output larger than this (default 2 GiB).
            For large N use vector products instead: ``torch.autograd.grad`` /
            ``torch.func.vjp`` or ``torch.func.jvp`` through :func:`torch_svdjac.svd`
            cost O(N³) each.

    Returns:
        :class:`SVDJacobian` ``(U, S, Vh, dU, dS, dVh)``. The C++ kernels compute them when
        nothing will differentiate the result. When something will (``A`` requires grad in
        grad mode, a ``torch.func`` grad or jvp transform, a forward-AD dual level), or ``A``
        is not on the CPU, the factors come from :func:`torch_svdjac.svd` and the Jacobian
        from ``reference.py``, and all six are differentiable.

    Raises:
        TypeError: ``A`` is not a dense float32/float64 tensor, or ``max_bytes`` or
            ``degenerate_tol`` is not a number.
        ValueError: the output would exceed ``max_bytes`` (the message states its size), a
            negative ``max_bytes`` or ``degenerate_tol``, or any condition
            :func:`torch_svdjac.svd` rejects (fewer than 2 dims, non-finite entries).

    Example:
        >>> import torch, torch_svdjac
        >>> A = torch.tensor([[3.0, 0.0], [0.0, 2.0]], dtype=torch.float64)
        >>> J = torch_svdjac.svd_jacobian(A)
        >>> J.dS[0]  # ∂s_0/∂A = u_0 v_0ᵀ
        tensor([[1., 0.],
                [0., 0.]], dtype=torch.float64)
    """
    # The common call (a plain CPU tensor, default tolerance, an int budget, nothing that will
    # differentiate the result), decided in fewer Python steps than the checked path below
    # takes to reach the same kernel call: it follows the previous call's megabytes of
    # writes, when every step runs with cold caches (the checked path costs ~20 µs more at
    # 32×32). Whatever fails a condition here takes the checked path, which names the problem.
    if (
        type(A) is Tensor
        and degenerate_tol is None
        and type(max_bytes) is int
        and A.is_cpu
        and A.dtype in _REAL_DTYPES
        and A.ndim >= 2
        and A.layout is torch.strided
        and not A.is_nested
        and not (A.requires_grad and torch.is_grad_enabled())
        and not torch.compiler.is_compiling()  # Dynamo cannot trace the next check
        # No torch.func transform. (Today's torch.func.jvp also opens a forward-AD level, which
        # the next check refuses, and grad makes A require grad: this guards against that
        # changing.)
        and get_interpreter_stack() is None
        and getattr(forward_ad, "_current_level", 0) < 0  # no forward-AD dual level
    ):
        M, N = A.shape[-2:]
        if A.numel() * min(M, N) * (M + 1 + N) * A.element_size() <= max_bytes:  # jacobian_nbytes
            return SVDJacobian._make(_ops.svd_with_jacobian(A, None))  # (its errors name svd_jacobian)
    A = _check_matrix(A, "A", "svd_jacobian")
    tol = _check_tol(degenerate_tol, "svd_jacobian")
    if isinstance(max_bytes, bool) or not isinstance(max_bytes, numbers.Real):
        raise TypeError(f"svd_jacobian(): argument 'max_bytes' must be a non-negative number, got {max_bytes!r}")
    if not max_bytes >= 0:  # also NaN
        raise ValueError(f"svd_jacobian(): argument 'max_bytes' must be a non-negative number, got {max_bytes!r}")
    nbytes = jacobian_nbytes(A.shape, A.dtype)
    if nbytes > max_bytes:
        *batch, M, N = A.shape
        K = min(M, N)
        per = A.element_size() * math.prod(batch)
        raise ValueError(
            f"svd_jacobian(): the Jacobian of argument 'A' with shape {tuple(A.shape)} ({A.dtype}) needs "
            f"{_size(nbytes)} (dU {_size(per * M * K * M * N)}, dS {_size(per * K * M * N)}, dVh {_size(per * K * N * M * N)}), "
            f"more than max_bytes = {_size(max_bytes)}. Pass a larger max_bytes, split the batch, or use "
            "vector-Jacobian / Jacobian-vector products through torch_svdjac.svd (O(N³) each)."
        )
    with _as_op("svd_jacobian"):
        if torch.compiler.is_compiling():
            # Traced by Dynamo, which cannot trace the interpreter checks of _use_kernels. Only
            # reverse mode can differentiate the result here (a torch.func grad transform in
            # the compiled function makes A require grad), so requires_grad decides; a vmap
            # level's BatchedTensor hides it (and Dynamo cannot unwrap one), so under vmap
            # with grad mode on the differentiable path serves.
            _refuse_forward_mode_when_compiling("svd_jacobian")
            kernels = A.is_cpu and not (torch.is_grad_enabled() and (A.requires_grad or is_batchedtensor(A)))
        else:
            kernels = _use_kernels(A) and _nothing_differentiates_primals()
        if kernels:
            # Nothing will differentiate the result: skip the autograd.Function around the SVD.
            return SVDJacobian._make(_ops.svd_with_jacobian(A, tol))
        U, S, Vh = svd(A, degenerate_tol=tol)
        return SVDJacobian(U, S, Vh, *reference.svd_jacobian(U, S, Vh, tol))


def finite_difference_jacobian(A: Tensor, *, step: Optional[float] = None) -> SVDJacobian:
    r"""The SVD Jacobian by central differences with the sign and basis alignment of the
    paper's §2.3 (docs/math.md D9). O(N⁵): a check of :func:`svd_jacobian`, not a substitute.

    Each perturbed SVD of ``A ± h e_i e_jᵀ`` is aligned to the SVD of ``A``: column pairs
    flipped to match signs, each cluster of singular values closer than ``h`` rotated onto
    the reference basis (orthogonal Procrustes), left and right vectors of singular values
    below ``h`` aligned separately. Without this, LAPACK's independent sign choices make the
    quotients meaningless.

    At repeated or zero singular values a single ``s_k`` has a kink, and the derivatives of
    the individual ``s_k`` (``dS``), and at zero singular values of non-square matrices also
    ``dU``/``dVh``, are one finite choice each: the differences and :func:`svd_jacobian` pick
    different ones there (rotated diag(2, 2, 1): ``dS`` differs by ~0.4; at a zero ``s_k`` the
    differences give 0, :func:`svd_jacobian` ``u_k v_kᵀ``). Compare what is
    differentiable there, e.g. gauge-invariant contractions (projectors, ``ΣS²``).

    Args:
        A: ``(*, M, N)`` float32/float64 tensor.
        step: the step ``h`` (absolute); default ``eps(dtype)^(1/3) · s_max`` per matrix. In
            float32 that is 5e-3 · s_max: singular values or gaps below it get O(1) errors (the
            alignment merges such gaps into one cluster), so check float32 inputs in float64
            (``A.double()``).

    Returns:
        :class:`SVDJacobian` in the layout of :func:`svd_jacobian` (not differentiable).
    """
    A = _check_matrix(A, "A", "finite_difference_jacobian")
    if A.device.type == "meta":
        raise ValueError("finite_difference_jacobian(): argument 'A' is a meta tensor; differences need its values")
    if step is not None:
        if isinstance(step, bool) or not isinstance(step, numbers.Real):
            raise TypeError(f"finite_difference_jacobian(): argument 'step' must be a positive number, got {step!r}")
        if not (math.isfinite(_as_float(step)) and step > 0):
            raise ValueError(
                f"finite_difference_jacobian(): argument 'step' must be a positive finite number, got {_describe_number(step)}"
            )
        step = float(step)
        if A.numel():  # all matrices checked before any work
            amax = A.detach().abs().amax((-2, -1))  # (*batch)
            lost = ~(step > 4 * torch.finfo(A.dtype).eps * amax)
            if bool(lost.any()):
                first = tuple(int(i) for i in lost.nonzero()[0])
                where = f" at batch index {first}" if first else ""  # as svd()'s own message: (1,) or (1, 0)
                raise ValueError(
                    f"finite_difference_jacobian(): argument 'step' ({step!r}) is too small for A (max |A| = "
                    f"{float(amax[first])!r}{where}): steps up to 4 eps max |A| are lost to rounding in A ± step"
                )
    *batch, M, N = A.shape
    K = min(M, N)
    with torch.no_grad(), _as_op("finite_difference_jacobian"):
        U, S, Vh = svd(A)
        flat = [t.reshape(math.prod(batch), *t.shape[len(batch):]) for t in (A, U, S, Vh)]  # (-1 fails at M N = 0)
        eye = torch.eye(M * N, dtype=A.dtype, device=A.device).view(M * N, M, N)
        out = {"dU": [], "dS": [], "dVh": []}
        for a, u, s, vh in zip(*flat):
            smax = float(s[0]) if K else 0.0
            h = step if step is not None else torch.finfo(A.dtype).eps ** (1 / 3) * (smax if smax > 0 else 1.0)
            perturbed = torch.cat([a + h * eye, a - h * eye])  # (2 M N, M, N)
            Up, Sp, Vhp = align_svd(*svd(perturbed), u, s, vh, tol=h)
            diff = [(x[: M * N] - x[M * N :]) / (2 * h) for x in (Up, Sp, Vhp)]  # leading (i, j)
            out["dU"].append(diff[0].permute(1, 2, 0).reshape(M, K, M, N))
            out["dS"].append(diff[1].mT.reshape(K, M, N))
            out["dVh"].append(diff[2].permute(1, 2, 0).reshape(K, N, M, N))
        J = {
            k: (torch.stack(v) if v else A.new_empty((0, *shape))).reshape(*batch, *shape)
            for (k, v), shape in zip(out.items(), [(M, K, M, N), (K, M, N), (K, N, M, N)])
        }
    return SVDJacobian(U, S, Vh, J["dU"], J["dS"], J["dVh"])
