"""prenom_warp: PRENOM object-level neural mapping on NVIDIA Warp kernels.

Importing this package compiles no kernel and does not import open3d.
"""

from .errors import DatasetError, InputTypeError, InputValueError, PrenomError, PriorFileError

__version__ = "0.1.0"

__all__ = [
    "__version__",
    "PrenomError",
    "InputValueError",
    "InputTypeError",
    "PriorFileError",
    "DatasetError",
]
