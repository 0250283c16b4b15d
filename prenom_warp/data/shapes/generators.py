"""Procedural shape families, one generator per category.

Each generator draws its parameters from ``rng`` and returns the parts of one
instance (:mod:`.sdf`) and the voxel size that resolves its thinnest feature
(at least about 2.2 voxels across). :func:`make_shape` meshes them into a
face-coloured watertight ``trimesh.Trimesh`` in the category's canonical frame
(:mod:`.categories`: +z up, user at -x, origin at the box centre, metres).

The parameter ranges are written next to each draw; they give the intra-class
variation the prior has to learn (a mug's radius, height, taper, wall and
bottom thickness, handle shape, reach and height; a chair's legs, seat and
back; a laptop's lid angle; ...).
"""

from __future__ import annotations

from typing import Callable, Optional

import numpy as np

from prenom_warp.base.errors import InputValueError
from .categories import category_spec
from .sdf import (
    Part,
    sd_2d_box,
    cut,
    decal,
    mesh_parts,
    placed,
    rotation,
    sd_box,
    sd_capsule,
    sd_cylinder,
    sd_ellipsoid,
    sd_lathe,
    sd_polygon,
    sd_sphere,
    sd_torus,
    solid,
)

__all__ = ["GENERATORS", "CLASSIC", "FAMILIES", "FAMILY_GENERATORS", "check_family", "make_shape", "shape_parts"]

# ---- placed primitives: each returns (sdf, (lo, hi)) in the shape's frame -------------------------


def _box(center, size, R=None, radius=0.0):
    half = np.asarray(size, dtype=np.float64) / 2.0
    return placed(lambda q: sd_box(q, half, radius), (-half, half), R, center)


def _cylinder(center, radius, height, R=None):
    """Cylinder whose axis is the local z axis moved by R (z up by default)."""
    half = np.array([radius, radius, height / 2.0])
    return placed(lambda q: sd_cylinder(q, radius, height / 2.0), (-half, half), R, center)


def _sphere(center, radius):
    return placed(lambda q: sd_sphere(q, radius), (-np.full(3, radius), np.full(3, radius)), None, center)


def _ellipsoid(center, radii, R=None):
    r = np.asarray(radii, dtype=np.float64)
    return placed(lambda q: sd_ellipsoid(q, r), (-r, r), R, center)


def _capsules(points, radius):
    """Union of capsules along a polyline (a tube with round joints and ends)."""
    pts = np.asarray(points, dtype=np.float64)

    def sdf(q):
        d = sd_capsule(q, pts[0], pts[1], radius)
        for a, b in zip(pts[1:-1], pts[2:]):
            d = np.minimum(d, sd_capsule(q, a, b, radius))
        return d

    return sdf, (pts.min(axis=0) - radius, pts.max(axis=0) + radius)


def _lathe(profile):
    """Solid of revolution about z of an (r, z) polygon."""
    prof = np.asarray(profile, dtype=np.float64)
    r, z = prof[:, 0].max(), prof[:, 1]
    return (lambda q: sd_lathe(q, prof)), (np.array([-r, -r, z.min()]), np.array([r, r, z.max()]))


def _extrude_y(polygon_xz, length):
    """Prism: an (x, z) polygon extruded along y over [-length/2, length/2]."""
    poly = np.asarray(polygon_xz, dtype=np.float64)

    def sdf(q):
        return sd_2d_box(sd_polygon(q[:, [0, 2]], poly), np.abs(q[:, 1]) - length / 2.0)

    lo = np.array([poly[:, 0].min(), -length / 2.0, poly[:, 1].min()])
    hi = np.array([poly[:, 0].max(), length / 2.0, poly[:, 1].max()])
    return sdf, (lo, hi)


def _minus(a, b):
    """a with b removed, as one solid (a local cut that spares the other parts)."""
    return (lambda q: np.maximum(a[0](q), -b[0](q))), a[1]


def _union(*items):
    def sdf(q):
        d = items[0][0](q)
        for other in items[1:]:
            d = np.minimum(d, other[0](q))
        return d

    lo = np.min([it[1][0] for it in items], axis=0)
    hi = np.max([it[1][1] for it in items], axis=0)
    return sdf, (lo, hi)


# ---- colours ----------------------------------------------------------------------------------

_VIVID = [(200, 40, 40), (30, 90, 200), (40, 150, 70), (240, 200, 40), (240, 120, 30), (120, 60, 170), (20, 160, 170), (230, 230, 225), (40, 40, 45)]
_NEUTRAL = [(30, 30, 32), (70, 70, 75), (140, 140, 145), (190, 190, 195), (225, 225, 220)]
_WOOD = [(150, 100, 60), (120, 75, 40), (185, 140, 90), (95, 60, 35)]
_GREENS = [(50, 120, 45), (70, 150, 60), (35, 95, 40), (100, 160, 70), (60, 130, 90)]


def _pick(rng, palette, jitter=14):
    c = np.asarray(palette[rng.integers(len(palette))], dtype=np.float64)
    return tuple(np.clip(c + rng.uniform(-jitter, jitter, 3), 0, 255).astype(np.uint8))


def _u(rng, lo, hi):
    return float(rng.uniform(lo, hi))


# ---- categories ---------------------------------------------------------------------------------


def mug_parts(rng):
    """Mug: lathe body with a real cavity, tube handle along +x."""
    R = _u(rng, 0.033, 0.05)  # outer radius at the bottom
    Rt = R * _u(rng, 0.95, 1.2)  # taper
    H = _u(rng, 0.075, 0.125)
    t = _u(rng, 0.003, 0.007)  # wall thickness
    b = _u(rng, 0.005, 0.012)  # bottom thickness
    chamfer = _u(rng, 0.0, 0.004)

    def r_out(z):
        return R + (Rt - R) * z / H

    body = _lathe([(0, 0), (R - chamfer, 0), (R, chamfer), (Rt, H), (0, H)])
    cavity = _lathe([(0, b), (r_out(b) - t, b), (Rt - t, H), (Rt - t, H + 0.02), (0, H + 0.02)])
    body_color = _pick(rng, _VIVID)
    inner_color = body_color if rng.random() < 0.5 else _pick(rng, [(235, 235, 230)], 6)

    tube = _u(rng, 0.0035, 0.007)
    half_h = H * _u(rng, 0.22, 0.38)
    zc = np.clip(H * _u(rng, 0.42, 0.6), half_h + tube + 0.006, H - half_h - tube - 0.003)
    reach = _u(rng, 0.018, 0.034)
    squareness = _u(rng, 2.0, 5.0)  # superellipse exponent: 2 = round "C", 5 = boxy "D"
    lean = _u(rng, -0.3, 0.3)  # the lower half reaches further (>0) or less (<0)
    phi = np.linspace(0.0, np.pi, 24)
    s, c = np.sin(phi), np.cos(phi)
    out = np.abs(s) ** (2.0 / squareness) * (1.0 + lean * (phi / np.pi - 0.5))
    z = zc + half_h * np.sign(c) * np.abs(c) ** (2.0 / squareness)
    x = r_out(z) - t / 2.0 + reach * out
    handle = _capsules(np.stack([x, np.zeros_like(x), z], axis=1), tube)

    parts = [solid(*body, body_color), solid(*handle, body_color), cut(*cavity, inner_color)]
    if rng.random() < 0.35:  # a painted band
        zb, wb = _u(rng, 0.3, 0.7) * H, _u(rng, 0.08, 0.2) * H
        band = lambda q: np.maximum(np.abs(q[:, 2] - zb) - wb / 2, r_out(q[:, 2]) - t / 2 - np.hypot(q[:, 0], q[:, 1]))
        parts.append(decal(band, (np.array([-Rt, -Rt, 0]) * 1.01, np.array([Rt, Rt, H]) * 1.01), _pick(rng, _VIVID)))
    return parts, float(np.clip(min(t, 2 * tube) / 2.6, 0.0009, 0.0016))


def ball_parts(rng):
    """Ball: a sphere with one of several colour patterns (geometry is scale only)."""
    r = _u(rng, 0.09, 0.115)
    a, b = _pick(rng, _VIVID), _pick(rng, _VIVID + _NEUTRAL)
    pattern = rng.integers(4)
    if pattern == 0:
        color = a
    elif pattern == 1:  # stripes of latitude
        n = int(rng.integers(2, 5))
        color = lambda q: np.where((np.floor((q[:, 2] / r + 1) * n) % 2 == 0)[:, None], a, b)
    elif pattern == 2:  # beach ball: sectors of azimuth
        cols = np.array([_pick(rng, _VIVID) for _ in range(6)])
        color = lambda q: cols[((np.arctan2(q[:, 1], q[:, 0]) + np.pi) / (2 * np.pi) * 6).astype(int) % 6]
    else:  # football: dark patches around the 12 icosahedron vertices
        g = (1 + 5**0.5) / 2
        ico = np.array([[-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0], [0, -1, g], [0, 1, g],
                        [0, -1, -g], [0, 1, -g], [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1]], dtype=np.float64)
        ico /= np.linalg.norm(ico, axis=1, keepdims=True)
        ico = ico @ rotation("z", _u(rng, 0, np.pi)).T
        dark = (25, 25, 25)
        color = lambda q: np.where(
            ((q / np.linalg.norm(q, axis=1, keepdims=True)) @ ico.T).max(axis=1)[:, None] > 0.93, dark, (235, 235, 235)
        )
    return [solid(*_sphere((0, 0, 0), r), color)], 2 * r / 72


def book_parts(rng):
    """Book lying flat: covers + spine (one solid with the page recess), page block."""
    W, T = _u(rng, 0.12, 0.2), _u(rng, 0.012, 0.06)
    L = min(0.3, W * _u(rng, 1.15, 1.6))  # the long side (y) is the book's height
    c = _u(rng, 0.0028, 0.0045)  # cover board thickness
    inset = _u(rng, 0.002, 0.005)  # pages recessed from the cover edges
    shell, spine = _box((0, 0, 0), (W, L, T)), -W / 2 + c  # spine: inner face of the spine
    if rng.random() < 0.5:  # rounded spine, solid up to the cylinder's axis
        shell = _union(_box((T / 4, 0, 0), (W - T / 2, L, T)), _cylinder((-W / 2 + T / 2, 0, 0), T / 2, L, rotation("x", np.pi / 2)))
        spine = -W / 2 + T / 2
    recess = _box((spine + W, 0, 0), (2 * W, L + 1.0, T - 2 * c))
    covers = _minus(shell, recess)
    # The page block overlaps the boards by ov: touching-only solids would put
    # zero-distance grid nodes inside the union (a spurious internal surface).
    ov = c / 2
    x0, x1 = spine - ov, W / 2 - inset
    pages = _box(((x0 + x1) / 2, 0, 0), (x1 - x0, L - 2 * inset, T - 2 * c + 2 * ov))
    cover_color = _pick(rng, _VIVID + _WOOD)
    parts = [solid(*covers, cover_color), solid(*pages, _pick(rng, [(238, 232, 210)], 8))]
    if rng.random() < 0.6:  # a title label on the front cover
        y0, wl = _u(rng, -0.2, 0.2) * L, _u(rng, 0.1, 0.25) * L
        parts.append(decal(*_box((0.05 * W, y0, T / 2), (0.6 * W, wl, 2 * c)), _pick(rng, _VIVID + _NEUTRAL)))
    return parts, c / 2.2


def laptop_parts(rng):
    """Open laptop: base on the -x side of the hinge at x = 0, lid opened by the lid angle."""
    W, D = _u(rng, 0.29, 0.38), _u(rng, 0.2, 0.26)
    tb, tl = _u(rng, 0.012, 0.022), _u(rng, 0.0055, 0.009)
    Dl = D * _u(rng, 0.92, 1.0)
    alpha = np.radians(_u(rng, 95.0, 135.0))  # angle between the base top and the screen
    base = _box((-D / 2, 0, tb / 2), (D, W, tb), radius=min(0.004, tb / 3))
    direction = np.array([-np.cos(alpha), 0.0, np.sin(alpha)])  # hinge -> lid top edge
    back = np.array([np.sin(alpha), 0.0, np.cos(alpha)])  # screen face -> lid back
    R_lid = np.stack([back, [0.0, 1.0, 0.0], direction], axis=1)
    hinge = np.array([0.0, 0.0, tb])
    ov = min(0.6 * tb, 0.008)  # the lid's lower end sinks into the base (a solid hinge)
    lid_center = hinge + direction * (Dl - ov) / 2 + back * tl / 2
    lid = _box(lid_center, (tl, W, Dl + ov), R_lid, radius=min(0.003, tl / 3))
    body = _pick(rng, _NEUTRAL)
    dark = _pick(rng, [(25, 25, 28), (45, 45, 50)], 6)
    screen = _pick(rng, [(20, 30, 60), (30, 60, 110), (15, 15, 20), (40, 90, 130)], 10)
    bezel = _u(rng, 0.008, 0.02)
    # A slab around the screen face only (the lid's back is tl behind it).
    screen_decal = _box(hinge + direction * Dl / 2 - back * tl / 2, (2 * tl, W - 2 * bezel, Dl - 2 * bezel), R_lid)
    pitch = _u(rng, 0.017, 0.02)
    kx0, kx1 = -D * _u(rng, 0.5, 0.6), -D * _u(rng, 0.06, 0.1)

    def keys(q):  # dark key caps with body-coloured gaps
        gap = (np.abs(((q[:, 0] - kx0) / pitch) % 1.0 - 0.5) > 0.4) | (np.abs((q[:, 1] / pitch) % 1.0 - 0.5) > 0.4)
        return np.where(gap[:, None], body, dark)

    parts = [
        solid(*base, body),
        solid(*lid, body),
        decal(*_box(((kx0 + kx1) / 2, 0, tb), (kx1 - kx0, W * 0.86, 0.01)), keys),
        decal(*_box((-D * 0.78, 0, tb), (D * 0.24, W * _u(rng, 0.25, 0.35), 0.01)), _pick(rng, _NEUTRAL, 20)),
        decal(*screen_decal, screen),
    ]
    return parts, tl / 2.4


def display_parts(rng):
    """Monitor: panel facing -x (tilted back), neck and base behind it."""
    Wp = _u(rng, 0.45, 0.7)
    Hp = Wp * _u(rng, 0.56, 0.68)
    tp = _u(rng, 0.015, 0.04)
    beta = np.radians(_u(rng, 0.0, 12.0))  # backwards tilt of the panel
    zb = _u(rng, 0.07, 0.16)  # height of the panel's bottom edge
    tbase = _u(rng, 0.012, 0.02)
    R = rotation("y", beta)  # top edge moves to +x
    center = np.array([0.0, 0.0, zb + Hp / 2])
    panel = _box(center, (tp, Wp, Hp), R, radius=min(0.005, tp / 3))
    color = _pick(rng, _NEUTRAL)
    parts = [solid(*panel, color)]
    back_off = tp / 2
    if rng.random() < 0.5:  # electronics bulge on the back
        tb = _u(rng, 0.015, 0.035)
        parts.append(solid(*_box(center + R @ np.array([tp / 2 + tb / 2 - 0.003, 0, 0]), (tb, Wp * 0.6, Hp * 0.55), R, radius=0.004), color))
        back_off += tb
    neck_x, neck_y = _u(rng, 0.02, 0.035), _u(rng, 0.04, 0.08)
    attach = center + R @ np.array([back_off + neck_x / 2 - 0.003, 0, 0])
    neck_top = attach[2] + Hp * 0.1
    neck = _box((attach[0], 0, (tbase + neck_top) / 2), (neck_x, neck_y, neck_top - tbase + 0.004))
    if rng.random() < 0.4:
        neck = _cylinder((attach[0], 0, (tbase + neck_top) / 2), neck_y / 2.5, neck_top - tbase + 0.004)
    parts.append(solid(*neck, color))
    bx = attach[0] - _u(rng, 0.0, 0.04)
    if rng.random() < 0.5:
        base = _box((bx, 0, tbase / 2), (_u(rng, 0.15, 0.24), _u(rng, 0.18, 0.3), tbase), radius=min(0.006, tbase / 3))
    else:
        base = _cylinder((bx, 0, tbase / 2), _u(rng, 0.09, 0.13), tbase)
    parts.append(solid(*base, color))
    bezel = _u(rng, 0.006, 0.02)
    screen = _box(center - R @ np.array([tp / 2, 0, 0]), (0.012, Wp - 2 * bezel, Hp - 2 * bezel), R)
    parts.append(decal(*screen, _pick(rng, [(15, 15, 20), (20, 30, 60), (30, 60, 110)], 10)))
    return parts, min(tp / 3.0, 0.0035)


def _chair_legs(rng, Ds, Ws, seat_bottom, color):
    parts = []
    if rng.random() < 0.65:  # four legs, square or round, optionally splayed
        inset = _u(rng, 0.01, 0.04)
        xs, ys = Ds / 2 - inset, Ws / 2 - inset
        if rng.random() < 0.5:
            side = _u(rng, 0.025, 0.045)
            for sx in (-1, 1):
                for sy in (-1, 1):
                    center = (sx * (xs - side / 2), sy * (ys - side / 2), (seat_bottom + 0.004) / 2)
                    parts.append(solid(*_box(center, (side, side, seat_bottom + 0.004)), color))
            leg_r, splay = side / 2, 0.0
        else:
            leg_r, splay = _u(rng, 0.012, 0.022), _u(rng, 0.0, 0.05)
            for sx in (-1, 1):
                for sy in (-1, 1):
                    top = (sx * (xs - leg_r), sy * (ys - leg_r), seat_bottom + 0.002)
                    foot = (sx * (xs - leg_r + splay), sy * (ys - leg_r + splay), leg_r)
                    parts.append(solid(*_capsules([foot, top], leg_r), color))
        if rng.random() < 0.4:  # side stretchers, joining the legs where they are at that height
            zs, rs = _u(rng, 0.12, 0.22), max(0.009, leg_r * 0.6)
            out = xs - leg_r + splay * (1.0 - zs / seat_bottom)
            for sy in (-1, 1):
                y = sy * (ys - leg_r + splay * (1.0 - zs / seat_bottom))
                parts.append(solid(*_capsules([(-out, y, zs), (out, y, zs)], rs), color))
        return parts, 2 * leg_r
    # swivel chair: column, five-arm star, casters
    col_r, arm_len = _u(rng, 0.02, 0.035), _u(rng, 0.24, 0.32)
    wheel, z_arm = _u(rng, 0.022, 0.03), _u(rng, 0.07, 0.1)
    parts.append(solid(*_cylinder((0, 0, (z_arm + seat_bottom) / 2), col_r, seat_bottom - z_arm + 0.004), color))
    phase = _u(rng, 0, 2 * np.pi / 5)
    for k in range(5):
        a = phase + 2 * np.pi * k / 5
        tip = (arm_len * np.cos(a), arm_len * np.sin(a), z_arm)
        caster = (tip[0], tip[1], wheel)
        parts.append(solid(*_capsules([(0, 0, z_arm), tip, caster], 0.014), color))
        parts.append(solid(*_sphere(caster, wheel), (30, 30, 30)))
    return parts, 0.028


def _chair_back(rng, Ds, Ws, seat_top, color, frame):
    hb = _u(rng, 0.3, 0.48)
    gamma = np.radians(_u(rng, 0.0, 15.0))  # backwards tilt
    R = rotation("y", gamma)
    tbk = _u(rng, 0.02, 0.045)
    foot = np.array([Ds / 2 - tbk / 2, 0.0, seat_top - 0.01])
    style = rng.integers(3)
    if style == 0:  # solid panel
        wb = Ws * _u(rng, 0.8, 1.0)
        return [solid(*_box(foot + R @ np.array([0, 0, hb / 2]), (tbk, wb, hb), R, radius=min(0.008, tbk / 3)), color)], tbk
    post = _u(rng, 0.022, 0.035)
    parts = []
    for sy in (-1, 1):
        c = foot + R @ np.array([0, sy * (Ws / 2 - post / 2), hb / 2])
        parts.append(solid(*_box(c, (post, post, hb), R), frame))
    rail_h = _u(rng, 0.04, 0.09)
    parts.append(solid(*_box(foot + R @ np.array([0, 0, hb - rail_h / 2]), (post, Ws, rail_h), R), frame))
    n = int(rng.integers(2, 5))
    slat = _u(rng, 0.016, 0.025)
    if style == 1:  # vertical slats
        for y in np.linspace(-Ws / 2 + post, Ws / 2 - post, n + 2)[1:-1]:
            parts.append(solid(*_box(foot + R @ np.array([0, y, (hb - rail_h) / 2]), (slat, _u(rng, 0.02, 0.05), hb - rail_h + 0.004), R), frame))
    else:  # horizontal rails (ladder back)
        for z in np.linspace(0.0, hb - rail_h, n + 2)[1:-1]:
            parts.append(solid(*_box(foot + R @ np.array([0, 0, z]), (slat, Ws - post, _u(rng, 0.025, 0.05)), R), frame))
    return parts, min(post, slat)


def chair_parts(rng):
    """Chair: seat, legs (four or swivel), back (panel, slats or ladder) at +x, optional arms."""
    Ws, Ds = _u(rng, 0.38, 0.5), _u(rng, 0.36, 0.48)
    ts, hs = _u(rng, 0.025, 0.07), _u(rng, 0.42, 0.5)
    frame = _pick(rng, _WOOD + [(30, 30, 30), (170, 170, 175)])
    fabric = frame if rng.random() < 0.4 else _pick(rng, _VIVID + _NEUTRAL)
    parts = [solid(*_box((0, 0, hs - ts / 2), (Ds, Ws, ts), radius=min(0.01, ts / 3)), fabric)]
    legs, thin_legs = _chair_legs(rng, Ds, Ws, hs - ts, frame)
    back, thin_back = _chair_back(rng, Ds, Ws, hs, fabric, frame)
    parts += legs + back
    if rng.random() < 0.3:  # armrests
        za, ra = hs + _u(rng, 0.18, 0.25), 0.015
        for sy in (-1, 1):
            y = sy * (Ws / 2 - ra)
            parts.append(solid(*_capsules([(-Ds / 2 + 0.03, y, hs - 0.01), (-Ds / 2 + 0.03, y, za), (Ds / 2 - 0.02, y, za)], ra), frame))
    return parts, float(min(0.0058, min(thin_legs, thin_back, ts) / 2.5))


def keyboard_parts(rng):
    """Keyboard: slanted base (higher at +x), a grid of key caps, space bar, optional numpad."""
    numpad = rng.random() < 0.5
    pitch = 0.019 * _u(rng, 0.95, 1.05)
    n_rows = int(rng.integers(5, 7))
    n_cols = 15 + (5 if numpad else 0)  # one empty column between main block and numpad
    cap = pitch * _u(rng, 0.74, 0.84)
    kh = _u(rng, 0.004, 0.008)
    border = _u(rng, 0.008, 0.02)
    D, L = n_rows * pitch + 2 * border, n_cols * pitch + 2 * border
    tf = _u(rng, 0.01, 0.018)
    tb = tf + _u(rng, 0.0, 0.012)
    base = _extrude_y([(-D / 2, 0), (D / 2, 0), (D / 2, tb), (-D / 2, tf)], L)

    def z_top(x):
        return tf + (tb - tf) * (x + D / 2) / D

    x0, y0 = -D / 2 + border + pitch / 2, -L / 2 + border + pitch / 2
    keep = np.ones((n_rows, n_cols), dtype=bool)
    if numpad:
        keep[:, 15] = False
    space = (3, 10)  # columns of the space bar in the front row
    keep[0, space[0]:space[1]] = False

    def keys(q):
        i = np.clip(np.round((q[:, 0] - x0) / pitch), 0, n_rows - 1).astype(int)
        j = np.clip(np.round((q[:, 1] - y0) / pitch), 0, n_cols - 1).astype(int)
        local = np.stack([q[:, 0] - (x0 + i * pitch), q[:, 1] - (y0 + j * pitch), q[:, 2] - z_top(q[:, 0]) - kh / 2 + 0.001], axis=1)
        d = sd_box(local, (cap / 2, cap / 2, kh / 2 + 0.001), radius=0.001)
        return np.where(keep[i, j], d, 0.01)

    key_bounds = (np.array([-D / 2, -L / 2, 0.0]), np.array([D / 2, L / 2, tb + kh + 0.002]))
    sx0, sx1 = y0 + space[0] * pitch - pitch / 2, y0 + (space[1] - 1) * pitch + pitch / 2
    space_bar = _box((x0, (sx0 + sx1) / 2, z_top(x0) + kh / 2 - 0.001), (cap, sx1 - sx0 - (pitch - cap), kh + 0.002), radius=0.001)
    base_color = _pick(rng, _NEUTRAL)
    key_color = _pick(rng, _NEUTRAL)
    parts = [solid(*base, base_color), solid(keys, key_bounds, key_color), solid(*space_bar, key_color)]
    return parts, float(min(0.0018, kh / 2.4, (pitch - cap) / 1.8))


def mouse_parts(rng):
    """Mouse: egg-shaped shell cut flat at the bottom, button groove, scroll wheel at +x."""
    Lm, Wm, Hm = _u(rng, 0.095, 0.125), _u(rng, 0.055, 0.072), _u(rng, 0.03, 0.045)
    rz = Hm * _u(rng, 1.1, 1.4)
    z0 = Hm - rz
    front = Lm * _u(rng, 0.5, 0.6)  # the body spans x in [-back, front]
    back = Lm - front
    peak = _u(rng, -0.25, 0.0) * Lm  # highest point, towards the palm (-x)
    r_front, r_back = front - peak, back + peak

    def shell_sdf(q):
        # Two half-ellipsoids joined at the peak (egg shape).
        x = q[:, 0] - peak
        radii = np.stack([np.where(x > 0, r_front, r_back), np.full(len(q), Wm / 2), np.full(len(q), rz)], axis=1)
        return sd_ellipsoid(np.stack([x, q[:, 1], q[:, 2] - z0], axis=1), radii)

    shell = (shell_sdf, (np.array([-back, -Wm / 2, z0 - rz]), np.array([front, Wm / 2, Hm])))
    xw = Lm * _u(rng, 0.12, 0.28)  # scroll wheel position (front half)
    wr, ww = _u(rng, 0.007, 0.01), _u(rng, 0.005, 0.008)
    band = lambda q: np.maximum(np.abs(q[:, 1]) - 0.0012, xw - 0.5 * wr - q[:, 0])
    groove = (lambda q: np.maximum(band(q), -shell_sdf(q) - 0.002), shell[1])
    slot = (lambda q: np.maximum(sd_box(q - np.array([xw, 0, 0]), (wr + 0.002, ww / 2 + 0.001, 1.0)), -shell_sdf(q) - 0.004), shell[1])
    body = _minus(_minus(shell, groove), slot)
    z_surface = z0 + rz * np.sqrt(max(1e-6, 1 - ((xw - peak) / r_front) ** 2))
    wheel = _cylinder((xw, 0, z_surface - 0.35 * wr), wr, ww, rotation("x", np.pi / 2))
    floor = (lambda q: q[:, 2], (np.array([-back, -Wm, z0 - rz - 0.01]), np.array([front, Wm, 0.0])))
    color = _pick(rng, _NEUTRAL + _VIVID[:2])
    parts = [solid(*body, color), solid(*wheel, (40, 40, 40)), cut(*floor)]
    if rng.random() < 0.5:  # buttons in a second colour
        parts.append(decal(lambda q: np.maximum(xw - wr - 0.004 - q[:, 0], Hm * 0.55 - q[:, 2]), (np.array([-Lm, -Wm, 0]), np.array([Lm, Wm, Hm])), _pick(rng, _NEUTRAL)))
    return parts, 0.0011


def _leafy(rng, top, color):
    parts = []
    n = int(rng.integers(5, 11))
    for k in range(n):
        a = 2 * np.pi * k / n + _u(rng, -0.3, 0.3)
        tilt = _u(rng, 0.25, 1.1)  # from vertical
        d = np.array([np.sin(tilt) * np.cos(a), np.sin(tilt) * np.sin(a), np.cos(tilt)])
        stem_len, leaf_len = _u(rng, 0.03, 0.09), _u(rng, 0.04, 0.08)
        start = top + np.array([0.005 * np.cos(a), 0.005 * np.sin(a), -0.005])
        end = start + d * stem_len
        parts.append(solid(*_capsules([start, end], 0.0035), color))
        side = np.cross(d, [0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        normal = np.cross(side, d)
        R = np.stack([d, side, normal], axis=1)
        parts.append(solid(*_ellipsoid(end + d * leaf_len * 0.45, (leaf_len / 2, _u(rng, 0.012, 0.022), 0.0035), R), _pick(rng, _GREENS)))
    return parts


def _bush(rng, top, color):
    # Each ball overlaps one placed before it, so the bush is one piece.
    centers, radii = [top + [0.0, 0.0, 0.02]], [_u(rng, 0.035, 0.055)]
    for _ in range(int(rng.integers(4, 11))):
        k = int(rng.integers(len(centers)))
        r = _u(rng, 0.028, 0.055)
        d = rng.normal(size=3) * [1.0, 1.0, 0.5] + [0.0, 0.0, 0.8]
        c = centers[k] + d / np.linalg.norm(d) * 0.6 * (r + radii[k])
        c[:2] = np.clip(c[:2], -0.05, 0.05)
        c[2] = max(c[2], top[2])
        centers.append(c)
        radii.append(r)
    return [solid(*_sphere(c, r), _pick(rng, _GREENS)) for c, r in zip(centers, radii)]


def _cactus(rng, top, color):
    r = _u(rng, 0.018, 0.032)
    h = _u(rng, 0.1, 0.2)
    green = _pick(rng, _GREENS)
    parts = [solid(*_capsules([top - [0, 0, 0.01], top + [0, 0, h]], r), green)]
    for _ in range(int(rng.integers(0, 3))):
        a, z = _u(rng, 0, 2 * np.pi), top[2] + _u(rng, 0.3, 0.7) * h
        out = np.array([np.cos(a), np.sin(a), 0.0]) * _u(rng, 0.03, 0.05)
        base = np.array([0.0, 0.0, z])
        parts.append(solid(*_capsules([base, base + out, base + out + [0, 0, _u(rng, 0.03, 0.06)]], r * 0.6), green))
    return parts


def _flower(rng, top, color):
    h = _u(rng, 0.12, 0.22)
    stem = _pick(rng, _GREENS)
    parts = [solid(*_capsules([top - [0, 0, 0.01], top + [0, 0, h]], 0.0038), stem)]
    for k in range(int(rng.integers(2, 5))):
        a = _u(rng, 0, 2 * np.pi)
        z = top[2] + _u(rng, 0.15, 0.6) * h
        d = np.array([np.cos(a) * 0.8, np.sin(a) * 0.8, 0.6])
        d /= np.linalg.norm(d)
        side = np.cross(d, [0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        R = np.stack([d, side, np.cross(d, side)], axis=1)
        length = _u(rng, 0.04, 0.07)
        parts.append(solid(*_ellipsoid(np.array([0, 0, z]) + d * length * 0.5, (length / 2, 0.012, 0.0035), R), stem))
    petal = _pick(rng, [(90, 60, 200), (220, 60, 120), (240, 220, 60), (240, 240, 240), (230, 110, 30)])
    head = top + np.array([0, 0, h])
    core = _u(rng, 0.007, 0.01)
    parts.append(solid(*_sphere(head, core), _pick(rng, [(240, 200, 40)])))
    n = int(rng.integers(5, 9))
    for k in range(n):  # petals around the core, overlapping it
        a, r = 2 * np.pi * k / n, _u(rng, 0.008, 0.013)
        rho = 0.8 * (core + r)
        parts.append(solid(*_sphere(head + [rho * np.cos(a), rho * np.sin(a), _u(rng, -0.004, 0.006)], r), petal))
    return parts


def plant_parts(rng):
    """Potted plant: lathe pot with rim and soil, foliage (leafy, bush, cactus or flower)."""
    rb = _u(rng, 0.035, 0.06)
    rt = rb * _u(rng, 1.1, 1.45)
    hp = _u(rng, 0.07, 0.14)
    rim_w, rim_h = _u(rng, 0.0, 0.01), _u(rng, 0.012, 0.025)
    wall = _u(rng, 0.0045, 0.008)
    soil_z = hp - _u(rng, 0.008, 0.02)
    r_rim = rb + (rt - rb) * (hp - rim_h) / hp
    pot = _lathe([(0, 0), (rb, 0), (r_rim, hp - rim_h), (rt + rim_w, hp - rim_h), (rt + rim_w, hp), (rt - wall, hp), (rt - wall, soil_z), (0, soil_z)])
    pot_color = _pick(rng, [(180, 90, 50), (200, 110, 70), (230, 230, 225), (60, 60, 65), (70, 110, 160)])
    soil = _cylinder((0, 0, soil_z), rt - wall - 0.0005, 0.004)
    parts = [solid(*pot, pot_color), decal(*soil, (80, 55, 35))]
    style = rng.integers(4)
    top = np.array([0.0, 0.0, soil_z])
    parts += [_leafy, _bush, _cactus, _flower][style](rng, top, pot_color)
    return parts, 0.0021


# ---- families -------------------------------------------------------------------------------------
# Each category has the generator above as its "classic" family and further families that differ
# in structure (parts, topology, proportions), not only in parameter ranges; FAMILIES lists them.
# Every family keeps the category's canonical frame and draws colours and proportions from the rng.


def _torus(center, major, minor, R=None):
    """Torus around the local z axis (moved by R): a ring handle, a foot ring."""
    half = np.array([major + minor, major + minor, minor])
    return placed(lambda q: sd_torus(q, major, minor), (-half, half), R, center)


def _profile_lathe(rz, z0, z1, n=16):
    """(r, z) profile of a solid of revolution whose outer radius is ``rz(z)`` on [z0, z1]."""
    z = np.linspace(z0, z1, n)
    return [(0.0, z0)] + [(float(rz(v)), float(v)) for v in z] + [(0.0, z1)]


def _mug_from_profile(rng, r_out, H, t, b, handle, body_color=None):
    """Mug body of outer radius ``r_out(z)`` with a cavity ``t`` thick and a ``b`` thick bottom."""
    body = _lathe(_profile_lathe(r_out, 0.0, H))
    inner = _profile_lathe(lambda z: r_out(min(z, H)) - t, b, H + 0.02)
    cavity = _lathe(inner)
    color = body_color or _pick(rng, _VIVID)
    inner_color = color if rng.random() < 0.5 else _pick(rng, [(235, 235, 230)], 6)
    parts = [solid(*body, color)] + [solid(*h, color) for h in handle] + [cut(*cavity, inner_color)]
    return parts


def mug_barrel_parts(rng):
    """Barrel mug: bulging body (widest at mid height) with a round ring handle."""
    R, H = _u(rng, 0.033, 0.045), _u(rng, 0.08, 0.12)
    bulge = _u(rng, 0.12, 0.25)  # extra radius at mid height, relative
    t, b = _u(rng, 0.004, 0.007), _u(rng, 0.006, 0.012)

    def r_out(z):
        return R * (1.0 + bulge * np.sin(np.pi * np.clip(z / H, 0.0, 1.0)))

    zc = H * _u(rng, 0.45, 0.58)
    major, minor = H * _u(rng, 0.2, 0.28), _u(rng, 0.004, 0.007)
    # The ring sits against the wall at zc; its inner part merges with the wall (the cavity cut clears it).
    ring = _torus((r_out(zc) + major * _u(rng, 0.55, 0.75), 0.0, zc), major, minor, rotation("x", np.pi / 2))
    return _mug_from_profile(rng, r_out, H, t, b, [ring]), float(np.clip(min(t, 2 * minor) / 2.6, 0.0009, 0.0016))


def mug_tumbler_parts(rng):
    """Tumbler: strongly tapered cup without a handle, a raised grip band around it."""
    R, H = _u(rng, 0.026, 0.036), _u(rng, 0.09, 0.14)
    Rt = R * _u(rng, 1.3, 1.6)
    t, b = _u(rng, 0.003, 0.006), _u(rng, 0.008, 0.018)

    def r_out(z):
        return R + (Rt - R) * np.clip(z / H, 0.0, 1.0)

    z0 = H * _u(rng, 0.2, 0.35)
    z1 = z0 + H * _u(rng, 0.2, 0.35)
    bump = _u(rng, 0.003, 0.005)
    band = _lathe([(r_out(z0) - t / 2, z0), (r_out(z0) + bump, z0 + 0.003), (r_out(z1) + bump, z1 - 0.003), (r_out(z1) - t / 2, z1)])
    parts = _mug_from_profile(rng, r_out, H, t, b, [])
    parts.insert(1, solid(*band, _pick(rng, _NEUTRAL + _VIVID)))
    return parts, float(np.clip(t / 2.6, 0.0009, 0.0016))


def mug_stein_parts(rng):
    """Stein: tall straight cylinder on a wider foot, a square D handle of flat bars."""
    R, H = _u(rng, 0.036, 0.048), _u(rng, 0.11, 0.15)
    t, b = _u(rng, 0.004, 0.007), _u(rng, 0.008, 0.014)
    foot_r, foot_h = R + _u(rng, 0.004, 0.008), _u(rng, 0.006, 0.012)

    def r_out(z):
        return R + (foot_r - R) * float(z < foot_h)

    bar_w, bar_t = _u(rng, 0.012, 0.02), _u(rng, 0.006, 0.009)  # the handle bars' width (y) and thickness
    reach = _u(rng, 0.025, 0.04)
    z_lo, z_hi = H * _u(rng, 0.15, 0.3), H * _u(rng, 0.72, 0.88)
    xi, xo = R - t / 2, R + reach
    handle = [
        _box(((xi + xo) / 2, 0, z_hi - bar_t / 2), (xo - xi, bar_w, bar_t), radius=0.002),
        _box(((xi + xo) / 2, 0, z_lo + bar_t / 2), (xo - xi, bar_w, bar_t), radius=0.002),
        _box((xo - bar_t / 2, 0, (z_lo + z_hi) / 2), (bar_t, bar_w, z_hi - z_lo), radius=0.002),
    ]
    body = _lathe([(0, 0), (foot_r, 0), (foot_r, foot_h), (R, foot_h + 0.004), (R, H), (0, H)])
    cavity = _lathe([(0, b), (R - t, b), (R - t, H + 0.02), (0, H + 0.02)])
    color = _pick(rng, _VIVID + _WOOD + _NEUTRAL)
    parts = [solid(*body, color)] + [solid(*h, color) for h in handle] + [cut(*cavity, _pick(rng, [(235, 235, 230)], 6))]
    return parts, float(np.clip(min(t, bar_t) / 2.6, 0.0009, 0.0016))


def _five_star(rng, seat_bottom, color):
    """Swivel base: gas column, five arms, caster balls (parts, thinnest size)."""
    col_r, arm_len = _u(rng, 0.022, 0.035), _u(rng, 0.26, 0.33)
    wheel, z_arm = _u(rng, 0.022, 0.03), _u(rng, 0.07, 0.1)
    parts = [solid(*_cylinder((0, 0, (z_arm + seat_bottom) / 2), col_r, seat_bottom - z_arm + 0.01), color)]
    phase = _u(rng, 0, 2 * np.pi / 5)
    for k in range(5):
        a = phase + 2 * np.pi * k / 5
        tip = (arm_len * np.cos(a), arm_len * np.sin(a), z_arm)
        caster = (tip[0], tip[1], wheel)
        parts.append(solid(*_capsules([(0, 0, z_arm), tip, caster], 0.015), color))
        parts.append(solid(*_sphere(caster, wheel), (30, 30, 30)))
    return parts


def chair_office_parts(rng):
    """Office chair: thick seat on a five-star swivel base, tall padded back, T armrests."""
    Ws, Ds = _u(rng, 0.46, 0.54), _u(rng, 0.44, 0.52)
    ts, hs = _u(rng, 0.06, 0.09), _u(rng, 0.44, 0.52)
    frame = _pick(rng, [(30, 30, 30), (60, 60, 65), (170, 170, 175)])
    fabric = _pick(rng, _VIVID + _NEUTRAL)
    parts = [solid(*_box((0, 0, hs - ts / 2), (Ds, Ws, ts), radius=0.02), fabric)]
    parts += _five_star(rng, hs - ts + 0.01, frame)
    hb, tbk = _u(rng, 0.45, 0.62), _u(rng, 0.05, 0.08)
    R = rotation("y", np.radians(_u(rng, 5.0, 18.0)))
    foot = np.array([Ds / 2 - tbk / 2, 0.0, hs - 0.03])  # the back's foot sinks 3 cm into the seat
    parts.append(solid(*_box(foot + R @ np.array([0, 0, hb / 2]), (tbk, Ws * _u(rng, 0.85, 1.0), hb), R, radius=0.025), fabric))
    if rng.random() < 0.5:  # headrest on a stem, each overlapping the part below by 1 cm
        top = foot + R @ np.array([0, 0, hb])
        parts.append(solid(*_box(top + R @ np.array([0, 0, 0.04]), (0.025, 0.06, 0.1), R), frame))
        parts.append(solid(*_box(top + R @ np.array([0.0, 0, 0.13]), (0.06, Ws * 0.55, 0.1), R, radius=0.02), fabric))
    za = hs + _u(rng, 0.17, 0.24)
    for sy in (-1, 1):
        y = sy * (Ws / 2 + 0.015)
        parts.append(solid(*_box((0.02, sy * (Ws / 2 - 0.03), hs - ts - 0.005), (0.05, 0.11, 0.02)), frame))  # bracket under the seat
        parts.append(solid(*_box((0.02, y, (hs - ts + za) / 2), (0.035, 0.025, za - hs + ts)), frame))  # post
        parts.append(solid(*_box((0.0, y, za), (_u(rng, 0.22, 0.28), 0.07, 0.03), radius=0.01), frame))  # pad
    return parts, 0.0058


def chair_armchair_parts(rng):
    """Lounge armchair: wide thick cushion between full-depth arm blocks, block back, plinth or feet."""
    W, D = _u(rng, 0.65, 0.85), _u(rng, 0.62, 0.8)
    hs, ha, hb = _u(rng, 0.38, 0.45), _u(rng, 0.55, 0.66), _u(rng, 0.75, 0.95)
    wa, tb = _u(rng, 0.08, 0.16), _u(rng, 0.12, 0.2)  # arm width, back thickness
    z0 = _u(rng, 0.06, 0.14) if rng.random() < 0.5 else 0.0  # short feet or a plinth on the floor
    fabric = _pick(rng, _VIVID + _NEUTRAL + _WOOD)
    rnd = 0.03
    parts = [
        solid(*_box((0, 0, (z0 + hs) / 2), (D, W - 2 * wa + 0.02, hs - z0), radius=rnd), fabric),  # seat block
        solid(*_box((D / 2 - tb / 2, 0, (z0 + hb) / 2), (tb, W, hb - z0), radius=rnd), fabric),  # back
    ]
    for sy in (-1, 1):
        parts.append(solid(*_box((0, sy * (W / 2 - wa / 2), (z0 + ha) / 2), (D, wa, ha - z0), radius=rnd), fabric))
    if z0 > 0:
        leg = _pick(rng, _WOOD + [(30, 30, 30)])
        r = _u(rng, 0.018, 0.03)
        for sx in (-1, 1):
            for sy in (-1, 1):
                parts.append(solid(*_cylinder((sx * (D / 2 - 0.06), sy * (W / 2 - 0.06), (z0 + 0.02) / 2), r, z0 + 0.02), leg))
    return parts, 0.0058


def chair_stool_parts(rng):
    """Bar stool with a low back: tall round seat, splayed legs joined by a foot ring, a curved back rail."""
    rs, ts, hs = _u(rng, 0.17, 0.22), _u(rng, 0.03, 0.05), _u(rng, 0.6, 0.78)
    rl, splay = _u(rng, 0.012, 0.018), _u(rng, 0.04, 0.1)
    frame = _pick(rng, _WOOD + [(30, 30, 30), (170, 170, 175)])
    seat = _pick(rng, _VIVID + _NEUTRAL + _WOOD)
    parts = [solid(*_cylinder((0, 0, hs - ts / 2), rs, ts), seat)]
    r_top = rs * 0.75
    phase = np.pi / 4
    zr = _u(rng, 0.22, 0.35)  # foot ring height
    for k in range(4):
        a = phase + k * np.pi / 2
        d = np.array([np.cos(a), np.sin(a), 0.0])
        parts.append(solid(*_capsules([d * (r_top + splay) + [0, 0, rl], d * r_top + [0, 0, hs - ts + 0.005]], rl), frame))
    r_ring = r_top + splay * (1.0 - (zr - rl) / (hs - ts + 0.005 - rl))  # the legs' distance from the axis at zr
    parts.append(solid(*_torus((0, 0, zr), r_ring, rl * 0.8), frame))
    hb = _u(rng, 0.15, 0.3)
    span = np.radians(_u(rng, 40.0, 65.0))
    for sa in (-1, 1):
        a = sa * span
        base = np.array([rs * 0.85 * np.cos(a), rs * 0.85 * np.sin(a), hs - 0.01])
        parts.append(solid(*_capsules([base, base + [0.02, 0, hb]], rl), frame))
    arc = [(rs * 0.85 * np.cos(a) + 0.02, rs * 0.85 * np.sin(a), hs - 0.01 + hb) for a in np.linspace(-span, span, 9)]
    parts.append(solid(*_capsules(arc, _u(rng, 0.014, 0.022)), frame))
    return parts, float(min(0.0058, rl * 0.8 / 1.5))


def chair_cantilever_parts(rng):
    """Cantilever chair: one bent tube per side (floor, front rise, under the seat, up the back), no back legs."""
    Ws, Ds = _u(rng, 0.42, 0.5), _u(rng, 0.4, 0.48)
    ts, hs = _u(rng, 0.015, 0.03), _u(rng, 0.43, 0.48)
    rt = _u(rng, 0.011, 0.015)
    hb, lean = _u(rng, 0.35, 0.45), _u(rng, 0.03, 0.09)
    metal = _pick(rng, [(190, 190, 195), (30, 30, 30), (150, 150, 155)])
    shell = _pick(rng, _VIVID + _NEUTRAL + _WOOD)
    zt = hs - ts - rt * 0.6  # tube under the seat
    front = -Ds / 2 - _u(rng, 0.0, 0.04)
    y = Ws / 2 - rt
    parts = []
    for sy in (-1, 1):
        pts = [(Ds / 2 - 0.02, sy * y, rt), (front - 0.02, sy * y, rt), (front - 0.03, sy * y, rt + 0.08),
               (front + 0.02, sy * y, zt), (Ds / 2 - 0.03, sy * y, zt), (Ds / 2 + lean, sy * y, hs + hb)]
        parts.append(solid(*_capsules(pts, rt), metal))
    parts.append(solid(*_capsules([(Ds / 2 - 0.02, -y, rt), (Ds / 2 - 0.02, y, rt)], rt), metal))  # floor cross bar
    parts.append(solid(*_box((0, 0, hs - ts / 2), (Ds, Ws, ts), radius=min(0.006, ts / 3)), shell))
    gamma = np.arctan2(lean + 0.03, hs + hb - zt)  # the back tube's lean from vertical
    R = rotation("y", gamma)
    c = np.array([Ds / 2 - 0.03 + (lean + 0.03) * 0.6, 0.0, zt + (hs + hb - zt) * 0.6])
    parts.append(solid(*_box(c + R @ np.array([-rt - 0.004, 0, 0]), (ts, Ws, hb * _u(rng, 0.45, 0.7)), R, radius=min(0.006, ts / 3)), shell))
    return parts, float(min(0.0058, ts / 2.5, rt / 1.2))


def _open_lid(hinge, alpha, length, width, thickness, sink):
    """A laptop lid (or a tablet) hinged at ``hinge``, opened by ``alpha`` from the base's top.

    Returns (lid (sdf, bounds), R_lid, direction hinge -> top edge, back = screen face -> lid back).
    """
    direction = np.array([-np.cos(alpha), 0.0, np.sin(alpha)])
    back = np.array([np.sin(alpha), 0.0, np.cos(alpha)])
    R_lid = np.stack([back, [0.0, 1.0, 0.0], direction], axis=1)
    center = hinge + direction * (length - sink) / 2 + back * thickness / 2
    return _box(center, (thickness, width, length + sink), R_lid, radius=min(0.003, thickness / 3)), R_lid, direction, back


def _screen_decal(hinge, direction, back, R_lid, length, width, thickness, bezel, rng):
    slab = _box(hinge + direction * length / 2 - back * thickness / 2, (2 * thickness, width - 2 * bezel, length - 2 * bezel), R_lid)
    return decal(*slab, _pick(rng, [(20, 30, 60), (30, 60, 110), (15, 15, 20), (40, 90, 130)], 10))


def _key_decal(rng, x0, x1, width, z, body, dark):
    pitch = _u(rng, 0.017, 0.02)

    def keys(q):  # dark key caps with body-coloured gaps
        gap = (np.abs(((q[:, 0] - x0) / pitch) % 1.0 - 0.5) > 0.4) | (np.abs((q[:, 1] / pitch) % 1.0 - 0.5) > 0.4)
        return np.where(gap[:, None], body, dark)

    return decal(*_box(((x0 + x1) / 2, 0, z), (x1 - x0, width, 0.01)), keys)


def laptop_ultrabook_parts(rng):
    """Ultrabook: thin wedge base (thinner at the front), thin lid opened 60-100 deg, thin bezel."""
    W, D = _u(rng, 0.29, 0.33), _u(rng, 0.19, 0.23)
    t0, t1 = _u(rng, 0.006, 0.009), _u(rng, 0.012, 0.016)  # base thickness at the front and at the hinge
    tl = _u(rng, 0.0045, 0.006)
    alpha = np.radians(_u(rng, 60.0, 100.0))
    base = _extrude_y([(-D, 0.0), (0.0, 0.0), (0.0, t1), (-D, t0)], W)
    hinge = np.array([-0.002, 0.0, t1])
    Dl = D * _u(rng, 0.95, 1.0)
    lid, R_lid, direction, back = _open_lid(hinge, alpha, Dl, W, tl, min(0.6 * t1, 0.008))
    body, dark = _pick(rng, _NEUTRAL + [(200, 180, 160)]), _pick(rng, [(25, 25, 28), (45, 45, 50)], 6)
    z_keys = t0 + (t1 - t0) * 0.7
    parts = [solid(*base, body), solid(*lid, body), _key_decal(rng, -D * 0.55, -D * 0.08, W * 0.85, z_keys, body, dark),
             _screen_decal(hinge, direction, back, R_lid, Dl, W, tl, _u(rng, 0.004, 0.008), rng)]
    return parts, tl / 2.4


def laptop_gaming_parts(rng):
    """Gaming laptop: thick base reaching behind the hinge (vent block), thick lid, hinge barrels, wide bezel."""
    W, D = _u(rng, 0.35, 0.4), _u(rng, 0.25, 0.29)
    tb, tl = _u(rng, 0.024, 0.034), _u(rng, 0.01, 0.014)
    rear = _u(rng, 0.015, 0.035)  # the base's vent block behind the hinge line
    alpha = np.radians(_u(rng, 100.0, 125.0))
    base = _box(((rear - D) / 2, 0, tb / 2), (D + rear, W, tb), radius=0.005)
    hinge = np.array([0.0, 0.0, tb])
    Dl = D * _u(rng, 0.9, 0.98)
    lid, R_lid, direction, back = _open_lid(hinge, alpha, Dl, W, tl, min(0.6 * tb, 0.008))
    body = _pick(rng, [(30, 30, 32), (45, 45, 50), (70, 70, 75)])
    accent = _pick(rng, [(200, 40, 40), (40, 200, 80), (30, 120, 230)])
    parts = [solid(*base, body), solid(*lid, body)]
    barrel_len, barrel_r = _u(rng, 0.05, 0.09), tl * _u(rng, 0.8, 1.1)
    for sy in (-1, 1):
        parts.append(solid(*_cylinder(hinge + back * tl / 2 + [0, sy * W / 3, 0], barrel_r, barrel_len, rotation("x", np.pi / 2)), body))
    parts.append(decal(*_box((rear - 0.002, 0, tb / 2), (0.006, W * 0.8, tb * 0.5)), (15, 15, 15)))  # rear vents
    parts.append(_key_decal(rng, -D * 0.62, -D * 0.12, W * 0.9, tb, accent, (20, 20, 22)))
    parts.append(_screen_decal(hinge, direction, back, R_lid, Dl, W, tl, _u(rng, 0.015, 0.025), rng))
    return parts, min(tl / 2.4, 0.0045)


def laptop_tablet_parts(rng):
    """Detachable: a thin keyboard cover, the tablet standing on its lower edge, a kickstand behind it."""
    W, D = _u(rng, 0.27, 0.32), _u(rng, 0.18, 0.22)
    tk, tt = _u(rng, 0.005, 0.008), _u(rng, 0.008, 0.011)  # cover and tablet thickness
    ks = _u(rng, 0.004, 0.006)  # kickstand plate
    alpha = np.radians(_u(rng, 110.0, 135.0))
    cover = _box((-D / 2, 0, tk / 2), (D, W, tk), radius=min(0.002, tk / 3))
    hinge = np.array([0.0, 0.0, tk])
    Dl = D * _u(rng, 1.0, 1.08)
    tablet, R_lid, direction, back = _open_lid(hinge, alpha, Dl, W, tt, tk)
    top = hinge + direction * Dl * _u(rng, 0.45, 0.7) + back * tt / 2
    foot = np.array([top[0] + _u(rng, 0.05, 0.11), 0.0, ks / 2])
    ez = (top - foot) / np.linalg.norm(top - foot)
    ey = np.array([0.0, 1.0, 0.0])
    R_ks = np.stack([np.cross(ey, ez), ey, ez], axis=1)
    stand = _box((top + foot) / 2, (ks, W * _u(rng, 0.8, 0.95), np.linalg.norm(top - foot) + ks), R_ks, radius=min(0.002, ks / 3))
    body = _pick(rng, _NEUTRAL)
    cover_color = _pick(rng, _VIVID + _NEUTRAL)
    parts = [solid(*cover, cover_color), solid(*tablet, body), solid(*stand, body),
             _key_decal(rng, -D * 0.7, -D * 0.15, W * 0.88, tk, cover_color, (30, 30, 32)),
             _screen_decal(hinge, direction, back, R_lid, Dl, W, tt, _u(rng, 0.008, 0.015), rng)]
    return parts, min(tk, ks) / 2.3


def _panel_screen(center, R, tp, Wp, Hp, bezel, rng):
    screen = _box(center - R @ np.array([tp / 2, 0, 0]), (0.012, Wp - 2 * bezel, Hp - 2 * bezel), R)
    return decal(*screen, _pick(rng, [(15, 15, 20), (20, 30, 60), (30, 60, 110)], 10))


def display_arm_parts(rng):
    """Monitor on a desk arm: thin panel, a VESA plate, a jointed arm back to a clamp post behind it."""
    Wp = _u(rng, 0.5, 0.7)
    Hp, tp = Wp * _u(rng, 0.56, 0.62), _u(rng, 0.012, 0.025)
    zb = _u(rng, 0.12, 0.25)
    R = rotation("y", np.radians(_u(rng, 0.0, 8.0)))
    center = np.array([0.0, 0.0, zb + Hp / 2])
    color = _pick(rng, _NEUTRAL)
    metal = _pick(rng, [(30, 30, 30), (180, 180, 185), (120, 120, 125)])
    ra = _u(rng, 0.012, 0.018)
    plate = center + R @ np.array([tp / 2 + 0.008, 0, 0])
    p0 = center + R @ np.array([tp / 2 + 0.02, 0, 0])
    p1 = p0 + [_u(rng, 0.1, 0.18), 0, _u(rng, -0.05, 0.05)]
    p2 = np.array([p1[0] + _u(rng, 0.04, 0.1), 0.0, _u(rng, 0.15, 0.3)])
    p3 = np.array([p2[0], 0.0, 0.04])
    parts = [solid(*_box(center, (tp, Wp, Hp), R, radius=min(0.004, tp / 3)), color),
             solid(*_box(plate, (0.02, 0.1, 0.1), R), metal),
             solid(*_capsules([p0, p1, p2, p3], ra), metal),
             solid(*_box((p3[0], 0, 0.022), (0.07, 0.08, 0.044), radius=0.004), metal),
             _panel_screen(center, R, tp, Wp, Hp, _u(rng, 0.004, 0.012), rng)]
    return parts, min(tp / 3.0, 0.0035, ra / 1.2)


def display_tv_parts(rng):
    """Television: wide thick panel with a back box, low on two V feet near its ends."""
    Wp = _u(rng, 0.6, 0.8)
    Hp, tp = Wp * _u(rng, 0.54, 0.6), _u(rng, 0.02, 0.04)
    zb = _u(rng, 0.04, 0.08)
    center = np.array([0.0, 0.0, zb + Hp / 2])
    R = np.eye(3)
    color = _pick(rng, _NEUTRAL)
    tbx = _u(rng, 0.03, 0.06)
    parts = [solid(*_box(center, (tp, Wp, Hp), radius=min(0.004, tp / 3)), color),
             solid(*_box(center + [tp / 2 + tbx / 2 - 0.004, 0, -Hp * 0.05], (tbx, Wp * _u(rng, 0.6, 0.8), Hp * _u(rng, 0.5, 0.7)), radius=0.006), color)]
    rf, inset = _u(rng, 0.007, 0.012), _u(rng, 0.03, 0.12)
    xf, xb = -_u(rng, 0.05, 0.09), _u(rng, 0.07, 0.12)
    foot = _pick(rng, _NEUTRAL + [(180, 180, 185)])
    for sy in (-1, 1):
        y = sy * (Wp / 2 - inset)
        parts.append(solid(*_capsules([(xf, y, rf), (0.0, y, zb + 0.03), (xb, y, rf)], rf), foot))
    parts.append(_panel_screen(center, R, tp, Wp, Hp, _u(rng, 0.005, 0.015), rng))
    return parts, min(tp / 3.0, 0.0035, rf / 1.2)


def display_curved_parts(rng):
    """Curved monitor: the panel a slab of a vertical cylinder (its ends towards the viewer), pedestal stand."""
    Wp = _u(rng, 0.55, 0.75)
    Hp, tp = Wp * _u(rng, 0.42, 0.56), _u(rng, 0.015, 0.03)
    Rc = _u(rng, 0.8, 1.5)  # radius of curvature (1000R-1800R screens)
    phi = Wp / 2 / Rc
    zb = _u(rng, 0.08, 0.16)
    zc = zb + Hp / 2
    xa = -Rc  # the axis of curvature, in front of the panel's middle at x = 0
    ends = Rc * np.array([np.cos(phi), np.sin(phi)])

    def arc(q):
        vx, vy = q[:, 0] - xa, q[:, 1]
        rho, theta = np.sqrt(vx * vx + vy * vy), np.arctan2(vy, vx)
        cap = np.sqrt((vx - ends[0]) ** 2 + (np.abs(vy) - ends[1]) ** 2)  # rounded ends beyond the angle
        return np.where(np.abs(theta) <= phi, np.abs(rho - Rc), cap) - tp / 2

    def panel(q):
        return sd_2d_box(arc(q), np.abs(q[:, 2] - zc) - Hp / 2)

    lo = np.array([xa + (Rc - tp / 2) * np.cos(phi) - tp, -(Rc + tp) * np.sin(phi) - tp, zb])
    hi = np.array([tp / 2, (Rc + tp) * np.sin(phi) + tp, zb + Hp])
    bezel = _u(rng, 0.006, 0.014)

    def screen(q):
        vx, vy = q[:, 0] - xa, q[:, 1]
        rho, theta = np.sqrt(vx * vx + vy * vy), np.arctan2(vy, vx)
        return np.maximum.reduce([rho - (Rc - tp / 2 + 0.006), (np.abs(theta) - phi) * Rc + bezel, np.abs(q[:, 2] - zc) - Hp / 2 + bezel])

    color = _pick(rng, _NEUTRAL)
    tbase = _u(rng, 0.012, 0.02)
    nx, ny = _u(rng, 0.025, 0.04), _u(rng, 0.05, 0.09)
    xn = tp / 2 + nx / 2 - 0.004
    top = zc + Hp * 0.15
    parts = [solid(panel, (lo, hi), color),
             solid(*_box((xn, 0, (tbase + top) / 2), (nx, ny, top - tbase + 0.004)), color)]
    if rng.random() < 0.5:  # a V-shaped base plate or a disc
        foot = _extrude_y([(xn - 0.02, 0), (xn + 0.12, 0), (xn + 0.12, tbase), (xn - 0.02, tbase)], 0.05)
        parts.append(solid(*foot, color))
        for sy in (-1, 1):
            a = sy * _u(rng, 0.5, 0.8)
            parts.append(solid(*_capsules([(xn, 0, tbase / 2), (xn - 0.2 * np.cos(a), 0.2 * np.sin(a) * 1.2, tbase / 2)], tbase / 2 + 0.002), color))
    else:
        parts.append(solid(*_cylinder((xn - _u(rng, 0.0, 0.04), 0, tbase / 2), _u(rng, 0.09, 0.13), tbase), color))
    parts.append(decal(screen, (lo - 0.01, hi + 0.01), _pick(rng, [(15, 15, 20), (20, 30, 60), (30, 60, 110)], 10)))
    return parts, min(tp / 3.0, 0.0035)


_POT_COLORS = [(180, 90, 50), (200, 110, 70), (230, 230, 225), (60, 60, 65), (70, 110, 160)]


def _round_pot(rng, rb, rt, hp, bowl=False):
    """A pot about z from 0 to hp: a recess down to the soil, flat foot (parts, soil height, top radius)."""
    wall = _u(rng, 0.005, 0.008)
    soil_z = hp - _u(rng, 0.008, 0.02)
    if bowl:  # rounded sides: radius grows like a quarter circle from the foot to the rim
        z = np.linspace(0.0, hp, 10)
        r = rb + (rt - rb) * np.sin(0.5 * np.pi * z / hp)
        outer = [(0.0, 0.0)] + list(zip(r, z))
    else:
        outer = [(0.0, 0.0), (rb, 0.0), (rt, hp)]
    pot = _lathe(outer + [(rt - wall, hp), (rt - wall, soil_z), (0.0, soil_z)])
    soil = _cylinder((0, 0, soil_z), rt - wall - 0.0005, 0.004)
    return [solid(*pot, _pick(rng, _POT_COLORS)), decal(*soil, (80, 55, 35))], soil_z, rt - wall


def _box_pot(rng, side, hp):
    wall = _u(rng, 0.006, 0.01)
    soil_z = hp - _u(rng, 0.008, 0.02)
    pot = _minus(_box((0, 0, hp / 2), (side, side, hp), radius=0.004), _box((0, 0, soil_z + 0.05), (side - 2 * wall, side - 2 * wall, 0.1)))
    soil = _box((0, 0, soil_z), (side - 2 * wall - 0.001, side - 2 * wall - 0.001, 0.004))
    return [solid(*pot, _pick(rng, _POT_COLORS + _WOOD)), decal(*soil, (80, 55, 35))], soil_z, side / 2 - wall


def plant_grass_parts(rng):
    """Grass in a pot: many thin blades arching out of a cylinder or square pot (thin leaves)."""
    hp = _u(rng, 0.06, 0.11)
    if rng.random() < 0.5:
        rb = _u(rng, 0.04, 0.06)
        parts, soil_z, r_in = _round_pot(rng, rb, rb * _u(rng, 1.0, 1.1), hp)
    else:
        parts, soil_z, r_in = _box_pot(rng, _u(rng, 0.08, 0.12), hp)
    h = _u(rng, 0.1, 0.22)
    for k in range(int(rng.integers(12, 22))):
        a = _u(rng, 0, 2 * np.pi)
        d = np.array([np.cos(a), np.sin(a), 0.0])
        start = d * _u(rng, 0.0, 0.6) * r_in + [0, 0, soil_z - 0.004]
        lean, hk = _u(rng, 0.02, 0.08), h * _u(rng, 0.6, 1.0)
        pts = [start, start + d * lean * 0.25 + [0, 0, hk * 0.55], start + d * lean + [0, 0, hk]]
        parts.append(solid(*_capsules(pts, _u(rng, 0.003, 0.004)), _pick(rng, _GREENS)))
    return parts, 0.0021


def plant_tree_parts(rng):
    """Small tree: a tall pot, a trunk (optionally forked) and a canopy of overlapping balls."""
    hp = _u(rng, 0.09, 0.15)
    rb = _u(rng, 0.035, 0.05)
    parts, soil_z, _ = _round_pot(rng, rb, rb * _u(rng, 1.0, 1.2), hp)
    bark = _pick(rng, [(110, 75, 45), (90, 60, 35), (140, 100, 60)])
    ht, rt = _u(rng, 0.15, 0.3), _u(rng, 0.007, 0.011)
    top = np.array([_u(rng, -0.01, 0.01), _u(rng, -0.01, 0.01), soil_z + ht])
    parts.append(solid(*_capsules([(0, 0, soil_z - 0.01), (0, 0, soil_z + ht * 0.5), top], rt), bark))
    centers, radii = [top], [_u(rng, 0.04, 0.06)]
    for _ in range(int(rng.integers(4, 9))):
        k = int(rng.integers(len(centers)))
        r = _u(rng, 0.03, 0.05)
        d = rng.normal(size=3) * [1.0, 1.0, 0.6]
        d /= np.linalg.norm(d)
        d[2] = max(d[2], -0.3)  # the canopy grows sideways and up, never down the trunk
        # 0.6 (r + r_k) from a ball already placed: every ball overlaps its parent (one piece).
        c = centers[k] + d / np.linalg.norm(d) * 0.6 * (r + radii[k])
        centers.append(c)
        radii.append(r)
    parts += [solid(*_sphere(c, r), _pick(rng, _GREENS)) for c, r in zip(centers, radii)]
    return parts, 0.0021


def plant_broadleaf_parts(rng):
    """Broad-leaved plant in a bowl pot: a few large flat leaves on long stems."""
    rb = _u(rng, 0.04, 0.055)
    hp = _u(rng, 0.05, 0.09)
    parts, soil_z, _ = _round_pot(rng, rb, rb * _u(rng, 1.4, 1.7), hp, bowl=True)
    n = int(rng.integers(3, 7))
    for k in range(n):
        a = 2 * np.pi * k / n + _u(rng, -0.4, 0.4)
        tilt = _u(rng, 0.3, 0.9)
        d = np.array([np.sin(tilt) * np.cos(a), np.sin(tilt) * np.sin(a), np.cos(tilt)])
        start = np.array([0.004 * np.cos(a), 0.004 * np.sin(a), soil_z - 0.005])
        end = start + d * _u(rng, 0.06, 0.14)
        parts.append(solid(*_capsules([start, end], 0.004), _pick(rng, _GREENS)))
        side = np.cross(d, [0.0, 0.0, 1.0])
        side /= np.linalg.norm(side)
        R = np.stack([d, side, np.cross(d, side)], axis=1)
        length, width = _u(rng, 0.08, 0.14), _u(rng, 0.045, 0.075)
        parts.append(solid(*_ellipsoid(end + d * length * 0.45, (length / 2, width / 2, 0.0037), R), _pick(rng, _GREENS)))
    return parts, 0.0021


def plant_succulent_parts(rng):
    """Succulent: a low square or round planter, a rosette of thick pointed leaves in rings."""
    hp = _u(rng, 0.07, 0.1)
    if rng.random() < 0.5:
        parts, soil_z, r_in = _box_pot(rng, _u(rng, 0.13, 0.17), hp)
    else:
        r = _u(rng, 0.065, 0.085)
        parts, soil_z, r_in = _round_pot(rng, r * 0.9, r, hp)
    green = _pick(rng, [(110, 160, 120), (90, 140, 100), (140, 170, 110), (120, 120, 150)])
    center = np.array([0.0, 0.0, soil_z + 0.01])
    parts.append(solid(*_sphere(center, 0.02), green))
    rings = int(rng.integers(2, 4))
    for ring in range(rings):
        n = int(rng.integers(6, 10))
        tilt = np.radians(85 - 22 * ring) * _u(rng, 0.9, 1.05)  # outer rings lie flatter
        length = _u(rng, 0.05, 0.08) * (1.0 - 0.2 * ring)
        for k in range(n):
            a = 2 * np.pi * (k + 0.5 * ring) / n
            d = np.array([np.sin(tilt) * np.cos(a), np.sin(tilt) * np.sin(a), np.cos(tilt)])
            side = np.cross(d, [0.0, 0.0, 1.0])
            side /= np.linalg.norm(side)
            R = np.stack([d, side, np.cross(d, side)], axis=1)
            parts.append(solid(*_ellipsoid(center + d * length * 0.5, (length / 2, length * 0.22, _u(rng, 0.005, 0.008)), R), green))
    return parts, 0.0021


def _book_colors(rng):
    return _pick(rng, _VIVID + _WOOD), _pick(rng, [(238, 232, 210)], 8)


def book_paperback_parts(rng):
    """Paperback: a soft cover flush with the pages (no overhang, no recess), slightly rounded spine."""
    W, T = _u(rng, 0.11, 0.15), _u(rng, 0.008, 0.03)
    L = W * _u(rng, 1.4, 1.65)
    cover, pages = _book_colors(rng)
    block = _box((0, 0, 0), (W, L, T), radius=min(T / 3, 0.004))
    c = 0.0012  # the printed cover: a skin on the top, bottom and spine
    skin = lambda q: -np.maximum(np.abs(q[:, 2]) - (T / 2 - c), -W / 2 + c - q[:, 0])  # noqa: E731
    parts = [solid(*block, pages), decal(skin, (np.array([-W, -L, -T]), np.array([W, L, T])), cover)]
    if rng.random() < 0.6:
        parts.append(decal(*_box((0.05 * W, _u(rng, -0.2, 0.2) * L, T / 2), (0.6 * W, _u(rng, 0.1, 0.25) * L, 0.004)), _pick(rng, _VIVID + _NEUTRAL)))
    return parts, float(min(0.002, T / 5))


def _hardcover_half(W, L, T, c, inset, R, hinge):
    """One half of an open book: its board (c thick) and its page block, turned by R about the spine line."""
    board = placed(lambda q: sd_box(q, np.array([W / 2, L / 2, c / 2])), (-np.array([W, L, c]) / 2, np.array([W, L, c]) / 2), R, hinge + R @ np.array([W / 2, 0, c / 2]))
    ph = T - c + c / 2
    pages = placed(lambda q: sd_box(q, np.array([(W - inset) / 2, L / 2 - inset, ph / 2])),
                   (-np.array([W - inset, L - 2 * inset, ph]) / 2, np.array([W - inset, L - 2 * inset, ph]) / 2), R,
                   hinge + R @ np.array([(W - inset) / 2, 0, c / 2 + ph / 2]))
    return board, pages


def book_open_parts(rng):
    """Slightly open hardcover: the front half lifted 8-25 deg about the spine, a round spine joining the halves."""
    W, T = _u(rng, 0.12, 0.17), _u(rng, 0.01, 0.02)  # T: the thickness of one half
    L = W * _u(rng, 1.2, 1.5)
    c, inset = _u(rng, 0.0028, 0.004), _u(rng, 0.002, 0.004)
    angle = np.radians(_u(rng, 8.0, 25.0))
    hinge = np.array([-W / 2, 0.0, 0.0])
    cover, pages = _book_colors(rng)
    # The lower half lies board down; the upper one is the lower mirrored in z, then lifted about the spine line.
    flip = np.diag([1.0, 1.0, -1.0])
    lower = _hardcover_half(W, L, T, c, inset, np.eye(3), hinge + [0, 0, -T])
    up_R = rotation("y", -angle) @ flip
    upper = _hardcover_half(W, L, T, c, inset, up_R, hinge + rotation("y", -angle) @ np.array([0, 0, T]))
    spine = _cylinder(hinge + [0.0, 0, 0], T + 0.001, L, rotation("x", np.pi / 2))
    parts = [solid(*lower[0], cover), solid(*lower[1], pages), solid(*upper[0], cover), solid(*upper[1], pages), solid(*spine, cover)]
    return parts, c / 2.2


def book_tome_parts(rng):
    """Tome: very thick hardcover with wide board overhang, round spine with raised bands, corner guards."""
    W, T = _u(rng, 0.16, 0.22), _u(rng, 0.06, 0.09)
    L = W * _u(rng, 1.2, 1.4)
    c, inset = _u(rng, 0.004, 0.006), _u(rng, 0.005, 0.009)
    cover, pages = _pick(rng, _WOOD + [(120, 30, 30), (30, 60, 40), (30, 30, 70)]), _pick(rng, [(225, 215, 185)], 8)
    shell = _union(_box((T / 4, 0, 0), (W - T / 2, L, T)), _cylinder((-W / 2 + T / 2, 0, 0), T / 2, L, rotation("x", np.pi / 2)))
    spine = -W / 2 + T / 2
    recess = _box((spine + W, 0, 0), (2 * W, L + 1.0, T - 2 * c))
    ov = c / 2
    x0, x1 = spine - ov, W / 2 - inset
    parts = [solid(*_minus(shell, recess), cover), solid(*_box(((x0 + x1) / 2, 0, 0), (x1 - x0, L - 2 * inset, T - 2 * c + 2 * ov)), pages)]
    gold = _pick(rng, [(200, 170, 60)], 10)
    for y in np.linspace(-L / 2, L / 2, int(rng.integers(4, 7)) + 2)[1:-1]:
        parts.append(solid(*_cylinder((spine, y, 0), T / 2 + 0.003, 0.006, rotation("x", np.pi / 2)), gold))
    if rng.random() < 0.5:  # metal corner guards at the fore edge, on both boards
        g = _u(rng, 0.02, 0.03)
        for sy in (-1, 1):
            parts.append(solid(*_box((W / 2 - g / 2 + 0.001, sy * (L / 2 - g / 2 + 0.001), 0), (g, g, T + 0.003)), gold))
    return parts, c / 2.2


def ball_basketball_parts(rng):
    """Basketball: grooves along two great circles and two side circles (the seams), dark seam colour."""
    r = _u(rng, 0.1, 0.12)
    # Grooves wider and deeper than a real ball's (8-12 x 4-6 mm): at least two voxels of the
    # prior's 128^3 grid deep, so the pattern is geometry a reconstruction can see.
    w, depth = _u(rng, 0.008, 0.012), _u(rng, 0.004, 0.006)
    s = _u(rng, 0.6, 0.75)  # the side seams' circles at |x| = s r
    R = rotation("z", _u(rng, 0, np.pi)) @ rotation("x", _u(rng, -0.3, 0.3))
    ball = _sphere((0, 0, 0), r)
    color = _pick(rng, [(220, 110, 40), (200, 80, 30), (160, 60, 40), (230, 140, 60)])

    def grooves(q):
        p = q @ R
        near = r - depth - np.sqrt(np.einsum("ij,ij->i", p, p))
        bands = np.minimum.reduce([np.abs(p[:, 1]), np.abs(p[:, 2]), np.abs(np.abs(p[:, 0]) - s * r)]) - w / 2
        return np.maximum(bands, near)

    parts = [solid(*ball, color), cut(grooves, (np.full(3, -r), np.full(3, r)), (25, 25, 25))]
    return parts, float(min(w / 2.6, 0.0028))


def _truncated_icosahedron_centres() -> np.ndarray:
    """(32, 3) unit vectors: the 12 pentagon centres (an icosahedron's vertices, first) and the 20
    hexagon centres (its face centres) of a football's panels."""
    from scipy.spatial import ConvexHull

    g = (1 + 5**0.5) / 2
    ico = np.array([[-1, g, 0], [1, g, 0], [-1, -g, 0], [1, -g, 0], [0, -1, g], [0, 1, g],
                    [0, -1, -g], [0, 1, -g], [g, 0, -1], [g, 0, 1], [-g, 0, -1], [-g, 0, 1]], dtype=np.float64)
    faces = ico[ConvexHull(ico).simplices].mean(axis=1)
    c = np.concatenate([ico, faces])
    return c / np.linalg.norm(c, axis=1, keepdims=True)


def ball_panelled_parts(rng):
    """Stitched football: 32 pillowed panels (pentagons and hexagons), the surface dipping towards every seam."""
    r = _u(rng, 0.1, 0.115)
    depth, falloff = _u(rng, 0.005, 0.008), _u(rng, 0.018, 0.026)  # the dip at a seam and its width
    C = _truncated_icosahedron_centres() @ rotation("z", _u(rng, 0, np.pi)).T
    dark, light = (25, 25, 25), _pick(rng, [(235, 235, 235), (240, 230, 120), (230, 230, 240)], 8)
    two_tone = rng.random() < 0.6

    def pillows(q):
        n = np.sqrt(np.einsum("ij,ij->i", q, q))
        out = n - r  # the sphere's distance, exact far from the surface
        shell = np.flatnonzero(np.abs(out) < depth + 0.01)  # the panel search only near the surface
        cos = np.clip((q[shell] / np.maximum(n[shell], 1e-12)[:, None]) @ C.T, -1.0, 1.0)
        top2 = np.sort(np.partition(cos, -2, axis=1)[:, -2:], axis=1)
        # Half the angle between the two nearest panel centres times r: the distance to their shared seam.
        seam = 0.5 * r * (np.arccos(top2[:, 0]) - np.arccos(top2[:, 1]))
        dip = depth * np.clip(1.0 - seam / falloff, 0.0, 1.0) ** 2
        out[shell] = n[shell] - (r - dip)  # slope <= 2 depth / falloff < 0.9: close to a distance
        return out

    def colors(q):
        k = np.argmax((q / np.linalg.norm(q, axis=1, keepdims=True)) @ C.T, axis=1)
        return np.where(((k < 12) & two_tone)[:, None], dark, light)

    return [solid(pillows, (np.full(3, -r), np.full(3, r)), colors)], float(min(depth / 2.2, 0.0028))


def ball_squashed_parts(rng):
    """Soft ball resting on the floor: flattened (an oblate spheroid) with a flat contact patch."""
    r = _u(rng, 0.1, 0.12)
    rz = r * _u(rng, 0.78, 0.92)
    patch = rz * _u(rng, 0.05, 0.15)  # the height cut off at the bottom
    a, b = _pick(rng, _VIVID), _pick(rng, _VIVID + _NEUTRAL)
    n = int(rng.integers(2, 7))
    color = (lambda q: np.where((np.floor((np.arctan2(q[:, 1], q[:, 0]) + np.pi) / (2 * np.pi) * 2 * n) % 2 == 0)[:, None], a, b)) \
        if rng.random() < 0.6 else a
    floor = (lambda q: q[:, 2] + rz - patch, (np.array([-r, -r, -rz - 0.01]), np.array([r, r, -rz + patch])))
    return [solid(*_ellipsoid((0, 0, 0), (r, r, rz)), color), cut(*floor)], 2 * r / 72


def _moved(items, R, pivot):
    """(sdf, bounds) items turned by R about ``pivot`` (a keyboard tilted on its feet)."""
    pivot = np.asarray(pivot, dtype=np.float64)
    return [placed(sdf, bounds, R, pivot - R @ pivot) for sdf, bounds in items]


def _key_caps(x0, y0, pitch, keep, cap, kh, z_top):
    """A grid of key caps (sdf, bounds): cell (i, j) at (x0 + i pitch, y0 + j pitch) where ``keep``,
    each ``cap`` wide and ``kh`` high on the base top ``z_top(x)``."""
    n_rows, n_cols = keep.shape

    def keys(q):
        i = np.clip(np.round((q[:, 0] - x0) / pitch), 0, n_rows - 1).astype(int)
        j = np.clip(np.round((q[:, 1] - y0) / pitch), 0, n_cols - 1).astype(int)
        local = np.stack([q[:, 0] - (x0 + i * pitch), q[:, 1] - (y0 + j * pitch), q[:, 2] - z_top(q[:, 0]) - kh / 2 + 0.001], axis=1)
        d = sd_box(local, (cap / 2, cap / 2, kh / 2 + 0.001), radius=0.001)
        return np.where(keep[i, j], d, 0.01)

    top = float(np.max(z_top(np.array([x0 - pitch, x0 + n_rows * pitch]))))
    lo = np.array([x0 - pitch, y0 - pitch, 0.0])
    hi = np.array([x0 + n_rows * pitch, y0 + n_cols * pitch, top + kh + 0.002])
    return keys, (lo, hi)


def _space_bar(x0, y0, pitch, cols, cap, kh, z):
    sx0, sx1 = y0 + cols[0] * pitch - pitch / 2, y0 + (cols[1] - 1) * pitch + pitch / 2
    return _box((x0, (sx0 + sx1) / 2, z + kh / 2 - 0.001), (cap, sx1 - sx0 - (pitch - cap), kh + 0.002), radius=0.001)


def keyboard_lowprofile_parts(rng):
    """Low-profile compact keyboard: flat thin plate (no slant), chiclet keys in a recessed well, no numpad."""
    pitch = 0.019 * _u(rng, 0.95, 1.03)
    n_rows, n_cols = int(rng.integers(5, 7)), int(rng.integers(14, 17))
    cap, kh = pitch * _u(rng, 0.8, 0.87), _u(rng, 0.0035, 0.0045)
    border, tf, well = _u(rng, 0.008, 0.016), _u(rng, 0.007, 0.011), _u(rng, 0.002, 0.0028)
    D, L = n_rows * pitch + 2 * border, n_cols * pitch + 2 * border
    plate = _box((0, 0, tf / 2), (D, L, tf), radius=min(0.003, tf / 3))
    pocket = _box((0, 0, tf), (D - 2 * border + 0.002, L - 2 * border + 0.002, 2 * well))
    x0, y0 = -D / 2 + border + pitch / 2, -L / 2 + border + pitch / 2
    keep = np.ones((n_rows, n_cols), dtype=bool)
    space = (3, n_cols - 5)
    keep[0, space[0]:space[1]] = False
    floor = tf - well
    keys = _key_caps(x0, y0, pitch, keep, cap, kh, lambda x: np.full_like(x, floor))
    base_color, key_color = _pick(rng, _NEUTRAL + [(200, 200, 205)]), _pick(rng, _NEUTRAL)
    parts = [solid(*_minus(plate, pocket), base_color), solid(*keys, key_color),
             solid(*_space_bar(x0, y0, pitch, space, cap, kh, floor), key_color)]
    return parts, float(min(0.0015, kh / 2.4, (pitch - cap) / 1.8, well / 1.4))


def keyboard_tilted_parts(rng):
    """Full-size keyboard on fold-out feet: flat plate tilted up at the back, numpad, arrow-cluster gap."""
    pitch = 0.019 * _u(rng, 0.95, 1.05)
    n_rows = 6
    n_cols = 15 + 4 + 5  # main block, gap + navigation cluster, gap + numpad
    cap, kh = pitch * _u(rng, 0.74, 0.84), _u(rng, 0.005, 0.008)
    border, tf = _u(rng, 0.008, 0.016), _u(rng, 0.012, 0.018)
    D, L = n_rows * pitch + 2 * border, n_cols * pitch + 2 * border
    hf = _u(rng, 0.008, 0.015)  # foot height: the back rises by hf
    plate = _box((0, 0, tf / 2), (D, L, tf), radius=min(0.004, tf / 3))
    x0, y0 = -D / 2 + border + pitch / 2, -L / 2 + border + pitch / 2
    keep = np.ones((n_rows, n_cols), dtype=bool)
    keep[:, 15] = keep[:, 19] = False
    keep[2:4, 16:19] = False  # the navigation cluster: three rows of keys above the arrows
    keep[1, 16] = keep[1, 18] = False
    space = (3, 10)
    keep[0, space[0]:space[1]] = False
    keys = _key_caps(x0, y0, pitch, keep, cap, kh, lambda x: np.full_like(x, tf))
    bar = _space_bar(x0, y0, pitch, space, cap, kh, tf)
    feet = [_box((D / 2 - 0.02, sy * (L / 2 - 0.04), -hf / 2 + 0.002), (0.02, 0.03, hf + 0.004)) for sy in (-1, 1)]
    tilt = np.arctan2(hf, D - 0.02)
    moved = _moved([plate, keys, bar] + feet, rotation("y", -tilt), (-D / 2, 0.0, 0.0))
    base_color, key_color = _pick(rng, _NEUTRAL), _pick(rng, _NEUTRAL)
    parts = [solid(*moved[0], base_color), solid(*moved[1], key_color), solid(*moved[2], key_color)]
    parts += [solid(*m, base_color) for m in moved[3:]]
    return parts, float(min(0.0018, kh / 2.4, (pitch - cap) / 1.8))


def keyboard_split_parts(rng):
    """Ergonomic split keyboard: two key blocks turned apart about z, each with its palm rest at the front."""
    pitch = 0.019 * _u(rng, 0.95, 1.05)
    n_rows, n_cols = int(rng.integers(5, 7)), int(rng.integers(7, 9))
    cap, kh = pitch * _u(rng, 0.74, 0.84), _u(rng, 0.005, 0.008)
    border, tf = _u(rng, 0.008, 0.014), _u(rng, 0.012, 0.018)
    rest, tr = _u(rng, 0.05, 0.08), _u(rng, 0.02, 0.028)  # palm rest depth (x) and height
    angle = np.radians(_u(rng, 8.0, 15.0))
    D, Lh = n_rows * pitch + 2 * border, n_cols * pitch + 2 * border
    base_color, key_color = _pick(rng, _NEUTRAL), _pick(rng, _NEUTRAL)
    rest_color = _pick(rng, _NEUTRAL + [(60, 60, 65)])
    parts = []
    for sy in (-1, 1):
        yc = sy * (Lh / 2 - 0.01)  # the halves overlap by 2 cm in the middle
        plate = _box((0, yc, tf / 2), (D, Lh, tf), radius=min(0.004, tf / 3))
        palm = _box((-D / 2 - rest / 2 + 0.01, yc, tr / 2), (rest + 0.02, Lh * 0.9, tr), radius=min(0.008, tr / 3))
        x0, y0 = -D / 2 + border + pitch / 2, yc - Lh / 2 + border + pitch / 2
        keep = np.ones((n_rows, n_cols), dtype=bool)
        space = (1, n_cols - 2) if sy > 0 else (2, n_cols - 1)
        keep[0, space[0]:space[1]] = False
        keys = _key_caps(x0, y0, pitch, keep, cap, kh, lambda x: np.full_like(x, tf))
        bar = _space_bar(x0, y0, pitch, space, cap, kh, tf)
        moved = _moved([plate, palm, keys, bar], rotation("z", sy * angle), (D / 2, 0.0, 0.0))
        parts += [solid(*moved[0], base_color), solid(*moved[1], rest_color), solid(*moved[2], key_color), solid(*moved[3], key_color)]
    return parts, float(min(0.0018, kh / 2.4, (pitch - cap) / 1.8))


def _surface_point(sdf, origin, direction, reach):
    """The last point inside ``sdf`` along a ray from ``origin`` (a scan of 400 steps over ``reach`` metres)."""
    t = np.linspace(0.0, reach, 400)
    points = np.asarray(origin, dtype=np.float64) + t[:, None] * np.asarray(direction, dtype=np.float64)
    inside = np.flatnonzero(sdf(points) <= 0)
    return points[inside[-1]] if inside.size else np.asarray(origin, dtype=np.float64)


def _mouse_wheel(rng, body_sdf, xw, R=np.eye(3)):
    """A scroll wheel across the body's top ridge at x = xw (axis along R's y), sunk into the body."""
    wr, ww = _u(rng, 0.007, 0.01), _u(rng, 0.005, 0.008)
    up = R @ np.array([0.0, 0.0, 1.0])
    top = _surface_point(body_sdf, np.array([xw, 0.0, 0.0]) + 0.0 * up, up, 0.12)
    return solid(*_cylinder(top - up * 0.35 * wr, wr, ww, R @ rotation("x", np.pi / 2)), (40, 40, 40))


def _floor_cut(L, W, z0):
    return cut(lambda q: q[:, 2] - z0, (np.array([-L, -W, -0.1]), np.array([L, W, z0])))


def mouse_vertical_parts(rng):
    """Vertical mouse: a tall body rolled 25-45 deg onto its right side, flat foot, thumb ledge on the left."""
    Lm, Wm, Hm = _u(rng, 0.09, 0.12), _u(rng, 0.05, 0.065), _u(rng, 0.055, 0.075)
    roll = np.radians(_u(rng, 25.0, 45.0))
    R = rotation("x", -roll)  # the top leans towards -y (the hand's palm faces -y)
    radii = np.array([Lm / 2, Wm / 2, Hm])
    z_floor = -Hm * _u(rng, 0.2, 0.35)
    body_sdf = lambda q: sd_ellipsoid(q @ R, radii)  # noqa: E731
    ext = np.full(3, max(Lm / 2, Hm))
    color = _pick(rng, _NEUTRAL + _VIVID[:2])
    ledge_at = _surface_point(body_sdf, np.array([-Lm * 0.05, 0.0, z_floor + 0.008]), np.array([0.0, 1.0, 0.0]), 0.1)
    ledge = _ellipsoid(ledge_at, (Lm * _u(rng, 0.25, 0.35), _u(rng, 0.012, 0.018), 0.008))
    parts = [solid(body_sdf, (-ext, ext), color), solid(*ledge, color),
             _mouse_wheel(rng, body_sdf, Lm * _u(rng, 0.12, 0.25), R), _floor_cut(Lm, Hm + Wm, z_floor)]
    parts.append(decal(lambda q: Lm * 0.1 - q[:, 0], (-ext - 0.01, ext + 0.01), _pick(rng, _NEUTRAL)))
    return parts, 0.0011


def mouse_flat_parts(rng):
    """Travel mouse: low, symmetric, flat; a button split groove and a touch strip instead of a wheel."""
    Lm, Wm, Hm = _u(rng, 0.08, 0.1), _u(rng, 0.048, 0.06), _u(rng, 0.02, 0.028)
    rz = Hm * _u(rng, 1.3, 1.8)
    z0 = Hm - rz
    radii = np.array([Lm / 2, Wm / 2, rz])
    shell_sdf = lambda q: sd_ellipsoid(q - [0, 0, z0], radii)  # noqa: E731
    bounds = (np.array([-Lm / 2, -Wm / 2, z0 - rz]), np.array([Lm / 2, Wm / 2, Hm]))
    xg = -Lm * _u(rng, 0.0, 0.15)
    groove = (lambda q: np.maximum.reduce([np.abs(q[:, 1]) - 0.0012, xg - q[:, 0], -shell_sdf(q) - 0.0018]), bounds)
    color = _pick(rng, _NEUTRAL + _VIVID)
    strip = _box((Lm * 0.25, 0, Hm), (Lm * 0.2, 0.006, Hm * 0.6))
    parts = [solid(*_minus((shell_sdf, bounds), groove), color), _floor_cut(Lm, Wm, 0.0), decal(*strip, _pick(rng, _NEUTRAL, 20))]
    return parts, 0.0011


def mouse_trackball_parts(rng):
    """Thumb trackball: a broad right-hand body with a large ball set into its left (thumb) side."""
    Lm, Wm, Hm = _u(rng, 0.1, 0.13), _u(rng, 0.07, 0.09), _u(rng, 0.038, 0.05)
    rz = Hm * _u(rng, 1.1, 1.3)
    z0 = Hm - rz
    radii = np.array([Lm / 2, Wm / 2, rz])
    body_sdf = lambda q: sd_ellipsoid(q - [0, 0, z0], radii)  # noqa: E731
    bounds = (np.array([-Lm / 2, -Wm / 2, z0 - rz]), np.array([Lm / 2, Wm / 2, Hm]))
    rb = _u(rng, 0.016, 0.021)
    xb = Lm * _u(rng, 0.0, 0.15)
    side = _surface_point(body_sdf, np.array([xb, 0.0, Hm * 0.45]), np.array([0.0, 1.0, 0.0]), 0.1)
    ball = _sphere(side - [0, rb * 0.45, 0], rb)
    color = _pick(rng, _NEUTRAL)
    parts = [solid(body_sdf, bounds, color), solid(*ball, _pick(rng, _VIVID)),
             _mouse_wheel(rng, body_sdf, Lm * _u(rng, 0.15, 0.28)), _floor_cut(Lm, Wm, 0.0)]
    return parts, 0.0011


GENERATORS: dict[str, Callable] = {
    "display": display_parts,
    "laptop": laptop_parts,
    "chair": chair_parts,
    "mug": mug_parts,
    "ball": ball_parts,
    "keyboard": keyboard_parts,
    "mouse": mouse_parts,
    "book": book_parts,
    "plant": plant_parts,
}

CLASSIC = "classic"  # the family of GENERATORS: what make_shape builds when no family is named

# category -> {family: generator}; the classic family first.
FAMILY_GENERATORS: dict[str, dict[str, Callable]] = {
    "display": {CLASSIC: display_parts, "arm": display_arm_parts, "tv": display_tv_parts, "curved": display_curved_parts},
    "laptop": {CLASSIC: laptop_parts, "ultrabook": laptop_ultrabook_parts, "gaming": laptop_gaming_parts,
               "tablet": laptop_tablet_parts},
    "chair": {CLASSIC: chair_parts, "office": chair_office_parts, "armchair": chair_armchair_parts,
              "stool": chair_stool_parts, "cantilever": chair_cantilever_parts},
    "mug": {CLASSIC: mug_parts, "barrel": mug_barrel_parts, "tumbler": mug_tumbler_parts, "stein": mug_stein_parts},
    "ball": {CLASSIC: ball_parts, "basketball": ball_basketball_parts, "panelled": ball_panelled_parts,
             "squashed": ball_squashed_parts},
    "keyboard": {CLASSIC: keyboard_parts, "lowprofile": keyboard_lowprofile_parts, "tilted": keyboard_tilted_parts,
                 "split": keyboard_split_parts},
    "mouse": {CLASSIC: mouse_parts, "vertical": mouse_vertical_parts, "flat": mouse_flat_parts,
              "trackball": mouse_trackball_parts},
    "book": {CLASSIC: book_parts, "paperback": book_paperback_parts, "open": book_open_parts, "tome": book_tome_parts},
    "plant": {CLASSIC: plant_parts, "grass": plant_grass_parts, "tree": plant_tree_parts,
              "broadleaf": plant_broadleaf_parts, "succulent": plant_succulent_parts},
}

# category -> its family names, the classic one first.
FAMILIES: dict[str, tuple[str, ...]] = {c: tuple(f) for c, f in FAMILY_GENERATORS.items()}


def check_family(category: str, family) -> str:
    """``family`` of ``category`` as a name (None: the classic family); InputValueError naming the known ones."""
    category_spec(category)
    if family is None:
        return CLASSIC
    if family not in FAMILY_GENERATORS[category]:
        raise InputValueError(f"{category}: unknown family {family!r}; known: {', '.join(FAMILIES[category])}")
    return family


def shape_parts(category: str, rng: np.random.Generator, family: Optional[str] = None) -> tuple[list[Part], float]:
    """The parts and voxel size (metres) of one random instance of ``category`` (of ``family``;
    None: the classic family, the generator of :data:`GENERATORS`)."""
    return FAMILY_GENERATORS[category][check_family(category, family)](rng)


def make_shape(category: str, seed=0, detail: float = 1.0, family: Optional[str] = None):
    """One procedural instance: a watertight face-coloured ``trimesh.Trimesh``.

    Args:
        category: one of :data:`~.categories.CATEGORY_NAMES`.
        seed: an int or a sequence of ints for ``np.random.default_rng``; the
            same seed always gives the same shape.
        detail: voxel size divisor (2.0 halves the voxel: finer, slower);
            below 1 thin parts (mug walls, laptop lids) may be lost.
        family: one of ``FAMILIES[category]``; None (or "classic") is the
            category's classic family, the same shape for the same seed as
            before the families existed.
    Returns:
        The mesh in the canonical object frame, centred on its box, metres.
    """
    if detail <= 0:
        raise InputValueError(f"detail must be > 0, got {detail}")
    family = check_family(category, family)
    parts, voxel = shape_parts(category, np.random.default_rng(seed), family)
    mesh = mesh_parts(parts, voxel / detail)
    # The classic family's meshes stay as they always were (scenes and priors were made from them).
    return mesh if family == CLASSIC else _without_specks(mesh)


def _without_specks(mesh, min_faces: int = 64):
    """``mesh`` without closed components of fewer than ``min_faces`` faces, centred again.

    Marching cubes can close a speck of a few faces in a sharp crease (a grass
    blade leaving the soil, two seams crossing at a small angle): a cell
    whose corners see the crease's thin outside region apart from the rest.
    Each speck is a closed surface of its own, so dropping it keeps the mesh
    watertight.
    """
    import trimesh

    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    counts = np.bincount(labels)
    if counts.min() >= min_faces or len(counts) == 1:
        return mesh
    mesh.update_faces(counts[labels] >= min_faces)
    mesh.remove_unreferenced_vertices()
    mesh.apply_translation(-mesh.bounds.mean(axis=0))
    return mesh
