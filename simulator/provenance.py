"""What made a file: the rimr version, the code revision, and the library versions its bytes depend on.

Shards, manifests, checkpoints and reports record these, so a reader can tell whether two files were
made by the same code (the promise that a configuration gives the same bytes holds for one code
revision and one set of library versions, see docs/contract.md).
"""
from __future__ import annotations

import os
import subprocess
from importlib import metadata
from pathlib import Path

#: the repository root when rimr runs from a checkout (editable install); unused otherwise
REPO_ROOT = Path(__file__).resolve().parents[1]


def package_version() -> str:
    """rimr's distribution version, or "unknown" when it is not installed as a distribution."""
    try:
        return metadata.version("rimr")
    except metadata.PackageNotFoundError:
        return "unknown"


def code_revision() -> str:
    """RIMR_CODE_REVISION if set, else the git commit of the checkout rimr runs from, else "unknown"."""
    env = os.environ.get("RIMR_CODE_REVISION")
    if env:
        return env
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"
