"""Shared timing helper of the benchmark scripts."""
import statistics
import time


def timeit(fn, budget=1.0, min_reps=3, max_reps=50):
    """Median wall time of fn() after one warm-up call (which also first-touches the allocator):
    at least min_reps runs, more until `budget` seconds or max_reps runs."""
    fn()
    times = []
    start = time.perf_counter()
    while len(times) < min_reps or (time.perf_counter() - start < budget and len(times) < max_reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)
