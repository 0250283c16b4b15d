"""8-bit storage of a prior's hash tables: affine uint8 codes per level and feature (docs/priors.md).

For level l and feature f of the hash grid, the table's values are stored as
codes c in 0..255 with ``value = offset[l, f] + scale[l, f] * c`` (numpy
float32 arithmetic, the same on every machine), ``offset`` the slice's
minimum and ``scale`` its range / 255, so a value moves by at most
``scale / 2``. Per level because the levels' ranges differ by up to two
orders of magnitude (coarse dense levels carry the shape, fine hashed ones
small corrections); per feature too because the two features of a level
differ in range as well (on the shipped priors it lowers the tables' rms
error by 11-14 % at no cost but 128 bytes).

The table of ObjectField.flat_parameters() is entry-major: entry i of level l
holds its F features at ``(offsets[l] + i) * F + f`` (HashGridLayout).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from prenom_warp.base.errors import InputTypeError, InputValueError

__all__ = ["TableQuantisation", "quantise_table", "dequantise_table", "table_codes", "N_CODES"]

N_CODES = 256  # uint8


@dataclasses.dataclass(frozen=True, eq=False)
class TableQuantisation:
    """Per level and feature affine parameters of uint8 hash tables.

    Attributes:
        offset: (n_levels, F) float32, the value of code 0 (the slice's minimum).
        scale: (n_levels, F) float32 > 0, the step between codes.
    """

    offset: np.ndarray
    scale: np.ndarray

    def __post_init__(self):
        for name in ("offset", "scale"):
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.dtype != np.float32 or a.ndim != 2:
                raise InputTypeError(f"TableQuantisation.{name}: expected a (n_levels, F) float32 array, got {_describe(a)}")
            if not np.all(np.isfinite(a)):
                raise InputValueError(f"TableQuantisation.{name}: contains NaN or infinity")
        if self.offset.shape != self.scale.shape:
            raise InputValueError(f"TableQuantisation: offset {self.offset.shape} and scale {self.scale.shape} differ in shape")
        if np.any(self.scale <= 0):
            raise InputValueError("TableQuantisation.scale: every step must be > 0")

    def __eq__(self, other) -> bool:
        return (isinstance(other, TableQuantisation) and self.offset.tobytes() == other.offset.tobytes()
                and self.scale.tobytes() == other.scale.tobytes() and self.offset.shape == other.offset.shape)

    def to_arrays(self) -> dict:
        return {"hash_table_offset": np.ascontiguousarray(self.offset), "hash_table_scale": np.ascontiguousarray(self.scale)}


def _describe(value) -> str:
    return f"{value.dtype} {value.shape}" if isinstance(value, np.ndarray) else type(value).__name__


def _levels(table: np.ndarray, config):
    """(level, (n_entries, F) view of that level's slice of ``table``) for every level."""
    layout, F = config.layout, config.n_features_per_level
    if table.ndim != 1 or table.size != layout.n_params:
        raise InputValueError(f"table: expected ({layout.n_params},) values for this hash grid, got {table.shape}")
    rows = table.reshape(-1, F)
    for level, (first, n) in enumerate(zip(layout.offsets, layout.n_entries)):
        yield level, rows[first : first + n]


def _check_shape(quant: TableQuantisation, config) -> None:
    want = (config.n_levels, config.n_features_per_level)
    if quant.offset.shape != want:
        raise InputValueError(f"TableQuantisation: expected (n_levels, F) = {want} parameters, got {quant.offset.shape}")


def quantise_table(table: np.ndarray, config) -> tuple[np.ndarray, TableQuantisation]:
    """(codes, quantisation) of a float32 (n_params,) hash table of the grid ``config`` (HashGridConfig)."""
    table = np.asarray(table, dtype=np.float32)
    if not np.all(np.isfinite(table)):
        raise InputValueError("table: contains NaN or infinity")
    offset = np.zeros((config.n_levels, config.n_features_per_level), np.float32)
    scale = np.ones_like(offset)  # a constant slice keeps step 1: every value is code 0
    for level, rows in _levels(table, config):
        lo, hi = rows.min(axis=0), rows.max(axis=0)
        offset[level] = lo
        span = (hi.astype(np.float64) - lo) / (N_CODES - 1)
        scale[level] = np.where(span > 0, span, 1.0).astype(np.float32)
    quant = TableQuantisation(offset=offset, scale=scale)
    return _codes(table, quant, config), quant


def _codes(table: np.ndarray, quant: TableQuantisation, config) -> np.ndarray:
    codes = np.empty(table.shape, np.uint8)
    out = codes.reshape(-1, config.n_features_per_level)
    for level, rows in _levels(table, config):
        first = config.layout.offsets[level]
        c = np.rint((rows.astype(np.float64) - quant.offset[level]) / quant.scale[level])
        out[first : first + len(rows)] = np.clip(c, 0, N_CODES - 1)
    return codes


def dequantise_table(codes: np.ndarray, quant: TableQuantisation, config) -> np.ndarray:
    """The float32 (n_params,) table of uint8 ``codes``: ``offset[l, f] + scale[l, f] * code``."""
    if not isinstance(codes, np.ndarray) or codes.dtype != np.uint8:
        raise InputTypeError(f"codes: expected a uint8 array, got {_describe(codes)}")
    _check_shape(quant, config)
    table = np.empty(codes.shape, np.float32)
    out = table.reshape(-1, config.n_features_per_level)
    for level, rows in _levels(codes, config):
        first = config.layout.offsets[level]
        # float32 throughout: the product and the sum are rounded the same way on every machine.
        out[first : first + len(rows)] = quant.offset[level] + quant.scale[level] * rows.astype(np.float32)
    return table


def table_codes(table: np.ndarray, quant: TableQuantisation, config) -> np.ndarray:
    """The uint8 codes of a table whose values are exactly ``dequantise_table`` values of ``quant``.

    Raises:
        InputValueError: some value is not ``offset + scale * code`` for a code in 0..255
            (a table not quantised with ``quant``).
    """
    table = np.asarray(table, dtype=np.float32)
    _check_shape(quant, config)
    codes = _codes(table, quant, config)
    if not np.array_equal(dequantise_table(codes, quant, config), table):
        raise InputValueError("table: values are not uint8 codes of the table's quantisation (quantise it first)")
    return codes
