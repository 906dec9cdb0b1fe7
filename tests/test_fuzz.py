"""Property-based (hypothesis) tests of torch_svdjac.svd over shapes, dtypes and spectra.

Every example draws a shape (M, N in 1..8, 0-2 batch dims of size 1..3), a dtype (float32 /
float64) and a spectrum kind, then builds each matrix of the batch from a torch generator
seeded by a drawn integer, so every failure is reproducible from hypothesis' printed example:

* constructed spectra A = Q1 diag(s) Q2ᵀ with random orthogonal Q1, Q2: ``distinct``
  (log-uniform, unconstrained), ``separated`` (every gap and s_min ≥ s_max / (2K)),
  ``close_pair`` (separated but for one pair split by 1e-2 … 1e-8 relative: in float32 just
  above or below the degeneracy tolerance, in float64 well above it),
  ``clusters`` (exactly repeated values, optionally a zero cluster), ``zeros`` (trailing exact
  zeros, up to the zero matrix), ``geometric`` (decay to 1e-1 … 1e-300 in float64, to 1e-38 in
  float32 — values far below eps·s_max and into the subnormal range);
* plain ``random`` matrices (randn) and ``lowrank`` products randn(M, r) @ randn(r, N);
* an overall scale 10^e, e in [-150, 150] (float64) or [-18, 18] (float32: the float32
  exponent range is ~±38, so ±18 keeps s_max² representable, as ±150 does in float64).

Properties:

(a) forward: backward error, orthogonality, S sorted, non-negative and equal to LAPACK's
    singular values to Weyl's bound, finite outputs, the documented sign convention;
(b) gradients (backward) and JVPs (torch.func.jvp and torch.autograd.forward_ad) of
    gauge-invariant losses — S.pow(2).sum() (gradient 2A, an exact independent oracle),
    cluster-symmetric weighted sums of S (also through svdvals), projectors U_c U_cᵀ,
    V_c V_cᵀ and the "polar" factor U_c V_cᵀ at cuts c with a clear gap, and U⊥U⊥ᵀ / V⊥V⊥ᵀ
    with full_matrices=True — are finite and equal the same loss through an autograd.Function
    built from ``torch_svdjac.reference``: on torch_svdjac's own factors (the derivative code
    alone), and on LAPACK's float64 factors of the same matrix (another forward algorithm on
    the fused path, another basis inside every cluster);
(c) the same losses against central differences of torch.linalg.svd in float64 (clusters
    and zeros too: gauge-invariant losses need no alignment); for distinct spectra,
    sign-invariant but rotation-dependent losses against torch.linalg.svd's own autograd in
    float64 and central differences; svd_jacobian contracted with dA against torch.func.jvp.

Tolerances are stated next to each property, in units of eps(dtype) times a conditioning
number computed from the float64 spectrum; the comments give the worst ratio seen over the
long profile.

Profiles (registered below; tests/conftest.py runs every test on both kernel paths):

* ``ci`` (default): derandomized (seeded) and without the example database, 540 examples
  per kernel path over the 6 tests: ~10-20 s for this file on 2 cores.
* ``long``: 11,475 examples per kernel path (22,950 for the file), ~4 min on 2 cores::

      SVDJAC_HYPOTHESIS_PROFILE=long python -m pytest tests/test_fuzz.py -q

  (add ``-k auto`` or ``-k lapack`` for a single kernel path, ``--hypothesis-show-statistics``
  for the per-test counts). A failure prints the drawn ``Case(...)``; rebuilding it with
  ``Case(...)`` in a Python session reproduces the matrix exactly.
"""
from __future__ import annotations

import math
import os

import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import torch_svdjac
from torch_svdjac import reference

# ----------------------------------------------------------------------------- profiles
_COMMON = dict(
    deadline=None,
    derandomize=True,  # seeded: the same examples on every run and every machine
    database=None,  # no replay of examples saved by earlier runs: the run is what the seed says
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture, HealthCheck.data_too_large],
)
settings.register_profile("ci", max_examples=80, **_COMMON)
settings.register_profile("long", max_examples=1700, **_COMMON)
PROFILE = os.environ.get("SVDJAC_HYPOTHESIS_PROFILE", "ci")
if PROFILE not in ("ci", "long"):
    raise ValueError(f"SVDJAC_HYPOTHESIS_PROFILE must be 'ci' or 'long', got {PROFILE!r}")
_BASE = settings.get_profile(PROFILE)


def fuzz_settings(weight: float = 1.0) -> settings:
    """The selected profile, with ``weight`` times its example count (cheap tests get more).

    Applied per test rather than with settings.load_profile, so that loading this module does
    not change hypothesis' settings for any other test file."""
    return settings(_BASE, max_examples=max(1, round(_BASE.max_examples * weight)))


# ----------------------------------------------------------------------------- matrices
KINDS = ["distinct", "separated", "close_pair", "clusters", "zeros", "geometric", "random", "lowrank"]
GAP = 0.05  # a "clear gap": s_{c-1} - s_c >= GAP * s_max (relative conditioning <= 1/GAP)


def _orthonormal(g: torch.Generator, n: int, k: int) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(n, k, generator=g, dtype=torch.float64))
    return q * torch.sign(torch.diagonal(r)).where(torch.diagonal(r) != 0, torch.ones(()))


def _rand(g: torch.Generator, *shape) -> torch.Tensor:
    return torch.rand(shape, generator=g, dtype=torch.float64)


def _separated_levels(g: torch.Generator, n: int) -> torch.Tensor:
    """n descending values in (0, 1], s_0 = 1, every gap and the last value >= 1 / (2n)."""
    d = 0.5 + 0.5 * _rand(g, n)
    s = d.flip(0).cumsum(0).flip(0)
    return s / s[0] if n else s


def spectrum(g: torch.Generator, kind: str, K: int, decay: float) -> torch.Tensor:
    """Singular values (K,) in float64, descending, s_0 = 1 (or all 0)."""
    if K == 0:
        return torch.zeros(0, dtype=torch.float64)
    if kind == "distinct":
        s = 10.0 ** (-3.0 * _rand(g, K))
        return (s / s.max()).sort(descending=True).values
    if kind == "separated":
        return _separated_levels(g, K)
    if kind == "close_pair":  # separated, but one pair split by a relative gap 1e-2 ... 1e-8
        s = _separated_levels(g, K)
        if K > 1:
            i = int(torch.randint(0, K - 1, (1,), generator=g))
            s[i + 1] = s[i] * (1.0 - 10.0 ** -(2 + int(decay) % 7))
        return s
    if kind == "clusters":
        levels = int(torch.randint(1, K + 1, (1,), generator=g))
        with_zero = K > 1 and bool(_rand(g, 1) < 0.4)
        values = _separated_levels(g, levels)
        if with_zero:
            values = torch.cat([values, values.new_zeros(1)])
        # each of the K slots takes a level; every level used at least once (levels <= K)
        counts = torch.ones(len(values), dtype=torch.long)
        extra = torch.randint(0, len(values), (K - len(values),), generator=g) if K > len(values) else []
        for i in extra:
            counts[i] += 1
        if len(values) > K:  # a zero cluster did not fit: drop it
            values, counts = values[:K], counts[:K]
        return values.repeat_interleave(counts)
    if kind == "zeros":
        z = int(torch.randint(1, K + 1, (1,), generator=g))
        return torch.cat([_separated_levels(g, K - z), torch.zeros(z, dtype=torch.float64)])
    if kind == "geometric":
        if K == 1:
            return torch.ones(1, dtype=torch.float64)
        return 10.0 ** (-decay * torch.arange(K, dtype=torch.float64) / (K - 1))
    raise ValueError(kind)


def build_matrix(g: torch.Generator, kind: str, M: int, N: int, decay: float) -> torch.Tensor:
    """One M x N float64 matrix of the given kind with s_max = 1 (before scaling)."""
    K = min(M, N)
    if kind == "random":
        return torch.randn(M, N, generator=g, dtype=torch.float64)
    if kind == "lowrank":
        r = int(torch.randint(0, K + 1, (1,), generator=g))
        return torch.randn(M, r, generator=g, dtype=torch.float64) @ torch.randn(r, N, generator=g, dtype=torch.float64)
    if K == 0:
        return torch.zeros(M, N, dtype=torch.float64)
    s = spectrum(g, kind, K, decay)
    return (_orthonormal(g, M, K) * s) @ _orthonormal(g, N, K).T


class Case:
    """A drawn example: the input (float64 master copy and the cast one) and its metadata."""

    def __init__(self, dtype, batch, M, N, kind, exponent, decay, seed, full_matrices):
        self.dtype, self.batch, self.M, self.N, self.K = dtype, tuple(batch), M, N, min(M, N)
        self.kind, self.exponent, self.decay, self.seed = kind, exponent, decay, seed
        self.full_matrices = full_matrices
        self.g = torch.Generator().manual_seed(seed)
        count = math.prod(self.batch)
        mats = [build_matrix(self.g, kind, M, N, decay) for _ in range(count)]
        A = torch.stack(mats) if mats else torch.zeros(0, M, N, dtype=torch.float64)
        A = A.reshape(*self.batch, M, N) * 10.0**exponent
        self.A = A.to(dtype)  # the input
        self.A64 = self.A.double()  # exactly the same matrix, in float64
        self.eps = torch.finfo(dtype).eps

    def randn(self, *shape) -> torch.Tensor:
        return torch.randn(shape, generator=self.g, dtype=torch.float64)

    def __repr__(self):
        return (
            f"Case({self.dtype}, batch={self.batch}, M={self.M}, N={self.N}, kind={self.kind!r}, "
            f"exponent={self.exponent}, decay={self.decay}, seed={self.seed}, full_matrices={self.full_matrices})"
        )


@st.composite
def cases(draw, dtypes=(torch.float32, torch.float64), kinds=tuple(KINDS), max_dim=8, max_batch=3):
    dtype = draw(st.sampled_from(dtypes))
    # Sizes from 1: hypothesis favours boundary values, and with 0 allowed most examples were
    # empty (e.g. 60 of 80 in one test), checked only for shapes. Empty inputs have their own
    # tests (tests/test_svd.py, tests/test_inputs.py).
    batch = draw(st.lists(st.integers(1, max_batch), min_size=0, max_size=2))
    M, N = draw(st.integers(1, max_dim)), draw(st.integers(1, max_dim))
    kind = draw(st.sampled_from(kinds))
    emax = 150 if dtype == torch.float64 else 18
    exponent = draw(st.one_of(st.just(0), st.integers(-emax, emax)))
    dmax = 300 if dtype == torch.float64 else 38
    decay = float(draw(st.integers(1, dmax)))
    seed = draw(st.integers(0, 2**31 - 1))
    full_matrices = draw(st.booleans())
    return Case(dtype, batch, M, N, kind, exponent, decay, seed, full_matrices)


# ----------------------------------------------------------------------------- the oracles
class ReferenceSVD(torch.autograd.Function):
    """reference.py's backward and jvp (the library's formulas in plain torch) on factors
    from ``factorize``: LAPACK's (torch.linalg.svd) — a different forward algorithm from the
    fused Jacobi kernels of the "auto" path, and a different basis inside each cluster — or
    torch_svdjac's own (then only the derivative code differs)."""

    @staticmethod
    def forward(A, full_matrices, factorize):
        return factorize(A, full_matrices)

    @staticmethod
    def setup_context(ctx, inputs, output):
        ctx.full_matrices = inputs[1]
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(*output)
        ctx.save_for_forward(*output)

    @staticmethod
    def backward(ctx, gU, gS, gVh):
        return reference.svd_backward(gU, gS, gVh, *ctx.saved_tensors, ctx.full_matrices), None, None

    @staticmethod
    def jvp(ctx, dA, _full, _factorize):
        return reference.svd_jvp(dA, *ctx.saved_tensors, ctx.full_matrices)


def _our_factors(A, full_matrices):
    with torch.no_grad():
        return tuple(t.clone() for t in torch_svdjac.svd(A, full_matrices=full_matrices))


def reference_svd(A, full_matrices=False):
    """The reference formulas on LAPACK's factors of A (in A's dtype)."""
    return ReferenceSVD.apply(A, full_matrices, reference.svd)


def reference_on_our_factors(A, full_matrices=False):
    return ReferenceSVD.apply(A, full_matrices, _our_factors)


def torch_svd(A, full_matrices=False):
    return torch.linalg.svd(A, full_matrices=full_matrices)


# ----------------------------------------------------------------------------- losses
class Structure:
    """Per-matrix cuts with a clear gap, from LAPACK's float64 singular values of the input.

    ``cut[b]`` = c in 1..K with s_{c-1} - s_c >= GAP·s_max (s_K := 0), or 0 where the matrix
    has none; ``gap[b]`` that gap relative to s_max (inf where there is no cut);
    ``weights[b, k]`` random, constant on each group between cuts and 0 on a group reaching
    below GAP·s_max (a symmetric function of S there would not be differentiable: zeros);
    ``full_rank[b]``: s_{K-1} >= GAP·s_max (the range projector U_K U_Kᵀ is smooth);
    ``kappa_in[b]``: s_max / the smallest gap inside the block above the cut that the library
    does not truncate (0 if none). A loss invariant to rotations inside that block is, in
    exact arithmetic, blind to such gaps; in floating point the antisymmetric part of
    Uᵀ·gU inside the block is rounding noise ~eps·‖gU‖, which D5 multiplies by 1/gap — the
    price of truncating no earlier than the tolerance (DESIGN.md D8), shared by torch and
    reference.py. The tolerances below include it.
    """

    def __init__(self, case: Case):
        s = torch.linalg.svdvals(case.A64)  # (*batch, K)
        B, K = math.prod(case.batch), case.K
        s = s.reshape(B, K)
        smax = s[:, :1].clamp_min(torch.finfo(torch.float64).tiny) if K else s.new_ones(B, 1)
        nxt = torch.cat([s[:, 1:], s.new_zeros(B, 1)], dim=1)
        clear = (s - nxt) >= GAP * smax  # clear[b, k]: cut after index k (c = k + 1)
        clear &= s[:, :1] > 0
        self.cut = torch.zeros(B, dtype=torch.long)
        self.gap = torch.full((B,), math.inf, dtype=torch.float64)
        self.weights = torch.zeros(B, K, dtype=torch.float64)
        self.full_rank = clear[:, -1].clone() if K else torch.zeros(B, dtype=torch.bool)
        self.kappa_in = torch.zeros(B, dtype=torch.float64)
        tau = reference.DEFAULT_TOL_FACTOR * K * case.eps * smax[:, 0]  # DESIGN.md D8
        for b in range(B):
            cuts = [k + 1 for k in range(K) if bool(clear[b, k])]
            if cuts:
                c = cuts[int(torch.randint(0, len(cuts), (1,), generator=case.g))]
                self.cut[b] = c
                self.gap[b] = float((s[b, c - 1] - nxt[b, c - 1]) / smax[b, 0])
                inside = s[b, : c - 1] - s[b, 1:c]  # consecutive gaps above the cut
                # gaps well below tau are truncated by the library (their computed value in
                # case.dtype stays below tau); the others amplify rounding by s_max / gap
                kept = inside[inside > 0.5 * tau[b]]
                if kept.numel():
                    self.kappa_in[b] = float(smax[b, 0] / kept.min())
            start = 0
            for c in cuts:  # groups [start, c); anything after the last cut reaches 0 or below GAP
                self.weights[b, start:c] = 1.0 + float(_rand(case.g, 1))
                start = c
        self.cut = self.cut.reshape(case.batch)
        self.gap = self.gap.reshape(case.batch)
        self.weights = self.weights.reshape(*case.batch, K)
        self.full_rank = self.full_rank.reshape(case.batch)
        self.kappa_in = self.kappa_in.reshape(case.batch)
        self.smax = smax.reshape(case.batch)
        self.s = s.reshape(*case.batch, K)


def _mask(cut: torch.Tensor, K: int, dtype) -> torch.Tensor:
    return (torch.arange(K) < cut.unsqueeze(-1)).to(dtype)  # (*batch, K)


def _sym(X):
    return X + X.mT


def invariant_losses(case: Case, st_: Structure):
    """name -> (loss(U, S, Vh) -> per-matrix values (*batch,), kappa (*batch,)).

    kappa bounds the loss's relative sensitivity to rounding in the factors (s_max / gap)."""
    K, dt = case.K, case.dtype
    m = _mask(st_.cut, K, dt)  # 1 on the columns above the cut
    Gu = _sym(case.randn(*case.batch, case.M, case.M)).to(dt)
    Gv = _sym(case.randn(*case.batch, case.N, case.N)).to(dt)
    H = case.randn(*case.batch, case.M, case.N).to(dt)
    w = st_.weights.to(dt)
    kappa_cut = torch.where(torch.isinf(st_.gap), torch.ones_like(st_.gap), 1.0 / st_.gap) + st_.kappa_in
    ones = torch.ones(case.batch, dtype=torch.float64)
    frank = st_.full_rank.to(dt).unsqueeze(-1).unsqueeze(-1)
    kappa_frank = torch.full(case.batch, 1.0 / GAP, dtype=torch.float64)

    def inner(X, Y):
        return (X * Y).sum((-2, -1))

    def left(U):
        return U[..., :K]

    def right(Vh):
        return Vh[..., :K, :].mT

    losses = {
        "sum_S2": (lambda U, S, Vh: S.pow(2).sum(-1), ones),
        "cluster_symmetric_S": (lambda U, S, Vh: (w * S).sum(-1), torch.full(case.batch, 1.0 / GAP, dtype=torch.float64)),
        "U_projector": (lambda U, S, Vh: inner(Gu, (left(U) * m.unsqueeze(-2)) @ left(U).mT), kappa_cut),
        "V_projector": (lambda U, S, Vh: inner(Gv, (right(Vh) * m.unsqueeze(-2)) @ right(Vh).mT), kappa_cut),
        "polar_UVt": (lambda U, S, Vh: inner(H, (left(U) * m.unsqueeze(-2)) @ right(Vh).mT), kappa_cut),
    }
    if case.full_matrices and case.M > K:
        losses["U_perp_projector"] = (lambda U, S, Vh: inner(Gu, frank * (U[..., K:] @ U[..., K:].mT)), kappa_frank)
    if case.full_matrices and case.N > K:
        losses["V_perp_projector"] = (
            lambda U, S, Vh: inner(Gv, frank * (Vh[..., K:, :].mT @ Vh[..., K:, :])),
            kappa_frank,
        )
    return losses


def per_matrix_error(a: torch.Tensor, b: torch.Tensor, nbatch: int) -> torch.Tensor:
    """max |a - b| over each matrix of the batch, in float64, shape (*batch,)."""
    d = (a.double() - b.double()).abs()
    return d.flatten(nbatch).amax(-1) if d[(0,) * nbatch].numel() else d.new_zeros(d.shape[:nbatch])


# ----------------------------------------------------------------------------- (a) forward
# Backward error and orthogonality. One-sided Jacobi and Householder bidiagonalisation are
# backward stable: ‖A − U S Vᵀ‖_F ≤ p(M, N)·eps·‖A‖_F and ‖UᵀU − I‖ ≤ p(M, N)·eps with a
# modest p(M, N), at most linear in the dimension in practice (Higham, "Accuracy and Stability
# of Numerical Algorithms", ch. 19; Demmel & Veselić 1992 for Jacobi). Measured over 6,000
# matrices of these strategies (4 per batch): the fused Jacobi kernels ("auto" path, every
# matrix here is <= 8x8) reach 1.6·max(M, N)·eps·‖A‖_F and orthogonality 2.4·max(M, N)·eps;
# MKL's gesdd ("lapack" path, = torch.linalg.svd) reaches 14·max(M, N)·eps·‖A‖_F (41·eps on
# a 3x3: confirmed in 50-digit arithmetic, it is LAPACK's, not a measurement artefact) and
# orthogonality 3·max(M, N)·eps. Bounds: p = 4·max(M, N) + 8 everywhere, except LAPACK's
# backward error: 32·max(M, N). An implementation that loses a digit fails them.
def c_orth(M: int, N: int) -> float:
    return 4.0 * max(M, N) + 8.0


def c_backward(M: int, N: int) -> float:
    return c_orth(M, N) if torch_svdjac.get_path() == "auto" else 32.0 * max(M, N)


@fuzz_settings(2.0)
@given(case=cases())
def test_forward_properties(case):
    A = case.A
    U, S, Vh = torch_svdjac.svd(A, full_matrices=case.full_matrices)
    U2, S2, Vh2 = torch.linalg.svd(A, full_matrices=case.full_matrices)
    assert U.shape == U2.shape and S.shape == S2.shape and Vh.shape == Vh2.shape, case
    assert U.dtype == S.dtype == Vh.dtype == case.dtype
    assert all(bool(torch.isfinite(t).all()) for t in (U, S, Vh)), case
    if A.numel() == 0:
        return
    K, eps, c = case.K, case.eps, c_backward(case.M, case.N)
    nb = len(case.batch)
    assert bool((S >= 0).all()) and bool((S[..., :-1] >= S[..., 1:]).all()), (case, S)

    A64 = case.A64
    normA = torch.linalg.matrix_norm(A64)  # Frobenius, (*batch,)
    recon = (U[..., :K].double() * S.double().unsqueeze(-2)) @ Vh[..., :K, :].double()
    backward_error = torch.linalg.matrix_norm(recon - A64)
    assert bool((backward_error <= c * eps * normA).all()), (case, float((backward_error / (eps * normA)).max()))

    for Q in (U.double().mT @ U.double(), Vh.double() @ Vh.double().mT):
        eye = torch.eye(Q.shape[-1], dtype=torch.float64)
        orth = per_matrix_error(Q, eye, nb)
        assert bool((orth <= c_orth(case.M, case.N) * eps).all()), (case, float(orth.max() / eps))

    # Weyl: a backward error E moves each singular value by at most ‖E‖_2 ≤ ‖E‖_F, so two
    # backward-stable SVDs agree to the sum of their backward errors. Measured: S and
    # LAPACK's agree to 0.1 of 2·c_orth·eps·‖A‖_F (‖E‖_2 is usually far below the bounds
    # above), which is the bound used.
    s_lapack = torch.linalg.svdvals(A)
    err_s = per_matrix_error(S.unsqueeze(-1), s_lapack.unsqueeze(-1), nb)
    weyl = 2 * c_orth(case.M, case.N) * eps * normA
    assert bool((err_s <= weyl).all()), (case, float((err_s / (eps * normA)).max()))

    # The documented sign convention: each column of U has its first entry of largest
    # magnitude positive (extra columns of U under full_matrices likewise).
    idx = U.abs().argmax(-2, keepdim=True)
    assert bool((torch.gather(U, -2, idx) > 0).all()), case


# ----------------------------------------------------------------------------- (b) gradients
# Tolerances for gauge-invariant losses. Both sides compute the loss's gradient from
# backward-stable factors of the same matrix; a first-order perturbation bound makes the
# difference at most ~ p(M, N)·eps·kappa times the gradient's scale, with kappa = s_max/gap
# at the cut the loss uses plus Structure.kappa_in (1 for S.pow(2).sum(), whose gradient is
# 2A). We allow C·max(M, N)·eps·kappa relative to the larger of the gradient's max entry and
# the natural scale ‖G‖/(gap·s_max) of a projector's derivative, with
#   C_SAME = 8 against the reference formulas on our own factors (rounding in the derivative
#     code only; worst seen over the long profile on both paths: 0.4 of the tolerance);
#   C_GRAD = 64 against the reference on LAPACK's factors, and for the other comparisons: on
#     float64 inputs the oracle is the less accurate side — against a 40-digit mpmath
#     gradient of v_1 v_1ᵀ on 3x3 matrices, the fused kernels' gradient was within
#     3.2·max(M, N)·eps, the LAPACK-factor one up to 35·max(M, N)·eps (MKL's gesdd, see (a));
#     worst seen over the long profile: 0.22 of this tolerance.
C_GRAD = 64.0
C_SAME = 8.0


def _scale_of(loss_name, st_: Structure, case: Case):
    """Natural per-matrix scale of a loss's gradient (absolute units of A^-1 or 1)."""
    if loss_name == "sum_S2":
        if case.A.numel() == 0:
            return torch.zeros(case.batch, dtype=torch.float64)
        return 2 * torch.linalg.matrix_norm(case.A64, ord=2)
    if loss_name == "cluster_symmetric_S":
        return torch.full(case.batch, 2.0, dtype=torch.float64)
    gap = torch.where(torch.isinf(st_.gap), torch.full_like(st_.gap, GAP), st_.gap)
    return 1.0 / (gap * st_.smax)


def _check_close(got, want, scale, kappa, case, what, C=None):
    nb = len(case.batch)
    assert bool(torch.isfinite(got).all()), (case, what, "non-finite")
    if got.numel() == 0:
        return
    err = per_matrix_error(got, want, nb)
    ref = per_matrix_error(want, torch.zeros_like(want), nb)
    C = C_GRAD if C is None else C
    tol = C * max(case.M, case.N) * case.eps * kappa * torch.maximum(ref, scale)
    worst = float((err / tol).max())
    assert bool((err <= tol).all()), (case, what, f"error / tolerance = {worst:.3g}")


def _oracles(case: Case):
    """(what, input, svd, C) for the reference comparisons of (b).

    * the reference formulas on torch_svdjac's own factors: only the derivative code differs
      (C++ kernels vs plain torch; on the lapack path and for double backward, the same
      formulas in other orders), so C_SAME;
    * the reference formulas on LAPACK's factors of the same matrix in float64: another
      forward algorithm and another basis inside every cluster — a gauge-invariant loss
      must not see the difference. For float32 inputs this oracle is ~1e9 times more
      accurate than the tested value; for float64 it is the less accurate side (MKL's
      gesdd, see (a)), hence C_GRAD."""
    return (
        ("reference formulas on our factors", case.A, reference_on_our_factors, C_SAME),
        ("reference on LAPACK float64 factors", case.A64, reference_svd, C_GRAD),
    )


@fuzz_settings(1.0)
@given(case=cases())
def test_invariant_gradients_match_reference(case):
    st_ = Structure(case)
    losses = invariant_losses(case, st_)
    A = case.A.clone().requires_grad_()
    for name, (loss, kappa) in losses.items():
        (g,) = torch.autograd.grad(loss(*torch_svdjac.svd(A, full_matrices=case.full_matrices)).sum(), A)
        assert g.shape == A.shape and g.dtype == A.dtype
        scale = _scale_of(name, st_, case)
        for what, X, svd, C in _oracles(case):
            X = X.clone().requires_grad_()
            (g_ref,) = torch.autograd.grad(loss(*svd(X, case.full_matrices)).sum(), X)
            _check_close(g, g_ref, scale, kappa, case, f"{name} vs {what}", C)
        if name == "sum_S2":  # an exact, independent oracle: d‖A‖_F² / dA = 2A
            _check_close(g, 2 * case.A64, scale, kappa, case, "sum_S2 vs 2A")
        if name in ("sum_S2", "cluster_symmetric_S"):  # the same through svdvals
            (g_vals,) = torch.autograd.grad(loss(None, torch_svdjac.svdvals(A), None).sum(), A)
            _check_close(g_vals, g, scale, kappa, case, f"{name} via svdvals", C_SAME)


@fuzz_settings(1.0)
@given(case=cases(), forward_ad=st.booleans())
def test_invariant_jvps_match_reference(case, forward_ad):
    """torch.func.jvp (kernel jvp) or torch.autograd.forward_ad through torch_svdjac.svd equals
    the reference's jvp (both oracles of _oracles) and <reference gradient, dA>."""
    import torch.autograd.forward_ad as fwAD

    st_ = Structure(case)
    losses = invariant_losses(case, st_)
    dA = case.randn(*case.A.shape).to(case.dtype)
    for name, (loss, kappa) in losses.items():

        def f(A, svd=torch_svdjac.svd):
            return loss(*svd(A, full_matrices=case.full_matrices))

        if forward_ad:
            with fwAD.dual_level():
                out = f(fwAD.make_dual(case.A, dA))
                t = fwAD.unpack_dual(out).tangent
                t = torch.zeros_like(out) if t is None else t
        else:
            _, t = torch.func.jvp(f, (case.A,), (dA,))
        # a directional derivative: scale by the tangent's size
        scale = _scale_of(name, st_, case) * (dA.double().abs().flatten(len(case.batch)).sum(-1) if dA.numel() else 0.0)
        for what, X, svd, C in _oracles(case):
            dX = dA.to(X.dtype)
            _, t_ref = torch.func.jvp(lambda A: f(A, svd), (X,), (dX,))
            _check_close(t.unsqueeze(-1), t_ref.unsqueeze(-1), scale, kappa, case, f"{name}: jvp vs {what}", C)
            Xg = X.clone().requires_grad_()
            (g_ref,) = torch.autograd.grad(f(Xg, svd).sum(), Xg)
            t_adj = (g_ref.double() * dX.double()).sum((-2, -1))
            what = f"{name}: jvp vs <gradient, dA>, {what}"
            _check_close(t.unsqueeze(-1), t_adj.unsqueeze(-1), scale, kappa, case, what, C)


# ----------------------------------------------------------------------------- (c) independent oracles
def central_difference(fn, A64, dA64, h):
    """(fn(A + h dA) - fn(A - h dA)) / 2h in float64; h (*batch,) a step per matrix and fn
    a per-matrix loss (*batch,)."""
    hh = h[(...,) + (None,) * 2]
    return (fn(A64 + hh * dA64) - fn(A64 - hh * dA64)) / (2 * h)


@fuzz_settings(0.75)
@given(case=cases(max_batch=2))
def test_invariant_gradients_match_finite_differences(case):
    """Gauge-invariant losses, clusters and zeros included, against central differences of
    torch.linalg.svd in float64 (gauge-invariant, so no alignment is needed), along a random
    direction. Step h = 1e-4·gap·s_max / ‖dA‖: the truncation error is O((h/gap)²) relative."""
    st_ = Structure(case)
    losses = invariant_losses(case, st_)
    A = case.A.clone().requires_grad_()
    dA64 = case.randn(*case.A.shape)
    if case.A.numel() == 0:
        return
    gap = torch.where(torch.isinf(st_.gap), torch.full_like(st_.gap, GAP), st_.gap).clamp_max(GAP)
    dA64 = dA64 / torch.linalg.matrix_norm(dA64, ord=2).clamp_min(1e-300)[(...,) + (None,) * 2]
    h = 1e-4 * gap * torch.where(st_.smax > 1e-300, st_.smax, torch.ones_like(st_.smax))
    for name, (loss, kappa) in losses.items():
        (g,) = torch.autograd.grad(loss(*torch_svdjac.svd(A, full_matrices=case.full_matrices)).sum(), A)
        got = (g.double() * dA64).sum((-2, -1))
        fd = central_difference(lambda X: loss(*torch_svd(X, case.full_matrices)), case.A64, dA64, h)
        # float64 differences: truncation ~(h / (gap·s_max))² = 1e-8, rounding
        # ~eps64 / (1e-4·gap); the float32 gradient itself is good to ~max(M, N)·eps32·kappa.
        rel = 1e-6 + C_GRAD * max(case.M, case.N) * case.eps * kappa
        scale = _scale_of(name, st_, case) * 1.0  # ‖dA‖_2 = 1: directional derivative scale
        err = (got - fd).abs()
        tol = rel * torch.maximum(fd.abs(), scale)
        assert bool(torch.isfinite(got).all()), (case, name)
        assert bool((err <= tol).all()), (case, name, float((err / tol).max()))


def sign_invariant_loss(case: Case):
    """Depends on each singular pair separately (not rotation-invariant), but not on its
    sign: defined and smooth only where the singular values are distinct and nonzero.
    Its weights are numbers of case.dtype, so that it can be evaluated exactly on float64
    factors as well (type promotion)."""
    K = case.K
    Gu = case.randn(*case.batch, case.M, K).to(case.dtype)
    Gv = case.randn(*case.batch, K, case.N).to(case.dtype)
    H = case.randn(*case.batch, case.M, case.N).to(case.dtype)
    w = case.randn(*case.batch, K).to(case.dtype)
    ws = case.randn(*case.batch, K).to(case.dtype)

    def loss(U, S, Vh):
        U, Vh = U[..., :K], Vh[..., :K, :]
        return (
            (Gu * U * U).sum((-2, -1))
            + (Gv * Vh * Vh).sum((-2, -1))
            + (H * ((U * w.unsqueeze(-2)) @ Vh)).sum((-2, -1))
            + (ws * S).sum(-1)
        )

    return loss


def distinct_kappa(case: Case) -> torch.Tensor:
    """s_max / min(smallest gap, s_min) per matrix, from LAPACK's float64 singular values."""
    s = torch.linalg.svdvals(case.A64)
    if case.K == 0:
        return torch.ones(case.batch, dtype=torch.float64)
    gaps = torch.cat([s[..., :-1] - s[..., 1:], s[..., -1:]], dim=-1)
    return s[..., 0] / gaps.amin(-1).clamp_min(1e-300 * s[..., 0])


@fuzz_settings(1.0)
@given(case=cases(kinds=("separated", "distinct", "close_pair")))
def test_distinct_spectra_match_torch(case):
    """Distinct, nonzero singular values: gradients and JVPs of sign-invariant but
    rotation-dependent losses equal torch.linalg.svd's autograd in float64 on the same matrix,
    and central differences of torch.linalg.svd in float64 — "first derivatives are exact
    where the singular values are distinct" (README). ``separated`` spectra have every gap and
    s_min >= s_max/(2K); ``distinct`` and ``close_pair`` ones have gaps down to 1e-8·s_max,
    which catches a degeneracy tolerance that truncates too early (the tolerances scale
    with kappa², the conditioning of a singular vector's derivative)."""
    loss = sign_invariant_loss(case)
    full = case.full_matrices
    A = case.A.clone().requires_grad_()
    A64 = case.A64.clone().requires_grad_()
    (g,) = torch.autograd.grad(loss(*torch_svdjac.svd(A, full_matrices=full)).sum(), A)
    (g_torch,) = torch.autograd.grad(loss(*torch_svd(A64, full)).sum(), A64)
    # the derivative of a singular vector is ~ kappa / s_max
    kappa = distinct_kappa(case)
    smax = torch.linalg.matrix_norm(case.A64, ord=2) if case.A.numel() else torch.ones(case.batch, dtype=torch.float64)
    # the S term has an O(1) derivative, the singular-vector terms O(kappa / s_max)
    scale = 1.0 + kappa / smax.clamp_min(1e-300)
    _check_close(g, g_torch, scale, kappa, case, "gradient vs torch")
    if case.A.numel() == 0:
        return
    dA64 = case.randn(*case.A.shape)
    dA64 = dA64 / torch.linalg.matrix_norm(dA64, ord=2)[(...,) + (None,) * 2]  # ‖dA‖_2 = 1
    dA = dA64.to(case.dtype)
    _, t = torch.func.jvp(lambda X: loss(*torch_svdjac.svd(X, full_matrices=full)), (case.A,), (dA,))
    t_torch = (g_torch * dA.double()).sum((-2, -1))
    _check_close(t.unsqueeze(-1), t_torch.unsqueeze(-1), scale, kappa, case, "jvp vs torch")
    # h = 1e-4·s_max/kappa: truncation ~ (h·kappa/s_max)² = 1e-8 relative to the scale
    # kappa/s_max. Rounding: the loss is only determined to ~eps64·kappa·‖weights‖ (its
    # singular vectors are), i.e. ~1e4·eps64·kappa·‖weights‖ relative to that scale, so
    # central differences resolve the derivative only where kappa <= 1e4; beyond, torch's
    # autograd above is the oracle.
    h = 1e-4 * smax / kappa
    fd = central_difference(lambda X: loss(*torch_svd(X, full)), case.A64, dA.double(), h)
    tol = 1e-6 * torch.maximum(fd.abs(), scale)
    resolved = kappa <= 1e4
    for what, got in (("torch's jvp", t_torch), ("jvp", t.double())):
        if what == "jvp" and case.dtype != torch.float64:
            continue
        err = (got - fd).abs()
        assert bool(((err <= tol) | ~resolved).all()), (case, f"{what} vs central differences", float((err / tol).max()))


@fuzz_settings(1.0)
@given(case=cases(max_dim=5, max_batch=2))
def test_svd_jacobian_matches_jvp(case):
    """svd_jacobian (DESIGN.md D7) contracted with dA equals torch.func.jvp through svd (D4):
    two formulations of the same truncated derivative, any spectrum, same factors."""
    J = torch_svdjac.svd_jacobian(case.A)
    U, S, Vh = torch_svdjac.svd(case.A)
    for a, b in zip((J.U, J.S, J.Vh), (U, S, Vh)):
        assert torch.equal(a, b), case
    dA = case.randn(*case.A.shape).to(case.dtype)
    _, (dU, dS, dVh) = torch.func.jvp(lambda X: tuple(torch_svdjac.svd(X)), (case.A,), (dA,))
    nb = len(case.batch)
    contract = "...akij,...ij->...ak"
    for name, jac, tan in (
        ("dU", J.dU, dU),
        ("dS", J.dS.unsqueeze(-4), dS.unsqueeze(-2)),
        ("dVh", J.dVh, dVh),
    ):
        want = torch.einsum(contract, jac.double(), dA.double())
        if want.numel() == 0:
            continue
        err = per_matrix_error(tan, want, nb)
        # the same terms summed in different orders, some as large as 1/(truncation
        # tolerance): compare relative to the largest Jacobian entry times ‖dA‖_1
        big = per_matrix_error(jac, torch.zeros_like(jac), nb) * dA.double().abs().flatten(nb).sum(-1)
        tol = 8 * max(case.M, case.N) * case.eps * big
        assert bool((err <= tol).all()), (case, name, float((err / tol.clamp_min(1e-300)).max()))
