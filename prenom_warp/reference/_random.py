"""Pure-torch twin of :mod:`prenom_warp.kernels.random`, bit-exact.

uint32 wrap-around arithmetic is emulated in int64 with ``& 0xFFFFFFFF`` after
every step that can overflow 32 bits (each product stays below 2^63: a 32-bit
word times a 30-bit constant).
"""

from __future__ import annotations

import torch

_MASK = 0xFFFFFFFF
_LCG_MUL = 747796405
_LCG_INC = 2891336453
_RXS_MUL = 277803737
_INV_2_24 = 1.0 / 16777216.0

__all__ = ["pcg_hash", "uniform01"]


def pcg_hash(x: torch.Tensor) -> torch.Tensor:
    """PCG-RXS-M-XS hash of 32-bit words held in an int64 tensor (any shape)."""
    state = (x * _LCG_MUL + _LCG_INC) & _MASK
    word = (((state >> ((state >> 28) + 4)) ^ state) * _RXS_MUL) & _MASK
    return (word >> 22) ^ word


def uniform01(seed: int, index: torch.Tensor) -> torch.Tensor:
    """Uniform float32 in [0, 1) for draws ``index`` (int64, any shape) of stream ``seed``.

    Equal bit for bit to ``kernels.random.uniform01(seed, index mod 2^32)``.
    """
    seed_hash = pcg_hash(torch.tensor(seed & _MASK, dtype=torch.int64, device=index.device))
    bits = pcg_hash((seed_hash + (index & _MASK)) & _MASK) >> 8
    # bits < 2^24: exact in float32, and so is the scaling by 2^-24.
    return bits.to(torch.float32) * _INV_2_24
