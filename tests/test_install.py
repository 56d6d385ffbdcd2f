"""The package installs as one `kpgen` namespace and imports from outside the checkout."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PARTS = ["kpgen", "kpgen.render", "kpgen.datasets", "kpgen.model", "kpgen.cli"]


def _imports_from(python_path, cwd):
    code = "import importlib, json; print(json.dumps({m: importlib.import_module(m).__file__ for m in %r}))" % PARTS
    env = {"PYTHONPATH": str(python_path), "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd, env=env)
    assert out.returncode == 0, out.stderr
    import json

    return json.loads(out.stdout)


def test_a_regular_install_imports_from_outside_the_checkout(tmp_path):
    target = tmp_path / "site"
    build = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation",
         "--target", str(target), str(ROOT)], capture_output=True, text=True)
    assert build.returncode == 0, build.stderr
    # One namespace: nothing generic lands at the top of site-packages.
    top = {p.name for p in target.iterdir() if not p.name.endswith((".dist-info", ".egg-info"))}
    assert "kpgen" in top and not top & {"datasets", "model", "cli", "render"}
    files = _imports_from(target, cwd=tmp_path)
    for module, file in files.items():
        assert Path(file).is_relative_to(target), (module, file)
    assert Path(files["kpgen.datasets"]).parent.name == "datasets"


def test_the_editable_install_resolves_into_this_checkout(tmp_path):
    code = "import kpgen.render, kpgen.cli.main; print(kpgen.render.__file__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert Path(out.stdout.strip()) == ROOT / "render" / "__init__.py"
