"""Importing the package must be cheap: no kernel compiled, no open3d import."""

import json
import os
import pathlib
import subprocess
import sys


def test_import_compiles_no_kernel_and_skips_open3d(tmp_path: pathlib.Path):
    cache = tmp_path / "warp-cache"
    code = (
        "import sys, json, importlib, pkgutil\n"
        "import prenom_warp, prenom_warp.kernels, prenom_warp.ops, prenom_warp.reference\n"
        "for pkg in (prenom_warp.kernels, prenom_warp.ops, prenom_warp.reference):\n"
        "    for m in pkgutil.iter_modules(pkg.__path__):\n"
        "        importlib.import_module(pkg.__name__ + '.' + m.name)\n"
        "print(json.dumps({'open3d': 'open3d' in sys.modules}))\n"
    )
    env = dict(os.environ, WARP_CACHE_PATH=str(cache))
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == {"open3d": False}
    compiled = [p for p in cache.rglob("*") if p.suffix in (".o", ".so", ".cubin", ".ptx", ".dll")] if cache.exists() else []
    assert compiled == [], f"import compiled kernels: {compiled}"


def test_kernels_subpackage_is_installed_under_prenom_warp():
    import prenom_warp.kernels as kernels

    assert pathlib.Path(kernels.__file__).parent.name == "kernels"


def test_public_names_resolve():
    import prenom_warp

    missing = [name for name in prenom_warp.__all__ if not hasattr(prenom_warp, name)]
    assert missing == []


def test_every_op_has_a_twin_with_the_same_signature():
    import inspect

    from prenom_warp import ops, reference

    for name in reference.__all__:
        op, twin = getattr(ops, name), getattr(reference, name)
        assert inspect.signature(op).parameters.keys() == inspect.signature(twin).parameters.keys(), name


def test_pyproject_lists_every_subpackage():
    """A subpackage missing from pyproject's list would vanish from a (non-editable) install."""
    import tomllib

    root = pathlib.Path(__file__).resolve().parents[1]
    listed = set(tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    on_disk = {".".join(p.parent.relative_to(root).parts) for p in (root / "prenom_warp").rglob("__init__.py")}
    on_disk.add("prenom_warp.kernels")
    assert listed == on_disk
