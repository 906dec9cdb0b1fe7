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
