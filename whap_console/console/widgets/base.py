"""What every panel widget shares (see :mod:`whap_console.console.widgets`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from whap_console.console.panel import ClientPanel

ROLE_DRIVER = "driver"
ROLE_VIEWER = "viewer"

#: ``on(register, fn, driver_only=True)``: the panel's gate (:meth:`ClientPanel._on`)
Gate = Callable[..., None]


class Widget:
    """One folder of a browser's panel.

    Attributes:
        driver_inputs: handles disabled for viewers (their callbacks refuse viewers anyway).
        button_groups: the button groups among them (viser cannot disable those).
    """

    def __init__(self, panel: ClientPanel):
        self.panel = panel
        self.app = panel.app
        self.driver_inputs: list = []
        self.button_groups: list = []

    def build(self, gui) -> None:  # pragma: no cover - every widget overrides it
        raise NotImplementedError

    def bind(self, on: Gate) -> None:
        """Attach callbacks (default: none)."""

    def sync(self, role: str) -> None:
        """Mirror the shared state (UI thread; default: nothing)."""

    def mirror(self, handle, value, differs: bool) -> None:
        """Set ``handle.value`` to the shared ``value`` unless the driver just edited it."""
        if differs and not self.panel._recently_edited(handle):
            handle.value = value
