"""Pure numpy/torch geometry: poses (`cam_from_world`), cameras, triangulation, pose errors."""

from .camera import Camera, pixel_grid
from .pose import (Pose, angle_between, look_at, relative_pose, relative_pose_error, rotation_angle,
                   similarity_transform_pose)
from .triangulation import triangulate_dlt, triangulate_views

__all__ = ["Camera", "Pose", "angle_between", "look_at", "pixel_grid", "relative_pose",
           "relative_pose_error", "rotation_angle", "similarity_transform_pose", "triangulate_dlt",
           "triangulate_views"]
