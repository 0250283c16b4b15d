"""prenom_warp: PRENOM object-level neural mapping on NVIDIA Warp kernels.

    import prenom_warp as pw
    field = pw.ObjectField(pw.NeRFArchitecture(), device="cuda")
    trainer = pw.ObjectTrainer(field, views, pw.ObjectState(T_world_object, size), pw.TrainerConfig())
    trainer.train(iterations=1000)
    mesh = pw.extract_mesh(field, resolution=256, state=trainer.state, world=True)

Public names are loaded on first use, so ``import prenom_warp`` is cheap: it
compiles no kernel, does not start Warp and does not import open3d.
Conventions (frames, depth, rays, grids): docs/design.md.
"""

from __future__ import annotations

import importlib

from .errors import DatasetError, InputTypeError, InputValueError, PrenomError, PriorFileError

__version__ = "0.1.0"

# public name -> module that defines it
_LAZY = {
    # data vocabulary
    "CameraIntrinsics": "frames",
    "Detection": "frames",
    "RGBDFrame": "frames",
    "ObjectAnnotation": "frames",
    # object NeRF
    "NeRFArchitecture": "field",
    "ObjectField": "field",
    "ObjectState": "rays",
    "TrainingView": "trainer",
    "TrainerConfig": "trainer",
    "ObjectTrainer": "trainer",
    "extract_mesh": "mesh",
    "field_density_grid": "mesh",
    # data
    "open_sequence": "datasets",
    "RaycastRenderer": "render",
    "RenderObject": "render",
    "make_shape": "shapes",
    "make_task": "tasks",
    "TaskConfig": "tasks",
    "generate_scene": "scenes",
    "write_cube_diorama": "scenes",
    # evaluation
    "reconstruction_metrics": "metrics",
    "pose_errors": "metrics",
}

__all__ = [
    "__version__",
    "PrenomError",
    "InputValueError",
    "InputTypeError",
    "PriorFileError",
    "DatasetError",
    *_LAZY,
]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'prenom_warp' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
