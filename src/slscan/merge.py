"""Merge kernel: per-pose clouds -> poses in pose 0's left camera frame, one cloud, a mesh.

The work is split in two modules; this one is the public entry point.
"""

from .merge_mesh import merge_clouds, mesh_from_cloud, write_cloud_ply, write_mesh_ply
from .merge_register import DEFAULTS, NO_REGISTRATION, hint_disagreement, register_poses, voxel_levels

__all__ = ["DEFAULTS", "NO_REGISTRATION", "hint_disagreement", "register_poses", "voxel_levels",
           "merge_clouds", "mesh_from_cloud", "write_mesh_ply", "write_cloud_ply"]
