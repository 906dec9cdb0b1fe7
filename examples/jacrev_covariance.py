"""Covariance by torch.func.jacrev through a pipeline that calls torch_svdjac.svd (paper Eq. 10).

The pipeline: noisy point correspondences -> normalised 8-point F -> essential matrix -> the
translation direction t (the left null vector of E). Its covariance under 0.5 px noise is
Λ_t = J Λ_x Jᵀ with J from one jacrev call, checked against Monte-Carlo.

Run:  python examples/jacrev_covariance.py
"""
import torch

from torch_svdjac import svd
from torch_svdjac.geometry import add_noise, fundamental_8point, make_scene

scene = make_scene(n_points=40, generator=torch.Generator().manual_seed(0))
sigma = 0.5


def translation(x):  # x: (2, N, 2) = both images' points
    E = scene.K2.T @ fundamental_8point(x[0][None], x[1][None])[0] @ scene.K1
    t = svd(E).U[:, 2]
    return t * torch.sign(t @ scene.t)  # the sign gauge of the true t


x = torch.stack([scene.points1, scene.points2])
J = torch.func.jacrev(translation)(x).reshape(3, -1)  # (3, 4N)
cov_t = sigma**2 * J @ J.T  # Eq. 10 with Λ_x = σ² I

gen = torch.Generator().manual_seed(1)
samples = torch.stack([translation(add_noise(x, sigma, generator=gen)) for _ in range(500)])
print("analytical std of t:", cov_t.diagonal().sqrt().tolist())
print("Monte-Carlo std of t:", samples.std(0).tolist())
print("trace ratio analytical / Monte-Carlo:", float(cov_t.trace() / torch.cov(samples.T).trace()))
