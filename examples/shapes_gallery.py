"""Shapes gallery: a contact sheet of procedural instances, one of the shape families, and a sample synthetic frame.

Renders a few instances of each of the nine categories with the Warp ray
caster (one row per category, seen from the front-left, the user's side,
so the canonical frame shows: screens face the viewer, mug handles point
right-back along +x) and one frame of a synthetic table-top scene as RGB,
depth and instance mask side by side (boxes and categories drawn on the
mask). With ``--families``, also a sheet with one row per category and one
instance of each of its families (``FAMILIES``) per column, the family named under it.
Images are composed with numpy and OpenCV.

    python examples/shapes_gallery.py [--device cuda] [--small] [--families] [--out build/shapes_gallery]
"""

from __future__ import annotations

import argparse
import os
import pathlib
import time

import numpy as np

_ROOT = pathlib.Path(__file__).resolve().parents[1]
os.environ.setdefault("WARP_CACHE_PATH", str(_ROOT / "build" / "warp-cache"))

from prenom_warp.data.render import RaycastRenderer, RenderObject, intrinsics_from_fov, look_at  # noqa: E402
from prenom_warp.data.scenes import SceneConfig, generate_scene  # noqa: E402
from prenom_warp.data.shapes import CATEGORY_NAMES, FAMILIES, ProceduralShapes, make_shape  # noqa: E402

# Viewing direction (from the object towards the camera) per category: the
# user's side (-x), a little to the right (-y) and above.
_VIEW = {c: (-1.0, -0.75, 0.7) for c in CATEGORY_NAMES}
_VIEW.update(mug=(-0.35, -1.0, 0.75), book=(-0.6, -0.9, 1.0), keyboard=(-1.0, -0.5, 1.0), mouse=(-0.9, -0.8, 0.9))


def _bgr8(rgb: np.ndarray) -> np.ndarray:
    return (np.clip(rgb, 0, 1)[..., ::-1] * 255).round().astype(np.uint8)


def _label(image: np.ndarray, text: str, origin=(6, 18), scale=0.5):
    import cv2

    cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 3, cv2.LINE_AA)
    cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, (30, 30, 30), 1, cv2.LINE_AA)


def _colorize_depth(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Turbo colour map over the objects' depth range (near = red), black where invalid."""
    import cv2

    valid = depth > 0
    near = depth[mask > 0] if (mask > 0).any() else depth[valid]
    lo, hi = (near.min() - 0.3, near.max() + 0.6) if near.size else (0.0, 1.0)
    scaled = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
    image = cv2.applyColorMap((255 * (1 - scaled)).astype(np.uint8), cv2.COLORMAP_TURBO)
    image[~valid] = 0
    return image


def _colorize_mask(mask: np.ndarray, detections) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(7)
    palette = rng.integers(60, 255, (256, 3)).astype(np.uint8)
    palette[0] = 0
    image = np.ascontiguousarray(palette[np.clip(mask, 0, 255)])
    for det in detections:
        x0, y0, x1, y1 = det.box
        cv2.rectangle(image, (x0, y0), (x1 - 1, y1 - 1), (255, 255, 255), 1)
        _label(image, det.label, (x0 + 2, max(12, y0 + 12)), 0.4)
    return image


class Example:
    """Render the contact sheet and the sample frame; ``small`` for a quick CPU run."""

    def __init__(self, device: str = "cpu", small: bool = False, out_dir=_ROOT / "build" / "shapes_gallery",
                 families: bool = False):
        self.device = device
        self.families = families  # also the families sheet (families.png)
        self.small = small
        self.out_dir = pathlib.Path(out_dir)
        self.n_instances = 2 if small else 6
        self.tile = (96, 72) if small else (240, 180)
        self.detail = 0.5 if small else 1.0

    def contact_sheet(self) -> np.ndarray:
        """(rows x tile) BGR uint8 image: one row per category."""
        w, h = self.tile
        K = intrinsics_from_fov(w, h, 35.0)
        rows = []
        for category in CATEGORY_NAMES:
            source = ProceduralShapes(category, n_instances=200, detail=self.detail)
            tiles = []
            for instance in source.instance_ids[: self.n_instances]:
                mesh = source.mesh(instance)
                direction = np.asarray(_VIEW[category]) / np.linalg.norm(_VIEW[category])
                distance = 0.55 * np.linalg.norm(mesh.extents) / np.tan(np.radians(17.5))
                renderer = RaycastRenderer([RenderObject(mesh)], device=self.device)
                tiles.append(_bgr8(renderer.render(K, look_at(direction * distance, np.zeros(3))).rgb[0]))
            row = np.concatenate(tiles, axis=1)
            _label(row, category)
            rows.append(row)
        return np.concatenate(rows, axis=0)

    def _tile(self, mesh, category: str, K) -> np.ndarray:
        direction = np.asarray(_VIEW[category]) / np.linalg.norm(_VIEW[category])
        distance = 0.55 * np.linalg.norm(mesh.extents) / np.tan(np.radians(17.5))
        renderer = RaycastRenderer([RenderObject(mesh)], device=self.device)
        return _bgr8(renderer.render(K, look_at(direction * distance, np.zeros(3))).rgb[0])

    def families_sheet(self) -> np.ndarray:
        """(rows x tile) BGR uint8 image: one row per category, one instance of each family per column."""
        w, h = self.tile
        K = intrinsics_from_fov(w, h, 35.0)
        width = max(len(f) for f in FAMILIES.values())
        rows = []
        for category in CATEGORY_NAMES:
            tiles = []
            for family in FAMILIES[category]:
                tile = self._tile(make_shape(category, seed=[1, 36], detail=self.detail, family=family), category, K)
                _label(tile, family, (6, h - 8), 0.4)
                tiles.append(tile)
            tiles += [np.full((h, w, 3), 255, np.uint8)] * (width - len(tiles))
            row = np.concatenate(tiles, axis=1)
            _label(row, category)
            rows.append(row)
        return np.concatenate(rows, axis=0)

    def sample_frame(self) -> np.ndarray:
        """RGB | depth | instance mask of one synthetic scene frame (BGR uint8)."""
        scale = 0.25 if self.small else 1.0
        config = SceneConfig(
            n_frames=4, width=int(640 * scale), height=int(480 * scale),
            focal=SceneConfig.focal * scale, cx=320.0 * scale - 0.5, cy=240.0 * scale - 0.5,
        )
        sources = {c: ProceduralShapes(c, config.shape_instances, detail=self.detail) for c in CATEGORY_NAMES}
        categories = ["laptop", "mug", "book", "plant", "mouse", "keyboard"]
        scene = generate_scene(seed=2, config=config, device=self.device, categories=categories, sources=sources)
        frame = scene.frames[1]
        return np.concatenate([_bgr8(frame.rgb), _colorize_depth(frame.depth, frame.instance_mask), _colorize_mask(frame.instance_mask, frame.detections)], axis=1)

    def run(self) -> list:
        import cv2

        self.out_dir.mkdir(parents=True, exist_ok=True)
        written = []
        sheets = [("contact_sheet.png", self.contact_sheet), ("synthetic_frame.png", self.sample_frame)]
        if self.families:
            sheets.append(("families.png", self.families_sheet))
        for name, make in sheets:
            start = time.perf_counter()
            path = self.out_dir / name
            cv2.imwrite(str(path), make())
            print(f"{path}  ({time.perf_counter() - start:.1f} s)")
            written.append(path)
        return written


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu", help="Warp device: cpu, cuda, cuda:1, ...")
    parser.add_argument("--small", action="store_true", help="a quick low-resolution run")
    parser.add_argument("--out", default=str(_ROOT / "build" / "shapes_gallery"))
    parser.add_argument("--families", action="store_true", help="also the families sheet: one instance of every shape family")
    args = parser.parse_args()
    Example(args.device, args.small, args.out, families=args.families).run()
