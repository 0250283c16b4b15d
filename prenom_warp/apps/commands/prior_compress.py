"""``prenom prior-compress FILES... --out DIR | --in-place``: prior files re-encoded smaller.

Each prior is loaded, re-encoded by :func:`prenom_warp.priors.compress_prior`
(hash tables in uint8 by default, the density grid in float16 with
``--grid-dtype float16``) and written under the same name. The run is a file
conversion with no settings beyond its flags, so it has no config (no
``--config``/``--save-config``) and writes no log (``--out`` holds the priors
only). ``--device`` and ``--seed`` are accepted for consistency and unused.
"""

from __future__ import annotations

import argparse
import datetime
import os
import pathlib

from ._common import add_shared_arguments

NAME = "prior-compress"
HELP = "re-encode prior files smaller: hash tables in uint8, optionally the density grid in float16"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("priors", nargs="+", type=pathlib.Path, metavar="FILE", help="prior files (<category>.safetensors)")
    parser.add_argument("--table-dtype", choices=["uint8", "float16", "float32"], default="uint8",
                        help="storage of the hash tables (uint8: affine codes per level and feature)")
    parser.add_argument("--grid-dtype", choices=["float16", "float32"], default=None,
                        help="storage of the density grid (default: as in each file)")
    parser.add_argument("--in-place", action="store_true", help="replace each file (written atomically) instead of --out")
    add_shared_arguments(parser, out_help="folder for the re-encoded files (same names); or --in-place",
                         seed_help="unused (accepted for consistency)",
                         device_help="unused: the conversion runs on the CPU (accepted for consistency)", config=False)


def out_dir(args: argparse.Namespace):
    return None  # no log: --out holds prior files only (it may be a prior search folder)


def run(args: argparse.Namespace) -> int:
    from prenom_warp.base.errors import InputValueError
    from prenom_warp.priors import compress_prior, load_prior, save_prior
    from prenom_warp.priors.training import git_commit

    if (args.out is None) == (not args.in_place):
        raise InputValueError("prior-compress: give either --out DIR or --in-place")
    note = {"command": "prenom prior-compress", "git_commit": git_commit(),
            "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
    for path in args.priors:
        prior = load_prior(path)
        compressed = compress_prior(prior, table_dtype=args.table_dtype, grid_dtype=args.grid_dtype, note=note)
        destination = path if args.in_place else args.out / path.name
        size = os.path.getsize(path)
        save_prior(compressed, destination)
        record = compressed.provenance["encodings"][-1]
        print(f"{prior.category}: {size / 1e6:.2f} -> {os.path.getsize(destination) / 1e6:.2f} MB"
              f" (tables {prior.table_dtype} -> {compressed.table_dtype}, rms change {record['table_rms_change']:.2e};"
              f" grid {prior.grid_dtype} -> {compressed.grid_dtype}): {destination}")
    return 0
