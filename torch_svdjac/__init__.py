"""torch_svdjac: a differentiable SVD for PyTorch that stays finite at repeated singular
values, after Papadopoulo & Lourakis, "Estimating the Jacobian of the Singular Value
Decomposition" (ECCV 2000)."""
from . import reference
from ._ops import get_path, set_path
from .autograd import SVDFunction
from .jacobian import SVDJacobian, finite_difference_jacobian, svd_jacobian
from .linalg import SVDResult, svd, svdvals

__all__ = [
    "SVDFunction",
    "SVDJacobian",
    "SVDResult",
    "finite_difference_jacobian",
    "get_path",
    "reference",
    "set_path",
    "svd",
    "svd_jacobian",
    "svdvals",
]
__version__ = "0.1.0"
