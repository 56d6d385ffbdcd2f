"""Shared fixtures: the real test assets of ../shared/assets and one GL context per session."""

from pathlib import Path

import pytest

ASSETS = Path(__file__).resolve().parents[1].parent / "shared" / "assets"
LMO = ASSETS / "bop_lmo_mini"

SHARED_MESHES = {
    "ape": LMO / "models" / "obj_000001.ply",
    "can": LMO / "models" / "obj_000005.ply",
    "duck": LMO / "models" / "obj_000009.ply",
    "banana": ASSETS / "meshes" / "ycb_banana" / "textured_simple_reoriented.obj",
    "fuze": ASSETS / "meshes" / "fuze" / "fuze.obj",
    "gltf_duck": ASSETS / "meshes" / "duck" / "Duck.glb",
}


def asset(path: Path) -> Path:
    """``path`` if the shared assets are here, else skip the test saying why."""
    if not path.exists():
        pytest.skip(f"shared test asset {path} is absent (../shared/assets is not checked out)")
    return path


@pytest.fixture(scope="session")
def renderer():
    from kpgen.render.renderer import shared_renderer

    return shared_renderer()


def mirror(source: Path, target: Path) -> Path:
    """``source`` rebuilt under ``target`` from folders and symlinks to its files (the shared
    assets stay untouched: a test replaces a link, never the file behind it)."""
    for path in sorted(source.rglob("*")):
        copy = target / path.relative_to(source)
        if path.is_dir():
            copy.mkdir(parents=True, exist_ok=True)
        else:
            copy.parent.mkdir(parents=True, exist_ok=True)
            copy.symlink_to(path)
    return target


@pytest.fixture(scope="session")
def ycbv_keypoints(tmp_path_factory) -> Path:
    """A folder of keypoint files (plain FPS on the surface) for the four ycbv_mini objects, for
    the tests that import those frames for another purpose than keypoint selection: with it,
    `from_ycbv(..., keypoints_dir=...)` runs no SIFT-FPS (tens of seconds per import)."""
    from kpgen.keypoints.files import points_text
    from kpgen.keypoints.select import SelectSettings, plain_fps_keypoints
    from kpgen.mesh import load_model

    folder = tmp_path_factory.mktemp("ycbv_keypoints")
    for mesh in sorted((asset(ASSETS / "ycbv_mini") / "models").glob("*/textured_simple.obj")):
        points = plain_fps_keypoints(load_model(mesh, units="m"), SelectSettings(n=8))
        (folder / f"{mesh.parent.name}_8_kps.txt").write_text(points_text(points))
    return folder
