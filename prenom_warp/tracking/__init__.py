"""Camera tracking for recordings without poses (docs/mapping.md, "Camera tracking").

- :mod:`.dense`: dense RGB-D odometry in torch (photometric + geometric,
  image pyramid, Gauss-Newton on SE(3)), the twin of open3d's hybrid odometry.
- :mod:`.odometry`: the open3d and torch backends behind one interface.
- :mod:`.model`: the fused keyframe point cloud and frame-to-model ICP.
- :mod:`.tracker`: the tracker (keyframes by motion, lost frames) and
  :func:`track_frames`, which tracks on a background thread beside the mapper.
- :mod:`.metrics`: absolute trajectory error and relative pose error.

Imports base and data; nothing above. Importing this package does not import open3d.
"""

from .dense import OdometryConfig, OdometryResult, RGBDPyramid, dense_odometry
from .metrics import absolute_trajectory_error, relative_pose_errors, rigid_alignment, trajectory_errors
from .model import PointModel, align_to_model, align_to_model_open3d
from .odometry import BACKENDS, resolve_backend
from .tracker import LEVEL_CAMERA, Tracker, TrackingConfig, track_frames

__all__ = [
    "OdometryConfig",
    "OdometryResult",
    "RGBDPyramid",
    "dense_odometry",
    "PointModel",
    "align_to_model",
    "align_to_model_open3d",
    "BACKENDS",
    "resolve_backend",
    "Tracker",
    "TrackingConfig",
    "track_frames",
    "LEVEL_CAMERA",
    "absolute_trajectory_error",
    "relative_pose_errors",
    "rigid_alignment",
    "trajectory_errors",
]
