"""Where the shipped data lives: ``assets/`` and ``static/``.

In a wheel they are packed as ``whap_console/_assets`` and ``whap_console/_static``; in a source checkout
(editable install) they are the top-level ``assets/`` and ``static/`` folders.
"""

from __future__ import annotations

from pathlib import Path

from whap_console.core.errors import ConfigError

_PKG = Path(__file__).resolve().parents[1]  # the whap_console package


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
#: the default skin: the optimised layout (the paper's counts, 27 on link 2 and 22 on link 3, 50–120 mm spacing,
#: the smallest covering radius per face found; ``scripts/generate_puma_assets.py``)
PUMA560_SKIN = URDF_DIR / "puma560_skin.toml"
#: the first layout, a hand-placed grid on the same faces (the forearm's front and back faces carry 3 sensors each
#: and leave points 186 mm from the nearest sensor), kept for comparison
PUMA560_SKIN_GRID = URDF_DIR / "puma560_skin_grid.toml"


def output_directory(path, option: str = "--out") -> Path:
    """``path`` as a created directory; a :class:`ConfigError` naming ``option`` if it cannot be made."""
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(out, option, f"cannot create the output directory ({exc.strerror})",
                          "a writable directory") from None
    return out
