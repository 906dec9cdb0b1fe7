"""Unusual inputs through every public op: bad dtypes and ranks, non-finite entries, and
memory layouts (views, strides, stride 0, special tensor kinds) — correct results (checked
against torch.linalg.svd on a contiguous copy) or a clear exception naming the argument.

tests/test_svd.py already covers svd() itself for int64/bool/float16/bfloat16/complex, 0-d and
1-d inputs, non-tensors, non-finite entries of a contiguous float64 batch, and its forward on
transposed/sliced/expanded inputs; tests/test_ops.py the C++ operators' own checks. This file
adds the other public functions, backward and forward mode through non-contiguous inputs,
non-finite entries in float32 and in non-contiguous batches, and more layouts.
"""
import math
import os
import re
import subprocess
import sys

import pytest
import torch

import torch_svdjac

OPS = {
    "svdvals": torch_svdjac.svdvals,
    "svd_jacobian": torch_svdjac.svd_jacobian,
    "finite_difference_jacobian": torch_svdjac.finite_difference_jacobian,
}
ALL_OPS = {"svd": torch_svdjac.svd, **OPS}


# --------------------------------------------------------------------------- dtypes, ranks, types
@pytest.mark.parametrize("op", OPS)
@pytest.mark.parametrize(
    "dtype", [torch.int64, torch.int32, torch.int8, torch.uint8, torch.bool, torch.float16, torch.bfloat16]
)
def test_unsupported_real_dtypes(op, dtype):
    with pytest.raises(TypeError, match=rf"{op}\(\): argument 'A' must be float32 or float64, got {dtype}"):
        OPS[op](torch.ones(3, 3, dtype=dtype))


@pytest.mark.parametrize("op", OPS)
@pytest.mark.parametrize("dtype", [torch.complex64, torch.complex128])
def test_complex_not_implemented(op, dtype):
    with pytest.raises(NotImplementedError, match=rf"{op}\(\): argument 'A' has complex dtype {dtype}"):
        OPS[op](torch.ones(2, 3, 3, dtype=dtype))


@pytest.mark.parametrize("op", OPS)
@pytest.mark.parametrize("shape", [(), (1,), (4,)])
def test_too_few_dims(op, shape):
    message = rf"{op}\(\): argument 'A' must have at least 2 dimensions .*got shape {re.escape(str(shape))}"
    with pytest.raises(ValueError, match=message):
        OPS[op](torch.ones(shape, dtype=torch.float64))


@pytest.mark.parametrize("op", OPS)
@pytest.mark.parametrize("value", [[[1.0, 0.0], [0.0, 1.0]], 3.0, None])
def test_not_a_tensor(op, value):
    with pytest.raises(TypeError, match=rf"{op}\(\): argument 'A' must be a torch.Tensor, got {type(value).__name__}"):
        OPS[op](value)


@pytest.mark.filterwarnings("ignore:Sparse CSR tensor support is in beta")  # torch's own notice
@pytest.mark.parametrize("op", ALL_OPS)
@pytest.mark.parametrize("make", [torch.Tensor.to_sparse, torch.Tensor.to_sparse_csr], ids=["coo", "csr"])
def test_sparse_refused(op, make):
    with pytest.raises(TypeError, match=rf"{op}\(\): argument 'A' must be a dense \(strided\) tensor, got layout"):
        ALL_OPS[op](make(torch.eye(3, dtype=torch.float64)))


@pytest.mark.parametrize("op", sorted(ALL_OPS))
@pytest.mark.parametrize("layout", [torch.strided, torch.jagged])
def test_nested_refused(op, layout):
    """A nested tensor of the strided kind reports layout torch.strided: it passed the check and
    failed in the dispatcher ("Could not run 'svdjac::svd' ... 'AutogradNestedTensor'")."""
    A = torch.nested.nested_tensor([torch.eye(3), torch.eye(3)], layout=layout)
    with pytest.raises(TypeError, match=rf"{op}\(\): argument 'A' must be a dense \(strided\) tensor, got (a nested tensor|layout)"):
        ALL_OPS[op](A)


@pytest.mark.parametrize("path", ["auto", "lapack", ""])
def test_kernel_path_from_the_environment(path):
    """SVDJAC_PATH selects the path at import (the subprocess tests of both paths rely on it):
    the profiler names the kernel that ran (svd_jacobi: the fused one, svd_lapack). Set but
    empty, it counts as unset (it had refused the import)."""
    code = (
        "import torch, torch_svdjac\n"
        "with torch.profiler.profile() as prof:\n"
        "    torch_svdjac.svd(torch.eye(3, dtype=torch.float64))\n"
        "names = {e.name for e in prof.events()}\n"
        "print(torch_svdjac.get_path(), 'svdjac::svd_jacobi' in names, 'svdjac::svd_lapack' in names)\n"
    )
    env = dict(os.environ, SVDJAC_PATH=path)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    path = path or "auto"
    assert out.stdout.split() == [path, str(path == "auto"), str(path == "lapack")]


def test_bad_kernel_path_in_the_environment():
    """A bad SVDJAC_PATH named set_path's argument, which the user never passed."""
    env = dict(os.environ, SVDJAC_PATH="LAPACK")
    out = subprocess.run([sys.executable, "-c", "import torch_svdjac"], env=env, capture_output=True, text=True)
    assert out.returncode != 0
    assert "ValueError: the environment variable SVDJAC_PATH must be one of ['auto', 'lapack'] (or unset or empty), got 'LAPACK'" in out.stderr


def test_finite_differences_refuse_meta():
    with pytest.raises(ValueError, match="argument 'A' is a meta tensor"):
        torch_svdjac.finite_difference_jacobian(torch.empty(3, 3, device="meta", dtype=torch.float64))


@pytest.mark.parametrize(
    "step, error",
    [(True, TypeError), ("1e-3", TypeError), (0.0, ValueError), (-1, ValueError), (math.nan, ValueError),
     (math.inf, ValueError), (10**400, ValueError)],
)
def test_bad_step(step, error):
    with pytest.raises(error, match="argument 'step' must be a positive"):
        torch_svdjac.finite_difference_jacobian(torch.eye(3, dtype=torch.float64), step=step)


def test_step_below_the_resolution_of_A():
    """A step lost in rounding (A ± h == A) used to return an all-zero Jacobian."""
    A = torch.eye(3, dtype=torch.float64).expand(2, 3, 3).clone()
    A[1] *= 1e10
    with pytest.raises(ValueError, match=r"argument 'step' \(1e-300\) is too small for A"):
        torch_svdjac.finite_difference_jacobian(A[0], step=1e-300)
    with pytest.raises(ValueError, match=r"at batch index \(1,\)"):
        torch_svdjac.finite_difference_jacobian(A, step=1e-7)
    # with two batch dims the index is a tuple, as in the other messages (it was the flat 2)
    B = torch.eye(3, dtype=torch.float64).expand(2, 2, 3, 3).clone()
    B[1, 0] *= 1e10
    with pytest.raises(ValueError, match=r"\(max \|A\| = 10000000000.0 at batch index \(1, 0\)\)"):
        torch_svdjac.finite_difference_jacobian(B, step=1e-7)
    assert torch_svdjac.finite_difference_jacobian(A[0], step=1e-7).dS.abs().max() > 0.5


@pytest.mark.parametrize("full", ["no", 1, None])
def test_full_matrices_must_be_a_bool(full):
    """As torch.linalg.svd: a string used to count as True."""
    with pytest.raises(TypeError, match=f"svd\\(\\): argument 'full_matrices' must be a bool, got {type(full).__name__}"):
        torch_svdjac.svd(torch.eye(3, dtype=torch.float64), full_matrices=full)


@pytest.mark.parametrize("op", ["svd", "svdvals"])
def test_driver_takes_only_none(op):
    """torch.linalg.svd's keyword: None (its default) is accepted, as torch does on the CPU; a
    cuSOLVER routine's name is refused with a reason (it was an unexpected-keyword TypeError)."""
    A = torch.randn(4, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    assert torch.equal(torch_svdjac.svdvals(A), ALL_OPS[op](A, driver=None)[1 if op == "svd" else slice(None)])
    with pytest.raises(ValueError, match=f"{op}\\(\\): argument 'driver' must be None, got 'gesvd'"):
        ALL_OPS[op](A, driver="gesvd")


def test_svd_function_apply_checks_its_flags():
    with pytest.raises(TypeError, match="SVDFunction.apply\\(\\): argument 'full_matrices' must be a bool, got int"):
        torch_svdjac.SVDFunction.apply(torch.eye(3, dtype=torch.float64), 1, None)
    for tol, error in ((True, TypeError), ("1e-3", TypeError), (10**400, ValueError), (-1.0, ValueError)):
        with pytest.raises(error, match="SVDFunction.apply\\(\\): argument 'tol'"):
            torch_svdjac.SVDFunction.apply(torch.eye(3, dtype=torch.float64), False, tol)


@pytest.mark.parametrize("op", ["svdvals", "svd_jacobian"])
@pytest.mark.parametrize("tol", [-1.0, math.nan, math.inf, 10**400, -(10**400)])
def test_bad_tolerance(op, tol):
    with pytest.raises(ValueError, match="argument 'degenerate_tol' must be a finite number >= 0"):
        OPS[op](torch.eye(3, dtype=torch.float64), degenerate_tol=tol)


@pytest.mark.parametrize("op", ["svdvals", "svd_jacobian"])
def test_huge_integer_tolerance_named_without_its_digits(op):
    """10**400 is finite as an int but not as a float: the message says so instead of calling
    it "not finite" and printing 401 digits."""
    for tol, words in [(10**400, "an integer"), (-(10**400), "a negative integer")]:
        with pytest.raises(ValueError, match=f"got {words} of 401 digits, beyond float's range$"):
            OPS[op](torch.eye(3, dtype=torch.float64), degenerate_tol=tol)


@pytest.mark.parametrize("op", ["svd", "svdvals", "svd_jacobian"])
def test_tensor_tolerance_refused(op):
    with pytest.raises(TypeError, match="argument 'degenerate_tol' must be a Python float or None, not a Tensor"):
        ALL_OPS[op](torch.eye(3, dtype=torch.float64), degenerate_tol=torch.tensor(1e-3))


# --------------------------------------------------------------------------- non-finite entries
def _batched_with(bad, dtype, layout):
    """A (2, 3, 4, 5) batch whose matrix at logical index (1, 2) holds one non-finite entry."""
    if layout == "contiguous":
        A = torch.ones(2, 3, 4, 5, dtype=dtype)
    elif layout == "permuted batch":  # memory order of the batch differs from the logical one
        A = torch.ones(3, 2, 4, 5, dtype=dtype).transpose(0, 1)
    elif layout == "transposed matrices":
        A = torch.ones(2, 3, 5, 4, dtype=dtype).mT
    else:
        raise ValueError(layout)
    A[1, 2, 3, 0] = bad
    return A


@pytest.mark.parametrize("op", ["svd", *OPS, "torch.ops.svdjac.svd"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("layout", ["contiguous", "permuted batch", "transposed matrices"])
def test_non_finite_names_batch_index(op, bad, dtype, layout):
    A = _batched_with(bad, dtype, layout)
    fn = (lambda A: torch.ops.svdjac.svd(A, False)) if op == "torch.ops.svdjac.svd" else ALL_OPS[op]
    with pytest.raises(ValueError, match=r"argument 'A' contains non-finite values.*at batch index \(1, 2\)"):
        fn(A)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_input_requiring_grad(bad):
    """The same error through the autograd.Function (input requiring grad, and under
    torch.func transforms), not a NaN gradient later."""
    A = torch.ones(4, 3, 3, dtype=torch.float64)
    A[3, 1, 1] = bad
    with pytest.raises(ValueError, match=r"non-finite.*batch index \(3,\)"):
        torch_svdjac.svd(A.clone().requires_grad_())
    with pytest.raises(ValueError, match=r"non-finite.*batch index \(3,\)"):
        torch.func.jacrev(torch_svdjac.svdvals)(A)
    with pytest.raises(ValueError, match=r"non-finite"):
        torch.func.vmap(torch_svdjac.svdvals)(A)


@pytest.mark.parametrize("n", [3, 12])  # the fused kernels and LAPACK/BLAS
def test_overflowed_singular_values_have_no_derivative(n):
    """A finite float32 A with entries near its largest has S = inf (as torch.linalg.svd
    gives); every derivative then dropped all couplings as degenerate and came out finite but
    meaningless (with a NaN put into S by hand, a gradient off by 0.78-0.93). Now the
    derivatives refuse it."""
    A = torch.full((2, n, n), 2e38) + 1e37 * torch.eye(n)
    A[0] = torch.randn(n, n, generator=torch.Generator().manual_seed(0))
    U, S, Vh = torch_svdjac.svd(A)
    assert bool(torch.isinf(S[1, 0])) and bool(torch.isfinite(S[0]).all())  # the forward is torch's
    A.requires_grad_()
    with pytest.raises(ValueError, match=r"svd_backward\(\): argument 'S' has non-finite values in the matrix at batch index \(1,\)"):
        torch_svdjac.svd(A).U[..., 0].sum().backward()
    with pytest.raises(ValueError, match=r"svd_jvp\(\): argument 'S' has non-finite values"):
        torch.func.jvp(lambda a: torch_svdjac.svd(a).U, (A.detach(),), (torch.ones_like(A),))
    with pytest.raises(ValueError, match=r"svd_jacobian\(\): the singular values of argument 'A' overflow its dtype in the matrix at batch index \(1,\)"):
        torch_svdjac.svd_jacobian(A.detach())
    with pytest.raises(ValueError, match=r"svd_jacobian\(\): argument 'S' has non-finite values"):
        torch.ops.svdjac.svd_jacobian(U, S, Vh, None)
    S64 = torch.tensor([2.0, float("nan"), 0.5], dtype=torch.float64)  # a NaN factor, passed by hand
    with pytest.raises(ValueError, match="argument 'S' has non-finite values"):
        torch.ops.svdjac.svd_backward(None, torch.ones(3, dtype=torch.float64), None, torch.eye(3, dtype=torch.float64),
                                      S64, torch.eye(3, dtype=torch.float64), False, None)


# --------------------------------------------------------------------------- layouts
def _base(gen, shape):
    return torch.randn(shape, generator=gen, dtype=torch.float64)


def _inference(t):
    with torch.inference_mode():
        return t.clone()


# name -> (shape of the base tensor, view of it passed to the ops). Gradients flow back to
# the base through the view.
LAYOUTS = {
    "transposed": ((2, 5, 4), lambda b: b.mT),
    "sliced": ((2, 9, 7), lambda b: b[:, ::2, 1::2]),
    "batch_stride0": ((1, 4, 3), lambda b: b.expand(3, 4, 3)),
    "column_stride0": ((4, 1), lambda b: b.expand(4, 3)),  # rank 1: repeated zero singular values
    "all_stride0": ((), lambda b: b.expand(3, 2)),
    "channels_last": ((2, 3, 4, 5), lambda b: b.contiguous(memory_format=torch.channels_last)),
    "neg_view": ((2, 3, 3), lambda b: torch._neg_view(b)),
    "overlapping_as_strided": ((12,), lambda b: b.as_strided((4, 3), (2, 1))),
    "empty_transposed": ((0, 3, 2), lambda b: b.mT),
}


@pytest.fixture(params=list(LAYOUTS))
def layout(request):
    return request.param


def _make(gen, layout, dtype=torch.float64, requires_grad=False):
    shape, view = LAYOUTS[layout]
    base = _base(gen, shape).to(dtype).requires_grad_(requires_grad)
    return base, view(base)


def test_layout_forward(gen, layout):
    _, A = _make(gen, layout)
    C = A.clone(memory_format=torch.contiguous_format)
    S_ref = torch.linalg.svdvals(C)
    eps = torch.finfo(A.dtype).eps
    atol = 50 * eps * max(1.0, float(S_ref.max()) if S_ref.numel() else 1.0)
    for full in (False, True):
        U, S, Vh = torch_svdjac.svd(A, full_matrices=full)
        U2, S2, Vh2 = torch.linalg.svd(C, full_matrices=full)
        assert U.shape == U2.shape and S.shape == S2.shape and Vh.shape == Vh2.shape
        torch.testing.assert_close(S, S_ref, atol=atol, rtol=0)
        K = S.shape[-1]
        torch.testing.assert_close((U[..., :K] * S.unsqueeze(-2)) @ Vh[..., :K, :], C, atol=atol, rtol=0)
        eye = torch.eye(U.shape[-1], dtype=A.dtype).expand(*U.shape[:-2], -1, -1)
        torch.testing.assert_close(U.mT @ U, eye, atol=atol, rtol=0)
    torch.testing.assert_close(torch_svdjac.svdvals(A), S_ref, atol=atol, rtol=0)
    J = torch_svdjac.svd_jacobian(A)
    torch.testing.assert_close(J.S, S_ref, atol=atol, rtol=0)
    # dS_k/dA = u_k v_kᵀ (paper Eq. 7), checked as d(s_k³)/dA against torch's autograd on
    # the contiguous copy (s³ is smooth at the repeated zeros of the rank-1 layouts, s is not)
    dS3 = 3 * J.S.pow(2)[..., None, None] * J.dS
    torch.testing.assert_close(dS3, _svdvals_cubed_jacobian(C), atol=1e-10, rtol=0)


def _svdvals_cubed_jacobian(C):
    """∂(s_k³)/∂A via torch.func.jacrev of torch.linalg.svdvals, batched: (*, K, M, N)."""
    *batch, M, N = C.shape
    K = min(M, N)
    flat = C.reshape(-1, M, N)
    if flat.shape[0] == 0 or K == 0:
        return C.new_zeros((*batch, K, M, N))
    jac = torch.func.vmap(torch.func.jacrev(lambda X: torch.linalg.svdvals(X).pow(3)))(flat)
    return jac.reshape(*batch, K, M, N)


def test_layout_backward(gen, layout):
    """Gradients of sum(S³) (gauge-invariant, smooth at repeated zeros) reach the base tensor
    through the view, equal to torch.linalg.svdvals' on the same graph; svdvals and
    svd_jacobian (differentiable when A requires grad) give the same."""
    base, A = _make(gen, layout, requires_grad=True)
    _, view = LAYOUTS[layout]
    base2 = base.detach().clone().requires_grad_()
    (expected,) = torch.autograd.grad(torch.linalg.svdvals(view(base2)).pow(3).sum(), base2, allow_unused=True)
    expected = torch.zeros_like(base) if expected is None else expected
    for name, s_of in (
        ("svd", lambda A: torch_svdjac.svd(A).S),
        ("svd full", lambda A: torch_svdjac.svd(A, full_matrices=True).S),
        ("svdvals", torch_svdjac.svdvals),
        ("svd_jacobian", lambda A: torch_svdjac.svd_jacobian(A).S),
    ):
        (g,) = torch.autograd.grad(s_of(A).pow(3).sum(), base, allow_unused=True)
        g = torch.zeros_like(base) if g is None else g
        assert g.shape == base.shape and bool(torch.isfinite(g).all()), name
        torch.testing.assert_close(g, expected, atol=1e-10, rtol=1e-10, msg=name)


def test_layout_jvp(gen, layout):
    """Non-contiguous primal and tangent (the tangent is the same view of another base)."""
    base, A = _make(gen, layout)
    _, view = LAYOUTS[layout]
    dA = view(_base(gen, base.shape))
    C, dC = A.contiguous(), dA.contiguous()
    _, t = torch.func.jvp(lambda X: torch_svdjac.svdvals(X).pow(3).sum(-1), (A,), (dA,))
    _, t_ref = torch.func.jvp(lambda X: torch.linalg.svdvals(X).pow(3).sum(-1), (C,), (dC,))
    torch.testing.assert_close(t, t_ref, atol=1e-10, rtol=1e-10)


@pytest.mark.parametrize("full_matrices", [False, True])
def test_non_contiguous_cotangents_and_factors(gen, full_matrices):
    """The C++ backward / jvp / Jacobian with transposed and stride-0 cotangents, tangents and
    factors give what they give on contiguous copies."""
    ops = torch.ops.svdjac
    X = _base(gen, (2, 5, 3))
    U, S, Vh = ops.svd(X, full_matrices)
    gU = _base(gen, (2, U.shape[-1], 5)).mT
    gS = _base(gen, (2, 1)).expand(2, 3)
    gVh = _base(gen, Vh.shape[-2:]).expand(2, -1, -1)
    Ut, Vht = U.mT.contiguous().mT, Vh.mT.contiguous().mT  # column-major factors
    dA = _base(gen, (5, 1)).expand(2, 5, 3)
    expected = ops.svd_backward(gU.contiguous(), gS.contiguous(), gVh.contiguous(), U, S, Vh, full_matrices, None)
    for factors in ((U, S, Vh), (Ut, S, Vht)):
        got = ops.svd_backward(gU, gS, gVh, *factors, full_matrices, None)
        torch.testing.assert_close(got, expected, atol=1e-14, rtol=0)
        expected_jvp = ops.svd_jvp(dA.contiguous(), U, S, Vh, full_matrices, None)
        for a, b in zip(ops.svd_jvp(dA, *factors, full_matrices, None), expected_jvp):
            torch.testing.assert_close(a, b, atol=1e-14, rtol=0)
    thin = (U[..., :3], S, Vh[..., :3, :])
    column_major = (thin[0].mT.contiguous().mT, S, thin[2].mT.contiguous().mT)
    for a, b in zip(ops.svd_jacobian(*column_major, None), ops.svd_jacobian(*[t.contiguous() for t in thin], None)):
        torch.testing.assert_close(a, b, atol=1e-14, rtol=0)
    # through autograd: U.sum() sends an expanded cotangent, (U * ones).sum() a dense one
    A = X.clone().requires_grad_()
    out = torch_svdjac.svd(A, full_matrices=full_matrices)
    (g1,) = torch.autograd.grad(out.U.sum() + out.S.sum() + out.Vh.mT.sum(), A)
    out = torch_svdjac.svd(A, full_matrices=full_matrices)
    ones = [torch.ones_like(t).contiguous() for t in out]
    (g2,) = torch.autograd.grad(sum((t * o).sum() for t, o in zip(out, ones)), A)
    torch.testing.assert_close(g1, g2, atol=1e-14, rtol=0)


def test_parameter_and_inference_tensors(gen):
    X = _base(gen, (2, 4, 3))
    P = torch.nn.Parameter(X.clone())
    (g,) = torch.autograd.grad(torch_svdjac.svdvals(P).pow(2).sum(), P)
    torch.testing.assert_close(g, 2 * X)
    Xi = _inference(X)
    torch.testing.assert_close(torch_svdjac.svdvals(Xi), torch.linalg.svdvals(X))
    torch.testing.assert_close(torch_svdjac.svd_jacobian(Xi).dS, torch_svdjac.svd_jacobian(X).dS)
    with torch.inference_mode():
        U, S, Vh = torch_svdjac.svd(X)
        J = torch_svdjac.svd_jacobian(X)
    torch.testing.assert_close(S, torch.linalg.svdvals(X))
    torch.testing.assert_close(J.S, S)


# --------------------------------------------------------------------------- error messages
def test_as_op_renames_only_svd_value_errors():
    """The context manager behind those messages: a ValueError of the shared svd() path is
    renamed, anything else passes through unchanged, and nothing is raised without an error."""
    from torch_svdjac.linalg import _as_op

    def raised(op, error):
        with pytest.raises(type(error)) as info:
            with _as_op(op):
                raise error
        return str(info.value)

    assert raised("svd_jacobian", ValueError("svd(): argument 'A' is bad")) == "svd_jacobian(): argument 'A' is bad"
    assert raised("svd", ValueError("svd(): argument 'A' is bad")) == "svd(): argument 'A' is bad"
    assert raised("svdvals", ValueError("other op(): x")) == "other op(): x"
    assert raised("svdvals", TypeError("svd(): x")) == "svd(): x"
    with _as_op("svdvals"):
        pass


@pytest.mark.parametrize("case", ["non-finite", "tolerance"])
def test_messages_name_the_called_op(case):
    """A user who called svdvals() or svd_jacobian() should not be told about svd()."""
    A = torch.ones(2, 3, 3, dtype=torch.float64)
    if case == "non-finite":
        A[1, 0, 0] = math.nan
        calls = {name: (lambda fn=fn: fn(A)) for name, fn in OPS.items()}
    else:
        calls = {name: (lambda fn=fn: fn(A, degenerate_tol=-1.0)) for name, fn in OPS.items()}
        del calls["finite_difference_jacobian"]  # it has no degenerate_tol
    wrong = []
    for name, call in calls.items():
        with pytest.raises(ValueError) as info:
            call()
        if not str(info.value).startswith(f"{name}():"):
            wrong.append((name, str(info.value)))
    assert not wrong, wrong


@pytest.mark.parametrize(
    "call, argument",
    [
        (lambda: torch_svdjac.svd(torch.eye(3), degenerate_tol="small"), "degenerate_tol"),
        (lambda: torch_svdjac.svd_jacobian(torch.eye(3), max_bytes=None), "max_bytes"),
    ],
    ids=["degenerate_tol", "max_bytes"],
)
def test_non_numeric_arguments_are_named(call, argument):
    with pytest.raises((TypeError, ValueError), match=f"argument '{argument}'"):
        call()


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_half_precision_under_autocast_runs_in_float32(dtype):
    """Under CPU autocast a layer's half-precision output reaches the SVD: torch.linalg.svd runs
    it in float32, and so do these (they raised TypeError); outside autocast half precision is
    still refused."""
    gen = torch.Generator().manual_seed(7)
    A = torch.randn(4, 3, 3, generator=gen).to(dtype).requires_grad_()
    with torch.autocast("cpu", dtype=dtype):
        U, S, Vh = torch_svdjac.svd(A)
        vals = torch_svdjac.svdvals(A)
        J = torch_svdjac.svd_jacobian(A.detach())
        want = torch.linalg.svd(A.detach())
    assert S.dtype == vals.dtype == J.S.dtype == want.S.dtype == torch.float32
    torch.testing.assert_close(S, torch_svdjac.svd(A.detach().float()).S)
    torch.testing.assert_close(vals, want.S)
    torch.testing.assert_close(J.dS, torch_svdjac.svd_jacobian(A.detach().float()).dS)
    (g,) = torch.autograd.grad(S.sum(), A)
    assert g.dtype == dtype
    torch.testing.assert_close(g.float(), (U @ Vh).detach(), atol=1e-2, rtol=0)  # dΣs/dA = U Vᵀ
    with pytest.raises(TypeError, match=f"must be float32 or float64, got {dtype}"):
        torch_svdjac.svd(A)
