"""Shapes of the paper's nine categories: canonical frames, procedural families, user meshes.

- :mod:`.categories`: :class:`CategorySpec` per category (mean size, what +x
  means, rotational symmetry); the one frame rule is in docs/shapes.md.
- :mod:`.generators`: :func:`make_shape`, four or five procedural families per
  category (:data:`FAMILIES`, the "classic" one first), watertight face-coloured
  meshes built from signed-distance parts (:mod:`.sdf`).
- :mod:`.source`: :class:`ProceduralShapes`, :class:`MeshFolderShapes` (user
  folders incl. ShapeNet's layout) and the seeded 95/5 :func:`split_instances`.

Importing this package loads neither Warp nor scikit-image.
"""

from .categories import CATEGORIES, CATEGORY_NAMES, SHAPENET_SYNSETS, CategorySpec, category_spec
from .generators import CLASSIC, FAMILIES, GENERATORS, check_family, make_shape, shape_parts
from .source import (
    TEST_FRACTION,
    MeshFolderShapes,
    ProceduralShapes,
    ShapeSource,
    canonical_rotation,
    normalize_mesh,
    split_instances,
)

__all__ = [
    "CATEGORIES",
    "CATEGORY_NAMES",
    "SHAPENET_SYNSETS",
    "CategorySpec",
    "category_spec",
    "GENERATORS",
    "CLASSIC",
    "FAMILIES",
    "check_family",
    "make_shape",
    "shape_parts",
    "TEST_FRACTION",
    "ShapeSource",
    "ProceduralShapes",
    "MeshFolderShapes",
    "canonical_rotation",
    "normalize_mesh",
    "split_instances",
]
