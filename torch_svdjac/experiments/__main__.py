"""``python -m torch_svdjac.experiments [epipoles|motion|selfcalib|realpair|all] [--quick] [--trials N] [--out DIR] [--seed S]``

Reproduces the paper's experiments and writes CSV files, PNG figures and ``report.md`` to
``--out``. ``--quick`` runs reduced settings in a few minutes on two cores; the default uses the
paper's: ``epipoles`` (§3.2, Figs. 3–4) and ``motion`` (§3.3) at σ = 0.1 … 2.0 px in steps of
0.1 with 1000 trials, ``selfcalib`` (§3.1, Figs. 1–2) at σ = 0 … 4 px in steps of 0.1 with 100
trials; ``realpair`` runs on scikit-image's stereo_motorcycle pair (σ estimated from the
matches, ``--trials`` bootstrap resamples). ``--sigmas`` and ``--trials`` override every
experiment's settings.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import epipoles, motion, realpair, selfcalib

EXPERIMENTS = {"epipoles": epipoles, "motion": motion, "selfcalib": selfcalib, "realpair": realpair}


def _progress(enabled: bool):
    if not enabled:
        return lambda items, desc="": items
    from tqdm.auto import tqdm

    return lambda items, desc="": tqdm(items, desc=desc)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="svdjac-experiments", description=__doc__.splitlines()[0])
    parser.add_argument("experiment", nargs="?", default="all", choices=[*EXPERIMENTS, "all"])
    parser.add_argument("--quick", action="store_true", help="reduced settings (minutes)")
    parser.add_argument("--trials", type=int, help="Monte-Carlo trials per noise level")
    parser.add_argument("--sigmas", help="comma-separated noise levels in pixels (overrides the mode's)")
    parser.add_argument("--out", type=Path, default=Path("svdjac-out"), help="output folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.trials is not None and args.trials < 10:
        parser.error("--trials must be at least 10")
    sigmas = None
    if args.sigmas:
        try:
            sigmas = [float(x) for x in args.sigmas.split(",")]
        except ValueError:
            parser.error(f"--sigmas must be comma-separated numbers, got {args.sigmas!r}")
        if any(not s >= 0 for s in sigmas):
            parser.error("--sigmas must be non-negative")

    names = list(EXPERIMENTS) if args.experiment == "all" else [args.experiment]
    progress = _progress(not args.no_progress)
    start = time.perf_counter()
    sections, timings = [], []
    for name in names:
        module = EXPERIMENTS[name]
        settings = module.QUICK if args.quick else module.FULL
        t0 = time.perf_counter()
        result = module.run(sigmas or settings["sigmas"], args.trials or settings["trials"], args.seed, args.out, progress)
        timings.append(f"{name} {time.perf_counter() - t0:.0f} s")
        sections.append(module.report(result))
    mode = "quick" if args.quick else "full"
    command = " ".join(argv if argv is not None else sys.argv[1:])
    header = [
        "# torch_svdjac — paper reproductions",
        "",
        f"Mode: {mode}; command: `python -m torch_svdjac.experiments {command}`; "
        f"{time.perf_counter() - start:.0f} s ({', '.join(timings)}).",
        "",
    ]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.md").write_text("\n".join(header + sections))
    print(f"wrote {args.out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
