"""Typed scene events: what changed in the scene before a step, and the warnings a step raised.

A :class:`SceneEvent` is ``(kind, *payload)`` — still a tuple, so code that compares or unpacks events keeps
working — with the payload readable by name (:data:`EVENT_FIELDS`)::

    ev = SceneEvent("obstacles", [pipe])
    ev.kind == "obstacles"; ev.obstacles == [pipe]; ev == ("obstacles", [pipe])
    SceneEvent("fault", 3, "dead", 1.25).sensor == 3

Kinds: scene changes applied by :class:`~whap_console.sim.simulation.Simulation` (``reset``, ``obstacles``,
``strategy``, ``estimate``, ``frame``, ``set_q``), fault injections and operator actions on the fault monitor
(:mod:`whap_console.core.faults`), detections (``fault``) and the per-step warning ``near_singular``.
Unknown kinds are allowed (an extension's events); their payload is read by position.
"""

from __future__ import annotations

from typing import Any

#: the payload's field names, per kind
EVENT_FIELDS: dict[str, tuple[str, ...]] = {
    "reset": ("q", "seed"),  # q: (n,) [rad] as a list; seed: int
    "obstacles": ("obstacles",),  # list[Obstacle]
    "strategy": ("strategy",),  # str
    "estimate": ("estimate",),  # "single" | "fusion"
    "frame": ("frame",),  # "world" | "tool"
    "set_q": ("q",),  # (n,) [rad] as a list
    "near_singular": ("detail",),  # None
    "fault": ("sensor", "fault_kind", "t"),  # detected: sensor index, kind, time [s]
    "fault_injected": ("sensor", "fault_kind", "value"),
    "fault_removed": ("sensor",),
    "fault_bypassed": ("sensor", "fault_kind"),
    "fault_unbypassed": ("sensor",),
    "fault_acknowledged": ("sensor", "fault_kind"),
    "fault_cleared": ("sensor",),
}


class SceneEvent(tuple):
    """``(kind, *payload)`` with named access to the payload (see the module docstring)."""

    __slots__ = ()

    def __new__(cls, kind: str, *payload: Any) -> SceneEvent:
        if not isinstance(kind, str):
            raise TypeError(f"an event kind is a string, got {kind!r}")
        return tuple.__new__(cls, (kind, *payload))

    @classmethod
    def of(cls, value: Any) -> SceneEvent:
        """A :class:`SceneEvent` from an event given as a tuple/list ``(kind, *payload)`` or a bare kind."""
        if isinstance(value, SceneEvent):
            return value
        if isinstance(value, (tuple, list)) and value:
            return cls(*value)
        return cls(value)

    @property
    def kind(self) -> str:
        return self[0]

    @property
    def payload(self) -> tuple:
        return tuple(self[1:])

    @property
    def fields(self) -> dict[str, Any]:
        """The payload by name (positions beyond the known names as ``arg<k>``)."""
        names = EVENT_FIELDS.get(self[0], ())
        return {(names[k] if k < len(names) else f"arg{k}"): v for k, v in enumerate(self[1:])}

    def __getattr__(self, name: str) -> Any:
        names = EVENT_FIELDS.get(self[0], ())
        if name in names:
            k = names.index(name) + 1
            return self[k] if k < len(self) else None
        raise AttributeError(f"a {self[0]!r} event has no field {name!r} (fields: {', '.join(names) or 'none'})")

    def __repr__(self) -> str:
        return f"SceneEvent({', '.join(repr(v) for v in self)})"

    def __reduce__(self):  # pickle (stress workers) as the typed value
        return (SceneEvent, tuple(self))
