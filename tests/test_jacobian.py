"""svd_jacobian (DESIGN.md D7) and finite_difference_jacobian (D9)."""
import fractions
import math
import os
import subprocess
import sys

import mpmath
import pytest
import torch
import torch.autograd.forward_ad as forward_ad

import torch_svdjac
from torch._C._functorch import get_interpreter_stack
from torch_svdjac import _ops, reference
from torch_svdjac.autograd import _use_kernels
from torch_svdjac.jacobian import jacobian_nbytes
from helpers import W, det_fixed, essential, torch_svd, with_spectrum

SHAPES = [(3, 3), (5, 3), (3, 5), (6, 6), (4, 7)]


def jacfwd_torch(A):
    return torch.func.jacfwd(lambda A: tuple(torch_svd(A)))(A)


@pytest.mark.parametrize("shape", SHAPES)
def test_matches_torch_jacfwd(gen, shape):
    A = torch.randn(shape, generator=gen, dtype=torch.float64)
    J = torch_svdjac.svd_jacobian(A)
    dU, dS, dVh = jacfwd_torch(A)
    assert J.dU.shape == dU.shape and J.dS.shape == dS.shape and J.dVh.shape == dVh.shape
    for ours, theirs in ((J.dU, dU), (J.dS, dS), (J.dVh, dVh)):
        torch.testing.assert_close(ours, theirs, atol=1e-12, rtol=0)
    for ours, theirs in zip(J[:3], torch_svd(A)):
        torch.testing.assert_close(ours, theirs)


@pytest.mark.parametrize("shape", [(40, 33), (33, 40), (32, 32)])
def test_large_single_matrix_matches_torch_jacfwd(gen, shape):
    """Single matrices with K >= 32: several column panels per table row, rows left of the
    diagonal block read from earlier rows, and (40 x 33, 33 x 40) rectangular sides."""
    A = torch.randn(shape, generator=gen, dtype=torch.float64)
    for ours, theirs in zip(torch_svdjac.svd_jacobian(A)[3:], jacfwd_torch(A)):
        torch.testing.assert_close(ours, theirs, atol=1e-11, rtol=0)


def test_batched_matches_vmap_jacfwd(gen):
    A = torch.randn(2, 3, 4, 3, generator=gen, dtype=torch.float64)
    J = torch_svdjac.svd_jacobian(A)
    want = torch.func.vmap(torch.func.vmap(jacfwd_torch))(A)
    for ours, theirs in zip(J[3:], want):
        torch.testing.assert_close(ours, theirs, atol=1e-12, rtol=0)


@pytest.mark.parametrize("shape", SHAPES)
def test_matches_backward_and_jvp(gen, shape):
    """The same numbers as svd's VJP and JVP, contracted with random cotangents/tangents."""
    A = torch.randn(shape, generator=gen, dtype=torch.float64)
    J = torch_svdjac.svd_jacobian(A)
    gU, gS, gVh = (torch.randn(t.shape, generator=gen, dtype=A.dtype) for t in J[:3])
    dA = torch.randn(shape, generator=gen, dtype=A.dtype)
    gA = torch.ops.svdjac.svd_backward(gU, gS, gVh, *J[:3], False, None)
    vjp = torch.einsum("akij,ak->ij", J.dU, gU) + torch.einsum("kij,k->ij", J.dS, gS) + torch.einsum("kbij,kb->ij", J.dVh, gVh)
    torch.testing.assert_close(vjp, gA, atol=1e-12, rtol=0)
    tangents = torch.ops.svdjac.svd_jvp(dA, *J[:3], False, None)
    for jac, tangent in zip(J[3:], tangents):
        torch.testing.assert_close(torch.einsum("...ij,ij->...", jac, dA), tangent, atol=1e-12, rtol=0)


def test_kernel_matches_reference(gen):
    for dtype, atol in ((torch.float64, 1e-13), (torch.float32, 1e-4)):
        for shape in [(3, 3), (2, 5, 3), (3, 6), (4, 4)]:
            A = torch.randn(shape, generator=gen, dtype=torch.float64).to(dtype)
            U, S, Vh = torch_svdjac.svd(A)
            for ours, theirs in zip(torch.ops.svdjac.svd_jacobian(U, S, Vh, None), reference.svd_jacobian(U, S, Vh, None)):
                torch.testing.assert_close(ours, theirs, atol=atol, rtol=0)


def test_opcheck(gen):
    for shape in [(3, 3), (2, 4, 3), (3, 5), (0, 3, 3), (2, 0)]:
        A = torch.randn(shape, generator=gen, dtype=torch.float64)
        U, S, Vh = torch_svdjac.svd(A)
        for tol in (None, 1e-3):
            torch.library.opcheck(torch.ops.svdjac.svd_jacobian.default, (U, S, Vh, tol))
            torch.library.opcheck(torch.ops.svdjac.svd_with_jacobian.default, (A, tol))


@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("shape", [(32, 32), (40, 13), (13, 40), (3, 12, 9), (1, 20, 20)])
def test_fused_op_equals_svd_then_jacobian(gen, threads, shape):
    """svd_with_jacobian (one matrix with enough k's: LAPACK on one thread while the others
    pre-write the first blocks of theirs) returns svd followed by svd_jacobian: the Jacobian of
    its own factors exactly (the pre-written zeros are all overwritten), and the factors of svd
    to rounding (its LAPACK call runs on one thread, a lone svd call may use MKL's threads)."""
    torch.set_num_threads(threads)
    A = torch.randn(shape, generator=gen, dtype=torch.float64)
    fused = torch.ops.svdjac.svd_with_jacobian(A, None)
    for a, b in zip(fused[3:], torch.ops.svdjac.svd_jacobian(*fused[:3], None)):
        assert a.shape == b.shape and torch.equal(a, b)
    for a, b in zip(fused[:3], torch.ops.svdjac.svd(A, False)):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)


def test_every_entry_is_written(kernel_path):
    """Outputs start from torch.empty: with glibc's MALLOC_PERTURB_ every new allocation holds
    garbage (-5.3e303) instead of the zeros of fresh pages, so an entry a kernel skips (or a
    pre-written zero it fails to overwrite) shows up against the reference. Fused and separate
    ops, one matrix split by whole k's or by pieces, batches, the small kernels, 1 and 2 threads."""
    code = (
        "import torch, torch_svdjac\n"
        "from torch_svdjac import reference\n"
        "if not float(torch.empty(4096, dtype=torch.float64)[0]) < -1e300:\n"
        "    raise SystemExit('MALLOC_PERTURB_ is inactive')\n"
        "g = torch.Generator().manual_seed(0)\n"
        "worst = 0.0\n"
        "for threads in (1, 2):\n"
        "    torch.set_num_threads(threads)\n"
        "    for shape in [(32, 32), (40, 7), (7, 40), (33, 17), (3, 9, 6), (50, 3, 3), (20, 2, 2), (6, 4, 4)]:\n"
        "        A = torch.randn(shape, generator=g, dtype=torch.float64)\n"
        "        fused = torch.ops.svdjac.svd_with_jacobian(A, None)\n"
        "        U, S, Vh = torch.ops.svdjac.svd(A, False)\n"
        "        R = reference.svd_jacobian(U, S, Vh, None)\n"
        "        for ours, ref in zip((*fused[3:], *torch.ops.svdjac.svd_jacobian(U, S, Vh, None)), (*R, *R)):\n"
        "            worst = max(worst, float((ours - ref).abs().max()) / 1e-10)\n"
        "        gU, gS, gVh, dA = (torch.randn(t.shape, generator=g, dtype=A.dtype) for t in (U, S, Vh, A))\n"
        "        ours = [torch.ops.svdjac.svd_backward(gU, gS, gVh, U, S, Vh, False, None),\n"
        "                *torch.ops.svdjac.svd_jvp(dA, U, S, Vh, False, None)]\n"
        "        refs = [reference.svd_backward(gU, gS, gVh, U, S, Vh, False, None), *reference.svd_jvp(dA, U, S, Vh, False, None)]\n"
        "        for a, b in zip(ours, refs):\n"
        "            worst = max(worst, float((a - b).abs().max()) / 1e-10)\n"
        "print(worst)\n"
    )
    env = dict(os.environ, MALLOC_PERTURB_="1", SVDJAC_PATH=kernel_path)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    if out.returncode != 0 and "MALLOC_PERTURB_ is inactive" in out.stderr:
        # glibc's malloc only (not e.g. musl, macOS, or the sanitizer build's allocator)
        pytest.skip("this allocator ignores MALLOC_PERTURB_: fresh allocations are not garbage")
    assert out.returncode == 0, out.stderr
    assert float(out.stdout.strip().splitlines()[-1]) <= 1.0


@pytest.mark.parametrize("shape", [(32, 32), (4, 3), (2, 3, 3)])
def test_non_finite_named_compiled_too(shape):
    """The fused operator's own errors name svd_jacobian (under torch.compile no Python
    wrapper renames them; they named svd)."""
    A = torch.ones(shape, dtype=torch.float64)
    A[..., 1, 2] = math.inf
    torch._dynamo.reset()
    for f in (torch_svdjac.svd_jacobian, torch.compile(torch_svdjac.svd_jacobian, backend="eager", fullgraph=True)):
        with pytest.raises(ValueError, match=r"^svd_jacobian\(\): argument 'A' contains non-finite values"):
            f(A)


def test_fused_op_refuses_non_finite_one_matrix():
    """The error raised on LAPACK's thread inside the fused op's parallel region reaches the
    caller as the usual ValueError."""
    torch.set_num_threads(2)
    A = torch.ones(32, 32, dtype=torch.float64)
    A[5, 7] = math.nan
    with pytest.raises(ValueError, match=r"svd_jacobian\(\): argument 'A' contains non-finite values"):
        torch_svdjac.svd_jacobian(A)


@pytest.mark.parametrize("shape", [(3, 3), (32, 32), (40, 33), (3, 2, 4, 4), (4, 5)])
def test_overflowing_jacobian_refused(gen, shape):
    """A finite, well-conditioned A at subnormal scale (distinct singular values ~1e-309) has a
    Jacobian whose entries (~1/s) overflow: it came back with NaN (inf times 0 in the
    products), unflagged. Both operators refuse it, naming the batch index; the same A scaled
    up is fine."""
    A = torch.randn(shape, generator=gen, dtype=torch.float64)
    want = r"svd_jacobian\(\): the Jacobian overflows float64" + (r" in the matrix at batch index \(2, 1\)" if A.dim() > 2 else "")
    tiny = A * 1e3
    if A.dim() > 2:
        tiny[2, 1] *= 1e-312  # one matrix of the batch
    else:
        tiny = tiny * 1e-312
    with pytest.raises(ValueError, match=want):
        torch_svdjac.svd_jacobian(tiny)
    U, S, Vh = torch.linalg.svd(tiny, full_matrices=False)
    with pytest.raises(ValueError, match=want):
        torch.ops.svdjac.svd_jacobian(U, S, Vh, None)
    assert all(bool(t.isfinite().all()) for t in torch_svdjac.svd_jacobian(A * 1e-300)[3:])  # entries ~1e300 fit


@pytest.mark.parametrize("vector_bytes", ["32", "64"])
def test_both_vector_widths_match_reference(vector_bytes):
    """The table products use 64-byte vectors on AVX-512 machines and 32-byte ones elsewhere;
    SVDJAC_VECTOR_BYTES forces either (read at load time, so in a fresh process). Shapes with
    column counts that are and are not multiples of the vector widths, float32 and float64."""
    code = (
        "import torch, torch_svdjac\n"
        "from torch_svdjac import reference\n"
        "g = torch.Generator().manual_seed(0)\n"
        "worst = 0.0\n"
        "for shape, dtype in [((40, 36), torch.float64), ((33, 17), torch.float64), ((2, 19, 21), torch.float64),\n"
        "                     ((24, 40), torch.float32)]:\n"
        "    A = torch.randn(shape, generator=g, dtype=dtype)\n"
        "    J = torch_svdjac.svd_jacobian(A)\n"
        "    R = reference.svd_jacobian(J.U.double(), J.S.double(), J.Vh.double(), None)\n"
        "    for ours, ref in zip(J[3:], R):\n"
        "        scale = 1e-11 if dtype == torch.float64 else 1e-3\n"
        "        worst = max(worst, float((ours.double() - ref).abs().max()) / scale)\n"
        "print(worst)\n"
    )
    env = dict(os.environ, SVDJAC_VECTOR_BYTES=vector_bytes)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert float(out.stdout.strip().splitlines()[-1]) <= 1.0


def test_bit_identical_across_thread_counts(gen):
    # One matrix with K >= 4 threads is split by whole k's, which threads take from their own
    # range and from the back of others' (timing-dependent). With fewer k's (40 x 7) the
    # pieces (k, group of rows) are split evenly: with 2, 3 and 5 threads some threads start
    # inside a k, on a group of rows of dU (pieces 42, 28, 17, 51, 68) or of dVh (piece 34 of
    # 5 threads), and recompute the earlier groups' table rows (7 k x 12 groups).
    singles = [torch.randn(40, 36, generator=gen, dtype=torch.float64), torch.randn(40, 7, generator=gen, dtype=torch.float64)]
    for A in (torch.randn(500, 3, 3, generator=gen, dtype=torch.float64), torch.randn(20, 10, 10, generator=gen, dtype=torch.float64), *singles):
        outs = []
        for threads in (1, 2, 3, 5):
            torch.set_num_threads(threads)
            outs.append(torch_svdjac.svd_jacobian(A))
        for out in outs[1:]:
            for a, b in zip(outs[0], out):
                assert torch.equal(a, b)


# --------------------------------------------------------------------------- high precision
def mp_svd(A):
    U, S, Vh = mpmath.svd_r(mpmath.matrix(A), full_matrices=False)
    return U, S, Vh


def mp_aligned_jacobian(A_list, U_ref, Vh_ref, h=mpmath.mpf("1e-18")):
    """Central differences at 40 digits, each perturbed SVD sign-aligned to (U_ref, Vh_ref)."""
    M, N = len(A_list), len(A_list[0])
    K = min(M, N)

    def aligned(A):
        U, S, Vh = mp_svd(A)
        for k in range(K):
            dot = sum(U[a, k] * U_ref[a][k] for a in range(M)) + sum(Vh[k, b] * Vh_ref[k][b] for b in range(N))
            if dot < 0:
                for a in range(M):
                    U[a, k] = -U[a, k]
                for b in range(N):
                    Vh[k, b] = -Vh[k, b]
        return U, S, Vh

    dU = [[[[0] * N for _ in range(M)] for _ in range(K)] for _ in range(M)]
    dS = [[[0] * N for _ in range(M)] for _ in range(K)]
    dVh = [[[[0] * N for _ in range(M)] for _ in range(N)] for _ in range(K)]
    for i in range(M):
        for j in range(N):
            plus = [[mpmath.mpf(x) for x in row] for row in A_list]
            minus = [[mpmath.mpf(x) for x in row] for row in A_list]
            plus[i][j] += h
            minus[i][j] -= h
            (Up, Sp, Vp), (Um, Sm, Vm) = aligned(plus), aligned(minus)
            for k in range(K):
                dS[k][i][j] = (Sp[k] - Sm[k]) / (2 * h)
                for a in range(M):
                    dU[a][k][i][j] = (Up[a, k] - Um[a, k]) / (2 * h)
                for b in range(N):
                    dVh[k][b][i][j] = (Vp[k, b] - Vm[k, b]) / (2 * h)
    return [torch.tensor([[[[float(x) for x in r] for r in m] for m in l] for l in dU], dtype=torch.float64),
            torch.tensor([[[float(x) for x in r] for r in m] for m in dS], dtype=torch.float64),
            torch.tensor([[[[float(x) for x in r] for r in m] for m in l] for l in dVh], dtype=torch.float64)]


@pytest.mark.parametrize("shape", [(3, 3), (3, 2), (2, 4)])
def test_matches_40_digit_reference(gen, shape):
    with mpmath.workdps(40):
        A = torch.randn(shape, generator=gen, dtype=torch.float64)
        J = torch_svdjac.svd_jacobian(A)
        ref = mp_aligned_jacobian(A.tolist(), J.U.tolist(), J.Vh.tolist())
    for ours, theirs in zip(J[3:], ref):
        torch.testing.assert_close(ours, theirs, atol=1e-12, rtol=0)


# --------------------------------------------------------------------------- degenerate inputs
def rotation_jacobian(J):
    """∂R/∂A for R = U_f W V_fᵀ with det-fixed factors, contracted from a full Jacobian."""
    Uf, Vf = det_fixed(J.U, J.Vh)
    du = J.U.new_ones(3)
    du[2] = Uf[0, 2] / J.U[0, 2] if J.U[0, 2] != 0 else torch.sign(torch.det(J.U))
    dv = J.U.new_ones(3)
    dv[2] = torch.sign(torch.det(J.Vh.mT))
    dUf = J.dU * du[None, :, None, None]  # column fixes are constants
    dVf = J.dVh.permute(1, 0, 2, 3) * dv[None, :, None, None]  # dV[b, k, i, j]
    return torch.einsum("akij,kl,bl->abij", dUf, W, Vf) + torch.einsum("ak,kl,blij->abij", Uf, W, dVf)


@pytest.mark.parametrize("seed", range(4))
def test_essential_rotation_jacobian_matches_aligned_fd(seed):
    E = essential(torch.Generator().manual_seed(seed))
    J = torch_svdjac.svd_jacobian(E)
    assert all(bool(torch.isfinite(t).all()) for t in J)
    fd = torch_svdjac.finite_difference_jacobian(E)
    torch.testing.assert_close(rotation_jacobian(J), rotation_jacobian(fd), atol=1e-6, rtol=0)
    # minimum norm: no component along the unresolvable in-cluster rotation (D2: x + y = 0)
    omega_u = torch.einsum("am,akij->mkij", J.U, J.dU)
    omega_v = torch.einsum("bm,kbij->mkij", J.Vh.mT, J.dVh)
    assert (omega_u[0, 1] + omega_v[0, 1]).abs().max() < 1e-12


def test_repeated_and_zero_projectors(gen):
    """Spectrum (2, 2, 1, 0) in a 5 x 4 matrix: the projector onto the repeated pair and the
    null-vector outer products, contracted from svd_jacobian, match aligned differences."""
    A = with_spectrum(gen, [2.0, 2.0, 1.0, 0.0], 5, 4)
    J = torch_svdjac.svd_jacobian(A)
    fd = torch_svdjac.finite_difference_jacobian(A)

    def d_projector(J, cols, left=True):
        X = J.U[:, cols] if left else J.Vh[cols].mT
        dX = J.dU[:, cols] if left else J.dVh[cols].permute(1, 0, 2, 3)
        d = torch.einsum("akij,bk->abij", dX, X)
        return d + d.permute(1, 0, 2, 3)

    for cols in (slice(0, 2), slice(2, 3)):
        for left in (True, False):
            torch.testing.assert_close(d_projector(J, cols, left), d_projector(fd, cols, left), atol=1e-6, rtol=0)
    vcol = slice(3, 4)
    torch.testing.assert_close(d_projector(J, vcol, False), d_projector(fd, vcol, False), atol=1e-6, rtol=0)


# --------------------------------------------------------------------------- finite differences
@pytest.mark.parametrize("shape", [(3, 3), (5, 3), (3, 5), (2, 4, 4)])
def test_finite_differences_match_closed_form(gen, shape):
    A = torch.randn(shape, generator=gen, dtype=torch.float64)
    J, fd = torch_svdjac.svd_jacobian(A), torch_svdjac.finite_difference_jacobian(A)
    for ours, theirs in zip(J[3:], fd[3:]):
        scale = max(1.0, float(ours.abs().max()))
        assert float((ours - theirs).abs().max()) < 1e-6 * scale


def test_naive_differences_fail_where_aligned_ones_do_not(gen):
    """At s_3 = 0 the perturbed SVD of A ± h e_i e_jᵀ flips u_3 or v_3 (s_3 = |δ| ≥ 0): naive
    quotients of LAPACK's output are O(1/h) garbage; aligned ones match the closed form."""
    A = with_spectrum(gen, [3.0, 2.0, 0.0], 3, 3)
    J = torch_svdjac.svd_jacobian(A)
    h = 1e-6
    naive_dU, naive_dVh = torch.zeros_like(J.dU), torch.zeros_like(J.dVh)
    for i in range(3):
        for j in range(3):
            E = torch.zeros(3, 3, dtype=A.dtype)
            E[i, j] = h
            (Up, _, Vhp), (Um, _, Vhm) = torch.linalg.svd(A + E), torch.linalg.svd(A - E)
            naive_dU[..., i, j], naive_dVh[..., i, j] = (Up - Um) / (2 * h), (Vhp - Vhm) / (2 * h)
    error = max(float((naive_dU - J.dU).abs().max()), float((naive_dVh - J.dVh).abs().max()))
    assert error > 1e3
    fd = torch_svdjac.finite_difference_jacobian(A, step=h)
    torch.testing.assert_close(fd.dU, J.dU, atol=1e-6, rtol=0)
    torch.testing.assert_close(fd.dVh, J.dVh, atol=1e-6, rtol=0)


class TestInputs:
    def test_budget_refused_before_allocating(self):
        A = torch.zeros(128, 128, dtype=torch.float64)
        with pytest.raises(ValueError, match=r"needs 4311744512 bytes \(4\.311744512 GB\) .*max_bytes = 2147483648 bytes \(2\.147483648 GB\)"):
            torch_svdjac.svd_jacobian(A)
        # small sizes exactly (both sides used to round to the same 3 digits of GB)
        with pytest.raises(ValueError, match=r"needs 2304 bytes \(dU 1024 bytes, dS 256 bytes, dVh 1024 bytes\), more than max_bytes = 2303 bytes"):
            torch_svdjac.svd_jacobian(torch.zeros(4, 4), max_bytes=2303)
        # a fractional budget is stated as given (it was rounded down: 1.5 read "1 bytes")
        with pytest.raises(ValueError, match=r"more than max_bytes = 1\.5 bytes\."):
            torch_svdjac.svd_jacobian(torch.zeros(4, 4), max_bytes=1.5)

    def test_budget_refused_under_dynamic_shapes(self):
        """Under torch.compile with dynamic shapes the sizes are symbolic: the message still
        states them (formatting them used to crash Dynamo)."""
        torch._dynamo.reset()
        f = torch.compile(torch_svdjac.svd_jacobian, backend="eager", dynamic=True)
        with pytest.raises(ValueError, match=r"svd_jacobian\(\): .* needs 6912 bytes"):
            f(torch.zeros(3, 4, 4), max_bytes=1000)

    def test_bad_arguments(self):
        with pytest.raises(TypeError, match="argument 'A'"):
            torch_svdjac.svd_jacobian(torch.zeros(3, 3, dtype=torch.int32))
        with pytest.raises(ValueError, match="at least 2 dimensions"):
            torch_svdjac.finite_difference_jacobian(torch.zeros(3))
        with pytest.raises(ValueError, match="step"):
            torch_svdjac.finite_difference_jacobian(torch.eye(3), step=-1.0)

    @pytest.mark.parametrize(
        "max_bytes, error",
        [(True, TypeError), ("1e9", TypeError), (None, TypeError), (-1, ValueError), (-0.5, ValueError), (math.nan, ValueError)],
    )
    def test_max_bytes_must_be_a_non_negative_number(self, max_bytes, error):
        with pytest.raises(error, match="argument 'max_bytes' must be a non-negative number"):
            torch_svdjac.svd_jacobian(torch.eye(3), max_bytes=max_bytes)

    def test_max_bytes_accepts_any_real(self):
        A = torch.eye(3, dtype=torch.float64)
        need = jacobian_nbytes(A.shape, A.dtype)
        for ok in (need, float(need), fractions.Fraction(need)):
            assert torch.equal(torch_svdjac.svd_jacobian(A, max_bytes=ok).dS, torch_svdjac.svd_jacobian(A).dS)
        with pytest.raises(ValueError, match="max_bytes"):
            torch_svdjac.svd_jacobian(A, max_bytes=need - 0.5)

    def test_empty(self):
        J = torch_svdjac.svd_jacobian(torch.zeros(0, 3, 2, dtype=torch.float64))
        assert J.dU.shape == (0, 3, 2, 3, 2) and J.dS.shape == (0, 2, 3, 2) and J.dVh.shape == (0, 2, 2, 3, 2)

    @pytest.mark.parametrize("shape", [(0, 3, 2), (3, 0), (0, 3), (2, 3, 0), (2, 0, 0)])
    def test_empty_finite_differences(self, shape):
        A = torch.zeros(shape, dtype=torch.float64)
        J, fd = torch_svdjac.svd_jacobian(A), torch_svdjac.finite_difference_jacobian(A)
        assert [t.shape for t in fd] == [t.shape for t in J]

    def test_differentiable_when_input_requires_grad(self, gen):
        A = torch.randn(3, 3, generator=gen, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda A: tuple(torch_svdjac.svd_jacobian(A)), (A,))


def test_explicit_tolerance_is_honoured(gen):
    """degenerate_tol merges singular values closer than it (D8): a gap of 1e-9 counts as a
    repeated pair under tol = 1e-6 (bounded Jacobian, the reference's with that tol) and as
    distinct under the default (entries ~1/gap)."""
    Q1, _ = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=torch.float64))
    Q2, _ = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=torch.float64))
    A = Q1 @ torch.diag(torch.tensor([2.0, 2.0 + 1e-9, 1.0], dtype=torch.float64)) @ Q2.T
    J = torch_svdjac.svd_jacobian(A, degenerate_tol=1e-6)
    for got, want in zip(J[3:], reference.svd_jacobian(J.U, J.S, J.Vh, 1e-6)):
        torch.testing.assert_close(got, want, atol=1e-12, rtol=0)
    assert J.dU.abs().max() < 10
    assert torch_svdjac.svd_jacobian(A).dU.abs().max() > 1e6


# ------------------------------------------------------------------ which path serves a call
def _routing_cases():
    """(name, call, rules, primal): call(probe) runs probe(x) on what the code would see.
    rules: whether _use_kernels lets the kernels serve a derivative rule there (the innermost
    jvp level takes a jvp rule's result as the tangent itself); primal: whether they may serve
    svd_jacobian, whose result any grad or jvp level, or forward-AD level, differentiates."""
    A = torch.randn(3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(5))

    class Subclass(torch.Tensor):
        pass

    def no_grad(probe):
        with torch.no_grad():
            probe(A.clone().requires_grad_())

    def dual(probe):
        with forward_ad.dual_level():
            probe(forward_ad.make_dual(A, torch.ones_like(A)))

    def in_dual_level(probe):
        with forward_ad.dual_level():
            probe(A)

    return [
        ("plain", lambda probe: probe(A), True, True),
        ("requires_grad", lambda probe: probe(A.clone().requires_grad_()), False, False),
        ("requires_grad_under_no_grad", no_grad, True, True),
        ("parameter", lambda probe: probe(torch.nn.Parameter(A.clone())), False, False),
        ("subclass", lambda probe: probe(A.as_subclass(Subclass)), True, True),
        ("meta", lambda probe: probe(torch.empty(3, 3, device="meta", dtype=torch.float64)), False, False),
        ("vmap", lambda probe: torch.func.vmap(lambda x: probe(x) or x)(A.unsqueeze(0)), True, True),
        # reverse mode outside vmap records on the tensor a BatchedTensor wraps, which requires grad
        ("vmap_requires_grad", lambda probe: torch.func.vmap(lambda x: probe(x) or x)(A[None].clone().requires_grad_()), False, False),
        ("vmap_of_vmap_requires_grad",
         lambda probe: torch.func.vmap(torch.func.vmap(lambda x: probe(x) or x))(A[None, None].clone().requires_grad_()), False, False),
        ("func_grad", lambda probe: torch.func.grad(lambda x: (probe(x) or x).sum())(A), False, False),
        ("jvp", lambda probe: torch.func.jvp(lambda x: probe(x) or x, (A,), (A,)), True, False),
        ("jvp_of_vmap", lambda probe: torch.func.jvp(torch.func.vmap(lambda x: probe(x) or x), (A[None],), (A[None],)), False, False),
        ("vmap_of_jvp", lambda probe: torch.func.vmap(lambda x: torch.func.jvp(lambda y: probe(y) or y, (x,), (x,))[0])(A[None]), True, False),
        ("forward_ad_dual", dual, False, False),
        ("forward_ad_level_plain_tensor", in_dual_level, True, False),
    ]


_CASES = _routing_cases()
_IDS = [c[0] for c in _CASES]


@pytest.mark.parametrize("compiled", [False, True])
def test_reverse_mode_through_vmap_of_svd_jacobian(gen, compiled):
    """Gradients of a loss of vmap(svd_jacobian) reach the input and a closed-over parameter,
    and equal those of the batched call (they were lost, eagerly and compiled: the vmap
    level hid requires_grad)."""
    B = torch.randn(3, 4, 4, generator=gen, dtype=torch.float64)
    W = torch.randn(4, 4, generator=gen, dtype=torch.float64)
    C = torch.randn(3, 4, 4, 4, generator=gen, dtype=torch.float64)
    grads = []
    torch._dynamo.reset()
    for batched in (False, True):
        x, w = B.clone().requires_grad_(), W.clone().requires_grad_()
        f = lambda a: torch_svdjac.svd_jacobian(a @ w).dS
        if batched:
            dS = f(x)
        else:
            g = lambda x: torch.func.vmap(f)(x)
            dS = (torch.compile(g, backend="aot_eager", fullgraph=True) if compiled else g)(x)
        grads.append(torch.autograd.grad((dS * C).sum(), (x, w)))
    for a, b in zip(*grads):
        assert float(b.abs().max()) > 0.1
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_vmap_of_svd_jacobian_values(gen, dtype):
    """vmap(svd_jacobian) runs the kernels through their vmap rule: its values equal the
    batched call's, bit for bit (the kernels batch the same loop), for in_dims 0 and 1, a
    nested vmap and max_bytes; the batched call is checked against reference.py elsewhere. (The
    routing test reads no values under transforms: a vmap rule returning -dU passed the suite.)"""
    A = torch.randn(3, 2, 5, 4, generator=gen, dtype=dtype)
    want = torch_svdjac.svd_jacobian(A)
    cases = {
        "in_dims=0": lambda: torch.func.vmap(torch_svdjac.svd_jacobian)(A),
        "in_dims=1": lambda: torch.func.vmap(torch_svdjac.svd_jacobian, in_dims=1, out_dims=1)(A.transpose(0, 1)),
        "nested": lambda: torch.func.vmap(torch.func.vmap(torch_svdjac.svd_jacobian))(A),
        "max_bytes": lambda: torch.func.vmap(lambda a: torch_svdjac.svd_jacobian(a, max_bytes=2**20))(A),
    }
    for name, call in cases.items():
        got = call()
        if name == "in_dims=1":
            got = type(got)(*(t.transpose(0, 1) for t in got))
        for g, w in zip(got, want):
            assert torch.equal(g, w), name


@pytest.mark.parametrize("name, call, rules, primal", _CASES, ids=_IDS)
def test_kernel_routing(name, call, rules, primal):
    """_use_kernels (the derivative rules' routing, with its no-transform shortcut) decides
    right inside transforms and autograd, and for subclasses and other devices."""
    seen = []
    call(lambda x: seen.append(_use_kernels(x)))
    assert seen == [rules]


@pytest.mark.parametrize("name, call, rules, primal", _CASES, ids=_IDS)
def test_svd_jacobian_routing(name, call, rules, primal, monkeypatch):
    """svd_jacobian itself, through its fast path or its checked path, calls the kernels in
    exactly the contexts where nothing differentiates its result, and the answer is the
    reference's."""
    calls = []
    kernel = _ops.svd_with_jacobian
    monkeypatch.setattr(_ops, "svd_with_jacobian", lambda *args: calls.append(args) or kernel(*args))
    checked = []

    def probe(x):
        J = torch_svdjac.svd_jacobian(x)
        if x.device.type == "cpu" and get_interpreter_stack() is None:  # values readable here
            want = reference.svd_jacobian(J.U.detach(), J.S.detach(), J.Vh.detach(), None)
            for got, ref in zip(J[3:], want):
                torch.testing.assert_close(got.detach().as_subclass(torch.Tensor), ref, atol=1e-12, rtol=0)
            checked.append(name)

    call(probe)
    assert bool(calls) == primal
    transformed = ("meta", "vmap", "vmap_requires_grad", "vmap_of_vmap_requires_grad", "func_grad", "jvp", "jvp_of_vmap",
                   "vmap_of_jvp")
    assert checked == ([] if name in transformed else [name])


@pytest.mark.parametrize("shape", [(3, 3), (5, 4)])
def test_forward_mode_through_svd_jacobian(gen, shape):
    """Tangents of svd_jacobian's outputs, by torch.func.jvp and by forward_ad dual tensors,
    are its central differences (the kernels, which have no derivative, must not serve)."""
    A = torch.randn(shape, generator=gen, dtype=torch.float64)
    T = torch.randn(shape, generator=gen, dtype=torch.float64)
    h = 1e-6
    plus, minus = torch_svdjac.svd_jacobian(A + h * T), torch_svdjac.svd_jacobian(A - h * T)
    _, by_jvp = torch.func.jvp(lambda A: tuple(torch_svdjac.svd_jacobian(A)), (A,), (T,))
    with forward_ad.dual_level():
        by_dual = [forward_ad.unpack_dual(t).tangent for t in torch_svdjac.svd_jacobian(forward_ad.make_dual(A, T))]
    for p, m, tj, td in zip(plus, minus, by_jvp, by_dual):
        fd = (p - m) / (2 * h)
        assert fd.abs().max() > 1e-3  # the tangent is not trivially zero
        torch.testing.assert_close(tj, fd, atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(td, fd, atol=1e-6, rtol=1e-6)


def test_reverse_and_second_order_through_svd_jacobian(gen):
    """jacrev and jacfwd of svd_jacobian's dS, and the hessian of a loss on it, equal central
    differences (README: svd_jacobian is itself differentiable under these transforms)."""
    A = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    h = 1e-6
    basis = torch.eye(9, dtype=torch.float64).view(9, 3, 3)

    def central(f):  # (*f(A).shape, 3, 3)
        d = torch.stack([(f(A + h * E) - f(A - h * E)) / (2 * h) for E in basis], -1)
        return d.reshape(*d.shape[:-1], 3, 3)

    dS = lambda A: torch_svdjac.svd_jacobian(A).dS
    fd = central(dS)
    assert fd.abs().max() > 1e-2
    torch.testing.assert_close(torch.func.jacrev(dS)(A), fd, atol=1e-6, rtol=0)
    torch.testing.assert_close(torch.func.jacfwd(dS)(A), fd, atol=1e-6, rtol=0)
    loss = lambda A: torch_svdjac.svd_jacobian(A).dS.pow(2).sum()
    torch.testing.assert_close(torch.func.hessian(loss)(A), central(torch.func.grad(loss)), atol=1e-6, rtol=0)


@pytest.mark.filterwarnings("ignore:Dynamo does not know how to trace the builtin")  # the graph break
@pytest.mark.parametrize("backend", ["eager", "aot_eager"])
def test_compiles_fullgraph(backend, monkeypatch):
    """svd_jacobian compiles without graph breaks and gives the eager answer: from the kernels
    when nothing requires grad, and differentiably (the reference formulas, reverse mode)
    when A does."""
    gen = torch.Generator().manual_seed(3)
    A = torch.randn(5, 4, dtype=torch.float64, generator=gen)
    W = torch.randn(5, 4, 5, 4, dtype=torch.float64, generator=gen)
    f = lambda A: (torch_svdjac.svd_jacobian(A).dU * W).sum() + torch_svdjac.svd_jacobian(A).dS.pow(2).sum()
    torch._dynamo.reset()
    calls = []
    fused = torch_svdjac.jacobian._ops.svd_with_jacobian
    monkeypatch.setattr(torch_svdjac.jacobian._ops, "svd_with_jacobian", lambda *a: calls.append(1) or fused(*a))
    compiled = torch.compile(f, backend=backend, fullgraph=True)
    got = compiled(A)
    assert calls  # the kernels served the compiled call (before the eager call below, which uses them too)
    torch.testing.assert_close(got, f(A), atol=1e-12, rtol=0)
    x, y = A.clone().requires_grad_(), A.clone().requires_grad_()
    gx, = torch.autograd.grad(compiled(x), x)
    gy, = torch.autograd.grad(f(y), y)
    torch.testing.assert_close(gx, gy, atol=1e-10, rtol=0)


def test_differentiable_svd_jacobian_under_inductor():
    """A batch of float64 matrices that requires grad runs the reference formulas compiled by
    inductor: a first version of their scaling used torch.frexp, whose vectorised float64 C++
    inductor fails to compile (CppCompileError)."""
    torch._dynamo.reset()
    gen = torch.Generator().manual_seed(4)
    A = torch.randn(16, 3, 3, dtype=torch.float64, generator=gen)
    W = torch.randn(16, 3, 3, 3, 3, dtype=torch.float64, generator=gen)
    f = lambda A: (torch_svdjac.svd_jacobian(A).dU * W).sum()
    x, y = A.clone().requires_grad_(), A.clone().requires_grad_()
    got = torch.compile(f, backend="inductor", fullgraph=True)(x)
    want = f(y)
    torch.testing.assert_close(got, want, atol=1e-10, rtol=0)
    torch.testing.assert_close(torch.autograd.grad(got, x)[0], torch.autograd.grad(want, y)[0], atol=1e-8, rtol=0)
