"""torch_svdjac: a differentiable SVD for PyTorch that stays finite at repeated singular
values, after Papadopoulo & Lourakis, "Estimating the Jacobian of the Singular Value
Decomposition" (ECCV 2000)."""
from . import reference
from .autograd import SVDFunction
from .linalg import SVDResult, svd, svdvals

__all__ = ["SVDFunction", "SVDResult", "reference", "svd", "svdvals"]
__version__ = "0.1.0"
