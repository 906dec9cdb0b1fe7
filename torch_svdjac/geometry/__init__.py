"""Two-view geometry with uncertainty (paper §3), in kornia's conventions."""
from .epipolar import (
    Epipoles,
    SphereEpipoles,
    epipoles_on_sphere_with_covariance,
    epipoles_with_covariance,
    fundamental_8point,
    fundamental_with_covariance,
    normalize_fundamental,
)
from .scenes import TwoViewScene, add_noise, make_scene

__all__ = [
    "Epipoles",
    "SphereEpipoles",
    "TwoViewScene",
    "add_noise",
    "epipoles_on_sphere_with_covariance",
    "epipoles_with_covariance",
    "fundamental_8point",
    "fundamental_with_covariance",
    "make_scene",
    "normalize_fundamental",
]
