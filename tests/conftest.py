"""Shared test setup: caches of drjit / Mesa go to a temporary HOME, torch stays on one thread."""
import os
import tempfile

_home = tempfile.mkdtemp(prefix="rimr-test-home-")
os.environ["HOME"] = _home
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_home, ".cache"))
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


import pytest  # noqa: E402


@pytest.fixture(scope="module")
def boxcar_assets(tmp_path_factory):
    """A mesh folder with one car-sized box (sedan) and a rig file with a tiny 32 x 24 camera."""
    import trimesh

    root = tmp_path_factory.mktemp("boxcar")
    trimesh.creation.box((4.2, 1.8, 1.4)).export(root / "box.obj")
    (root / "meshes.toml").write_text('[boxcar]\nfile = "box.obj"\ncategory = "sedan"\n')
    (root / "rig.toml").write_text('base = "3drimr-2snap"\n[camera]\nwidth = 32\nheight = 24\n')
    return root
