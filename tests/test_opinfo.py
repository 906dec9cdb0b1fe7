"""PyTorch's own OpInfo samples for ``linalg.svd``, run through ``torch_svdjac.svd``.

The samples come from the installed torch (``torch.testing._internal.opinfo``, the entry
``OpInfo("linalg.svd", sample_inputs_func=sample_inputs_svd, ...)``): batches (), (0,), (3,)
× M, N ∈ {0, 3, 5} × full_matrices ∈ {True, False} × four output-processing functions —
216 samples per real dtype. The matrices have distinct singular values in [2/3, 3/2]; each
sample's ``output_process_fn_grad`` makes the output gauge-invariant (|U|, S, (S, |Vh|),
(U Vh, S) of the thin factors), exactly as torch's own gradcheck tests use it, through the
OpInfo's ``gradcheck_wrapper``. Every real sample runs; none is skipped.

gradcheck and gradgradcheck run in slow mode (full Jacobians; the OpInfo itself asks only for
fast mode) with forward AD, undefined grads and vmap over backward and forward, for all 216
float64 samples on both kernel paths: ~30 s on 2 cores, so nothing here is marked slow.
Forward-over-reverse (torch's ``fwgrad_bwgrad`` test) passes too; it caught a layout bug in
``SVDFunction.jvp`` (see test_forward_ad_of_input_requiring_grad).

torch's testing internals import ``expecttest``, which is not among this project's test
dependencies; where it is missing a stub module (only its ``TestCase`` is used) stands in.
Importing them also calls ``torch.backends.disable_global_flags()`` (no test here sets
backend flags).
"""
from __future__ import annotations

import inspect
import sys
import types
import unittest

import pytest
import torch
import torch.autograd.forward_ad as fwAD
from torch.autograd.gradcheck import GradcheckError

try:
    import expecttest  # noqa: F401
except ImportError:  # pragma: no cover - depends on the environment
    _stub = types.ModuleType("expecttest")
    _stub.TestCase = unittest.TestCase
    sys.modules["expecttest"] = _stub

from torch.testing._internal.opinfo.definitions.linalg import op_db, sample_inputs_svd  # noqa: E402

import torch_svdjac  # noqa: E402

OP = next(op for op in op_db if op.name == "linalg.svd" and op.variant_test_name == "")
assert inspect.unwrap(OP.sample_inputs_func) is inspect.unwrap(sample_inputs_svd)

#: torch.linalg.svd keyword -> torch_svdjac.svd keyword. Anything else fails the sample.
KWARGS = {"full_matrices": "full_matrices"}


def samples(dtype):
    """The OpInfo's samples for ``dtype`` (requires_grad for the real ones), generated under
    the OpInfo's own per-sample seeding and without touching the global RNG."""
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return list(OP.sample_inputs("cpu", dtype, requires_grad=dtype in (torch.float32, torch.float64)))


SAMPLES64 = samples(torch.float64)
SAMPLES32 = samples(torch.float32)


def sample_id(sample) -> str:
    kw = ",".join(f"{k}={v}" for k, v in sample.kwargs.items())
    return f"{'x'.join(map(str, sample.input.shape))}-{kw}-{sample.output_process_fn_grad.__name__}"


IDS64 = [f"{i}-{sample_id(s)}" for i, s in enumerate(SAMPLES64)]


def svdjac_kwargs(sample) -> dict:
    unknown = set(sample.kwargs) - set(KWARGS)
    assert not unknown, f"OpInfo sample uses torch.linalg.svd kwargs {unknown} that have no mapping"
    assert not sample.args, f"OpInfo sample has positional args {sample.args}"
    return {KWARGS[k]: v for k, v in sample.kwargs.items()}


def processed(sample, svd=torch_svdjac.svd):
    """``A -> output_process_fn_grad(gradcheck_wrapper(svd, A, **kwargs))``: gauge-invariant."""
    kwargs = svdjac_kwargs(sample) if svd is torch_svdjac.svd else dict(sample.kwargs)

    def fn(A):
        return sample.output_process_fn_grad(OP.gradcheck_wrapper(svd, A, **kwargs))

    return fn


def test_sample_set():
    """The set the other tests run: every combination of sample_inputs_svd, nothing filtered."""
    assert len(SAMPLES64) == len(SAMPLES32) >= 200  # 216 with torch 2.15
    fns = {s.output_process_fn_grad.__name__ for s in SAMPLES64}
    assert fns == {"fn_U", "fn_S", "fn_Vh", "fn_UVh"}
    assert {s.kwargs["full_matrices"] for s in SAMPLES64} == {True, False}
    assert any(s.input.numel() == 0 for s in SAMPLES64) and any(s.input.dim() == 3 for s in SAMPLES64)
    assert all(s.input.requires_grad and s.input.dtype == torch.float64 for s in SAMPLES64)


@pytest.mark.parametrize("index", range(len(SAMPLES64)), ids=IDS64)
def test_gradcheck(index):
    """Reverse and forward mode against finite differences (slow mode: the full Jacobian),
    with undefined-grad, vmap-over-backward and vmap-over-forward checks."""
    s = SAMPLES64[index]
    assert torch.autograd.gradcheck(
        processed(s),
        (s.input,),
        fast_mode=False,
        check_forward_ad=True,
        check_backward_ad=True,
        check_undefined_grad=True,
        check_batched_grad=True,
        check_batched_forward_grad=True,
        check_grad_dtypes=True,
    )


@pytest.mark.parametrize("index", range(len(SAMPLES64)), ids=IDS64)
def test_gradgradcheck(index):
    """Reverse over reverse against finite differences of the full second derivative (slow
    mode; the differentiable reference path serves create_graph=True)."""
    s = SAMPLES64[index]
    assert torch.autograd.gradgradcheck(processed(s), (s.input,), fast_mode=False, check_batched_grad=True)
    # gradgradcheck only checks the double backward against the first backward *as computed
    # with create_graph=True* (reference.py's differentiable path): check that one against
    # the kernels' first backward (itself checked by test_gradcheck)
    outs = processed(s)(s.input)
    outs = outs if isinstance(outs, tuple) else (outs,)
    gen = torch.Generator().manual_seed(index)
    cot = [torch.randn(o.shape, generator=gen, dtype=o.dtype) for o in outs]
    (g,) = torch.autograd.grad(outs, s.input, cot, retain_graph=True)
    (g_graph,) = torch.autograd.grad(outs, s.input, cot, create_graph=True)
    assert g_graph.requires_grad or s.input.numel() == 0
    torch.testing.assert_close(g_graph, g, atol=1e-12, rtol=1e-12)


# Forward-over-reverse (torch's "fwgrad_bwgrad" OpInfo test; linalg.svd declares
# supports_fwgrad_bwgrad=True). When the input is a dual tensor that also requires grad, jvp()
# takes reference.svd_jvp; its tangents must have the primal outputs' contiguous layout, or
# autograd raises "!this_view_meta->has_fw_view() INTERNAL ASSERT FAILED ... Expected the
# output of forward differentiable view operations to have the tangent have the same layout
# as primal" (it did, for every non-empty sample, before SVDFunction.jvp made them contiguous).


def _forward_over_reverse(s):
    # check_undefined_grad belongs to the reverse-over-reverse check (test_gradgradcheck)
    return torch.autograd.gradgradcheck(
        processed(s),
        (s.input,),
        fast_mode=True,
        check_fwd_over_rev=True,
        check_rev_over_rev=False,
        check_undefined_grad=False,
    )


def test_forward_over_reverse_empty_samples():
    empty = [s for s in SAMPLES64 if s.input.numel() == 0]
    assert len(empty) >= 100
    for s in empty:
        assert _forward_over_reverse(s), sample_id(s)


def test_forward_over_reverse():
    """Every non-empty sample, one test (one line per failing sample would print 128); the
    assertion lists the samples that fail and the first error."""
    failures = []
    for i, s in enumerate(SAMPLES64):
        if s.input.numel() == 0:
            continue
        try:
            _forward_over_reverse(s)
        except (RuntimeError, GradcheckError) as e:
            failures.append((IDS64[i], f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"))
    assert not failures, (
        f"{len(failures)} samples fail forward-over-reverse, e.g. {failures[0]}; all: {[f[0] for f in failures]}"
    )


def test_forward_ad_of_input_requiring_grad():
    """Minimal reproducer: forward AD of an input that requires grad (what forward-over-
    reverse, and any forward-mode pass inside a graph being recorded, does)."""
    A = torch.randn(4, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0), requires_grad=True)
    dA = torch.ones_like(A)
    with fwAD.dual_level():
        U, S, Vh = torch_svdjac.svd(fwAD.make_dual(A, dA))
        tangent = fwAD.unpack_dual(S).tangent
    _, expected = torch.func.jvp(torch_svdjac.svdvals, (A.detach(),), (dA,))
    torch.testing.assert_close(tangent, expected)


@pytest.mark.parametrize("index", range(len(SAMPLES32)), ids=[sample_id(s) for s in SAMPLES32])
def test_float32_forward(index):
    """float32: the gauge-invariant outputs equal torch.linalg.svd's (float32) and the float64
    truth. Singular values lie in [2/3, 3/2] with gaps >= 1/12, so each singular vector is
    determined to ~eps·s_max/gap <= 18 eps: tolerance 64·max(M, N)·eps."""
    s = SAMPLES32[index]
    A = s.input.detach()
    ours = processed(s)(A)
    theirs = processed(s, torch.linalg.svd)(A)
    truth = processed(s, torch.linalg.svd)(A.double())
    ours, theirs, truth = (o if isinstance(o, tuple) else (o,) for o in (ours, theirs, truth))
    M, N = A.shape[-2:]
    tol = 64 * max(M, N, 1) * torch.finfo(torch.float32).eps
    for a, b, c in zip(ours, theirs, truth):
        assert a.dtype == torch.float32 and a.shape == b.shape == c.shape
        assert bool(torch.isfinite(a).all())
        torch.testing.assert_close(a, b, atol=tol, rtol=0)
        torch.testing.assert_close(a.double(), c, atol=tol, rtol=0)


@pytest.mark.parametrize("dtype", [torch.complex64, torch.complex128])
def test_complex_samples_raise(dtype):
    complex_samples = samples(dtype)
    assert len(complex_samples) == len(SAMPLES64)
    for s in complex_samples:
        for fn in (torch_svdjac.svd, torch_svdjac.svdvals, torch_svdjac.svd_jacobian):
            kwargs = svdjac_kwargs(s) if fn is torch_svdjac.svd else {}
            with pytest.raises(NotImplementedError, match=rf"argument 'A' has complex dtype {dtype}.*not supported"):
                fn(s.input, **kwargs)
