"""The experiments CLI in a tiny mode: files written, numbers in range."""
import csv
import os

import pytest

from torch_svdjac.experiments import __main__ as cli
from torch_svdjac.experiments.__main__ import main


def test_epipoles_tiny(tmp_path):
    assert main(["epipoles", "--sigmas", "0.25,1.0", "--trials", "150", "--out", str(tmp_path), "--no-progress"]) == 0
    for name in ("report.md", "epipoles.csv", "epipoles_coverage.png", "epipoles_ellipses.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    rows = list(csv.DictReader(open(tmp_path / "epipoles.csv")))
    assert [float(r["sigma"]) for r in rows] == [0.25, 1.0]
    for r in rows:
        for key in ("e1_statistical", "e2_statistical", "e1_analytical", "e2_analytical"):
            assert 0.6 <= float(r[key]) <= 0.9, (key, r[key])  # 0.75 ideally; 150 trials
        for key in ("e1_trace_ratio", "e2_trace_ratio"):
            assert 0.6 <= float(r[key]) <= 1.5, (key, r[key])
        # one noisy F: scatters with the draw (seeds 0-3: 0.71-0.83 and 0.91-1.28); a covariance
        # twice too large would give 0.94 and 2
        for key in ("e1_analytical_noisy", "e2_analytical_noisy"):
            assert 0.6 <= float(r[key]) <= 0.92, (key, r[key])
        for key in ("e1_trace_ratio_noisy", "e2_trace_ratio_noisy"):
            assert 0.6 <= float(r[key]) <= 1.6, (key, r[key])
        # every trial at its own F: the truth inside its own ellipse (binomial std 0.035 at 150
        # trials; a covariance half or twice the right size gives 0.50 or 0.94), the trace ratio's median
        for key in ("e1_own_ellipse_coverage", "e2_own_ellipse_coverage"):
            assert 0.62 <= float(r[key]) <= 0.88, (key, r[key])
        for key in ("e1_trace_ratio_draws_median", "e2_trace_ratio_draws_median"):
            assert 0.7 <= float(r[key]) <= 1.4, (key, r[key])
    report = (tmp_path / "report.md").read_text()
    assert "e1 own ellipse" in report
    assert "| 0.25 |" in report and "| 1 |" in report and "epipoles_coverage.png" in report  # (0.25 was "0.2")


def test_motion_tiny(tmp_path):
    assert main(["motion", "--sigmas", "0.5,1.0", "--trials", "150", "--out", str(tmp_path), "--no-progress"]) == 0
    for name in ("report.md", "motion.csv", "motion_coverage.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    rows = list(csv.DictReader(open(tmp_path / "motion.csv")))
    assert [float(r["sigma"]) for r in rows] == [0.5, 1.0]
    for r in rows:
        for key in ("R_statistical", "t_statistical", "R_analytical", "t_analytical"):
            assert 0.6 <= float(r[key]) <= 0.9, (key, r[key])
        for key in ("R_trace_ratio", "t_trace_ratio"):
            assert 0.6 <= float(r[key]) <= 1.5, (key, r[key])
        assert 0.0 < float(r["R_rms_deg"]) < 5.0 and 0.0 < float(r["t_rms_deg"]) < 5.0
        assert 0 <= int(r["R_left_out"]) <= 3 and 0 <= int(r["t_left_out"]) <= 3  # of 150: gross errors are rare at 1 px
    report = (tmp_path / "report.md").read_text()
    assert "Rigid-motion uncertainty" in report and "centred at the Monte-Carlo mean" in report
    assert "Few trials kept" not in report


def test_motion_leaves_out_r_and_t_apart_and_says_when_few_are_kept(tmp_path):
    """A trial whose t was flipped (a cheirality tie) but whose R is right was left out of R's
    statistics too; and a noise level where most trials are gross errors gave its coverages
    without a word. At 20 px (40 trials) a quarter of the rotations and half the translations
    are gross errors, each left out of its own statistic only."""
    assert main(["motion", "--sigmas", "20", "--trials", "40", "--out", str(tmp_path), "--no-progress"]) == 0
    (r,) = list(csv.DictReader(open(tmp_path / "motion.csv")))
    assert 0 < int(r["R_left_out"]) < int(r["t_left_out"]) < 40 - 4
    assert "**Few trials kept**" in (tmp_path / "report.md").read_text()


@pytest.mark.parametrize("name, sigma, column", [("epipoles", "1.0", "e1_analytical_noisy"), ("motion", "1.0", "t_analytical"),
                                                 ("selfcalib", "1.0", "fx_weighted_mean")])
def test_a_noise_level_does_not_depend_on_the_others(tmp_path, name, sigma, column):
    """One random stream per run made a level's draws depend on the levels before it: rerunning
    one row with --sigmas did not reproduce it."""
    trials = "10" if name == "selfcalib" else "40"
    rows = {}
    for sigmas in (f"0.5,{sigma}", sigma):
        out = tmp_path / sigmas
        assert main([name, "--sigmas", sigmas, "--trials", trials, "--out", str(out), "--no-progress"]) == 0
        rows[sigmas] = {r["sigma"]: r for r in csv.DictReader(open(out / f"{name}.csv"))}
    assert rows[sigma][sigma] == rows[f"0.5,{sigma}"][sigma]
    assert rows[f"0.5,{sigma}"]["0.5"][column] != rows[sigma][sigma][column]


def test_selfcalib_tiny(tmp_path):
    assert main(["selfcalib", "--sigmas", "0,1.0", "--trials", "10", "--out", str(tmp_path), "--no-progress"]) == 0
    for name in ("report.md", "selfcalib.csv", "selfcalib_focal.png", "selfcalib_principal.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    rows = {float(r["sigma"]): r for r in csv.DictReader(open(tmp_path / "selfcalib.csv"))}
    assert sorted(rows) == [0.0, 1.0]
    for mode in ("weighted", "unweighted"):
        for p in ("fx", "fy", "cx", "cy"):
            assert float(rows[0.0][f"{p}_{mode}_mean"]) < 1e-6  # noise-free: exact
        for p in ("fx", "fy"):  # 1 px: focal lengths within 20 % on average (~3-7 % typically)
            assert 0.0 < float(rows[1.0][f"{p}_{mode}_mean"]) < 0.2, (p, mode)
    assert "| 0 |" in (tmp_path / "report.md").read_text()


def test_bad_arguments(capsys):
    import pytest

    for argv in (["--trials", "3"], ["--sigmas", "a,b"], ["--sigmas", "-1"], ["nonsense"]):
        with pytest.raises(SystemExit):
            main(argv + ["--no-progress"])


@pytest.mark.parametrize("argv, message", [
    (["--trials", "100000000000"], "--trials must be between 10 and 100000, got 100000000000"),
    (["--seed", "99999999999999999999"], "--seed must be between 0 and 2**31 - 1"),
    (["--seed", "2147483648"], "--seed must be between 0 and 2**31 - 1"),
    (["--seed", "-1"], "--seed must be between 0 and 2**31 - 1, got -1"),
    (["--out", "/proc/no/such/folder"], "argument --out: cannot create '/proc/no/such/folder'"),
])
def test_out_of_range_arguments(no_runs, capsys, tmp_path, argv, message):
    """A huge --trials tried to allocate 80 TB, a huge --seed overflowed in torch, an --out that
    cannot be created failed after the run with a traceback."""
    argv = argv + (["--out", str(tmp_path)] if "--out" not in argv else [])
    with pytest.raises(SystemExit) as exit_info:
        main(["epipoles", "--no-progress"] + argv)
    assert exit_info.value.code == 2 and no_runs == []
    assert message in capsys.readouterr().err


@pytest.fixture
def no_runs(monkeypatch):
    """Every experiment's run() replaced by a recorder: arguments must be rejected before any work."""
    calls = []

    def run(sigmas, trials, seed, out, progress):
        calls.append(sigmas)
        return {}

    for module in cli.EXPERIMENTS.values():
        monkeypatch.setattr(module, "run", run)
        monkeypatch.setattr(module, "report", lambda result: "")
    return calls


@pytest.mark.parametrize("argv, message", [
    (["epipoles", "--sigmas", "inf"], "between 1e-06 and 100 pixels, got inf"),
    (["selfcalib", "--sigmas", "nan"], "got nan"),
    (["selfcalib", "--sigmas", "1e300"], "got 1e+300"),
    (["epipoles", "--sigmas", "1e-300"], "got 1e-300"),
    (["motion", "--sigmas", "0.5,101"], "got 101.0"),
    (["selfcalib", "--sigmas", ""], "must be comma-separated numbers, got ''"),
    (["selfcalib", "--sigmas", "0.5,,1"], "must be comma-separated numbers"),
    (["epipoles", "--sigmas", "0"], "0 is no noise level for epipoles"),
    (["motion", "--sigmas", "1e-300,0"], "got 1e-300"),
    (["motion", "--sigmas", "0,1"], "0 is no noise level for motion"),
    (["all", "--sigmas", "0.5,0"], "0 is no noise level for epipoles and motion"),
])
def test_bad_sigmas_rejected_up_front(no_runs, capsys, tmp_path, argv, message):
    with pytest.raises(SystemExit) as exit_info:
        main(argv + ["--no-progress", "--out", str(tmp_path)])
    assert exit_info.value.code == 2 and no_runs == []
    err = capsys.readouterr().err
    assert "argument --sigmas" in err and message in err, err


def test_out_must_be_writable(no_runs, capsys, tmp_path, monkeypatch):
    """An existing folder that cannot be written is refused before the run (the run used to go
    ahead and die with a traceback at its first file). chmod does not bind root, so as root a
    refusing TemporaryFile stands in for the read-only folder."""
    folder = tmp_path / "read-only"
    folder.mkdir()
    folder.chmod(0o555)
    if os.geteuid() == 0:
        def refuse(*args, **kwargs):
            raise PermissionError(13, "Permission denied")
        monkeypatch.setattr(cli.tempfile, "TemporaryFile", refuse)
    try:
        with pytest.raises(SystemExit) as exit_info:
            main(["epipoles", "--no-progress", "--out", str(folder)])
    finally:
        folder.chmod(0o755)
    assert exit_info.value.code == 2 and no_runs == []
    assert f"argument --out: cannot write to {str(folder)!r}: Permission denied" in capsys.readouterr().err
    assert list(folder.iterdir()) == []


def test_out_must_be_a_folder(no_runs, capsys, tmp_path):
    existing = tmp_path / "report.txt"
    existing.write_text("not a folder")
    for out in (existing, existing / "sub"):
        with pytest.raises(SystemExit):
            main(["selfcalib", "--sigmas", "1", "--out", str(out), "--no-progress"])
        assert no_runs == [] and f"{str(existing)!r} is an existing file" in capsys.readouterr().err
    assert existing.read_text() == "not a folder"


def test_good_sigmas_reach_the_experiments(no_runs, tmp_path):
    """σ = 0 (noise-free) is selfcalib's and realpair's; 1e-6 and 100 px are the ends of the range."""
    assert main(["selfcalib", "--sigmas", "0,1e-6,100", "--out", str(tmp_path / "new" / "dir"), "--no-progress"]) == 0
    assert main(["realpair", "--sigmas", "0", "--out", str(tmp_path), "--no-progress"]) == 0
    assert main(["motion", "--out", str(tmp_path), "--no-progress"]) == 0  # the mode's own sigmas
    assert no_runs[:2] == [[0.0, 1e-6, 100.0], [0.0]] and no_runs[2] == cli.motion.FULL["sigmas"]
    # -0 is 0: it had printed as "-0" and seeded another noise stream (level_generator hashes repr)
    assert main(["selfcalib", "--sigmas=-0", "--out", str(tmp_path), "--no-progress"]) == 0
    assert repr(no_runs[3][0]) == "0.0"


def test_motion_too_noisy_for_a_covariance(capsys, tmp_path):
    """At 100 px almost every trial is a gross error: an error message, not a traceback from a
    covariance of too few samples."""
    with pytest.raises(SystemExit) as exit_info:
        main(["motion", "--sigmas", "100", "--trials", "10", "--out", str(tmp_path), "--no-progress"])
    assert exit_info.value.code == 2
    assert "trials have R within the first-order range, fewer than the 4 a covariance needs" in capsys.readouterr().err


@pytest.mark.parametrize("argv, hidden, message", [
    (["realpair"], ("cv2",), "realpair needs the package opencv-python-headless, not installed: pip install -e '.[experiments]'"),
    (["all"], ("cv2", "skimage"), "all needs the packages opencv-python-headless, scikit-image, not installed"),
    (["epipoles"], ("matplotlib",), "epipoles needs the package matplotlib, not installed"),
    (["epipoles", "--progress"], ("tqdm",), "epipoles needs the package tqdm"),
])
def test_missing_optional_packages_are_named_up_front(no_runs, capsys, tmp_path, monkeypatch, argv, hidden, message):
    """Without the "experiments" extra the earlier experiments ran (minutes, in full mode) and the
    run then died with a ModuleNotFoundError traceback and no report."""
    real = cli.importlib.util.find_spec
    monkeypatch.setattr(cli.importlib.util, "find_spec", lambda name, *a: None if name in hidden else real(name, *a))
    progress = "--progress" in argv
    argv = [a for a in argv if a != "--progress"] + ([] if progress else ["--no-progress"])
    with pytest.raises(SystemExit) as exit_info:
        main(argv + ["--out", str(tmp_path)])
    assert exit_info.value.code == 2 and no_runs == []
    assert message in capsys.readouterr().err
    # realpair's packages are not asked of the synthetic experiments
    if "matplotlib" not in hidden and "tqdm" not in hidden:
        assert main(["selfcalib", "--no-progress", "--out", str(tmp_path)]) == 0


def test_report_names_a_command_that_can_be_pasted(no_runs, tmp_path, monkeypatch):
    """The command in the report is shell-quoted (a folder with a space, --sigmas with one), and a
    failed run leaves no earlier run's report beside its new files."""
    out = tmp_path / "with space"
    assert main(["selfcalib", "--sigmas", "0.5, 1", "--out", str(out), "--no-progress"]) == 0
    line = (out / "report.md").read_text().splitlines()[2]
    assert f"--sigmas '0.5, 1' --out '{out}' --no-progress`" in line, line

    def fail(*args):
        raise cli.SettingsError("too noisy")

    monkeypatch.setattr(cli.motion, "run", fail)
    with pytest.raises(SystemExit):
        main(["motion", "--out", str(out), "--no-progress"])
    assert not (out / "report.md").exists()
