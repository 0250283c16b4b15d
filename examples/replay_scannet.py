"""Replay a ScanNet scene (SensReader export with the 2D label exports) through the mapper.

SCENE is a folder with ``color/``, ``depth/``, ``pose/``, ``intrinsic/`` and
``instance-filt/`` + ``label-filt/``; ``scannetv2-labels.combined.tsv`` in it
or one of its two parents (docs/datasets.md). Frames are read in the depth
camera, 10 px cropped per border and depth beyond 6 m dropped (vMAP's
preprocessing); ScanNet records at 30 Hz, so the default keeps every 10th
frame. Prints one row per mapped object: category, dataset label,
observations, box centre and size, mesh faces. Output folder: docs/mapping.md.

    python examples/replay_scannet.py SCENE [--device cuda] [--small] [--out build/examples/scannet]
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from _common import DEFAULT, SMALL, budget, count_faces, example_parser, map_scene, print_table  # noqa: E402

COLUMNS = [
    ("id", "id", "d"),
    ("category", "category", "s"),
    ("source_label", "label", "s"),
    ("n_observations", "obs", "d"),
    ("centre", "centre (m)", "s"),
    ("size_mm", "size x, y, z (mm)", "s"),
    ("faces", "mesh faces", "d"),
]


def _row(out: pathlib.Path, record: dict) -> dict:
    centre = ", ".join(f"{row[3]:.3f}" for row in record["T_world_object"][:3])
    size = ", ".join(f"{1000 * s:.0f}" for s in record["size"])
    return dict(record, centre=centre, size_mm=size, faces=count_faces(out, record))


def main(argv=None) -> list:
    """Map the scene; returns the table's rows (objects.json records with the printed columns)."""
    parser = example_parser(__doc__, "scannet")
    parser.add_argument("scene", type=pathlib.Path, help="ScanNet scene folder (e.g. scans/scene0000_00)")
    args = parser.parse_args(argv)
    for sub in ("color", "depth", "pose"):
        if not (args.scene / sub).is_dir():
            parser.error(f"{args.scene}: no {sub}/ folder (give a ScanNet SensReader export)")
    run_budget = budget(args, dataclasses.replace(DEFAULT, stride=10), dataclasses.replace(SMALL, stride=10))
    records, run, wall = map_scene(args.scene, args.out, args, run_budget, extra=["--format", "scannet"])
    rows = [_row(args.out, record) for record in records]
    print(f"\n{args.scene.name}: {len(rows)} objects from {run['frames']} frames in {wall:.1f} s on {run['device']['device']}\n")
    print_table(COLUMNS, rows)
    return rows


if __name__ == "__main__":
    main()
