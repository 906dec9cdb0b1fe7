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
from .heads import EpipoleCovarianceHead, FundamentalCovarianceHead, RelativePoseCovarianceHead
from .kruppa import kruppa_residuals, self_calibrate
from .pose import (
    RelativePose,
    essential_from_fundamental_with_covariance,
    motion_with_covariance,
    pose_covariance,
    relative_pose,
    rotation_vector,
    rotation_vector_covariance,
)
from .scenes import TwoViewScene, add_noise, make_scene

__all__ = [
    "EpipoleCovarianceHead",
    "Epipoles",
    "FundamentalCovarianceHead",
    "RelativePoseCovarianceHead",
    "RelativePose",
    "SphereEpipoles",
    "TwoViewScene",
    "add_noise",
    "epipoles_on_sphere_with_covariance",
    "epipoles_with_covariance",
    "essential_from_fundamental_with_covariance",
    "fundamental_8point",
    "fundamental_with_covariance",
    "kruppa_residuals",
    "make_scene",
    "motion_with_covariance",
    "normalize_fundamental",
    "pose_covariance",
    "relative_pose",
    "rotation_vector",
    "rotation_vector_covariance",
    "self_calibrate",
]
