"""Ray casting of RGB-D views over a triangle mesh (``wp.Mesh`` BVH queries).

One thread per pixel of every view: the pixel's ray (docs/design.md, "Depth,
rays and samples": direction ``R K^-1 [u, v, 1]^T``, so the ray parameter of
a hit *is* its camera-z depth) is cast against one world-space mesh that holds
all objects; the hit face gives the instance id, the albedo and the normal for
Lambertian shading.
"""

from __future__ import annotations

import warp as wp

__all__ = ["raycast_views_kernel", "shade_lambert"]


@wp.func
def camera_ray(u: int, v: int, fx: float, fy: float, cx: float, cy: float) -> wp.vec3:
    """Camera-frame direction through the centre of pixel (u, v), z-component 1."""
    return wp.vec3((float(u) - cx) / fx, (float(v) - cy) / fy, 1.0)


@wp.func
def shade_lambert(
    albedo: wp.vec3,
    normal: wp.vec3,
    view_dir: wp.vec3,
    light_dir: wp.vec3,
    ambient: float,
    sun: float,
    headlight: float,
) -> wp.vec3:
    """Ambient + directional (sun) + headlight Lambertian shading, clamped to [0, 1].

    ``view_dir`` is the unit ray direction, ``light_dir`` the unit direction
    towards the sun. The normal is flipped towards the viewer so open meshes
    (user shapes, ShapeNet) shade the same from both sides.
    """
    n = normal
    if wp.dot(n, view_dir) > 0.0:
        n = -n
    k = ambient + sun * wp.max(wp.dot(n, light_dir), 0.0) + headlight * wp.max(-wp.dot(n, view_dir), 0.0)
    c = albedo * k
    return wp.vec3(wp.min(c[0], 1.0), wp.min(c[1], 1.0), wp.min(c[2], 1.0))


@wp.kernel
def raycast_views_kernel(
    mesh: wp.uint64,
    face_color: wp.array(dtype=wp.vec3),
    face_instance: wp.array(dtype=wp.int32),
    rotations: wp.array(dtype=wp.mat33),
    origins: wp.array(dtype=wp.vec3),
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    max_depth: float,
    light_dir: wp.vec3,
    ambient: float,
    sun: float,
    headlight: float,
    background: wp.vec3,
    rgb: wp.array3d(dtype=wp.vec3),
    depth: wp.array3d(dtype=wp.float32),
    instance: wp.array3d(dtype=wp.int32),
    face: wp.array3d(dtype=wp.int32),
):
    """Render (n_views, H, W) pixels; launch with ``dim=(n_views, H, W)``.

    Args:
        mesh: id of the world-space ``wp.Mesh`` of all objects.
        face_color: (n_faces,) albedo in [0, 1]; face_instance: (n_faces,) ids.
        rotations, origins: (n_views,) camera-to-world rotation (OpenCV axes)
            and camera centre in world coordinates (metres).
        max_depth: farthest camera-z depth that counts as a hit (metres).
        rgb, depth, instance, face: (n_views, H, W) outputs; misses get the
            background colour, depth 0, instance 0 and face -1.
    """
    view, v, u = wp.tid()
    d = rotations[view] * camera_ray(u, v, fx, fy, cx, cy)
    q = wp.mesh_query_ray(mesh, origins[view], d, max_depth)
    if q.result:
        f = q.face
        # t is measured in multiples of |d|, and d's camera-z component is 1,
        # so t is the camera-z depth of the hit (docs/design.md).
        depth[view, v, u] = q.t
        instance[view, v, u] = face_instance[f]
        face[view, v, u] = f
        rgb[view, v, u] = shade_lambert(
            face_color[f], q.normal, wp.normalize(d), light_dir, ambient, sun, headlight
        )
    else:
        depth[view, v, u] = 0.0
        instance[view, v, u] = 0
        face[view, v, u] = -1
        rgb[view, v, u] = background
