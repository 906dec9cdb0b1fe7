"""``python -m torch_svdjac.experiments [epipoles|motion|selfcalib|realpair|all] [--quick] [--trials N] [--sigmas S,...] [--out DIR] [--seed S] [--no-progress]``

Reproduces the paper's experiments and writes CSV files, PNG figures and ``report.md`` to
``--out``. ``--quick`` runs reduced settings in under a minute on two cores; the default uses the
paper's where it gives them: ``epipoles`` (§3.2, Figs. 3–4) at σ = 0.1 … 2.0 px in steps of 0.1
with 1000 trials, ``motion`` (§3.3, which has no experiment of its own) at the same settings, ``selfcalib`` (§3.1, Figs. 1–2) at σ = 0 … 4 px in steps of 0.1 with 100
trials; ``realpair`` runs on scikit-image's stereo_motorcycle pair (σ estimated from the
matches, ``--trials`` bootstrap resamples). ``--trials`` overrides every experiment's
settings, ``--sigmas`` those of the synthetic ones (realpair estimates its noise).
"""
from __future__ import annotations

import argparse
import importlib.util
import shlex
import sys
import tempfile
import time
from pathlib import Path

from . import epipoles, motion, realpair, selfcalib
from ._io import SettingsError

EXPERIMENTS = {"epipoles": epipoles, "motion": motion, "selfcalib": selfcalib, "realpair": realpair}
# --sigmas: beyond 100 px (a sixth of the 640-pixel image width) the correspondences carry no
# geometry; below 1e-6 px the noise nears float64 rounding of the pixels, and far below the
# covariances (σ² times a small matrix) underflow to zero. σ = 0 is selfcalib's noise-free check;
# epipoles and motion compare covariances, which are zero there (realpair ignores --sigmas).
SIGMA_RANGE = (1e-6, 100.0)
# --trials: the Monte-Carlo statistics need some; 10^5 trials of epipoles already hold ~1.5 GB of
# Jacobians (the paper uses 1000).
MIN_TRIALS, MAX_TRIALS = 10, 100_000
NEED_NOISE = ("epipoles", "motion")
# The optional packages (the "experiments" extra) each run imports, by import name: the figures'
# matplotlib for every experiment, tqdm for the progress bars, and realpair's image pair and
# matcher; with their PyPI names for the message.
NEEDS = {"realpair": ("cv2", "skimage")}
PYPI_NAMES = {"cv2": "opencv-python-headless", "skimage": "scikit-image"}


def _missing_packages(names, progress: bool):
    """The packages the chosen experiments import that are not installed (found without importing)."""
    modules = ["matplotlib", *(["tqdm"] if progress else []), *(m for name in names for m in NEEDS.get(name, ()))]
    return [PYPI_NAMES.get(m, m) for m in dict.fromkeys(modules) if importlib.util.find_spec(m) is None]


def _sigmas(text: str):
    """``--sigmas``: comma-separated numbers, each 0 or in SIGMA_RANGE (an argparse error otherwise)."""
    try:
        sigmas = [float(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be comma-separated numbers, got {text!r}") from None
    lo, hi = SIGMA_RANGE
    for s in sigmas:
        if not (s == 0 or lo <= s <= hi):
            raise argparse.ArgumentTypeError(f"each noise level must be 0 or between {lo:g} and {hi:g} pixels, got {s!r}")
    return [s + 0.0 for s in sigmas]  # -0 is 0 (the noise streams are seeded by the level's repr)


def _out_dir(text: str) -> Path:
    """``--out``: a folder, or a path that can become one (no existing file on the way)."""
    path = Path(text)
    existing = next((p for p in (path, *path.parents) if p.exists()), None)
    if existing is not None and not existing.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} cannot be an output folder: {str(existing)!r} is an existing file")
    return path


def _progress(enabled: bool):
    if not enabled:
        return lambda items, desc="": items
    from tqdm.auto import tqdm

    return lambda items, desc="": tqdm(items, desc=desc)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="svdjac-experiments",
        description="Reproduce the paper's experiments: CSV files, PNG figures and report.md in --out.")
    parser.add_argument("experiment", nargs="?", default="all", choices=[*EXPERIMENTS, "all"])
    parser.add_argument("--quick", action="store_true", help="reduced settings (under a minute)")
    parser.add_argument("--trials", type=int, help="Monte-Carlo trials per noise level")
    lo, hi = SIGMA_RANGE
    parser.add_argument(
        "--sigmas", type=_sigmas,
        help=f"comma-separated noise levels in pixels (overrides the mode's), each between {lo:g} and {hi:g} "
             f"(beyond {hi:g} px, a sixth of the 640-pixel image width, the correspondences carry no geometry; "
             f"below {lo:g} px the noise nears float64 rounding, and far below the covariances underflow), "
             "or 0 (noise-free: selfcalib only; realpair ignores --sigmas)")
    parser.add_argument("--out", type=_out_dir, default="svdjac-out", help="output folder (not an existing file)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    if args.trials is not None and not MIN_TRIALS <= args.trials <= MAX_TRIALS:
        parser.error(f"--trials must be between {MIN_TRIALS} and {MAX_TRIALS}, got {args.trials}")
    if not 0 <= args.seed < 2**31:  # realpair seeds OpenCV's RNG, a C int
        parser.error(f"--seed must be between 0 and 2**31 - 1, got {args.seed}")
    sigmas = args.sigmas
    names = list(EXPERIMENTS) if args.experiment == "all" else [args.experiment]
    if sigmas is not None and 0 in sigmas:
        noisy = [name for name in names if name in NEED_NOISE]
        if noisy:
            parser.error(f"argument --sigmas: 0 is no noise level for {' and '.join(noisy)}: the covariances compared are zero there")
    missing = _missing_packages(names, not args.no_progress)
    if missing:  # found at the end of a run (minutes in), with a traceback and no report
        parser.error(f"{args.experiment} needs the package{'s' if len(missing) > 1 else ''} "
                     f"{', '.join(missing)}, not installed: pip install -e '.[experiments]' (or pip install {' '.join(missing)})")
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        parser.error(f"argument --out: cannot create {str(args.out)!r}: {e.strerror or e}")
    try:  # before the experiments run, not at their first file (minutes later, with a traceback)
        with tempfile.TemporaryFile(dir=args.out):
            pass
    except OSError as e:
        parser.error(f"argument --out: cannot write to {str(args.out)!r}: {e.strerror or e}")
    # a run that stops part-way (a SettingsError) must not leave an earlier run's report beside new CSVs
    if (args.out / "report.md").is_file():
        (args.out / "report.md").unlink()
    progress = _progress(not args.no_progress)
    start = time.perf_counter()
    sections, timings = [], []
    for name in names:
        module = EXPERIMENTS[name]
        settings = module.QUICK if args.quick else module.FULL
        t0 = time.perf_counter()
        try:
            result = module.run(sigmas if sigmas is not None else settings["sigmas"], args.trials or settings["trials"],
                                args.seed, args.out, progress)
        except SettingsError as e:
            parser.error(str(e))
        timings.append(f"{name} {time.perf_counter() - t0:.0f} s")
        sections.append(module.report(result))
    mode = "quick" if args.quick else "full"
    command = shlex.join(argv if argv is not None else sys.argv[1:])  # quoted: it can be pasted into a shell
    header = [
        "# torch_svdjac — paper reproductions",
        "",
        f"Mode: {mode}; command: `python -m torch_svdjac.experiments {command}`; "
        f"{time.perf_counter() - start:.0f} s ({', '.join(timings)}).",
        "",
    ]
    (args.out / "report.md").write_text("\n".join(header + sections))
    print(f"wrote {args.out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
