"""Multiresolution hash encoding kernels (Instant-NGP, tiny-cuda-nn layout).

One thread per (level, point): ``wp.tid()`` gives ``(level, point)`` so the
threads of a warp work on consecutive points of *one* level and their table
reads stay inside that level's table, the cache-friendly order tiny-cuda-nn
uses. The index arithmetic follows tiny-cuda-nn's ``grid_index``: uint32
throughout, wrap-around on overflow, then ``% n_entries``.

The kernels are generic over the feature vector type ``vector(F, float32)``
(``F = n_features_per_level``); the overloads for every F tiny-cuda-nn
supports (1, 2, 4, 8) are declared here so the module hash, and so the
compiled cache entry, does not depend on which F is launched first.
Declaring overloads compiles nothing.

Layouts (see ``prenom_warp/ops/hash_encoding.py``):
    params: (n_entries_total,) of vector(F), entry ``offset_l + e`` of level l.
    out, grad_out: (n_points, n_levels) of vector(F), i.e. the float tensor
    (n_points, n_levels * F) with feature f of level l at column l * F + f.
"""

from __future__ import annotations

from typing import Any

import warp as wp

# Kernels here are differentiated by hand (the backward kernel); Warp's adjoint
# code would only cost compile time.
wp.set_module_options({"enable_backward": False})

# tiny-cuda-nn's spatial hash primes (coherent_prime_hash; the x prime is 1).
HASH_PRIME_Y = wp.constant(wp.uint32(2654435761))
HASH_PRIME_Z = wp.constant(wp.uint32(805459861))

# |pos| < 2^31 is the range where floor(pos) converts to int32 exactly; it is
# False for NaN and inf, so non-finite points fall out of the same test.
INT32_RANGE = wp.constant(wp.float32(2147483648.0))

SUPPORTED_FEATURES = (1, 2, 4, 8)


@wp.struct
class HashLevel:
    """Per-level layout, precomputed on the host (ops/hash_encoding.py)."""

    scale: wp.float32  # x * scale + 0.5 maps [0, 1] onto the level's grid
    resolution: wp.uint32  # vertices per axis, ceil(scale) + 1
    n_entries: wp.uint32  # table entries of the level (vector(F) each)
    offset: wp.int32  # first entry of the level in the flat table
    dense: wp.int32  # 1: index = x + y*res + z*res^2, 0: spatial hash


@wp.func_native("return fmaf(a, b, c);")
def fma32(a: wp.float32, b: wp.float32, c: wp.float32) -> wp.float32:
    """a * b + c rounded once; spelled out so CPU and CUDA agree (nvcc would
    contract ``x * scale + 0.5`` into an fma, the CPU compiler would not)."""
    ...


@wp.func
def grid_position(level: HashLevel, x: wp.vec3) -> wp.vec3:
    """Position in grid units, tcnn's fmaf(scale, x, 0.5f) per axis."""
    return wp.vec3(fma32(level.scale, x[0], 0.5), fma32(level.scale, x[1], 0.5), fma32(level.scale, x[2], 0.5))


@wp.func
def in_grid_range(pos: wp.vec3) -> bool:
    return abs(pos[0]) < INT32_RANGE and abs(pos[1]) < INT32_RANGE and abs(pos[2]) < INT32_RANGE


@wp.func
def grid_coord(integral: wp.float32) -> wp.uint32:
    # int32 -> uint32 wraps negatives like tiny-cuda-nn's (uint32_t)(int)floorf(pos).
    return wp.uint32(wp.int32(integral))


@wp.func
def locate(level: HashLevel, x: wp.vec3):
    """(valid, cell, frac): the point's cell (lower corner, uint32 per axis) and
    its position inside the cell in [0, 1)^3; valid is False where the grid
    position is non-finite or beyond int32 (cell and frac are then unused)."""
    pos = grid_position(level, x)
    valid = in_grid_range(pos)
    cell = wp.vec3ui(wp.uint32(0))
    frac = wp.vec3(0.0)
    if valid:
        base = wp.vec3(wp.floor(pos[0]), wp.floor(pos[1]), wp.floor(pos[2]))
        frac = pos - base
        cell = wp.vec3ui(grid_coord(base[0]), grid_coord(base[1]), grid_coord(base[2]))
    return valid, cell, frac


@wp.func
def table_index(level: HashLevel, cx: wp.uint32, cy: wp.uint32, cz: wp.uint32) -> wp.int32:
    """Entry of the corner (cx, cy, cz) in the flat table (uint32 wrap-around)."""
    index = wp.uint32(0)
    if level.dense != 0:
        res = level.resolution
        index = cx + cy * res + cz * (res * res)
    else:
        index = cx ^ (cy * HASH_PRIME_Y) ^ (cz * HASH_PRIME_Z)
    # The modulo also wraps the corners on the upper face (coordinate = res)
    # and points outside [0, 1]^3 back into the level's table.
    return level.offset + wp.int32(index % level.n_entries)


@wp.func
def corner_weight(frac: wp.vec3, corner: int) -> wp.float32:
    """Trilinear weight of corner ``corner`` (bit a set: upper vertex on axis a)."""
    w = wp.float32(1.0)
    for axis in range(3):
        if (corner >> axis) & 1 != 0:
            w *= frac[axis]
        else:
            w *= 1.0 - frac[axis]
    return w


@wp.func
def corner_entry(level: HashLevel, cell: wp.vec3ui, corner: int) -> wp.int32:
    one = wp.uint32(1)
    return table_index(
        level,
        cell[0] + (wp.uint32(corner) & one),
        cell[1] + ((wp.uint32(corner) >> one) & one),
        cell[2] + ((wp.uint32(corner) >> wp.uint32(2)) & one),
    )


# Atomic add of a feature vector: on sm_90+ one vector reduction per 2 or 4
# floats (red.global.v2/v4.f32.add: half or a quarter of the atomic
# transactions of per-float atomics), elsewhere Warp's per-component atomics.
# The target entry must be aligned to its size (up to 16 bytes): the backward
# pass adds into a freshly allocated gradient, so it is.
@wp.func_native("""
#if defined(__CUDA_ARCH__) && (__CUDA_ARCH__ >= 900)
    float* p = reinterpret_cast<float*>(&wp::index(target, i));
    constexpr int n = sizeof(value) / sizeof(float);
    if constexpr (n % 4 == 0) {
        for (int k = 0; k < n; k += 4)
            asm volatile("red.global.v4.f32.add [%0], {%1, %2, %3, %4};"
                         :: "l"(p + k), "f"(value.c[k]), "f"(value.c[k + 1]), "f"(value.c[k + 2]), "f"(value.c[k + 3])
                         : "memory");
    } else if constexpr (n == 2) {
        asm volatile("red.global.v2.f32.add [%0], {%1, %2};" :: "l"(p), "f"(value.c[0]), "f"(value.c[1]) : "memory");
    } else {
        wp::atomic_add(target, i, value);
    }
#else
    wp::atomic_add(target, i, value);
#endif
""")
def atomic_add_features(target: wp.array(dtype=Any), i: int, value: Any):
    """target[i] += value, atomically (per float), no return value."""
    ...


@wp.kernel
def hash_grid_forward(
    points: wp.array(dtype=wp.vec3),
    params: wp.array(dtype=Any),
    levels: wp.array(dtype=HashLevel),
    out: wp.array2d(dtype=Any),
):
    """out[i, l] = sum_corners w * params[entry]; zero where the point is out of range."""
    l, i = wp.tid()
    level = levels[l]
    valid, cell, frac = locate(level, points[i])
    acc = params.dtype()
    if valid:
        for corner in range(8):
            acc += corner_weight(frac, corner) * params[corner_entry(level, cell, corner)]
    out[i, l] = acc


@wp.kernel
def hash_grid_backward(
    points: wp.array(dtype=wp.vec3),
    grad_out: wp.array2d(dtype=Any),
    levels: wp.array(dtype=HashLevel),
    grad_params: wp.array(dtype=Any),
):
    """grad_params[entry] += w * grad_out[i, l] for the 8 corners (atomic: entries collide)."""
    l, i = wp.tid()
    level = levels[l]
    valid, cell, frac = locate(level, points[i])
    if valid:
        g = grad_out[i, l]
        for corner in range(8):
            atomic_add_features(grad_params, corner_entry(level, cell, corner), corner_weight(frac, corner) * g)


def feature_vector(n_features: int):
    """The Warp vector type of one table entry, ``vector(F, float32)``."""
    return wp.types.vector(length=n_features, dtype=wp.float32)


for _f in SUPPORTED_FEATURES:
    _vec = feature_vector(_f)
    wp.overload(
        hash_grid_forward,
        [wp.array(dtype=wp.vec3), wp.array(dtype=_vec), wp.array(dtype=HashLevel), wp.array2d(dtype=_vec)],
    )
    wp.overload(
        hash_grid_backward,
        [wp.array(dtype=wp.vec3), wp.array2d(dtype=_vec), wp.array(dtype=HashLevel), wp.array(dtype=_vec)],
    )
del _f, _vec
