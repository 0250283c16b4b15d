"""Category priors: meta-learned NeRF initialisations with their density grid and mesh.

Public API (docs/priors.md; the mapper loads priors through these names only):

- :class:`CategoryPrior`: category, architecture, parameters (flat float32),
  density_grid (64^3 raw densities), mesh_vertices / mesh_faces (normalised
  frame), symmetric, canonical_frame, training, provenance; ``mesh()``,
  ``make_field(device)``, ``density_grid_tensor(device)``.
- :func:`build_prior`: the grid and mesh of a trained field;
  :func:`rebuild_prior_mesh`: the same prior meshed again from its stored grid;
  :func:`compress_prior`: the same prior with uint8 tables (and a float16 grid).
- :func:`save_prior` / :func:`load_prior`: the versioned, checksummed
  safetensors file (:mod:`.format`); every problem is a PriorFileError.
- :func:`find_prior` / :func:`available_priors`: lookup by label in user
  folders, $PRENOM_PRIOR_PATH, then the shipped collection :data:`DATA_DIR`.
- :func:`contact_sheet`, :func:`plot_curves`: pictures (:mod:`.preview`).

Importing this package compiles no kernel.
"""

from .collection import DATA_DIR, available_priors, find_prior, prior_filename, search_folders
from .format import PRIOR_FORMAT, PRIOR_FORMAT_VERSION, PRIOR_SUFFIX, load_prior, save_prior
from .preview import contact_sheet, plot_curves, render_prior
from .prior import (
    CANONICAL_FRAME_RULE,
    DEFAULT_GRID_RESOLUTION,
    GRID_DTYPES,
    TABLE_DTYPES,
    CategoryPrior,
    TableQuantisation,
    build_prior,
    compress_prior,
    canonical_frame_of,
    rebuild_prior_mesh,
    parameter_counts,
)

__all__ = [
    "CategoryPrior",
    "build_prior",
    "rebuild_prior_mesh",
    "compress_prior",
    "TableQuantisation",
    "save_prior",
    "load_prior",
    "find_prior",
    "available_priors",
    "search_folders",
    "prior_filename",
    "parameter_counts",
    "canonical_frame_of",
    "contact_sheet",
    "plot_curves",
    "render_prior",
    "DATA_DIR",
    "PRIOR_FORMAT",
    "PRIOR_FORMAT_VERSION",
    "PRIOR_SUFFIX",
    "CANONICAL_FRAME_RULE",
    "DEFAULT_GRID_RESOLUTION",
    "TABLE_DTYPES",
    "GRID_DTYPES",
]
