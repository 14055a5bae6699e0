"""gpsfm-colmap: global projective structure-from-motion as a COLMAP mapper.

Public API (imported lazily, so ``import gpsfm_colmap`` stays cheap):

* :func:`read_database` — read a COLMAP database read-only;
* :func:`build_tracks`, :class:`ViewGraph` — tracks and the view graph;
* :func:`efns_fundamental` — maximum-likelihood fundamental matrix (EFNS);
* :func:`projective_reconstruction` — the GPSfM core from measured F and tracks;
* :func:`reconstruct` — the whole mapper: database in, ``pycolmap.Reconstruction`` models out.
"""

from __future__ import annotations

import importlib
import zlib  # noqa: F401  (before pycolmap, whose own zlib breaks a later one: estimators.kernels)

__version__ = "0.1.0"

_EXPORTS = {
    "read_database": ".io.database",
    "DatabaseData": ".io.database",
    "build_tracks": ".scene.tracks",
    "Tracks": ".scene.tracks",
    "ViewGraph": ".scene.view_graph",
    "efns_fundamental": ".estimators.efns",
    "efns_fundamental_batch": ".estimators.efns",
    "EFNSOptions": ".estimators.efns",
    "projective_reconstruction": ".controllers.projective",
    "ProjectiveOptions": ".controllers.projective",
    "reconstruct": ".controllers.mapper",
    "MapperOptions": ".controllers.mapper",
    "UserError": ".errors",
}

__all__ = sorted(_EXPORTS) + ["__version__"]


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name], __name__), name)
    raise AttributeError(f"module 'gpsfm_colmap' has no attribute {name!r}")


def __dir__() -> list[str]:
    """The public API too (its names are imported lazily, on first use)."""
    return sorted(set(globals()) | set(__all__))
