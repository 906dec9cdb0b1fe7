"""Full SVD Jacobian: torch_svdjac.svd_jacobian vs torch.func over torch.linalg.svd, aligned
finite differences, and the cost of merely writing the output — measured in one run.

    python benchmarks/bench_jacobian.py            # the README table
    python benchmarks/bench_jacobian.py --quick    # small sizes only
    python benchmarks/bench_jacobian.py --no-memory
    python benchmarks/bench_jacobian.py --default-malloc   # glibc's own settings (see below)

Times are medians, each method timed in three rounds alternating with the others
(timing.compare); "x" columns are (their time) / (svd_jacobian time), so > 1 means
svd_jacobian is faster; "floor" is svd_jacobian / fill (1 = as fast as writing the answer).
"jacfwd_c" is the same jacfwd under torch.compile (compiled before the timing; the compile
time is printed after the table; --no-compile skips it). A row marked "*" was timed on a
loaded machine: the median of svd_jacobian or of fill exceeded 1.5 times its minimum there.
Peak memory is the growth of the peak RSS of a fresh process running its first call (Linux):
for jacfwd at small N mostly its one-time setup. Each shape runs in its own process with
glibc's mmap/trim thresholds raised (see main()), so that repeated calls reuse memory instead
of page-faulting fresh pages; --default-malloc keeps glibc's defaults, under which a large
output is a fresh mmap on every call (64x64: ~66,000 page faults per call).
"""
import argparse
import json
import os
import subprocess
import sys
import warnings

import statistics
import time

import torch
from timing import compare_runs

import torch_svdjac
from torch_svdjac.jacobian import jacobian_nbytes


# torch's forward-mode AD (jacfwd) scripts its own decompositions on first use, and
# torch.jit.script warns that it is deprecated: torch's business, not this table's.
warnings.filterwarnings("ignore", message=r"`torch\.jit\.script` is deprecated", category=FutureWarning)
warnings.filterwarnings("ignore", message=r"`torch\._prims_common\.check` is deprecated", category=FutureWarning)  # inductor's


def svd_tuple(A):
    return tuple(torch.linalg.svd(A, full_matrices=False))


def methods(A, compiled=False):
    """The timed calls; with ``compiled``, also torch.compile of the jacfwd baseline (compiled
    here, by one call: the seconds it took are returned as the second value)."""
    batched = A.dim() == 3
    jf = torch.func.jacfwd(svd_tuple)
    jr = torch.func.jacrev(svd_tuple)
    n = jacobian_nbytes(A.shape, A.dtype) // A.element_size()
    fns = {
        "svd_jacobian": lambda: torch_svdjac.svd_jacobian(A),
        "jacfwd": (lambda: torch.func.vmap(jf)(A)) if batched else (lambda: jf(A)),
        "jacrev": (lambda: torch.func.vmap(jr)(A)) if batched else (lambda: jr(A)),
        "finite_diff": lambda: torch_svdjac.finite_difference_jacobian(A),
        "fill": lambda: torch.empty(n, dtype=A.dtype).fill_(1.0),
    }
    if not compiled:
        return fns, None
    jfc = torch.compile(torch.func.vmap(jf) if batched else jf)
    start = time.perf_counter()
    jfc(A)
    fns["jacfwd_c"] = lambda: jfc(A)
    return fns, time.perf_counter() - start


def make(shape, seed=0):
    return torch.randn(shape, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def peak_memory(shape, method):
    """Peak-RSS growth (bytes) of one call in a fresh process (Linux: the peak is reset
    through /proc/self/clear_refs just before the call)."""
    code = (
        "import sys, json\n"
        f"sys.path.insert(0, {os.path.dirname(os.path.abspath(__file__))!r})\n"
        "from bench_jacobian import methods, make\n"
        f"fn = methods(make({tuple(shape)!r}))[0][{method!r}]\n"
        "def status(key):\n"
        "    return next(int(l.split()[1]) for l in open('/proc/self/status') if l.startswith(key))\n"
        "open('/proc/self/clear_refs', 'w').write('5')\n"
        "before = status('VmRSS:')\n"
        "fn()\n"
        "print(json.dumps((status('VmHWM:') - before) * 1024))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def fmt_time(t):
    return f"{t * 1e3:9.2f} ms" if t >= 1e-3 else f"{t * 1e6:9.1f} us"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="only N <= 16 and a batch of 10^3")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory column")
    parser.add_argument("--skip-fd-above", type=int, default=64, help="skip finite differences above this N")
    parser.add_argument("--shapes", help="comma-separated shapes such as 32x32,100x3x3 (overrides the defaults)")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile'd jacfwd column")
    parser.add_argument("--default-malloc", action="store_true", help="keep glibc's mmap/trim thresholds")
    parser.add_argument("--row", action="store_true", help=argparse.SUPPRESS)  # one shape, no header
    args = parser.parse_args()

    if args.quick:
        shapes = [(3, 3), (8, 8), (16, 16), (12, 6), (6, 12), (1000, 3, 3)]
    else:
        shapes = [(3, 3), (8, 8), (16, 16), (32, 32), (64, 64), (48, 24), (24, 48), (10000, 3, 3)]
    if args.shapes:
        shapes = [tuple(int(d) for d in item.split("x")) for item in args.shapes.split(",")]
    if not args.row:
        malloc = "glibc's defaults" if args.default_malloc else "glibc keeps freed memory"
        print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float64; each shape in a fresh process ({malloc})")
        header = (
            f"{'shape':>14} {'output':>9} {'svd_jacobian':>13} {'jacfwd':>13} {'x':>6} "
            + ("" if args.no_compile else f"{'jacfwd_c':>13} {'x':>6} ")
            + f"{'jacrev':>13} {'x':>6} {'finite_diff':>13} {'x':>6} {'fill':>13} {'floor':>6}"
        )
        if not args.no_memory:
            header += f" {'peak MB, 1st call (ours/jacfwd)':>32}"
        print(header, flush=True)
        # A fresh process per shape, with glibc told to keep freed memory: otherwise whether a
        # large freed output is handed back to the OS (and page-faulted in again, ~4 ms per
        # 17 MB here) depends on the allocator's history, and timings of every method become
        # bimodal. The same setting applies to all methods, the fill baseline included.
        env = dict(os.environ) if args.default_malloc else dict(
            os.environ, MALLOC_MMAP_THRESHOLD_="4294967296", MALLOC_TRIM_THRESHOLD_="4294967296")
        compile_times, loaded = [], False
        for shape in shapes:
            cmd = ([sys.executable, __file__, "--row", "--shapes", "x".join(map(str, shape)), "--skip-fd-above", str(args.skip_fd_above)]
                   + (["--no-memory"] if args.no_memory else []) + (["--no-compile"] if args.no_compile else []))
            out = subprocess.run(cmd, check=True, env=env, stdout=subprocess.PIPE, text=True).stdout.splitlines()
            print(out[0], flush=True)
            loaded = loaded or out[0].endswith(" *")
            compile_times += out[1:]
        if loaded:
            print("* loaded machine: the median of svd_jacobian or fill exceeded 1.5x its minimum in that row")
        if compile_times:
            print("torch.compile of jacfwd took (s, once per shape): " + ", ".join(compile_times))
        return
    for shape in shapes:
        A = make(shape)
        ms, compile_time = methods(A, compiled=not args.no_compile)
        N = max(shape[-2:])
        if N > args.skip_fd_above:
            del ms["finite_diff"]
        runs = compare_runs(ms)
        t = {"finite_diff": float("nan"), **{name: statistics.median(ts) for name, ts in runs.items()}}
        loaded = any(statistics.median(runs[m]) > 1.5 * min(runs[m]) for m in ("svd_jacobian", "fill"))
        ours = t["svd_jacobian"]
        row = (
            f"{'x'.join(map(str, shape)):>14} {jacobian_nbytes(shape, A.dtype) / 1e6:7.1f}MB {fmt_time(ours):>13} "
            f"{fmt_time(t['jacfwd']):>13} {t['jacfwd'] / ours:6.1f} "
            + ("" if args.no_compile else f"{fmt_time(t['jacfwd_c']):>13} {t['jacfwd_c'] / ours:6.1f} ")
            + f"{fmt_time(t['jacrev']):>13} {t['jacrev'] / ours:6.1f} "
            f"{fmt_time(t['finite_diff']):>13} {t['finite_diff'] / ours:6.1f} {fmt_time(t['fill']):>13} {ours / t['fill']:6.2f}"
        )
        if not args.no_memory:
            row += f" {peak_memory(shape, 'svd_jacobian') / 1e6:20.1f} / {peak_memory(shape, 'jacfwd') / 1e6:9.1f}"
        print(row + (" *" if loaded else ""), flush=True)
        if compile_time is not None:
            print(f"{'x'.join(map(str, shape))} {compile_time:.1f}", flush=True)


if __name__ == "__main__":
    main()
