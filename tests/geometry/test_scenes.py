"""make_scene and add_noise: argument checks, and no hang on a scene that cannot be made."""
import contextlib
import math
import signal

import pytest
import torch

from torch_svdjac.geometry import add_noise, make_scene

D = torch.float64


@contextlib.contextmanager
def deadline(seconds=10):
    """Fail (instead of hanging the suite) if the body runs longer than ``seconds``."""
    def expire(signum, frame):
        raise TimeoutError(f"still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


BAD = {  # make_scene keyword arguments -> (exception, message)
    "t zero": (dict(t=torch.zeros(3, dtype=D)), ValueError, "argument 't' is zero"),
    "t NaN": (dict(t=torch.tensor([1.0, math.nan, 0.0], dtype=D)), ValueError, "argument 't' has non-finite values"),
    "t shape": (dict(t=torch.ones(4, dtype=D)), ValueError, r"argument 't' must have shape \(3,\)"),
    "t list": (dict(t=[1.0, 0.0, 0.0]), TypeError, "argument 't' must be a torch.Tensor"),
    "R facing away": (dict(R=torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=D))), ValueError, "no common field of view"),
    "R reflection": (dict(R=torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=D))), ValueError, "argument 'R' must be a rotation"),
    "R scaled": (dict(R=2 * torch.eye(3, dtype=D)), ValueError, "argument 'R' must be a rotation"),
    "R NaN": (dict(R=torch.full((3, 3), math.nan, dtype=D)), ValueError, "argument 'R' has non-finite values"),
    "R shape": (dict(R=torch.eye(4, dtype=D)), ValueError, r"argument 'R' must have shape \(3, 3\)"),
    "depth negative": (dict(depth=(-10.0, -4.0)), ValueError, "argument 'depth' must satisfy 0 < near < far"),
    "depth reversed": (dict(depth=(10.0, 4.0)), ValueError, "argument 'depth' must satisfy 0 < near < far"),
    "depth inf": (dict(depth=(4.0, math.inf)), ValueError, "argument 'depth' must be finite"),
    "depth triple": (dict(depth=(1.0, 2.0, 3.0)), TypeError, "argument 'depth' must be a pair"),
    "image_size zero": (dict(image_size=(0, 0)), ValueError, "argument 'image_size' must be positive"),
    "image_size negative": (dict(image_size=(640, -480)), ValueError, "argument 'image_size' must be positive"),
    "image_size NaN": (dict(image_size=(640, math.nan)), ValueError, "argument 'image_size' must be finite"),
    "image_size scalar": (dict(image_size=640), TypeError, "argument 'image_size' must be a pair"),
    "focal zero": (dict(focal=0.0), ValueError, "argument 'focal' must be finite and positive"),
    "focal NaN": (dict(focal=math.nan), ValueError, "argument 'focal' must be finite and positive"),
    "epipoles NaN": (dict(epipoles=((math.nan, 1.0), (2.0, 3.0))), ValueError, "argument 'epipoles' must be finite"),
    "epipoles one": (dict(epipoles=((1.0, 2.0),)), TypeError, r"argument 'epipoles' must be a pair \(e1, e2\)"),
    "epipoles short": (dict(epipoles=((1.0, 2.0), (3.0,))), TypeError, r"argument 'epipoles' must be a pair \(x, y\) of numbers"),
    "epipoles string": (dict(epipoles="ab"), TypeError, r"argument 'epipoles' must be a pair \(e1, e2\)"),
    # R and t were silently ignored
    "epipoles and R": (dict(epipoles=((458.123, 384.11), (526, 402)), R=torch.eye(3, dtype=torch.float64)), ValueError,
                       "argument 'epipoles' fixes the pose: pass either 'epipoles' or 'R' and 't', not both"),
    "epipoles and t": (dict(epipoles=((458.123, 384.11), (526, 402)), t=torch.tensor([1.0, 0, 0], dtype=torch.float64)),
                       ValueError, "argument 'epipoles' fixes the pose"),
    "dtype int": (dict(dtype=torch.int64), TypeError, "argument 'dtype' must be torch.float32 or torch.float64"),
    "dtype half": (dict(dtype=torch.float16), TypeError, "argument 'dtype' must be torch.float32 or torch.float64"),
    "dtype string": (dict(dtype="float64"), TypeError, "argument 'dtype' must be torch.float32 or torch.float64"),
    "n_points float": (dict(n_points=2.5), TypeError, "argument 'n_points' must be an int"),
    "n_points zero": (dict(n_points=0), ValueError, "argument 'n_points' must be positive, got 0"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_make_scene_rejects_bad_arguments(case):
    kwargs, error, message = BAD[case]
    kwargs = {"n_points": 10, **kwargs}
    with deadline(), pytest.raises(error, match=message):
        make_scene(generator=torch.Generator().manual_seed(0), **kwargs)


def test_make_scene_rejects_a_bad_generator():
    with pytest.raises(TypeError, match="argument 'generator' must be a torch.Generator or None, got int"):
        make_scene(n_points=10, generator=5)


def test_make_scene_gives_up_on_a_tiny_common_field_of_view():
    """Points seen by both cameras exist but are too rare: a bounded search, then a ValueError."""
    R = torch.linalg.matrix_exp(torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [-1.0, 0.0, 0.0]], dtype=D) * 0.84)
    with deadline(), pytest.raises(ValueError, match=r"only [1-9]\d* of 40000 random points"):  # ~1 in 3000 visible
        make_scene(n_points=100, R=R, t=torch.tensor([0.0, 0.0, 1.0], dtype=D), generator=torch.Generator().manual_seed(0))


@pytest.mark.parametrize("t", [[0.0, 0.0, 1e-300], [1e300, 0.0, 1e300], [5e-324, 0.0, 0.0]])
def test_make_scene_normalises_tiny_and_huge_t(t):
    t = torch.tensor(t, dtype=D)
    with deadline():
        s = make_scene(n_points=10, t=t, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(s.t, t / t.abs().max() / (t / t.abs().max()).norm(), atol=1e-15, rtol=0)
    assert bool(torch.isfinite(s.points1).all() & torch.isfinite(s.points2).all() & torch.isfinite(s.F).all())


def test_make_scene_valid_pose_arguments():
    """An integer t and a float32 R are taken (in ``dtype``); the scene stays consistent."""
    R = torch.linalg.matrix_exp(torch.tensor([[0.0, -0.1, 0.05], [0.1, 0.0, -0.02], [-0.05, 0.02, 0.0]])).float()
    s = make_scene(n_points=20, R=R, t=torch.tensor([2, 0, 1]), generator=torch.Generator().manual_seed(1))
    assert s.R.dtype == s.t.dtype == D
    torch.testing.assert_close(s.t, torch.tensor([2.0, 0.0, 1.0], dtype=D) / 5**0.5)
    x1 = torch.cat([s.points1, torch.ones(20, 1, dtype=D)], -1)
    x2 = torch.cat([s.points2, torch.ones(20, 1, dtype=D)], -1)
    assert float(((x2 @ s.F) * x1).sum(-1).abs().max()) < 1e-10  # epipolar constraint


@pytest.mark.parametrize("sigma", [math.inf, math.nan, -1.0])
def test_add_noise_rejects_bad_sigma(sigma):
    with pytest.raises(ValueError, match="argument 'sigma' must be finite and >= 0"):
        add_noise(torch.zeros(5, 2, dtype=D), sigma, generator=torch.Generator().manual_seed(0))


@pytest.mark.parametrize("kwargs, error, message", [
    (dict(sigma="a"), TypeError, "argument 'sigma' must be a number, got str"),
    (dict(n_samples=-1), ValueError, "argument 'n_samples' must be >= 0, got -1"),
    (dict(n_samples=2.5), TypeError, "argument 'n_samples' must be an int or None, got float"),
    (dict(generator=3), TypeError, "argument 'generator' must be a torch.Generator or None, got int"),
    (dict(points=torch.zeros(5, 2, dtype=torch.int64)), TypeError, "argument 'points' must be a floating-point tensor, got torch.int64"),
])
def test_add_noise_rejects_bad_arguments(kwargs, error, message):
    """These raised torch's own errors (randn overloads, 'normal_kernel_cpu' for Long, negative dimension)."""
    args = {"points": torch.zeros(5, 2, dtype=D), "sigma": 1.0, **kwargs}
    with pytest.raises(error, match=message):
        add_noise(args.pop("points"), args.pop("sigma"), **args)


def test_tensor_and_numpy_arguments():
    """Epipoles as a (2, 2) tensor or array, or pairs of them, and a tensor sigma in add_noise
    (the checks added for lists of numbers had refused them; the code before took them)."""
    import numpy as np

    E = ((458.123, 384.11), (526.0, 402.0))
    ref = make_scene(n_points=10, epipoles=E).F
    for e in (torch.tensor(E, dtype=D), np.array(E), (torch.tensor(E[0], dtype=D), np.array(E[1]))):
        assert torch.equal(make_scene(n_points=10, epipoles=e).F, ref)
    s = make_scene(n_points=10, image_size=(np.int64(640), torch.tensor(480)))
    assert s.image_size == (640, 480) and all(type(v) is int for v in s.image_size)
    noisy = add_noise(torch.zeros(3, 2, dtype=D), torch.tensor(0.5), generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(noisy, add_noise(torch.zeros(3, 2, dtype=D), 0.5, generator=torch.Generator().manual_seed(0)))


def test_add_noise_follows_the_points_device():
    """The noise is drawn on the generator's device and added on the points' (it was drawn on
    the CPU always, so points elsewhere failed; the meta device stands in for a GPU)."""
    points = torch.zeros(5, 2, dtype=D, device="meta")
    assert add_noise(points, 1.0, generator=torch.Generator().manual_seed(0)).device.type == "meta"
    assert add_noise(points, 1.0, n_samples=3).shape == (3, 5, 2)
    cpu = add_noise(torch.zeros(5, 2, dtype=D), 1.0, generator=torch.Generator().manual_seed(0))
    again = add_noise(torch.zeros(5, 2, dtype=D), 1.0, generator=torch.Generator().manual_seed(0))
    assert torch.equal(cpu, again) and bool((cpu != 0).all())


def test_depths_whatever_the_scale_of_K():
    """K is defined up to scale, but the depths were z · K⁻¹uv without dividing by its third
    coordinate: K = 2 K₀ put the points at depths 2–5 instead of 4–10, and K = −K₀ behind
    camera 1 (no common field of view)."""
    K0 = torch.tensor([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]], dtype=D)
    ref = make_scene(K=K0, n_points=50, generator=torch.Generator().manual_seed(3))
    assert float(ref.X[:, 2].min()) >= 4.0 and float(ref.X[:, 2].max()) <= 10.0
    for c in (2.0, 0.1, -1.0):
        s = make_scene(K=c * K0, n_points=50, generator=torch.Generator().manual_seed(3))
        torch.testing.assert_close(s.X, ref.X, rtol=1e-14, atol=1e-14)
        torch.testing.assert_close(s.points1, ref.points1, rtol=1e-14, atol=0)
        torch.testing.assert_close(s.points2, ref.points2, rtol=1e-14, atol=0)
