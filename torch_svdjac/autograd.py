"""The SVD as a ``torch.autograd.Function``: forward, setup_context, backward, jvp, vmap.
Two twins with the same derivatives serve where that Function would be slower or refused:
``SVDFunctionEager`` (plain eager reverse mode, cheaper per call) and
``SVDFunctionCompiled`` (torch.compile, which refuses a custom jvp).

CPU tensors run the C++ kernels of ``_ops``; other devices, and any call whose result
must itself be differentiated (double backward, ``torch.func`` transforms stacked on
each other), run the plain-torch formulas of ``reference``.
"""
from __future__ import annotations

import numbers
import sys
from typing import Optional

import torch
import torch.autograd.forward_ad as forward_ad
from torch import Tensor
from torch._C._functorch import (
    TransformType,
    get_interpreter_stack,
    get_unwrapped,
    is_functorch_wrapped_tensor,
    is_legacy_batchedtensor,
)
from torch._functorch.pyfunctorch import retrieve_all_functorch_interpreters

from . import _ops, reference


def _transforms_allow_kernels() -> bool:
    """Whether the active torch.func transforms leave the kernels' result undifferentiated.

    The kernels have no derivative of their own. A vmap level is served by their vmap
    rules and the innermost jvp level consumes the jvp rule's result as a tangent; any
    grad level, or a jvp level outside another transform, would differentiate it again.
    """
    if get_interpreter_stack() is None:
        return True  # no transform (the common case, without building the interpreter list)
    interpreters = retrieve_all_functorch_interpreters()  # outermost first
    for i, interpreter in enumerate(interpreters):
        key = interpreter.key()
        if key == TransformType.Grad or (key == TransformType.Jvp and i != len(interpreters) - 1):
            return False
    return True


def _plain_eager(A: Tensor) -> bool:
    """Whether ``svd(A)`` runs in plain eager autograd: a tensor or parameter (no other
    subclass), outside torch.func transforms, forward-mode AD levels, torch function modes and
    torch.compile. Only reverse mode can then differentiate the result, which
    :class:`SVDFunctionEager` serves."""
    return (
        not torch.compiler.is_compiling()  # first: Dynamo cannot trace the checks below
        and type(A) in (Tensor, torch.nn.Parameter)
        and getattr(forward_ad, "_current_level", 0) < 0
        and not torch._C._is_torch_function_mode_enabled()
        and get_interpreter_stack() is None
    )


def _nested_jvp() -> bool:
    """Inside an autograd.Function's jvp rule: whether an outer jvp level is active. Such a
    level does not differentiate the rule (measured with torch 2.15: jvp-of-jvp and
    jacfwd(jacfwd(.)) come out as silent zeros)."""
    return sum(i.key() == TransformType.Jvp for i in retrieve_all_functorch_interpreters()) > 1


def _refuse_forward_over_forward() -> None:
    if _nested_jvp():
        raise NotImplementedError(
            "svd(): forward-over-forward differentiation (torch.func.jvp of a jvp, "
            "jacfwd(jacfwd(...))) is not supported: PyTorch does not differentiate an "
            "autograd.Function's jvp rule again, so the result would be silently zero. "
            "Use torch.func.hessian, jacfwd(jacrev(...)) or jacrev(jacfwd(...)) instead."
        )


def _refuse_forward_mode_when_compiling(op: str) -> None:
    """Under torch.compile, refuses forward-mode AD (a torch.func jvp/jacfwd/hessian or a
    forward-AD dual level, which Dynamo traces as ``forward_ad._current_level``): Dynamo
    refuses an autograd.Function with a jvp rule, and the traced operators have no forward
    derivative, so the tangents would silently come out zero (measured with torch 2.15)."""
    if getattr(forward_ad, "_current_level", -1) >= 0:
        raise NotImplementedError(
            f"{op}(): forward-mode differentiation (torch.func.jvp, jacfwd, hessian or forward_ad) inside "
            "torch.compile is not supported: the compiled operators have no forward derivative. Apply the "
            "transform outside the compiled function, or use reverse mode (torch.func.jacrev, .backward())."
        )


def _use_kernels(*tensors: Optional[Tensor]) -> bool:
    """True when the C++ kernels may serve: CPU tensors whose result is not differentiated
    again. ``torch.is_grad_enabled()`` inside backward means create_graph=True; then, and
    under transforms that differentiate the result, or for a dual tensor of
    ``torch.autograd.forward_ad``, the reference path serves."""
    grad = torch.is_grad_enabled()
    transforms = get_interpreter_stack() is not None
    # A forward-AD level of its own (torch.func's jvp also opens one; its interpreters decide).
    dual_level = getattr(forward_ad, "_current_level", 0) >= 0 and not transforms
    for t in tensors:
        if t is not None:
            if t.device.type != "cpu":
                return False
            if grad and (t.requires_grad or (transforms and _unwrapped_requires_grad(t))):
                return False
            if dual_level and (is_legacy_batchedtensor(t) or forward_ad.unpack_dual(t).tangent is not None):
                return False  # (legacy-vmap tensors, e.g. gradcheck's batched checks, cannot be unpacked)
    return _transforms_allow_kernels()


def _unwrapped_requires_grad(t: Tensor) -> bool:
    """Whether the tensor beneath torch.func's wrappers requires grad: a vmap level's
    BatchedTensor says False while reverse mode outside the transform records the ops on the
    tensor it wraps (grad levels are refused by _transforms_allow_kernels)."""
    while is_functorch_wrapped_tensor(t):
        t = get_unwrapped(t)
    return t.requires_grad


def _nothing_differentiates_primals() -> bool:
    """Whether a primal result (what a user's call returns, as opposed to a derivative rule's)
    escapes differentiation: no torch.func grad or jvp level and no forward-AD dual level.
    Stricter than _transforms_allow_kernels, which lets the innermost jvp level through
    because there the jvp rule's result is itself the tangent."""
    if getattr(forward_ad, "_current_level", 0) >= 0:
        return False
    if get_interpreter_stack() is None:
        return True
    return not any(i.key() in (TransformType.Grad, TransformType.Jvp) for i in retrieve_all_functorch_interpreters())


def _forward(A: Tensor, full_matrices: bool):
    if A.device.type == "cpu":
        return _ops.svd(A, full_matrices)
    # The meta device has no data to check, and a compiled graph must not sync.
    checkable = A.device.type != "meta" and not torch.compiler.is_compiling()
    if checkable and not bool(torch.isfinite(A).all()):
        bad = ~torch.isfinite(A).flatten(-2).all(-1)  # (*batch)
        where = ""
        if bad.dim() > 0:
            first = tuple(int(i) for i in bad.nonzero()[0])
            where = f" in the matrix at batch index ({', '.join(map(str, first))})"
        raise ValueError(f"svd(): argument 'A' contains non-finite values (NaN or Inf){where}")
    return reference.svd(A, full_matrices)


def _backward(gU, gS, gVh, U, S, Vh, full_matrices, tol):
    if _use_kernels(gU, gS, gVh, U, S, Vh):
        return _ops.svd_backward(gU, gS, gVh, U, S, Vh, full_matrices, tol)
    return reference.svd_backward(gU, gS, gVh, U, S, Vh, full_matrices, tol)


class SVDFunction(torch.autograd.Function):
    """``(U, S, Vh) = svd(A)`` with the degeneracy-safe derivatives of docs/math.md D2–D6.

    Arguments of ``apply``: ``A (..., M, N)``, ``full_matrices: bool``,
    ``tol: float | None`` (absolute degeneracy tolerance; None = D8's default).
    """

    @staticmethod
    def forward(A: Tensor, full_matrices: bool, tol: Optional[float]):
        # svd() has checked them; a direct apply() would otherwise fail only in backward
        if not isinstance(full_matrices, bool):
            raise TypeError(f"SVDFunction.apply(): argument 'full_matrices' must be a bool, got {type(full_matrices).__name__}")
        if tol is not None and (isinstance(tol, bool) or not isinstance(tol, numbers.Real)):
            raise TypeError(f"SVDFunction.apply(): argument 'tol' must be None or a float, got {type(tol).__name__}")
        if tol is not None and not 0.0 <= tol <= sys.float_info.max:
            from .linalg import _describe_number  # (linalg imports this module)

            raise ValueError(
                f"SVDFunction.apply(): argument 'tol' must be None or a finite number >= 0, got {_describe_number(tol)}"
            )
        return _forward(A, full_matrices)

    @staticmethod
    def setup_context(ctx, inputs, output):
        _, full_matrices, tol = inputs
        ctx.full_matrices, ctx.tol = full_matrices, tol
        ctx.set_materialize_grads(False)  # unused outputs arrive as None: no zero work
        ctx.save_for_backward(*output)
        ctx.save_for_forward(*output)

    @staticmethod
    def backward(ctx, gU, gS, gVh):
        U, S, Vh = ctx.saved_tensors
        return _backward(gU, gS, gVh, U, S, Vh, ctx.full_matrices, ctx.tol), None, None

    @staticmethod
    def jvp(ctx, dA, _full_matrices, _tol):
        _refuse_forward_over_forward()
        U, S, Vh = ctx.saved_tensors
        if _use_kernels(dA, U, S, Vh):
            return _ops.svd_jvp(dA, U, S, Vh, ctx.full_matrices, ctx.tol)
        # Tangents must have the primal outputs' (contiguous) layout, or forward AD of an input
        # that requires grad (forward-over-reverse) trips autograd's view-layout assert.
        return tuple(t.contiguous() for t in reference.svd_jvp(dA, U, S, Vh, ctx.full_matrices, ctx.tol))

    @staticmethod
    def vmap(info, in_dims, A, full_matrices, tol):
        # The kernels batch over every leading dim: vmap is one call with one more.
        A = A.movedim(in_dims[0], 0)
        return SVDFunction.apply(A, full_matrices, tol), (0, 0, 0)


class SVDFunctionEager(torch.autograd.Function):
    """Reverse-mode-only twin of :class:`SVDFunction` in the older ``forward(ctx, ...)`` style,
    for plain eager autograd (:func:`_plain_eager`). That style costs about 9 µs per call where
    ``setup_context``, which torch.func transforms require, costs about 20 µs (measured with
    torch 2.15 on a 3×3 matrix); the derivatives are the same functions.
    """

    @staticmethod
    def forward(ctx, A: Tensor, full_matrices: bool, tol: Optional[float]):
        U, S, Vh = _forward(A, full_matrices)
        ctx.full_matrices, ctx.tol = full_matrices, tol
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(U, S, Vh)
        return U, S, Vh

    @staticmethod
    def backward(ctx, gU, gS, gVh):
        U, S, Vh = ctx.saved_tensors
        return _backward(gU, gS, gVh, U, S, Vh, ctx.full_matrices, ctx.tol), None, None


def _svd_differentiable_setup_context(ctx, inputs, output):
    _, ctx.full_matrices, ctx.tol = inputs
    ctx.save_for_backward(*output)


def _svd_differentiable_backward(ctx, gU, gS, gVh):
    U, S, Vh = ctx.saved_tensors
    return _backward(gU, gS, gVh, U, S, Vh, ctx.full_matrices, ctx.tol), None, None


torch.library.register_autograd(
    "svdjac::svd_differentiable", _svd_differentiable_backward, setup_context=_svd_differentiable_setup_context
)


class SVDFunctionCompiled(torch.autograd.Function):
    """Backward-only twin of :class:`SVDFunction`, used under ``torch.compile``.

    Dynamo does not trace a Function that defines ``jvp``; the same forward and
    backward without it compile with ``fullgraph=True``. Under ``vmap`` Dynamo inlines the
    forward and drops this backward, so on the CPU the forward is the operator
    ``svd_differentiable``, which carries the same reverse mode itself (gradients through
    ``vmap`` inside a compiled function came out None or zero without it).
    """

    @staticmethod
    def forward(A: Tensor, full_matrices: bool, tol: Optional[float]):
        if A.device.type == "cpu":
            return _ops.svd_differentiable(A, full_matrices, tol)
        return _forward(A, full_matrices)

    @staticmethod
    def setup_context(ctx, inputs, output):
        _, full_matrices, tol = inputs
        ctx.full_matrices, ctx.tol = full_matrices, tol
        ctx.save_for_backward(*output)

    @staticmethod
    def backward(ctx, gU, gS, gVh):
        U, S, Vh = ctx.saved_tensors
        if U.device.type == "cpu" and not torch.is_grad_enabled():
            gA = _ops.svd_backward(gU, gS, gVh, U, S, Vh, ctx.full_matrices, ctx.tol)
        else:
            gA = reference.svd_backward(gU, gS, gVh, U, S, Vh, ctx.full_matrices, ctx.tol)
        return gA, None, None
