"""Registers and spills of the per-sample MLP's kernels for sm_90, from ptxas on this machine (no GPU needed).

Each variant's Warp module is compiled to PTX (``wp.compile_aot_module``),
its PTX version lowered to what the local ptxas reads, and assembled with
``ptxas -v -arch=sm_90``; ptxas reports each entry function's registers and
spill bytes. The GPU-side counterpart (what the driver loaded) is
benchmarks/kernel_attributes.py.

    python benchmarks/sample_mlp_registers.py [--ptxas /usr/local/cuda/bin/ptxas]
"""

from __future__ import annotations

import argparse
import pathlib
import re
import shutil
import subprocess
import tempfile

import warp as wp

# (n_in, width, hidden layers), (samples forward, backward), storage, dot chains, forward stores.
VARIANTS = [
    ((32, 64, 1), (2, 2), "bfloat16", 1, False),
    ((32, 64, 1), (2, 2), "bfloat16", 4, False),
    ((32, 64, 1), (2, 2), "bfloat16", 1, True),
    ((32, 64, 1), (1, 1), "bfloat16", 1, True),
    ((32, 32, 2), (1, 1), "bfloat16", 1, False),
    ((32, 32, 2), (1, 1), "bfloat16", 1, True),
    ((32, 16, 1), (2, 2), "bfloat16", 1, True),
]


def ptxas_report(ptxas: str, ptx: pathlib.Path, folder: pathlib.Path) -> list[tuple[str, int, int]]:
    """(entry, registers, spill store bytes) per entry function of one PTX file."""
    text = re.sub(r"^\.version \d+\.\d+", ".version 9.0", ptx.read_text(), flags=re.M)  # the local ptxas's
    source = folder / "module.ptx"
    source.write_text(text)
    run = subprocess.run([ptxas, "-v", "-arch=sm_90", "-o", str(folder / "module.cubin"), str(source)],
                         capture_output=True, text=True, check=True)  # fmt: skip
    rows = []
    for block in run.stderr.split("Compiling entry function")[1:]:
        name = re.search(r"'(\w+)'", block).group(1)
        regs = int(re.search(r"Used (\d+) registers", block).group(1))
        spills = int(re.search(r"(\d+) bytes spill stores", block).group(1))
        rows.append(("backward" if "backward" in name else "forward", regs, spills))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ptxas", default=shutil.which("ptxas") or "/usr/local/cuda/bin/ptxas")
    args = parser.parse_args()
    wp.config.quiet = True
    wp.init()
    from prenom_warp.kernels.sample_mlp import sample_mlp_kernels

    for shape, samples, storage, chains, stores in VARIANTS:
        forward, _ = sample_mlp_kernels(*shape, 4, samples, storage, chains, stores)
        with tempfile.TemporaryDirectory() as name:
            folder = pathlib.Path(name)
            paths = wp.compile_aot_module(forward.module, arch=90, module_dir=name, use_ptx=True)
            rows = [row for p in paths if str(p).endswith(".ptx") for row in ptxas_report(args.ptxas, pathlib.Path(p), folder)]
        label = f"{shape[1]}x{shape[2]} samples {samples} {storage} chains {chains} forward_stores {int(stores)}"
        print(f"{label:60s} " + "  ".join(f"{kind} {regs} regs {spills} B spilled" for kind, regs, spills in sorted(rows)))


if __name__ == "__main__":
    main()
