"""examples/train_relative_pose.py in --quick mode (5–10 s on 2 cores; conftest runs it once
per kernel path): torch.linalg.svd's run turns NaN, torch_svdjac's trains below 2°."""
import importlib.util
import math
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _load_example():
    spec = importlib.util.spec_from_file_location("train_relative_pose", ROOT / "examples" / "train_relative_pose.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_train_relative_pose_quick(capsys):
    results = _load_example().main(["--quick"])
    log = capsys.readouterr().out

    # (a) torch.linalg.svd: NaN gradient on the first step, NaN parameters and loss after it; NaN only
    # at problems whose computed s1 == s2 exactly, where torch_svdjac's gradient matches finite differences.
    torch_run = results["torch"]
    assert torch_run["first_nan_grad_step"] == 1 and torch_run["first_nan_loss_step"] == 2
    assert not torch_run["params_finite"]
    assert "step 1: loss" in log and "gradient finite: False" in log and "loss nan" in log
    diag = torch_run["diagnostic"]
    assert diag["nan_problems"] > 0 and diag["nan_at_ties"] == diag["nan_problems"]
    assert diag["fd_error"] < 1e-6

    # (b) torch_svdjac.svd: finite gradients throughout, the loss falls, and the held-out median rotation
    # error goes from tens of degrees (uniform weights) to < 2° (quick mode gives ~0.5° at seed 0).
    hist = results["svdjac"]["history"]
    assert math.isclose(hist[0]["loss"], torch_run["history"][0]["loss"], rel_tol=1e-9)  # the same first step
    assert results["svdjac"]["nonfinite_steps"] == 0 and all(math.isfinite(h["loss"]) for h in hist)
    per_epoch = len(hist) // results["svdjac"]["epochs"]
    first, last = (sum(h["loss"] for h in part) / len(part) for part in (hist[:per_epoch], hist[-per_epoch:]))
    assert last < 0.25 * first
    assert results["uniform"]["rot_median"] > 10.0
    assert results["trained"]["rot_median"] < 2.0
    assert results["trained"]["t_median"] < 5.0
    assert "median held-out rotation error with torch_svdjac" in log


def test_train_relative_pose_refuses_bad_arguments(capsys):
    """An explicit 0 ran the default (``args.epochs or 20``); a batch size, thread count or
    point count too small died with tracebacks from range(), torch or topk."""
    import pytest

    main = _load_example().main
    for argv, message in ((["--epochs", "0"], "--epochs must be at least 1, got 0"),
                          (["--train-scenes", "0"], "--train-scenes must be at least 1, got 0"),
                          (["--test-scenes", "0"], "--test-scenes must be at least 1, got 0"),
                          (["--points", "5"], "--points must be at least 9 (each point's features look at its 8 nearest"),
                          (["--batch-size", "0"], "--batch-size must be at least 1, got 0"),
                          (["--threads", "0"], "--threads must be at least 1, got 0"),
                          (["--lr", "nan"], "--lr must be a positive finite number, got nan")):
        with pytest.raises(SystemExit) as exit_info:
            main(["--quick", *argv])
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err, argv
