"""Counter-based random numbers shared by the samplers and their torch twins.

A PCG hash (O'Neill's PCG-RXS-M-XS output permutation applied to one LCG step,
as in Jarzynski & Olano, "Hash Functions for GPU Rendering", JCGT 2020) turns
(seed, index) into a uniform float in [0, 1) without any per-thread state, so a
kernel and :mod:`prenom_warp.reference._random` produce bit-identical numbers
for the same (seed, index). Sample ``j`` of ray ``r`` uses
``index = r * n_samples + j`` (uint32 wrap-around).
"""

from __future__ import annotations

import warp as wp

# All arithmetic below is uint32 with wrap-around, so every constant is typed.
_LCG_MUL = wp.constant(wp.uint32(747796405))
_LCG_INC = wp.constant(wp.uint32(2891336453))
_RXS_MUL = wp.constant(wp.uint32(277803737))
# 24 random bits scaled by 2^-24: exact in float32, and the result is < 1.
_INV_2_24 = wp.constant(1.0 / 16777216.0)


@wp.func
def pcg_hash(x: wp.uint32) -> wp.uint32:
    """PCG-RXS-M-XS hash of a 32-bit word."""
    state = x * _LCG_MUL + _LCG_INC
    word = ((state >> ((state >> wp.uint32(28)) + wp.uint32(4))) ^ state) * _RXS_MUL
    return (word >> wp.uint32(22)) ^ word


@wp.func
def uniform01(seed: wp.uint32, index: wp.uint32) -> float:
    """A uniform float32 in [0, 1) for draw ``index`` of stream ``seed``."""
    bits = pcg_hash(pcg_hash(seed) + index) >> wp.uint32(8)
    return wp.float32(bits) * _INV_2_24


@wp.kernel
def uniform01_kernel(seed: wp.uint32, index: wp.array(dtype=wp.int64), out: wp.array(dtype=float)):
    """out[i] = uniform01(seed, index[i] mod 2^32): the test hook for the bit-exact twin.

    ``index`` is int64 because torch has no uint32 tensors Warp can view.
    """
    i = wp.tid()
    out[i] = uniform01(seed, wp.uint32(index[i] & wp.int64(0xFFFFFFFF)))
