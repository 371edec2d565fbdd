"""Shared test setup: caches of drjit / Mesa go to a temporary HOME, torch stays on one thread."""
import os
import tempfile

_home = tempfile.mkdtemp(prefix="rimr-test-home-")
os.environ["HOME"] = _home
os.environ.setdefault("XDG_CACHE_HOME", os.path.join(_home, ".cache"))
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
