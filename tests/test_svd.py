"""Forward behaviour of torch_svdjac.svd: agreement with torch.linalg.svd, shapes, edge cases, errors."""
import math

import pytest
import torch

import torch_svdjac

SHAPES = [(3, 3), (5, 3), (3, 5), (4, 7, 6), (2, 6, 9), (2, 3, 1, 4)]


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("full_matrices", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_matches_torch(gen, shape, full_matrices, dtype):
    A = torch.randn(shape, generator=gen, dtype=torch.float64).to(dtype)
    U, S, Vh = torch_svdjac.svd(A, full_matrices=full_matrices)
    U2, S2, Vh2 = torch.linalg.svd(A, full_matrices=full_matrices)
    assert U.shape == U2.shape and S.shape == S2.shape and Vh.shape == Vh2.shape
    assert U.dtype == S.dtype == Vh.dtype == dtype
    assert U.is_contiguous() and S.is_contiguous() and Vh.is_contiguous()
    eps = torch.finfo(dtype).eps
    K = min(shape[-2:])
    torch.testing.assert_close(S, S2, atol=20 * eps * S2.max().item(), rtol=0)
    recon = (U[..., :K] * S.unsqueeze(-2)) @ Vh[..., :K, :]
    assert (recon - A).abs().max() < 50 * eps * A.abs().max()
    eye_u = torch.eye(U.shape[-1], dtype=dtype)
    eye_v = torch.eye(Vh.shape[-2], dtype=dtype)
    assert (U.mT @ U - eye_u).abs().max() < 50 * eps
    assert (Vh @ Vh.mT - eye_v).abs().max() < 50 * eps
    assert bool((S[..., :-1] >= S[..., 1:]).all())


@pytest.mark.parametrize("shape", [(9, 9), (12, 10), (10, 12), (32, 32), (40, 17)])
@pytest.mark.parametrize("full_matrices", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_lapack_path_reproduces_torch(gen, shape, full_matrices, dtype):
    """Above the fused kernels' sizes the svd calls LAPACK's ?gesdd itself, with the arguments
    torch.linalg.svd passes: on a single matrix the factors are torch's, bit for bit, up to the
    sign convention (a transposed or misplaced factor fails this)."""
    A = torch.randn(shape, generator=gen, dtype=torch.float64).to(dtype)[:, : shape[1]]
    U, S, Vh = torch_svdjac.svd(A, full_matrices=full_matrices)
    U2, S2, Vh2 = torch.linalg.svd(A, full_matrices=full_matrices)
    assert torch.equal(S, S2)
    K = S.shape[0]
    su = torch.sign((U * U2).sum(0))  # nonzero: each column matches its twin up to sign
    sv = torch.sign((Vh * Vh2).sum(1))
    assert torch.equal(su[:K], sv[:K])  # u_k and v_k flip together
    assert torch.equal(U, U2 * su) and torch.equal(Vh, Vh2 * sv[:, None])


@pytest.mark.parametrize("shape", [(2, 8193, 3), (2, 3, 8193)])
def test_fallback_above_direct_gesdd_sizes(gen, shape):
    """Above 8192 rows or columns the svd leaves its direct ?gesdd call (a bound on LAPACK's
    32-bit sizes) for at::linalg_svd: the same factors as torch, up to the sign convention,
    and non-finite input is still refused with its batch index."""
    A = torch.randn(shape, generator=gen, dtype=torch.float64)
    with torch.profiler.profile() as prof:
        U, S, Vh = torch_svdjac.svd(A)
    assert "aten::linalg_svd" in {e.name for e in prof.events()}  # the fallback served
    U2, S2, Vh2 = torch.linalg.svd(A, full_matrices=False)
    # To rounding, not bitwise: each task passes its matrices as a view at an offset, and MKL's
    # results depend on the data's alignment (on an AMD EPYC the second matrix's S differed from
    # torch's batched call by 2.8e-14 of 91; on the Intel machine they were equal)
    torch.testing.assert_close(S, S2, rtol=1e-13, atol=0)
    su = torch.sign((U * U2).sum(-2, keepdim=True))
    sv = torch.sign((Vh * Vh2).sum(-1, keepdim=True))
    assert torch.equal(su.mT, sv)
    torch.testing.assert_close(U, U2 * su, rtol=0, atol=1e-12)
    torch.testing.assert_close(Vh, Vh2 * sv, rtol=0, atol=1e-12)
    A[1, 2, 1] = math.nan
    with pytest.raises(ValueError, match=r"non-finite.*batch index \(1,\)"):
        torch_svdjac.svd(A)


def test_result_is_named_tuple(gen):
    A = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    out = torch_svdjac.svd(A)
    assert isinstance(out, torch_svdjac.SVDResult)
    assert out.U is out[0] and out.S is out[1] and out.Vh is out[2]
    torch.testing.assert_close(torch_svdjac.svdvals(A), torch.linalg.svdvals(A))


@pytest.mark.parametrize("make", [lambda A: A.mT, lambda A: A[..., ::2, :], lambda A: A[:1].expand(3, -1, -1)])
def test_non_contiguous_inputs(gen, make):
    A = make(torch.randn(3, 6, 6, generator=gen, dtype=torch.float64))
    assert not A.is_contiguous()
    U, S, Vh = torch_svdjac.svd(A)
    torch.testing.assert_close((U * S.unsqueeze(-2)) @ Vh, A)
    torch.testing.assert_close(S, torch.linalg.svdvals(A))


@pytest.mark.parametrize("shape", [(0, 3), (3, 0), (0, 0), (0, 3, 3), (2, 0, 4)])
@pytest.mark.parametrize("full_matrices", [False, True])
def test_empty(shape, full_matrices):
    A = torch.zeros(shape, dtype=torch.float64, requires_grad=True)
    U, S, Vh = torch_svdjac.svd(A, full_matrices=full_matrices)
    U2, S2, Vh2 = torch.linalg.svd(A.detach(), full_matrices=full_matrices)
    assert U.shape == U2.shape and S.shape == S2.shape and Vh.shape == Vh2.shape
    (U.sum() + S.sum() + Vh.sum()).backward()
    assert A.grad.shape == A.shape and bool((A.grad == 0).all())


def test_zero_matrix_gradients_are_finite():
    A = torch.zeros(3, 4, dtype=torch.float64, requires_grad=True)
    U, S, Vh = torch_svdjac.svd(A, full_matrices=True)
    (S.sum() + (U @ U.mT).sum() + (Vh.mT @ Vh).sum()).backward()
    # U Uᵀ = I and Vᵀ V = I are constants; Σ s_k has D1's subgradient Σ u_k v_kᵀ (of the
    # factors returned), as at any point
    torch.testing.assert_close(A.grad, U[:, :3].detach() @ Vh[:3].detach(), rtol=0, atol=1e-15)


class TestBadInput:
    def test_integer_dtype(self):
        with pytest.raises(TypeError, match=r"argument 'A' must be float32 or float64, got torch.int64"):
            torch_svdjac.svd(torch.ones(3, 3, dtype=torch.int64))

    def test_bool_and_half(self):
        for dt in (torch.bool, torch.float16, torch.bfloat16):
            with pytest.raises(TypeError, match="argument 'A'"):
                torch_svdjac.svd(torch.ones(3, 3, dtype=dt))

    def test_complex(self):
        with pytest.raises(NotImplementedError, match="complex"):
            torch_svdjac.svd(torch.ones(3, 3, dtype=torch.complex128))

    @pytest.mark.parametrize("shape", [(), (3,)])
    def test_too_few_dims(self, shape):
        with pytest.raises(ValueError, match=r"argument 'A' must have at least 2 dimensions"):
            torch_svdjac.svd(torch.ones(shape, dtype=torch.float64))

    def test_not_a_tensor(self):
        with pytest.raises(TypeError, match="must be a torch.Tensor"):
            torch_svdjac.svd([[1.0, 0.0], [0.0, 1.0]])

    @pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
    def test_non_finite_names_batch_index(self, bad):
        A = torch.ones(2, 3, 4, 4, dtype=torch.float64)
        A[1, 2, 0, 3] = bad
        with pytest.raises(ValueError, match=r"argument 'A' contains non-finite.*batch index \(1, 2\)"):
            torch_svdjac.svd(A)

    def test_non_finite_single_matrix(self):
        A = torch.eye(3)
        A[0, 0] = math.nan
        with pytest.raises(ValueError, match="non-finite"):
            torch_svdjac.svd(A)

    @pytest.mark.parametrize("tol", [-1.0, math.nan, math.inf])
    def test_bad_tolerance(self, tol):
        with pytest.raises(ValueError, match="degenerate_tol"):
            torch_svdjac.svd(torch.eye(3), degenerate_tol=tol)


def test_other_devices_use_reference():
    """Non-CPU tensors take reference.py (shapes checked on the data-free meta device)."""
    A = torch.empty(2, 5, 3, device="meta", dtype=torch.float64, requires_grad=True)
    U, S, Vh = torch_svdjac.svd(A, full_matrices=True)
    assert U.device.type == "meta" and U.shape == (2, 5, 5) and S.shape == (2, 3) and Vh.shape == (2, 3, 3)
    (gA,) = torch.autograd.grad((U.sum() + S.sum() + Vh.sum()), A)
    assert gA.shape == A.shape and gA.device.type == "meta"


class _Called(Exception):
    pass


class _Refusing:
    """Stands in for an autograd.Function: records that its path was taken."""

    @staticmethod
    def apply(*args):
        raise _Called


def _transformed_cases():
    """(name, call) pairs: calls that a torch.func transform, forward-mode AD or a torch
    function mode may see, or a tensor subclass: they need the setup_context Function."""
    import torch.autograd.forward_ad as fwAD
    from torch.overrides import TorchFunctionMode

    A = torch.randn(3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3))

    def vmap():
        torch.func.vmap(torch_svdjac.svd)(A.unsqueeze(0))

    def func_grad():
        torch.func.grad(lambda x: torch_svdjac.svd(x).S.sum())(A)

    def jvp():
        torch.func.jvp(torch_svdjac.svd, (A,), (A,))

    def forward_ad():
        with fwAD.dual_level():
            torch_svdjac.svd(fwAD.make_dual(A, A))

    class Passthrough(TorchFunctionMode):
        def __torch_function__(self, func, types, args=(), kwargs=None):
            return func(*args, **(kwargs or {}))

    def function_mode():
        with Passthrough():
            torch_svdjac.svd(A)

    class Subclass(torch.Tensor):
        pass

    def subclass():
        torch_svdjac.svd(A.as_subclass(Subclass))

    return [(f.__name__, f) for f in (vmap, func_grad, jvp, forward_ad, function_mode, subclass)]


def _refuse(monkeypatch, *names):
    for name in names:
        monkeypatch.setattr(torch_svdjac.linalg, name, _Refusing)


def test_untracked_call_skips_the_autograd_function(gen, monkeypatch):
    """A plain CPU call that nothing differentiates returns the kernel's factors without an
    autograd.Function (about 18 us of Python on a 3x3); grad mode off counts as plain."""
    A = torch.randn(4, 6, 5, generator=gen, dtype=torch.float64)
    expected = torch.ops.svdjac.svd(A, True)
    _refuse(monkeypatch, "SVDFunction", "SVDFunctionEager")
    for result in (torch_svdjac.svd(A, full_matrices=True), torch_svdjac.svd(A.clone().requires_grad_().detach(), True)):
        assert isinstance(result, torch_svdjac.SVDResult)
        for got, want in zip(result, expected):
            assert torch.equal(got, want)
    with torch.no_grad():
        torch_svdjac.svd(A.clone().requires_grad_())


@pytest.mark.parametrize("leaf", ["tensor", "parameter"])
def test_plain_autograd_takes_the_eager_function(gen, monkeypatch, leaf):
    """Plain eager reverse mode (a tensor or an nn.Parameter that requires grad) takes
    SVDFunctionEager, never the setup_context Function ..."""
    A = torch.randn(5, 4, generator=gen, dtype=torch.float64)
    x = torch.nn.Parameter(A.clone()) if leaf == "parameter" else A.clone().requires_grad_()
    _refuse(monkeypatch, "SVDFunction")
    U, S, Vh = torch_svdjac.svd(x)
    assert U.grad_fn is not None and "SVDFunctionEager" in type(U.grad_fn).__name__
    _refuse(monkeypatch, "SVDFunctionEager")
    with pytest.raises(_Called):
        torch_svdjac.svd(x)


def test_eager_function_gives_the_same_derivatives(gen):
    """... and its first and second derivatives are SVDFunction's, bit for bit."""
    from torch_svdjac.autograd import SVDFunction, SVDFunctionEager

    A = torch.randn(2, 5, 4, generator=gen, dtype=torch.float64)
    cot = [torch.randn(s, generator=gen, dtype=torch.float64) for s in ((2, 5, 5), (2, 4), (2, 4, 4))]
    results = []
    for fn in (SVDFunction, SVDFunctionEager):
        x = A.clone().requires_grad_()
        out = fn.apply(x, True, None)
        (g,) = torch.autograd.grad(out, x, cot, create_graph=True)
        (gg,) = torch.autograd.grad((g * g).sum(), x)
        results.append((*out, g, gg))
    for a, b in zip(*results):
        assert torch.equal(a, b)


@pytest.mark.parametrize("name", [name for name, _ in _transformed_cases()])
def test_transformed_calls_keep_the_autograd_function(monkeypatch, name):
    """Anything a torch.func transform, forward-mode AD, a function mode or a subclass may see
    takes the setup_context Function (which raises here, standing in for it)."""
    call = dict(_transformed_cases())[name]
    _refuse(monkeypatch, "SVDFunction")
    with pytest.raises(_Called):
        call()
