"""Files shipped inside the package, found through :mod:`importlib.resources`.

They are package data (``pyproject.toml``), so an installed grainctl finds them
wherever it runs from, as a checkout does:

- ``grainctl/models/``: the trained checkpoints (:data:`SHIPPED_MODELS`);
- ``grainctl/api/static/``: the dashboard's files.
"""

from __future__ import annotations

import os
from importlib.resources import files
from pathlib import Path


def package_path(*parts: str) -> Path:
    """A file or folder shipped in the ``grainctl`` package, as a filesystem path.

    Installed packages (wheels, checkouts) are directories, so the resource is a real
    file; a zipped install is not supported (the model loader and the static file
    server need paths)."""
    res = files("grainctl").joinpath(*parts)
    return Path(os.fspath(res))  # type: ignore[call-overload]


MODELS_DIR = package_path("models")
STATIC_DIR = package_path("api", "static")

# name -> checkpoint: what each model was trained on is in README "Models"
SHIPPED_MODELS = {
    "grain-sim-small": MODELS_DIR / "grain-sim-small.pt",
    "grain-sim-vector": MODELS_DIR / "grain-sim-vector.pt",
    "grain-sim-quantile": MODELS_DIR / "grain-sim-quantile.pt",
    "grain-release-small": MODELS_DIR / "grain-release-small.pt",
    "grain-release-quantile": MODELS_DIR / "grain-release-quantile.pt",
}
