"""The package's layers: every import points from a higher layer to a lower one.

The layers (docs/design.md, "Package layout"), lowest first. ``core`` and
``data`` share a level and never import each other. The reference twins are
imported by the product path only lazily (inside a function), so that a
user's process never loads them unless ``use_reference`` asks.
"""

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "prenom_warp"

# subpackage -> level; a module may import from a strictly lower level or its own subpackage
LEVELS = {
    "base": 0,
    "kernels": 1,
    "ops": 2,
    "reference": 3,
    "core": 4,
    "data": 4,
    "priors": 5,
    "tracking": 5,
    "search": 6,
    "mapping": 7,
    "evaluation": 8,
    "apps": 9,
}


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        if len(parts) == 1:
            continue  # prenom_warp/__init__.py: the public API, above every layer
        yield path, parts
    for path in sorted((ROOT / "kernels").rglob("*.py")):
        yield path, ("kernels",) + path.relative_to(ROOT / "kernels").with_suffix("").parts


def _imports(path: pathlib.Path, parts: tuple):
    """(lineno, absolute module, imported names, at module level?) for each prenom_warp import."""
    tree = ast.parse(path.read_text())
    is_package = parts[-1] == "__init__"
    here = ["prenom_warp", *parts[:-1]] if not is_package else ["prenom_warp", *parts[:-1]]
    top_level = {id(node) for node in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - (node.level - 1)]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            if module.startswith("prenom_warp"):
                yield node.lineno, module, [alias.name for alias in node.names], id(node) in top_level
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("prenom_warp"):
                    yield node.lineno, alias.name, [], id(node) in top_level


def _subpackage(module: str, names: list) -> str | None:
    rest = module.split(".")[1:]
    if rest:
        return rest[0]
    # ``from prenom_warp import x``: x names the subpackage
    return names[0] if len(names) == 1 and names[0] in LEVELS else None


def test_imports_point_down():
    wrong = []
    for path, parts in _modules():
        own = parts[0]
        for lineno, module, names, _ in _imports(path, parts):
            target = _subpackage(module, names)
            if target is None:
                wrong.append(f"{path.relative_to(ROOT)}:{lineno} imports the package root ({module} {names})")
                continue
            if target == own:
                continue
            if LEVELS[target] >= LEVELS[own]:
                wrong.append(f"{path.relative_to(ROOT)}:{lineno} ({own}) imports {module} ({target})")
    assert wrong == [], "\n".join(wrong)


def test_reference_twins_are_imported_lazily_by_the_product_path():
    eager = []
    for path, parts in _modules():
        if parts[0] == "reference":
            continue
        for lineno, module, names, at_module_level in _imports(path, parts):
            if at_module_level and _subpackage(module, names) == "reference":
                eager.append(f"{path.relative_to(ROOT)}:{lineno} imports {module} at import time")
    assert eager == [], "\n".join(eager)


def test_no_private_name_is_imported_across_modules():
    private = []
    for path, parts in _modules():
        for lineno, module, names, _ in _imports(path, parts):
            hidden = [part for part in module.split(".") if part.startswith("_") and not part.startswith("__")]
            if hidden and _subpackage(module, names) != parts[0]:
                private.append(f"{path.relative_to(ROOT)}:{lineno} imports from {module}, private to another subpackage")
            for name in names:
                if name.startswith("_") and not name.startswith("__"):
                    if _is_module(module, name):
                        continue  # a private module of a package (``from . import _common``) is its own business
                    private.append(f"{path.relative_to(ROOT)}:{lineno} imports {name} from {module}")
    assert private == [], "\n".join(private)


def _is_module(module: str, name: str) -> bool:
    parts = module.split(".")[1:] + [name]
    root = ROOT / "kernels" if parts and parts[0] == "kernels" else PACKAGE
    parts = parts[1:] if parts and parts[0] == "kernels" else parts
    target = root.joinpath(*parts)
    return target.with_suffix(".py").exists() or (target / "__init__.py").exists()


@pytest.mark.parametrize("name", sorted(LEVELS))
def test_each_layer_is_a_package(name):
    folder = ROOT / "kernels" if name == "kernels" else PACKAGE / name
    assert (folder / "__init__.py").exists()
