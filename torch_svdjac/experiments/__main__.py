"""``python -m torch_svdjac.experiments [epipoles|all] [--quick] [--trials N] [--out DIR] [--seed S]``

Reproduces the paper's experiments and writes CSV files, PNG figures and ``report.md`` to
``--out``. ``--quick`` runs reduced settings in well under five minutes on two cores; the
default uses the paper's (σ = 0.1 … 2.0 in steps of 0.1, 1000 trials). Implemented so far:
``epipoles`` (§3.2, Figs. 3–4).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import epipoles

EXPERIMENTS = {"epipoles": epipoles}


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

    if args.sigmas:
        sigmas = [float(x) for x in args.sigmas.split(",")]
    elif args.quick:
        sigmas = [0.1, 0.5, 1.0, 1.5, 2.0]
    else:
        sigmas = [round(0.1 * i, 1) for i in range(1, 21)]
    trials = args.trials or (200 if args.quick else 1000)
    names = list(EXPERIMENTS) if args.experiment == "all" else [args.experiment]
    progress = _progress(not args.no_progress)

    start = time.perf_counter()
    sections = []
    for name in names:
        result = EXPERIMENTS[name].run(sigmas, trials, args.seed, args.out, progress)
        sections.append(EXPERIMENTS[name].report(result))
    mode = "quick" if args.quick else "full"
    header = [
        "# torch_svdjac — paper reproductions",
        "",
        f"Mode: {mode}; command: `python -m torch_svdjac.experiments {' '.join(argv if argv is not None else sys.argv[1:])}`; "
        f"{time.perf_counter() - start:.0f} s.",
        "",
    ]
    (args.out / "report.md").write_text("\n".join(header + sections))
    print(f"wrote {args.out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
