"""The real-pair experiment (scikit-image's stereo_motorcycle) once, in a small setting: files written,
matches plausible, motion close to the rectified ground truth, covariances positive definite."""
import csv
import math

import pytest
import torch

pytest.importorskip("cv2")
pytest.importorskip("skimage")
pytest.importorskip("matplotlib")

from torch_svdjac.experiments import realpair  # noqa: E402

KEYS = list(realpair.ESTIMATORS)


@pytest.fixture(scope="module")
def _results():
    return {}


@pytest.fixture
def result(_results, kernel_path, tmp_path_factory):
    """The run on this test's kernel path, once per path (~10 s on 2 cores each; a module-scoped
    fixture alone would have run before the path fixture, on one path for both)."""
    if kernel_path not in _results:
        out = tmp_path_factory.mktemp(f"realpair_{kernel_path}")
        _results[kernel_path] = out, realpair.run([1.0], 20, 0, out, lambda items, desc="": items)
    return _results[kernel_path]


def test_files_matches_and_report(result):
    out, res = result
    assert res["figures"] == ["realpair_matches.png", "realpair_uncertainty.png"]
    for name in ("realpair.csv", *res["figures"]):
        assert (out / name).stat().st_size > 0, name
    s = {row["quantity"]: float(row["value"]) for row in csv.DictReader(open(out / "realpair.csv"))}
    assert s["inliers"] == res["summary"]["inliers"] and s["bootstrap_n"] == 20
    assert 100 < s["inliers"] <= s["matches"] <= min(s["keypoints1"], s["keypoints2"])
    for key in KEYS:
        assert 0.05 < s[f"{key}_sigma"] < 1.0 and s[f"{key}_rms_F"] < 1.0, key  # a fraction of a pixel
    text = realpair.report(res)
    assert text.startswith("## ") and "| quantity |" in text and "Where the ground truth falls" in text
    assert f"**{int(s['inliers'])} inliers**" in text and "realpair_uncertainty.png" in text


@pytest.mark.parametrize("key", KEYS)
def test_motion_close_to_rectified(result, key):
    a = result[1]["analysis"][key]
    assert a["rotation_deg"] < 2.0
    assert torch.allclose(a["R"].T @ a["R"], torch.eye(3, dtype=torch.float64), atol=1e-10)
    assert abs(float(a["t"].norm()) - 1) < 1e-10
    assert a["t_angle_deg"] < 5.0 and float(a["t"][0]) < 0  # along −x: camera 2 = [R | t] is to the right
    for e in ("e1", "e2"):  # epipoles at infinity along x
        assert a[e]["angle_deg"] < 2.0 and abs(float(a[e]["dir"][2])) < 1e-3


@pytest.mark.parametrize("key", KEYS)
def test_covariances_positive_definite(result, key):
    a = result[1]["analysis"][key]
    for name, C, rank in (("omega", a["cov_omega"], 3), ("t", a["cov_t"], 2), ("joint", a["cov_joint"], 5),
                          ("e1", a["e1"]["cov"], 2), ("e2", a["e2"]["cov"], 2)):
        ev = torch.linalg.eigvalsh(C)
        assert torch.isfinite(C).all() and torch.allclose(C, C.T, atol=1e-12 * float(C.abs().max())), name
        assert float(ev[-rank]) > 0 and (rank == len(ev) or float(ev[0]) < 1e-8 * float(ev[-1])), name  # PD on the tangent space
    ev = torch.linalg.eigvalsh(a["cov_F"]).tolist()  # PSD of rank 7: the scale and det gauges
    assert ev[0] > -1e-12 * ev[-1] and ev[1] < 1e-6 * ev[-1] and ev[2] > 1e-12 * ev[-1]
    assert float((a["cov_t"] @ a["t"]).norm()) < 1e-8 * float(a["cov_t"].norm())  # t in the null space of cov_t
    for d, p in ((a["d_R"], a["p_R"]), (a["d_t"], a["p_t"]), (a["d_joint"], a["p_joint"]), (a["e1"]["d"], a["e1"]["p"])):
        assert math.isfinite(d) and d >= 0 and 0.0 <= p <= 1.0


def test_verdict_words_follow_the_trace_ratios():
    """The verdict said "about the right size, if anything small" whatever the ratios: a run with
    ratios 1.14 / 1.13 (the analytical covariance larger than the bootstrap's) said so too."""
    from torch_svdjac.experiments.realpair import _size_word

    def word(omega, t):
        return _size_word({"omega_trace_ratio": omega, "t_trace_ratio": t})

    assert word(0.79, 0.79) == "about the right size, if anything small"
    assert word(1.14, 1.13) == "about the right size, if anything large"
    assert word(0.9, 1.1) == "about the right size"
    assert word(0.5, 0.6) == "too small" and word(1.5, 2.0) == "too large"
