"""Batched SVD: torch_svdjac.svd vs torch.linalg.svd — forward, forward+backward, forward+jvp.

    python benchmarks/bench_svd.py                 # the README table (a few minutes)
    python benchmarks/bench_svd.py --quick         # B = 10^3 and 10^4 only
    python benchmarks/bench_svd.py --full          # adds B = 10^6 for the small sizes

Both run in the same process on the same inputs, alternating in three rounds
(timing.compare); times are medians, printed as ns per
matrix, and "x" is torch / torch_svdjac (> 1: torch_svdjac is faster); "single" rows time
one unbatched matrix per call. forward+backward pulls random cotangents of (U, S, Vh) back
with torch.autograd.grad (inputs have distinct singular values, where torch's backward is
defined); forward+jvp uses torch.func.jvp.
"""
import argparse

import torch
from timing import compare

import torch_svdjac


def cases(svd, A, dA, cotangents):
    def fwd():
        svd(A)

    def fwd_bwd():
        x = A.detach().requires_grad_()
        torch.autograd.grad(tuple(svd(x)), x, cotangents)

    def fwd_jvp():
        torch.func.jvp(lambda x: tuple(svd(x)), (A,), (dA,))

    return {"forward": fwd, "fwd+bwd": fwd_bwd, "fwd+jvp": fwd_jvp}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--full", action="store_true")
    parser.add_argument("--dtypes", default="float64,float32")
    args = parser.parse_args()

    small_batches = [10**3, 10**4] if args.quick else [10**3, 10**5]
    if args.full:
        small_batches.append(10**6)
    configs = [(n, b) for n in (2, 3, 4, 8) for b in small_batches]
    configs += [(64, 10 if args.quick else 100), (256, 2 if args.quick else 10)]
    # One unbatched matrix (B = None): per-call overhead, where Python dominates small N.
    configs += [(3, None), (32, None)]
    torch_svd = lambda A: torch.linalg.svd(A, full_matrices=False)  # noqa: E731
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads; ns per matrix (torch / torch_svdjac = x)")
    print(f"{'dtype':>8} {'N':>4} {'B':>8} | " + " | ".join(f"{m:>28}" for m in ("forward", "fwd+bwd", "fwd+jvp")))
    for dtype in [getattr(torch, d) for d in args.dtypes.split(",")]:
        for n, b in configs:
            gen = torch.Generator().manual_seed(0)
            shape = (n, n) if b is None else (b, n, n)
            A = torch.randn(shape, generator=gen, dtype=torch.float64).to(dtype)
            dA = torch.randn(shape, generator=gen, dtype=torch.float64).to(dtype)
            cot = tuple(torch.randn(t.shape, generator=gen, dtype=torch.float64).to(dtype) for t in torch_svd(A))
            ours, theirs = cases(torch_svdjac.svd, A, dA, cot), cases(torch_svd, A, dA, cot)
            cells = []
            reps = 30 if b else 2000  # a single small call takes microseconds
            for mode in ours:  # the two alternate in rounds (timing.compare), so that changing load hits both
                t = compare({"ours": ours[mode], "torch": theirs[mode]}, budget=0.5, max_reps=reps)
                t_ours, t_theirs = t["ours"], t["torch"]
                cells.append(f"{t_theirs / (b or 1) * 1e9:9.0f} / {t_ours / (b or 1) * 1e9:8.0f} = {t_theirs / t_ours:5.1f}x")
            print(f"{str(dtype).split('.')[-1]:>8} {n:>4} {b or 'single':>8} | " + " | ".join(cells), flush=True)


if __name__ == "__main__":
    main()
