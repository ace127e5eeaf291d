"""All strategies by name, for the console's selector, the headless API and ``compare``."""

from __future__ import annotations

from whap_console.core.constants import D_MAX, D_MIN
from whap_console.core.errors import ConfigError
from whap_console.core.strategies.base import Strategy
from whap_console.core.strategies.edge_guard import WhapEdgeGuard
from whap_console.core.strategies.hold import WhapHold
from whap_console.core.strategies.ls_repulsion import LeastSquaresRepulsion
from whap_console.core.strategies.passthrough import Passthrough
from whap_console.core.strategies.qp_damper import QPVelocityDamper
from whap_console.core.strategies.uniform_slowdown import UniformSlowdown
from whap_console.core.strategies.whap import WhapEq8, WhapEq14, WhapEq17

#: the strategy a simulation, scenario or console uses unless told otherwise
DEFAULT_STRATEGY = "whap_hold"

#: name -> (human label, factory taking (d_min, d_max))
STRATEGIES: dict[str, tuple[str, object]] = {
    "whap_hold": ("WHAP, held command tracked within Eq. 14's bounds, with the edge guard (across and along the "
                  "face normal) and the cell points (beyond the paper; default)",
                  lambda d_min, d_max: WhapHold(edge_points=True, edge_rule="model", cell_points=True,
                                                edge_normal_rows=True)),
    "whap_hold_no_cells": ("WHAP hold with the edge guard across the edges only, without the cell points and the "
                           "Eq. 7 guard (beyond the paper; the default before issue 15's control cases)",
                           lambda d_min, d_max: WhapHold(edge_points=True, edge_rule="model")),
    "whap_hold_no_edges": ("WHAP, held command tracked within Eq. 14's bounds, no edge guard (beyond the paper)",
                           lambda d_min, d_max: WhapHold(edge_points=False)),
    "whap_hold_edges_witness": ("WHAP hold with the first edge points' witness veto (beyond the paper; "
                                "for comparison)", lambda d_min, d_max: WhapHold(edge_points=True,
                                                                                  edge_rule="witness")),
    "whap": ("WHAP filter (Eq. 14)", lambda d_min, d_max: WhapEq14()),
    "whap_eq8": ("WHAP conservative (Eq. 8)", lambda d_min, d_max: WhapEq8()),
    "whap_eq17": ("WHAP weighted pseudo-inverse (Eq. 17)", lambda d_min, d_max: WhapEq17()),
    "whap_edge_guard": ("WHAP + tangential guard inside d_min (beyond the paper)",
                        lambda d_min, d_max: WhapEdgeGuard()),
    "uniform_slowdown": ("Uniform slowdown, MoveIt Servo θ = 20 mm",
                         lambda d_min, d_max: UniformSlowdown(theta=0.020)),
    "uniform_slowdown_matched": ("Uniform slowdown, θ = d_max",
                                 lambda d_min, d_max: UniformSlowdown.matched(d_min, d_max)),
    "qp_damper": ("QP velocity damper (Clarabel)", lambda d_min, d_max: QPVelocityDamper()),
    "ls_repulsion": ("Least-squares repulsion (Eq. 3)", lambda d_min, d_max: LeastSquaresRepulsion()),
    "none": ("None (raw command)", lambda d_min, d_max: Passthrough()),
}


def make_strategy(name: str, d_min: float = D_MIN, d_max: float = D_MAX, source: str | None = None) -> Strategy:
    """Instantiate strategy ``name``; unknown names raise :class:`ConfigError` listing the valid ones."""
    try:
        _, factory = STRATEGIES[name]
    except KeyError:
        raise ConfigError(source, "strategy", f"unknown strategy '{name}'", " | ".join(STRATEGIES)) from None
    s = factory(d_min, d_max)
    s.name = name
    return s


def strategy_names() -> list[str]:
    return list(STRATEGIES)


def register_strategy(name: str, label: str, factory) -> None:
    """Add a user strategy under ``name`` (the :class:`~whap_console.core.strategies.base.Strategy` contract:
    ``factory(d_min, d_max)`` returns a callable ``ControlContext -> StrategyOutput``). It is then selectable
    everywhere a built-in is: ``SimConfig(strategy=name)``, ``Simulation.set_strategy``, scenario files,
    ``compare``. Raises :class:`ConfigError` if ``name`` is taken or ``factory`` is not callable."""
    if not isinstance(name, str) or not name or name in STRATEGIES:
        raise ConfigError(None, "strategy", f"cannot register {name!r}",
                          "a new, non-empty name (taken: " + ", ".join(STRATEGIES) + ")")
    if not callable(factory):
        raise ConfigError(None, f"strategy '{name}'", "the factory is not callable", "factory(d_min, d_max)")
    STRATEGIES[name] = (str(label), factory)
