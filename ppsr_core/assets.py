"""Where the robot's URDF and meshes live.

``ui_assets/`` (next to the package) holds ``urdf/ppsr.urdf`` and ``meshes/``; mesh paths in the
URDF are relative (``../meshes/...``) so pinocchio, yourdfpy and viser load it unchanged. The
environment variable ``PPSR_ASSETS_DIR`` points elsewhere (e.g. an installed copy). Regenerate
with ``python -m ppsr_core._build_assets``.
"""

from __future__ import annotations

import os
from pathlib import Path

#: Environment variable overriding the assets folder.
ASSETS_ENV_VAR: str = "PPSR_ASSETS_DIR"


def assets_dir() -> Path:
    """The assets folder: ``$PPSR_ASSETS_DIR`` if set, else ``<repo>/ui_assets``."""
    override = os.environ.get(ASSETS_ENV_VAR)
    if override:
        return Path(override).expanduser().resolve()
    return Path(__file__).resolve().parent.parent / "ui_assets"


def urdf_path() -> Path:
    """Path of the robot description ``<assets>/urdf/ppsr.urdf``."""
    return assets_dir() / "urdf" / "ppsr.urdf"


def meshes_dir() -> Path:
    """Folder of the meshes referenced by the URDF, ``<assets>/meshes``."""
    return assets_dir() / "meshes"


def traces_dir() -> Path:
    """Folder of the recorded breathing traces shipped with the dashboard,
    ``<assets>/traces`` (``t_s,displacement_mm`` CSV files)."""
    return assets_dir() / "traces"
