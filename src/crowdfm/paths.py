"""Where crowdfm finds outside data: the PEDSIM scenarios, BARN layouts and human trajectories.

Nothing is downloaded. The search order for the shared data folder is:
1. the environment variable ``CROWDFM_DATA`` (a folder holding ``scenarios/``, ``barn/``, ``human/``);
2. ``../shared/data`` next to the current directory or any of its parents;
3. ``../shared/data`` next to the source checkout this package was installed from (editable installs).
The package runs without any of them: it ships its own worlds in ``crowdfm/worlds``.
"""

from __future__ import annotations

import os
from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
WORLDS_DIR = PACKAGE_DIR / "worlds"
WEIGHTS_DIR = PACKAGE_DIR / "weights"


def shared_data_dir() -> Path | None:
    env = os.environ.get("CROWDFM_DATA")
    if env:
        p = Path(env).expanduser()
        return p if p.is_dir() else None
    for base in [Path.cwd(), *Path.cwd().parents, *PACKAGE_DIR.parents]:
        cand = base.parent / "shared" / "data" if base.name else None
        if cand is not None and cand.is_dir():
            return cand
        cand = base / "shared" / "data"
        if cand.is_dir():
            return cand
    return None


def shared_subdir(name: str) -> Path | None:
    """``scenarios``, ``barn`` or ``human`` inside the shared data folder, if present."""
    root = shared_data_dir()
    if root is None:
        return None
    p = root / name
    return p if p.is_dir() else None
