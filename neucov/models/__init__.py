"""Neural covariance models in plain torch: Cylinder3D and PointNet++ backbones, the Cholesky
regression head, and the sparse convolutions Cylinder3D runs on (CPU and CUDA alike).

Every model takes plain tensors, is configured by a frozen dataclass (widths, grids) and returns
a frozen output dataclass whose ``chol`` is the (B, 6, 6) lower-triangular factor L of the
predicted covariance Y_hat = L L^T (twist order [u; omega]); `neucov.learning.loss.covariance_loss`
takes L directly.
"""

from neucov.models.cylinder3d import Cylinder3D, Cylinder3DConfig, Cylinder3DOutput
from neucov.models.cylinder_partition import CylinderGrid, collate_scans, cylinder_partition
from neucov.models.head import (
    ClosedFormCorrectionHead,
    CovarianceHead,
    closed_form_features,
    covariance_from_cholesky,
    fit_axis_scale,
    raw_to_cholesky,
)
from neucov.models.pointnet2 import PointNet2, PointNet2Config, PointNet2Output
from neucov.models.sparse import SparseConv3d, SparseInverseConv3d, SparseTensor, SubMConv3d

__all__ = [
    "ClosedFormCorrectionHead",
    "CovarianceHead",
    "Cylinder3D",
    "Cylinder3DConfig",
    "Cylinder3DOutput",
    "CylinderGrid",
    "PointNet2",
    "PointNet2Config",
    "PointNet2Output",
    "SparseConv3d",
    "SparseInverseConv3d",
    "SparseTensor",
    "SubMConv3d",
    "closed_form_features",
    "collate_scans",
    "covariance_from_cholesky",
    "cylinder_partition",
    "fit_axis_scale",
    "raw_to_cholesky",
]
