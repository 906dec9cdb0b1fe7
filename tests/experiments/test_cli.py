"""The experiments CLI in a tiny mode: files written, numbers in range."""
import csv

from torch_svdjac.experiments.__main__ import main


def test_epipoles_tiny(tmp_path):
    assert main(["epipoles", "--sigmas", "0.5,1.0", "--trials", "150", "--out", str(tmp_path), "--no-progress"]) == 0
    for name in ("report.md", "epipoles.csv", "epipoles_coverage.png", "epipoles_ellipses.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    rows = list(csv.DictReader(open(tmp_path / "epipoles.csv")))
    assert [float(r["sigma"]) for r in rows] == [0.5, 1.0]
    for r in rows:
        for key in ("e1_statistical", "e2_statistical", "e1_analytical", "e2_analytical"):
            assert 0.6 <= float(r[key]) <= 0.9, (key, r[key])  # 0.75 ideally; 150 trials
        for key in ("e1_trace_ratio", "e2_trace_ratio"):
            assert 0.6 <= float(r[key]) <= 1.5, (key, r[key])
    report = (tmp_path / "report.md").read_text()
    assert "| 0.5 |" in report and "epipoles_coverage.png" in report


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
        assert 0 <= int(r["wrong_branch"]) <= 3  # of 150: cheirality rarely fails at 1 px
    assert "Rigid-motion uncertainty" in (tmp_path / "report.md").read_text()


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
    assert "| 1.0 |" in (tmp_path / "report.md").read_text()


def test_bad_arguments(capsys):
    import pytest

    for argv in (["--trials", "3"], ["--sigmas", "a,b"], ["--sigmas", "-1"], ["nonsense"]):
        with pytest.raises(SystemExit):
            main(argv + ["--no-progress"])
