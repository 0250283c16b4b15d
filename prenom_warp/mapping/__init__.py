"""Online multi-object mapping (paper, Section III-B; docs/mapping.md).

- :mod:`.association`: detections -> tracks (2D IoU, projected IoU, cloud tests).
- :mod:`.object_state`: coarse ground-parallel 9-DoF state (line segments, extents).
- :mod:`.canonicalisation`: prior yaw sweep and ICP to the prior mesh.
- :mod:`.mapper`: the mapper (readiness, NeRF per object, per-frame budget, offline mode).
- :mod:`.output`: the output folder contract (objects.json, objects.txt, PLYs, run.json).

Importing this package compiles no kernel and does not import open3d.
"""

from .association import AssociationConfig, Associator, Observation, Track, box_iou, cloud_tests, observe, project_box
from .canonicalisation import CanonicalisationConfig, CanonicalisationResult, canonical_yaw, canonicalise, refine_with_icp
from .mapper import Mapper, MapperConfig, MappedObject, MapperWarning, lookup_prior
from .object_state import StateConfig, coarse_state, detect_lines, estimate_yaw, gravity_rotation, object_lines
from .output import read_objects, rotation_to_quaternion, write_output

__all__ = [
    "AssociationConfig",
    "Associator",
    "Observation",
    "Track",
    "box_iou",
    "cloud_tests",
    "observe",
    "project_box",
    "CanonicalisationConfig",
    "CanonicalisationResult",
    "canonical_yaw",
    "canonicalise",
    "refine_with_icp",
    "Mapper",
    "MapperConfig",
    "MappedObject",
    "MapperWarning",
    "lookup_prior",
    "StateConfig",
    "coarse_state",
    "detect_lines",
    "estimate_yaw",
    "gravity_rotation",
    "object_lines",
    "read_objects",
    "rotation_to_quaternion",
    "write_output",
]
