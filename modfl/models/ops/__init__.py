"""Pure-torch replacements for the compiled operators GPD models use (MinkowskiEngine, pointnet2, knn).

Same code on CPU and CUDA; kernels keep MinkowskiEngine's layout so official checkpoints load.
"""

from .point_ops import (ball_query, cylinder_query, cylinder_query_multi, furthest_point_sample, group_points,
                        inverse_distance_weights, knn, three_interpolate, three_nn)
from .pointwise import PointwiseConv1d, PointwiseConv2d
from .quantize import sparse_quantize, voxel_coordinates
from .sparse_conv import SparseBatchNorm, SparseConv3d, SparseConvDown, SparseConvTransposeUp, sparse_relu
from .sparse_tensor import SparseLevel, SparseTensor, kernel_offsets, sparse_cat

__all__ = [
    "PointwiseConv1d", "PointwiseConv2d", "SparseBatchNorm", "SparseConv3d", "SparseConvDown", "SparseConvTransposeUp", "SparseLevel", "SparseTensor",
    "ball_query", "cylinder_query", "cylinder_query_multi", "furthest_point_sample", "group_points",
    "inverse_distance_weights", "three_interpolate", "three_nn", "kernel_offsets", "knn", "sparse_cat", "sparse_quantize", "sparse_relu",
    "voxel_coordinates",
]
