"""The prior file: one versioned, checksummed safetensors file per category (docs/priors.md).

Container: :mod:`prenom_warp.base.checkpoint` (format name ``prenom_warp.prior``,
arrays as safetensors tensors, the JSON document in the header metadata,
SHA-256 over the canonical JSON and every array, atomic writes).

Arrays:
    hash_table         (n_table,)   float32, float16 or uint8 (``table_dtype``)
    hash_table_offset  (L, F)       float32, only with uint8 tables
    hash_table_scale   (L, F)       float32 > 0, only with uint8 tables: entry
                       value = offset[l, f] + scale[l, f] * code (priors/quantise.py)
    mlp                (n_mlp,)     float32
                       (hash_table then mlp = ObjectField.flat_parameters())
    density_grid       (R, R, R)    float32 or float16 raw densities, R = 64
    mesh_vertices      (V, 3)       float32 in [0, 1]^3
    mesh_faces         (F, 3)       int32, or uint16 when V <= 65536

JSON document: ``category``, ``canonical_frame``, ``symmetric``,
``architecture`` (NeRFArchitecture.to_dict), ``table_dtype``,
``n_parameters``, ``n_table_parameters``, ``grid_resolution``,
``training``, ``provenance``; from version 2 ``encoding``: how each array
is stored (``ENCODING_KEYS``).

Version history: 1 -- float32/float16 tables, float32 grid, int32 faces, no
``encoding``; 2 -- ``encoding``, uint8 tables, float16 grid, uint16 faces.
Version 1 files load as they did.
"""

from __future__ import annotations

import os
import pathlib
from typing import Union

import numpy as np
import torch

from prenom_warp.base.checkpoint import read_archive, write_archive
from prenom_warp.base.errors import InputTypeError, InputValueError, PriorFileError
from prenom_warp.core.field import NeRFArchitecture
from .prior import GRID_DTYPES, TABLE_DTYPES, CategoryPrior, parameter_counts
from .quantise import TableQuantisation, dequantise_table, table_codes

__all__ = ["save_prior", "load_prior", "PRIOR_FORMAT", "PRIOR_FORMAT_VERSION", "PRIOR_SUFFIX", "ENCODING_KEYS"]

PRIOR_FORMAT = "prenom_warp.prior"
PRIOR_FORMAT_VERSION = 2
PRIOR_SUFFIX = ".safetensors"

_DOCUMENT_KEYS = {
    "category": str,
    "canonical_frame": str,
    "symmetric": bool,
    "architecture": dict,
    "table_dtype": str,
    "n_parameters": int,
    "n_table_parameters": int,
    "grid_resolution": int,
    "training": dict,
    "provenance": dict,
}
# The document's "encoding" (version 2): per array, its stored dtype and how to read it back.
_AFFINE = {"scheme": "affine", "per": "level-feature", "offset": "hash_table_offset", "scale": "hash_table_scale"}
ENCODING_KEYS = {
    "hash_table": {"float32": {}, "float16": {}, "uint8": _AFFINE},
    "density_grid": {d: {} for d in GRID_DTYPES},
    "mesh_faces": {"int32": {}, "uint16": {}},
}
_V1_TABLE_DTYPES = ("float32", "float16")


def _encoding(prior: CategoryPrior, faces_dtype: str) -> dict:
    table = {"dtype": prior.table_dtype, **ENCODING_KEYS["hash_table"][prior.table_dtype]}
    return {"hash_table": table, "density_grid": {"dtype": prior.grid_dtype}, "mesh_faces": {"dtype": faces_dtype}}


def save_prior(prior: CategoryPrior, path: Union[str, os.PathLike]) -> pathlib.Path:
    """Write ``prior`` to ``path`` (atomically; the folder is created). Returns the path."""
    if not isinstance(prior, CategoryPrior):
        raise InputTypeError(f"prior: expected a CategoryPrior, got {type(prior).__name__}")
    n_table, _ = parameter_counts(prior.architecture)
    flat = prior.parameters.numpy()
    # uint16 indices where they fit: lossless, and half the faces' bytes of a mesh under 65 537 vertices.
    faces_dtype = "uint16" if len(prior.mesh_vertices) <= 2**16 else "int32"
    if prior.table_dtype == "uint8":
        table = table_codes(flat[:n_table], prior.table_quantisation, prior.architecture.hash_grid_config())
    else:
        table = flat[:n_table].astype(np.dtype(prior.table_dtype))
    arrays = {
        "hash_table": table,
        "mlp": flat[n_table:],
        "density_grid": prior.density_grid.astype(np.dtype(prior.grid_dtype)),
        "mesh_vertices": prior.mesh_vertices,
        "mesh_faces": prior.mesh_faces.astype(np.dtype(faces_dtype)),
    }
    if prior.table_quantisation is not None:
        arrays.update(prior.table_quantisation.to_arrays())
    document = {
        "category": prior.category,
        "canonical_frame": prior.canonical_frame,
        "symmetric": prior.symmetric,
        "architecture": prior.architecture.to_dict(),
        "table_dtype": prior.table_dtype,
        "n_parameters": prior.n_parameters,
        "n_table_parameters": n_table,
        "grid_resolution": prior.grid_resolution,
        "training": prior.training,
        "provenance": prior.provenance,
        "encoding": _encoding(prior, faces_dtype),
    }
    try:
        return write_archive(path, arrays, document, format=PRIOR_FORMAT, version=PRIOR_FORMAT_VERSION)
    except InputValueError as exc:  # e.g. NaN in training/provenance
        raise InputValueError(f"save_prior({path}): {exc}") from exc


def _check_document(path: pathlib.Path, document: dict) -> None:
    for key, kind in _DOCUMENT_KEYS.items():
        if key not in document:
            raise PriorFileError(f"{path}: metadata lacks {key!r}")
        value = document[key]
        if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
            raise PriorFileError(f"{path}: metadata {key!r} must be an integer, got {value!r}")
        if kind is not int and not isinstance(value, kind):
            raise PriorFileError(f"{path}: metadata {key!r} must be a {kind.__name__}, got {type(value).__name__}")
    if document["table_dtype"] not in TABLE_DTYPES:
        raise PriorFileError(f"{path}: table_dtype {document['table_dtype']!r} is not one of {TABLE_DTYPES}")


def _file_encoding(path: pathlib.Path, document: dict, version: int) -> dict:
    """{array: dtype} of the file, from ``encoding`` (version 2) or what version 1 stored, checked."""
    if version == 1:
        if "encoding" in document or document["table_dtype"] not in _V1_TABLE_DTYPES:
            raise PriorFileError(f"{path}: a format version 1 file has {_V1_TABLE_DTYPES} tables and no 'encoding'"
                                 " (uint8 tables, float16 grids and uint16 faces need version 2)")
        return {"hash_table": document["table_dtype"], "density_grid": "float32", "mesh_faces": "int32"}
    encoding = document.get("encoding")
    if not isinstance(encoding, dict):
        raise PriorFileError(f"{path}: metadata lacks 'encoding' (required from format version 2)")
    if set(encoding) != set(ENCODING_KEYS):
        raise PriorFileError(f"{path}: 'encoding' must name exactly {sorted(ENCODING_KEYS)}, got {sorted(encoding)}")
    dtypes = {}
    for name, allowed in ENCODING_KEYS.items():
        entry = encoding[name]
        dtype = entry.get("dtype") if isinstance(entry, dict) else None
        if dtype not in allowed:
            raise PriorFileError(f"{path}: encoding of {name!r} must have a dtype of {sorted(allowed)}, got {entry!r}")
        if entry != {"dtype": dtype, **allowed[dtype]}:
            raise PriorFileError(f"{path}: encoding of {name!r} must be {({'dtype': dtype, **allowed[dtype]})!r}, got {entry!r}")
        dtypes[name] = dtype
    if dtypes["hash_table"] != document["table_dtype"]:
        raise PriorFileError(f"{path}: inconsistent header: table_dtype {document['table_dtype']!r} but the encoding"
                             f" stores the hash tables as {dtypes['hash_table']!r}")
    return dtypes


def _check_array(path: pathlib.Path, arrays: dict, name: str, dtype, shape) -> np.ndarray:
    """The array ``name`` after checking dtype and shape (None in ``shape``: any length)."""
    if name not in arrays:
        raise PriorFileError(f"{path}: array {name!r} is missing")
    a = arrays[name]
    ok_shape = a.ndim == len(shape) and all(s is None or s == n for s, n in zip(shape, a.shape))
    if a.dtype != np.dtype(dtype) or not ok_shape:
        want = tuple("n" if s is None else s for s in shape)
        raise PriorFileError(f"{path}: array {name!r} must be {np.dtype(dtype)} {want}, got {a.dtype} {a.shape}")
    return np.array(a)  # a writable copy (safetensors may hand out read-only views)


def load_prior(path: Union[str, os.PathLike]) -> CategoryPrior:
    """Read and validate a prior file.

    Checks, each failure a :class:`~prenom_warp.base.errors.PriorFileError` naming
    the file and the problem: size against the header (truncation), format
    name, format version (a newer one is refused), checksum, metadata keys
    and types, the encoding (version 2; version 1 files have none) and its
    agreement with ``table_dtype`` and the arrays present, the architecture,
    every array's dtype and shape, the parameter count against the
    architecture, and the values (finite parameters, densities >= 0, vertices
    in [0, 1]^3, face indices in range). uint8 tables are dequantised, a
    float16 grid and uint16 faces widened: the prior holds float32 parameters
    and grid and int32 faces whatever the file stores.
    """
    path = pathlib.Path(path)
    archive = read_archive(path, format=PRIOR_FORMAT, version=PRIOR_FORMAT_VERSION, error=PriorFileError)
    document, arrays = archive.document, archive.arrays
    _check_document(path, document)
    try:
        architecture = NeRFArchitecture.from_dict(document["architecture"])
    except (InputValueError, InputTypeError, TypeError) as exc:
        raise PriorFileError(f"{path}: invalid architecture ({exc})") from exc
    n_table, n_mlp = parameter_counts(architecture)
    if document["n_parameters"] != n_table + n_mlp or document["n_table_parameters"] != n_table:
        raise PriorFileError(
            f"{path}: parameter count {document['n_parameters']} ({document['n_table_parameters']} in the hash"
            f" tables) does not match the architecture's {n_table + n_mlp} ({n_table})"
        )
    encoding = _file_encoding(path, document, archive.version)
    r = document["grid_resolution"]
    table = _check_array(path, arrays, "hash_table", encoding["hash_table"], (n_table,))
    mlp = _check_array(path, arrays, "mlp", np.float32, (n_mlp,))
    grid = _check_array(path, arrays, "density_grid", encoding["density_grid"], (r, r, r)).astype(np.float32)
    vertices = _check_array(path, arrays, "mesh_vertices", np.float32, (None, 3))
    faces = _check_array(path, arrays, "mesh_faces", encoding["mesh_faces"], (None, 3)).astype(np.int32)
    quantisation = _quantisation(path, arrays, architecture, encoding["hash_table"])
    if quantisation is not None:
        table = dequantise_table(table, quantisation, architecture.hash_grid_config())
    parameters = torch.from_numpy(np.concatenate([table.astype(np.float32), mlp]))
    try:
        return CategoryPrior(
            category=document["category"],
            architecture=architecture,
            parameters=parameters,
            density_grid=grid,
            mesh_vertices=vertices,
            mesh_faces=faces,
            symmetric=document["symmetric"],
            canonical_frame=document["canonical_frame"],
            training=document["training"],
            provenance=document["provenance"],
            table_dtype=document["table_dtype"],
            table_quantisation=quantisation,
            grid_dtype=encoding["density_grid"],
        )
    except (InputValueError, InputTypeError) as exc:
        raise PriorFileError(f"{path}: {exc}") from exc


def _quantisation(path: pathlib.Path, arrays: dict, architecture, table_dtype: str):
    """The uint8 tables' TableQuantisation (None for float tables, which must come without one)."""
    names = (_AFFINE["offset"], _AFFINE["scale"])
    if table_dtype != "uint8":
        extra = [n for n in names if n in arrays]
        if extra:
            raise PriorFileError(f"{path}: inconsistent file: {table_dtype} hash tables with the uint8 arrays {extra}")
        return None
    shape = (architecture.n_levels, architecture.n_features_per_level)
    offset, scale = (_check_array(path, arrays, n, np.float32, shape) for n in names)
    try:
        return TableQuantisation(offset=offset, scale=scale)
    except (InputValueError, InputTypeError) as exc:
        raise PriorFileError(f"{path}: {exc}") from exc
