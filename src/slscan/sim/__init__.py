"""The virtual rig: renders scan archives with ground truth (slscan has no scanner of its own).

Public API:

* :func:`simulate` - scene spec -> scan archive folder + ``<archive>.truth/``.
* :func:`load_scene` / :func:`check_scene` - scene specs (``data/scenes/*.yaml``).
* :func:`render_board_view` - one camera's view of a checkerboard, for tests.
* :func:`make_rig_geometry` - the rig's true calibration and projector pose.
* :func:`make_workpiece` - the part meshes.
"""

from .board import board_corners, board_poses, render_board_view
from .rig import make_rig_geometry, pixel_rays, turntable_pose
from .scene import SCENE_KEYS, check_scene, default_scene, load_scene
from .workpieces import make_workpiece
from .writer import simulate

__all__ = ["simulate", "load_scene", "check_scene", "default_scene", "SCENE_KEYS",
           "render_board_view", "board_corners", "board_poses", "make_rig_geometry",
           "pixel_rays", "turntable_pose", "make_workpiece"]
