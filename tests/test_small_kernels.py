"""Accuracy of the fused small-matrix SVD against LAPACK on random and adversarial inputs."""
import math

import mpmath
import pytest
import torch

import torch_svdjac
from helpers import essential, random_rotation, with_spectrum


def adversarial(gen, dtype):
    """Zero, rank 1/2, exact essential, repeated σ, orthogonal, diagonal with ties, tiny and
    huge scales: the 3x3 inputs that break naive SVD kernels."""
    mats = [torch.zeros(3, 3, dtype=torch.float64)]
    for _ in range(20):
        a = torch.randn(3, 1, generator=gen, dtype=torch.float64)
        b = torch.randn(1, 3, generator=gen, dtype=torch.float64)
        mats.append(a @ b)  # rank 1
        mats.append(with_spectrum(gen, [2.0, 0.5, 0.0], 3, 3))  # rank 2
        mats.append(essential(gen))
        mats.append(with_spectrum(gen, [1.0, 1.0, 0.25], 3, 3))
        mats.append(with_spectrum(gen, [3.0, 1e-9, 1e-9], 3, 3))
        mats.append(random_rotation(gen))
        mats.append(torch.randn(3, 3, generator=gen, dtype=torch.float64) * torch.tensor([1.0, 1e-8, 1e-16], dtype=torch.float64))
    mats += [torch.eye(3, dtype=torch.float64), torch.diag(torch.tensor([2.0, 2.0, 1.0], dtype=torch.float64)),
             torch.diag(torch.tensor([1.0, -1.0, 1.0], dtype=torch.float64)), torch.diag(torch.tensor([0.0, 3.0, 3.0], dtype=torch.float64)),
             torch.ones(3, 3, dtype=torch.float64), torch.tensor([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]], dtype=torch.float64)]
    A = torch.stack(mats)
    if dtype == torch.float64:
        A = torch.cat([A, A * 1e-150, A * 1e150, A * 2.0 ** -1070 * 1e15])
    else:
        A = torch.cat([A, A * 1e-18, A * 1e18])
    return A.to(dtype)


def errors(A, U, S, Vh):
    """Per-matrix backward error max|A - U S Vh| / ||A||_2 and orthogonality errors."""
    Ad, Ud, Sd, Vhd = (t.double() for t in (A, U, S, Vh))
    scale = torch.linalg.matrix_norm(Ad, ord=2).clamp_min(torch.finfo(torch.float64).tiny)
    rec = ((Ud * Sd.unsqueeze(-2)) @ Vhd - Ad).abs().amax((-2, -1)) / scale
    eye = torch.eye(3, dtype=torch.float64)
    orth = torch.maximum((Ud.mT @ Ud - eye).abs().amax((-2, -1)), (Vhd @ Vhd.mT - eye).abs().amax((-2, -1)))
    return rec, orth


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_small_svd_no_worse_than_lapack(gen, dtype):
    """Sets the paths itself (so the kernel_path fixture only repeats it): the fused kernel
    ("auto") against LAPACK ("lapack")."""
    eps = torch.finfo(dtype).eps
    A = torch.cat([torch.randn(100_000, 3, 3, generator=gen, dtype=torch.float64).to(dtype), adversarial(gen, dtype)])
    torch_svdjac.set_path("auto")
    ours = torch_svdjac.svd(A)
    torch_svdjac.set_path("lapack")
    lapack = torch_svdjac.svd(A)
    torch_svdjac.set_path("auto")
    assert all(bool(torch.isfinite(t).all()) for t in ours)
    for mine, theirs in zip(errors(A, *ours), errors(A, *lapack)):
        bound = torch.maximum(torch.full_like(theirs, 10 * eps), 2 * theirs)
        assert bool((mine <= bound).all()), f"worst {float((mine / bound).max()):.2f} x the bound"
    # singular values: float32 against float64 LAPACK, float64 within a few ulps of LAPACK's
    scale = A.abs().amax((-2, -1)).double().clamp_min(1e-300)
    ref = torch.linalg.svdvals(A.double()) if dtype == torch.float32 else lapack.S.double()
    err = ((ours.S.double() - ref).abs().amax(-1) / scale)
    lapack_err = ((lapack.S.double() - torch.linalg.svdvals(A.double())).abs().amax(-1) / scale)
    assert bool((err <= torch.maximum(torch.full_like(err, 10 * eps), 2 * lapack_err)).all())
    assert bool((ours.S[..., :-1] >= ours.S[..., 1:]).all())


def test_singular_values_against_mpmath(gen, kernel_path):
    """A few adversarial matrices against 40-digit singular values."""
    A = adversarial(gen, torch.float64)[::7]
    S = torch_svdjac.svd(A).S
    eps = torch.finfo(torch.float64).eps
    with mpmath.workdps(40):
        for a, s in zip(A, S):
            scale = float(a.abs().max())
            if scale == 0.0:
                assert bool((s == 0).all())
                continue
            exact = mpmath.svd_r(mpmath.matrix((a / scale).tolist()), compute_uv=False)
            for k in range(3):
                assert abs(float(s[k]) / scale - float(exact[k])) <= 10 * eps


@pytest.mark.parametrize("shape", [(2, 2), (3, 3), (4, 4), (8, 8), (2, 5), (7, 3), (1, 4), (4, 1)])
@pytest.mark.parametrize("full_matrices", [False, True])
def test_shapes_and_sign_convention(gen, shape, full_matrices):
    """Both paths return the same factors up to rounding: one sign convention everywhere."""
    A = torch.randn(200, *shape, generator=gen, dtype=torch.float64)
    ours = torch_svdjac.svd(A, full_matrices=full_matrices)
    before = torch_svdjac.get_path()
    torch_svdjac.set_path("lapack" if before == "auto" else "auto")
    other = torch_svdjac.svd(A, full_matrices=full_matrices)
    torch_svdjac.set_path(before)
    K = min(shape)
    for a, b in zip(ours, other):
        # the extra columns of full_matrices are any basis of the complement: compare projectors
        if a.shape[-1] > K and a.shape[-2] == shape[0] and full_matrices:
            torch.testing.assert_close(a[..., K:] @ a[..., K:].mT, b[..., K:] @ b[..., K:].mT, atol=1e-12, rtol=0)
            a, b = a[..., :K], b[..., :K]
        elif a.dim() == 3 and a.shape[-2] > K and full_matrices:
            torch.testing.assert_close(a[..., K:, :].mT @ a[..., K:, :], b[..., K:, :].mT @ b[..., K:, :], atol=1e-12, rtol=0)
            a, b = a[..., :K, :], b[..., :K, :]
        torch.testing.assert_close(a, b, atol=1e-10, rtol=0)
    U = ours.U[..., :K]
    lead = torch.gather(U, -2, U.abs().argmax(-2, keepdim=True))
    assert bool((lead > 0).all())


def test_switch(kernel_path):
    with pytest.raises(ValueError, match="argument 'path'"):
        torch_svdjac.set_path("cuda")
    assert torch_svdjac.get_path() == kernel_path


def test_path_switch_changes_kernels(gen):
    """The profiler sees the fused Jacobi kernel under "auto" and LAPACK under "lapack" only."""
    A = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    names = {}
    before = torch_svdjac.get_path()
    for path in ("auto", "lapack"):
        torch_svdjac.set_path(path)
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            torch_svdjac.svd(A)
        names[path] = {e.name for e in prof.events()}
    torch_svdjac.set_path(before)
    assert "svdjac::svd_jacobi" in names["auto"] and "svdjac::svd_lapack" not in names["auto"]
    assert "svdjac::svd_lapack" in names["lapack"] and "svdjac::svd_jacobi" not in names["lapack"]


@pytest.mark.parametrize("shape", [(3, 3), (5, 3), (3, 5)])
def test_tiny_singular_value_of_a_graded_matrix_keeps_its_vector(shape):
    """s_3 = 1e-19 s_1 of A = B diag(1, 1e-3, 1e-19) is accurate in the fused kernel, and so must
    be u_3: the kernel completed every column at or below eps * s_max, which gave u_3 of the
    wrong sign (3x3) or direction (5x3), so with degenerate_tol=0 dS_3/dA = u_3 v_3^T came out
    wrong (against 60-digit mpmath)."""
    gen = torch.Generator().manual_seed(0)
    M, N = shape
    K = min(M, N)
    scales = torch.tensor([1.0, 1e-3, 1e-19], dtype=torch.float64)
    B = torch.randn(M, N, generator=gen, dtype=torch.float64)
    A = (B * scales) if N == K else (scales[:, None] * B)  # graded columns (tall) or rows (wide)
    Ag = A.clone().requires_grad_()
    (g,) = torch.autograd.grad(torch_svdjac.svd(Ag, degenerate_tol=0.0).S[K - 1], Ag)
    with mpmath.workdps(60):
        U, S, V = mpmath.svd_r(mpmath.matrix(A.tolist()))
        exact = torch.tensor([[float(U[i, K - 1] * V[K - 1, j]) for j in range(N)] for i in range(M)], dtype=torch.float64)
    torch.testing.assert_close(g, exact, atol=1e-10, rtol=0)


TINY_SCALES = [(torch.float32, 1e-6), (torch.float32, 1e-12), (torch.float32, 1e-21), (torch.float32, 1e-30),
               (torch.float64, 1e-12), (torch.float64, 1e-100), (torch.float64, 1e-160), (torch.float64, 1e-300)]


@pytest.mark.parametrize("dtype, t", TINY_SCALES)
def test_tiny_scales_keep_relative_accuracy(dtype, t):
    """A = diag(1, t [[1, 1], [0, 1]]) has S = (1, φt, t/φ). The kernel's orthogonality test
    squared the dot product (~t²) of the two small columns, which underflowed for t below ~6e-12
    (float32) or ~1e-81 (float64): they were never rotated, S came out as their norms (√2 t, t)
    and dS/dA was O(1) wrong. Checked against 60-digit mpmath: S to a few eps relative,
    dS_k/dA = u_k v_kᵀ to a few eps."""
    A = torch.zeros(3, 3, dtype=torch.float64)
    A[0, 0] = 1.0
    A[1:, 1:] = t * torch.tensor([[1.0, 1.0], [0.0, 1.0]], dtype=torch.float64)
    A = A.to(dtype)
    Ag = A.clone().requires_grad_()
    U, S, Vh = torch_svdjac.svd(Ag, degenerate_tol=0.0)
    grads = [torch.autograd.grad(S[k], Ag, retain_graph=True)[0] for k in range(3)]
    S = S.detach()
    with mpmath.workdps(60 + round(-math.log10(t))):  # mpmath's own tolerance is relative to its precision
        Um, Sm, Vm = mpmath.svd_r(mpmath.matrix(A.double().tolist()))
        exact_S = [float(Sm[k]) for k in range(3)]
        exact_g = [[[float(Um[i, k] * Vm[k, j]) for j in range(3)] for i in range(3)] for k in range(3)]
    eps = torch.finfo(dtype).eps
    for k in range(3):
        assert abs(float(S[k]) - exact_S[k]) <= 4 * eps * exact_S[k], (k, float(S[k]), exact_S[k])
        torch.testing.assert_close(grads[k].double(), torch.tensor(exact_g[k], dtype=torch.float64), atol=8 * eps, rtol=0)


@pytest.mark.parametrize("dtype, s", [(torch.float32, 1e-23), (torch.float64, 1e-170)])
def test_tiny_diagonal_entry_keeps_its_sign(dtype, s):
    """diag(1, -s) with s² below the smallest subnormal: the column norm underflowed to 0, so S
    was (1, 0) and u_2 an arbitrary completion, dS_2/dA[1, 1] = +1 instead of -1."""
    A = torch.diag(torch.tensor([1.0, -s], dtype=torch.float64)).to(dtype).requires_grad_()
    U, S, Vh = torch_svdjac.svd(A, degenerate_tol=0.0)
    assert S[1].item() == torch.tensor(s, dtype=dtype).item()
    (g,) = torch.autograd.grad(S[1], A)
    assert g.tolist() == [[0.0, 0.0], [0.0, -1.0]]
    torch.testing.assert_close((U * S) @ Vh, A.detach(), atol=0, rtol=0)


@pytest.mark.parametrize("dtype, e", [(torch.float32, 1e-30), (torch.float64, 1e-160), (torch.float64, 1e-300)])
def test_tiny_columns_beside_a_large_one(dtype, e):
    """Columns of size e next to one of size 1, not orthogonal to it: the pairs (1, e) and (e, e)
    both leave the squared test's range; all three singular values (1, ~e, ~e) are relatively
    accurate, against mpmath."""
    A = torch.tensor([[1.0, e, 0.3], [0.0, e, 0.2 * e], [0.0, 0.5 * e, e]], dtype=torch.float64).to(dtype)
    S = torch_svdjac.svd(A).S
    with mpmath.workdps(400):
        exact = mpmath.svd_r(mpmath.matrix(A.double().tolist()), compute_uv=False)
    for k in range(3):
        assert abs(S[k].item() - float(exact[k])) <= 4 * torch.finfo(dtype).eps * float(exact[k]), k
