"""The in-memory category prior (paper, Sec. III-A): architecture alpha_k, parameters theta_k,
prior density grid F_k and normalised prior mesh M_k, plus how it was made.

Frames and units follow docs/design.md: the grid holds raw densities (per
unit length of the normalised object frame) over the unit cube, vertex-aligned
and indexed ``[ix, iy, iz]``; the mesh is marching cubes on that grid at the
threshold (raw density 2.0 by default) with vertices in ``[0, 1]^3``.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Optional

import numpy as np
import torch

from prenom_warp.base.errors import InputTypeError, InputValueError
from prenom_warp.core.field import NeRFArchitecture, ObjectField
from prenom_warp.core.mesh import DEFAULT_MESH_THRESHOLD, field_density_grid, mesh_density_grid
from .quantise import TableQuantisation, dequantise_table, quantise_table, table_codes

__all__ = [
    "CategoryPrior",
    "build_prior",
    "rebuild_prior_mesh",
    "parameter_counts",
    "canonical_frame_of",
    "CANONICAL_FRAME_RULE",
    "compress_prior",
    "TableQuantisation",
    "TABLE_DTYPES",
    "GRID_DTYPES",
    "DEFAULT_GRID_RESOLUTION",
]

# The project's one canonical-frame rule (docs/shapes.md), stored with every prior.
CANONICAL_FRAME_RULE = (
    "prenom_warp shapes frame: origin at the centre of the object's box, axes along the box edges,"
    " +z up, the user on the -x side looking along +x (+y is the user's left)"
)
DEFAULT_GRID_RESOLUTION = 64  # R of the prior density grid (paper, IV-A)
# Storage precision of the hash tables (the MLP is always float32): float16 halves the file
# (tiny-cuda-nn trains hash tables in half precision too), uint8 (affine codes per level and
# feature, priors/quantise.py) halves it again; docs/priors.md.
TABLE_DTYPES = ("float32", "float16", "uint8")
# Storage precision of the density grid F_k: float16 halves its 1 MiB (64^3 float32).
GRID_DTYPES = ("float32", "float16")
_CATEGORY_NAME = re.compile(r"^[a-z0-9][a-z0-9_\-]{0,63}$")


def parameter_counts(architecture: NeRFArchitecture) -> tuple[int, int]:
    """(n_table, n_mlp): lengths of the hash-table and MLP parts of ObjectField.flat_parameters()."""
    n_table = architecture.hash_grid_config().n_params
    widths = [architecture.n_levels * architecture.n_features_per_level]
    widths += [architecture.n_neurons] * architecture.n_hidden_layers + [4]
    return n_table, sum(a * b for a, b in zip(widths[:-1], widths[1:]))


def canonical_frame_of(category: str) -> tuple[str, bool]:
    """(canonical_frame text, rotationally symmetric) of one of the nine categories."""
    from prenom_warp.data.shapes import category_spec

    spec = category_spec(category)
    return f"{CANONICAL_FRAME_RULE}; +x: {spec.forward}", bool(spec.rotationally_symmetric)


def _round_table(parameters: torch.Tensor, architecture: NeRFArchitecture, table_dtype: str):
    """(parameters with the tables as stored in ``table_dtype``, their TableQuantisation or None)."""
    n_table, _ = parameter_counts(architecture)
    if table_dtype == "float32":
        return parameters, None
    out = parameters.clone()
    if table_dtype == "float16":
        out[:n_table] = out[:n_table].to(torch.float16).to(torch.float32)
        return out, None
    config = architecture.hash_grid_config()
    codes, quant = quantise_table(parameters[:n_table].numpy(), config)
    out[:n_table] = torch.from_numpy(dequantise_table(codes, quant, config))
    return out, quant


def _round_grid(grid: np.ndarray, grid_dtype: str) -> np.ndarray:
    if grid_dtype == "float32":
        return grid
    top = float(np.finfo(np.float16).max)
    if grid.size and float(grid.max()) > top:
        raise InputValueError(
            f"density_grid: its largest density {float(grid.max()):.4g} is above float16's {top:.0f};"
            " keep grid_dtype='float32' for this prior"
        )
    return grid.astype(np.float16).astype(np.float32)


@dataclasses.dataclass
class CategoryPrior:
    """A category's prior: initial NeRF parameters, density grid and normalised mesh.

    Attributes:
        category: the label (e.g. "mug"), lowercase letters, digits, "_" or "-".
        architecture: the NeRF's architecture (and its training hyper-parameters).
        parameters: (n_parameters,) float32 CPU tensor, ObjectField.flat_parameters()
            order (hash tables, then the MLP's weights).
        density_grid: (R, R, R) float32 raw densities >= 0 over [0, 1]^3 (R = 64).
        mesh_vertices: (V, 3) float32 in [0, 1]^3 (normalised object frame).
        mesh_faces: (F, 3) int32 vertex indices, outward winding.
        symmetric: rotationally symmetric category (the yaw search is skipped).
        canonical_frame: the object-frame convention the prior was trained in.
        training: hyper-parameters of the run (JSON-safe).
        provenance: command, commit, seed, task count, duration, device (JSON-safe).
        table_dtype: storage precision of the hash tables in the file ("float32",
            "float16" or "uint8"); with "float16" the table values must already be
            float16 numbers, with "uint8" values ``offset + scale * code`` of
            ``table_quantisation`` (build_prior and compress_prior round them),
            so a file round trip is exact.
        table_quantisation: the uint8 tables' per level and feature affine
            parameters (TableQuantisation); None for float tables.
        grid_dtype: storage precision of the density grid ("float32" or
            "float16"; with "float16" the grid must hold float16 numbers).
    """

    category: str
    architecture: NeRFArchitecture
    parameters: torch.Tensor
    density_grid: np.ndarray
    mesh_vertices: np.ndarray
    mesh_faces: np.ndarray
    symmetric: bool
    canonical_frame: str
    training: dict = dataclasses.field(default_factory=dict)
    provenance: dict = dataclasses.field(default_factory=dict)
    table_dtype: str = "float32"
    table_quantisation: Optional[TableQuantisation] = None
    grid_dtype: str = "float32"

    def __post_init__(self):
        if not isinstance(self.category, str) or not _CATEGORY_NAME.match(self.category):
            raise InputValueError(f"category: expected a lowercase label ([a-z0-9_-], <= 64 chars), got {self.category!r}")
        if not isinstance(self.architecture, NeRFArchitecture):
            raise InputTypeError(f"architecture: expected a NeRFArchitecture, got {type(self.architecture).__name__}")
        if self.table_dtype not in TABLE_DTYPES:
            raise InputValueError(f"table_dtype: expected one of {TABLE_DTYPES}, got {self.table_dtype!r}")
        if self.grid_dtype not in GRID_DTYPES:
            raise InputValueError(f"grid_dtype: expected one of {GRID_DTYPES}, got {self.grid_dtype!r}")
        if (self.table_dtype == "uint8") != (self.table_quantisation is not None):
            raise InputValueError("table_quantisation: required with table_dtype 'uint8' and only then")
        if self.table_quantisation is not None and not isinstance(self.table_quantisation, TableQuantisation):
            raise InputTypeError(f"table_quantisation: expected a TableQuantisation, got {type(self.table_quantisation).__name__}")
        self._check_parameters()
        self._check_grid()
        self._check_mesh()
        if not isinstance(self.symmetric, (bool, np.bool_)):
            raise InputTypeError(f"symmetric: expected a bool, got {type(self.symmetric).__name__}")
        self.symmetric = bool(self.symmetric)
        if not isinstance(self.canonical_frame, str) or not self.canonical_frame:
            raise InputValueError("canonical_frame: expected a non-empty description")
        for name in ("training", "provenance"):
            if not isinstance(getattr(self, name), dict):
                raise InputTypeError(f"{name}: expected a dict, got {type(getattr(self, name)).__name__}")

    def _check_parameters(self) -> None:
        p = self.parameters
        if not isinstance(p, torch.Tensor) or p.dtype != torch.float32 or p.ndim != 1:
            raise InputTypeError(f"parameters: expected a 1-D float32 torch tensor, got {_describe(p)}")
        n_table, n_mlp = parameter_counts(self.architecture)
        if p.numel() != n_table + n_mlp:
            raise InputValueError(
                f"parameters: {p.numel()} values, but the architecture has {n_table + n_mlp}"
                f" ({n_table} hash-table + {n_mlp} MLP)"
            )
        self.parameters = p.detach().cpu().contiguous()
        if not bool(torch.isfinite(self.parameters).all()):
            raise InputValueError("parameters: contain NaN or infinity")
        if self.table_dtype == "float16":
            table = self.parameters[:n_table]
            if not torch.equal(table.to(torch.float16).to(torch.float32), table):
                raise InputValueError(
                    "parameters: table_dtype is float16 but the hash tables are not float16 values"
                    " (build the prior with table_dtype='float16', which rounds them)"
                )
        if self.table_dtype == "uint8":
            try:
                table_codes(self.parameters[:n_table].numpy(), self.table_quantisation, self.architecture.hash_grid_config())
            except InputValueError as exc:
                raise InputValueError(f"parameters: table_dtype is uint8 but {exc} (use compress_prior)") from None

    def _check_grid(self) -> None:
        g = self.density_grid
        if not isinstance(g, np.ndarray) or g.dtype != np.float32 or g.ndim != 3 or len(set(g.shape)) != 1 or g.shape[0] < 2:
            raise InputValueError(f"density_grid: expected a cubic (R, R, R) float32 array, got {_describe(g)}")
        if not np.all(np.isfinite(g)) or np.any(g < 0):
            raise InputValueError("density_grid: raw densities must be finite and >= 0")
        self.density_grid = np.ascontiguousarray(g)
        if self.grid_dtype == "float16" and not np.array_equal(g.astype(np.float16).astype(np.float32), g):
            raise InputValueError("density_grid: grid_dtype is float16 but the grid holds values that are not float16"
                                  " numbers (or are above float16's range)")

    def _check_mesh(self) -> None:
        v, f = self.mesh_vertices, self.mesh_faces
        if not isinstance(v, np.ndarray) or v.dtype != np.float32 or v.ndim != 2 or v.shape[1] != 3:
            raise InputValueError(f"mesh_vertices: expected (V, 3) float32, got {_describe(v)}")
        if not isinstance(f, np.ndarray) or f.dtype != np.int32 or f.ndim != 2 or f.shape[1] != 3:
            raise InputValueError(f"mesh_faces: expected (F, 3) int32, got {_describe(f)}")
        if not np.all(np.isfinite(v)) or np.any(v < 0.0) or np.any(v > 1.0):
            raise InputValueError("mesh_vertices: must be finite and inside [0, 1]^3 (the normalised object frame)")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise InputValueError(f"mesh_faces: indices must be in [0, {len(v)})")
        self.mesh_vertices, self.mesh_faces = np.ascontiguousarray(v), np.ascontiguousarray(f)

    @property
    def n_parameters(self) -> int:
        return int(self.parameters.numel())

    @property
    def grid_resolution(self) -> int:
        return int(self.density_grid.shape[0])

    def mesh(self, size=None):
        """The prior mesh M_k as a ``trimesh.Trimesh``: in the normalised frame ([0, 1]^3),
        or, given a box ``size`` (3,) in metres, in the object frame ((x_n - 1/2) * size)."""
        import trimesh

        vertices = self.mesh_vertices.astype(np.float64)
        if size is not None:
            from prenom_warp.core.rays import normalised_to_object

            vertices = normalised_to_object(vertices, size)
        return trimesh.Trimesh(vertices=vertices, faces=self.mesh_faces.astype(np.int64), process=False)

    def make_field(self, device=None, use_reference: bool = False) -> ObjectField:
        """A new ObjectField of the prior's architecture loaded with its parameters (CPU when None)."""
        field = ObjectField(self.architecture, device=device, use_reference=use_reference)
        field.load_flat_parameters(self.parameters)
        return field

    def density_grid_tensor(self, device=None) -> torch.Tensor:
        """The density grid as a (R, R, R) float32 tensor (e.g. ObjectTrainer's ``density_grid``)."""
        return torch.from_numpy(self.density_grid.copy()).to(device if device is not None else "cpu")


def _describe(value) -> str:
    if isinstance(value, (np.ndarray, torch.Tensor)):
        return f"{value.dtype} {tuple(value.shape)}"
    return type(value).__name__


@torch.no_grad()
def build_prior(
    field: ObjectField,
    category: str,
    *,
    training: Optional[dict] = None,
    provenance: Optional[dict] = None,
    grid_resolution: int = DEFAULT_GRID_RESOLUTION,
    threshold: float = DEFAULT_MESH_THRESHOLD,
    table_dtype: str = "float32",
    grid_dtype: str = "float32",
    symmetric: Optional[bool] = None,
    canonical_frame: Optional[str] = None,
    close_box_faces: bool = True,
) -> CategoryPrior:
    """The prior artefacts of a (meta-)trained field: F_k and M_k (paper, "Normalized mesh generation").

    Args:
        field: the network with the meta-learned parameters (not modified).
        category: the label; one of the nine categories gives ``symmetric``
            and ``canonical_frame`` from prenom_warp.data.shapes.
        training, provenance: JSON-safe dicts stored with the prior.
        grid_resolution: R of F_k (paper: 64).
        threshold: marching-cubes level on raw density (authors: 2.0); the
            value is recorded in ``training["mesh_threshold"]``.
        table_dtype: "float16" rounds the hash tables to float16, "uint8"
            quantises them (priors/quantise.py), *before* the grid and the
            mesh are computed, so the stored grid and mesh are exactly those
            of the stored parameters.
        grid_dtype: "float16" rounds F_k to float16 before M_k is meshed
            (InputValueError where a density is above float16's range).
        symmetric, canonical_frame: required for a category outside the nine.
        close_box_faces: mesh M_k closed where the density reaches the unit
            cube's faces (``mesh_density_grid(close_box_faces=True)``; recorded in
            ``training["mesh_close_box_faces"]``). The normalised frame is the
            object's tight box, so the category's shapes touch all six faces,
            and an open mesh lacks every surface that lies on one: a book's
            prior (a slab filling its box) kept only its rims, a keyboard's
            lacked its bottom. False: open there.

    Raises:
        InputValueError: the prior's density never crosses ``threshold``
            (no surface: train longer, or lower the threshold).
    """
    if not isinstance(field, ObjectField):
        raise InputTypeError(f"field: expected an ObjectField, got {type(field).__name__}")
    if table_dtype not in TABLE_DTYPES:
        raise InputValueError(f"table_dtype: expected one of {TABLE_DTYPES}, got {table_dtype!r}")
    if grid_dtype not in GRID_DTYPES:
        raise InputValueError(f"grid_dtype: expected one of {GRID_DTYPES}, got {grid_dtype!r}")
    if symmetric is None or canonical_frame is None:
        frame, sym = canonical_frame_of(category)
        canonical_frame = frame if canonical_frame is None else canonical_frame
        symmetric = sym if symmetric is None else symmetric
    parameters, quantisation = _round_table(field.flat_parameters().cpu(), field.architecture, table_dtype)
    work = ObjectField(field.architecture, device=field.device, use_reference=field.use_reference)
    work.load_flat_parameters(parameters)
    grid = _round_grid(field_density_grid(work, grid_resolution).cpu().numpy(), grid_dtype)
    vertices, faces = mesh_density_grid(grid, threshold, close_box_faces=close_box_faces)  # M_k = MC(F_k)
    training = dict(training or {})
    training["mesh_threshold"] = float(threshold)
    training["mesh_close_box_faces"] = bool(close_box_faces)
    return CategoryPrior(
        category=category,
        architecture=field.architecture,
        parameters=parameters,
        density_grid=grid,
        mesh_vertices=vertices.astype(np.float32),
        mesh_faces=faces.astype(np.int32),
        symmetric=bool(symmetric),
        canonical_frame=canonical_frame,
        training=training,
        provenance=dict(provenance or {}),
        table_dtype=table_dtype,
        table_quantisation=quantisation,
        grid_dtype=grid_dtype,
    )


def _max_relative_change(new: np.ndarray, old: np.ndarray) -> float:
    # Over densities in float16's normal range: smaller ones (sigma * step ~ 1e-6 and less, no
    # weight in any sample or mesh) become float16 subnormals or 0, a relative change of up to 1.
    keep = old >= np.finfo(np.float16).tiny
    return float(np.max(np.abs(new[keep] - old[keep]) / old[keep])) if keep.any() else 0.0


def compress_prior(prior: CategoryPrior, *, table_dtype: str = "uint8", grid_dtype: Optional[str] = None,
                   note: Optional[dict] = None) -> CategoryPrior:
    """The same prior with its hash tables (and optionally F_k) stored in another precision.

    The tables are re-encoded from the prior's values: "uint8" quantises them
    per level and feature (priors/quantise.py; a uint8 prior keeps its
    quantisation, so compressing twice changes nothing), "float16" rounds them,
    "float32" keeps the values. ``grid_dtype`` "float16" rounds F_k (None:
    keep the prior's). M_k and F_k are *not* computed again: they stay those
    of the prior's (finer) parameters, which the mapper uses as F_k and M_k
    as before; the field of the stored tables is what training starts from.
    The rms and largest change of the tables and of the grid are appended,
    with ``note`` (JSON-safe), to ``provenance["encodings"]``.

    Raises:
        InputValueError: an unknown dtype, or a grid above float16's range.
    """
    if not isinstance(prior, CategoryPrior):
        raise InputTypeError(f"prior: expected a CategoryPrior, got {type(prior).__name__}")
    if table_dtype not in TABLE_DTYPES:
        raise InputValueError(f"table_dtype: expected one of {TABLE_DTYPES}, got {table_dtype!r}")
    grid_dtype = prior.grid_dtype if grid_dtype is None else grid_dtype
    if grid_dtype not in GRID_DTYPES:
        raise InputValueError(f"grid_dtype: expected one of {GRID_DTYPES}, got {grid_dtype!r}")
    if table_dtype == prior.table_dtype:  # already stored so: unchanged (a uint8 prior keeps its codes)
        parameters, quantisation = prior.parameters, prior.table_quantisation
    else:
        parameters, quantisation = _round_table(prior.parameters, prior.architecture, table_dtype)
    grid = _round_grid(prior.density_grid, grid_dtype)
    n_table, _ = parameter_counts(prior.architecture)
    change = (parameters[:n_table] - prior.parameters[:n_table]).double()
    record = {
        "table_dtype": [prior.table_dtype, table_dtype],
        "grid_dtype": [prior.grid_dtype, grid_dtype],
        "table_rms_change": float(change.pow(2).mean().sqrt()) if n_table else 0.0,
        "table_max_change": float(change.abs().max()) if n_table else 0.0,
        "grid_max_relative_change": _max_relative_change(grid, prior.density_grid),
        **dict(note or {}),
    }
    provenance = dict(prior.provenance or {})
    provenance["encodings"] = list(provenance.get("encodings", [])) + [record]
    return dataclasses.replace(prior, parameters=parameters, density_grid=grid, provenance=provenance,
                               table_dtype=table_dtype, table_quantisation=quantisation, grid_dtype=grid_dtype)


def rebuild_prior_mesh(prior: CategoryPrior, *, close_box_faces: bool = True, note: Optional[dict] = None) -> CategoryPrior:
    """The same prior with M_k meshed again from its stored grid F_k (e.g. closed at the box's faces).

    Marching cubes on ``prior.density_grid`` at the prior's
    ``training["mesh_threshold"]`` (the paper's M_k = MC(F_k)); parameters,
    grid, architecture and history are kept as they are. The grid is used
    rather than the field evaluated again, so the mesh belongs to the stored
    grid exactly: a GPU-trained prior's field evaluated on the CPU differs
    from its stored grid by float round-off, which the exponential density
    amplifies (up to 7 % relative in the shipped mouse's densest voxels).
    ``note`` (JSON-safe) is appended to ``provenance["mesh_rebuilds"]``, so
    the file says when and why its mesh changed.
    """
    if not isinstance(prior, CategoryPrior):
        raise InputTypeError(f"prior: expected a CategoryPrior, got {type(prior).__name__}")
    threshold = float((prior.training or {}).get("mesh_threshold", DEFAULT_MESH_THRESHOLD))
    vertices, faces = mesh_density_grid(prior.density_grid, threshold, close_box_faces=close_box_faces)
    training = dict(prior.training or {})
    training["mesh_close_box_faces"] = bool(close_box_faces)
    provenance = dict(prior.provenance or {})
    provenance["mesh_rebuilds"] = list(provenance.get("mesh_rebuilds", [])) + [
        {"close_box_faces": bool(close_box_faces), **dict(note or {})}
    ]
    return dataclasses.replace(
        prior,
        mesh_vertices=vertices.astype(np.float32),
        mesh_faces=faces.astype(np.int32),
        training=training,
        provenance=provenance,
    )
