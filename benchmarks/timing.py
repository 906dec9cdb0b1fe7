"""Shared timing helpers of the benchmark scripts."""
import statistics
import time


def timeit(fn, budget=1.0, min_reps=3, max_reps=50):
    """Median wall time of fn() after one warm-up call (which also first-touches the allocator):
    at least min_reps runs, more until `budget` seconds or max_reps runs."""
    return statistics.median(_runs(fn, budget, min_reps, max_reps, warmup=0.0))


def _runs(fn, budget, min_reps, max_reps, warmup):
    start = time.perf_counter()
    fn()
    while time.perf_counter() - start < warmup:
        fn()
    times = []
    start = time.perf_counter()
    while len(times) < min_reps or (time.perf_counter() - start < budget and len(times) < max_reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def compare(fns, rounds=3, budget=1.0, min_reps=3, max_reps=60, warmup=0.05):
    """Median wall times of several functions: :func:`compare_runs`, each list's median."""
    return {name: statistics.median(ts) for name, ts in compare_runs(fns, rounds, budget, min_reps, max_reps, warmup).items()}


def compare_runs(fns, rounds=3, budget=1.0, min_reps=3, max_reps=60, warmup=0.05):
    """Wall times (lists) of several functions, measured in `rounds` rounds: each round warms
    each function up (one call, then until `warmup` seconds) and times a block of its runs
    (budget / rounds seconds, at least min_reps runs). On a shared machine, load that comes
    and goes then falls on all functions alike instead of on whichever ran at that moment.
    Blocks rather than single calls interleaved: calls of one function in a row see the
    allocator in its steady state, as a loop calling it would."""
    times = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            times[name] += _runs(fn, budget / rounds, min_reps, max(min_reps, max_reps // rounds), warmup)
    return times
