"""Where the shipped data lives: ``assets/`` and ``static/``.

In a wheel they are packed as ``whap_console/_assets`` and ``whap_console/_static``; in a source checkout
(editable install) they are the top-level ``assets/`` and ``static/`` folders.
"""

from __future__ import annotations

from pathlib import Path

_PKG = Path(__file__).resolve().parent


def _pick(packed: str, source: str) -> Path:
    p = _PKG / packed
    if p.is_dir():
        return p
    return _PKG.parent / source


ASSETS_DIR = _pick("_assets", "assets")
URDF_DIR = ASSETS_DIR / "urdf"
SCENARIO_DIR = ASSETS_DIR / "scenarios"
STATIC_DIR = _pick("_static", "static")

PUMA560_URDF = URDF_DIR / "puma560.urdf"
PUMA560_RAIL_URDF = URDF_DIR / "puma560_rail.urdf"
PUMA560_SKIN = URDF_DIR / "puma560_skin.toml"
