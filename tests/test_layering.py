"""The import order of the tree (docs/design.md, "Layout"): a module imports only from its own
layer or those below it, every import counted (top-level and deferred ones in functions)."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"kpgen": "kpgen", "render": "kpgen.render", "datasets": "kpgen.datasets", "model": "kpgen.model",
            "cli": "kpgen.cli"}

# lowest first; a module's layer is that of the longest prefix of its dotted name listed here
LAYERS = (
    ("kpgen",),  # core: errors, signals, io, geometry, mesh, objects, ...
    ("kpgen.keypoints",),
    ("kpgen.render",),
    ("kpgen.datasets", "kpgen.datasets.store"),
    ("kpgen.datasets.formats",),
    ("kpgen.datasets.library",),
    ("kpgen.datasets.synth",),
    ("kpgen.datasets.convert",),
    ("kpgen.datasets.analysis",),
    ("kpgen.model", "kpgen.model.stages", "kpgen.model.settings"),
    ("kpgen.model.data",),
    ("kpgen.model.net",),
    ("kpgen.model.train",),
    ("kpgen.model.pose",),
    ("kpgen.model.eval",),
    ("kpgen.cli",),
)
RANK = {prefix: rank for rank, prefixes in enumerate(LAYERS) for prefix in prefixes}


def layer(module: str) -> int:
    parts = module.split(".")
    for n in range(len(parts), 0, -1):
        if ".".join(parts[:n]) in RANK:
            return RANK[".".join(parts[:n])]
    raise KeyError(module)


def modules() -> dict:
    """Dotted name -> source path of every module of the package."""
    found = {}
    for folder, package in PACKAGES.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = list(path.relative_to(ROOT / folder).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join([package, *parts])] = path
    return found


def imports(source: str, module: str, is_package: bool = False) -> list:
    """(line, imported dotted name) of every import in ``source``, relative ones resolved."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = module.split(".")[: len(module.split(".")) - node.level + is_package]
                base = ".".join(anchor + ([base] if base else []))
            found.append((node.lineno, base))
    return found


def upward_imports(source: str, module: str, is_package: bool = False) -> list:
    """"module:line imports NAME (layer a over b)" for each import of a higher layer."""
    mine = layer(module)
    return [f"{module}:{line} imports {name} ({LAYERS[layer(name)][0]} is above {LAYERS[mine][0]})"
            for line, name in imports(source, module, is_package)
            if name.startswith("kpgen") and layer(name) > mine]


# the package's face: `kpgen.ShardDataset` and the like, imported on first use
FACADE = {"kpgen"}


def test_no_module_imports_from_a_layer_above_its_own():
    problems = []
    for module, path in modules().items():
        if module not in FACADE:
            problems += upward_imports(path.read_text(), module, path.name == "__init__.py")
    assert problems == []


def test_every_module_is_in_a_layer():
    for module in modules():
        layer(module)


@pytest.mark.parametrize("module, source, upward", [
    ("kpgen.datasets.store.shards", "from kpgen.model.eval import metrics\n", True),
    ("kpgen.datasets.formats.bop", "def f():\n    import kpgen.render.silhouette\n", False),
    ("kpgen.datasets.formats.bop", "def f():\n    from kpgen.datasets.convert.to_bop import export_bop\n", True),
    ("kpgen.model.net.ffb6d", "from .inputs import FFB6DInputs\n", False),
    ("kpgen.model.data.pipeline", "from ..net.config import FFB6DConfig\n", True),
    ("kpgen.geometry", "from kpgen.keypoints import select\n", True),
])
def test_the_check_sees_an_upward_import(module, source, upward):
    assert bool(upward_imports(source, module)) == upward


def test_the_data_side_runs_without_torch():
    """datasets/ is torch-free (and numba-free): a user converting data never loads the network."""
    heavy = []
    for module, path in modules().items():
        if module.startswith(("kpgen.datasets", "kpgen.keypoints", "kpgen.render")) or layer(module) == 0:
            heavy += [f"{module}:{line} imports {name}" for line, name in imports(path.read_text(), module)
                      if name.split(".")[0] in ("torch", "numba", "torchvision")]
    assert heavy == []
