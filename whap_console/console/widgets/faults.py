"""Faults folder: inject dead / stuck / noisy / offset, clear, bypass (:class:`~..services.faults.FaultService`)."""

from __future__ import annotations

from whap_console.console.services.faults import FAULT_ACTIONS
from whap_console.console.widgets.base import Gate, Widget

FAULT_KINDS = ("dead", "stuck", "noisy", "offset")


class FaultsWidget(Widget):
    def build(self, gui) -> None:
        self._last_text = None
        with gui.add_folder("Faults", order=6, expand_by_default=False):
            self.sensor_dd = gui.add_dropdown("Sensor", tuple(self.app.sim.skin.names))
            self.kind_dd = gui.add_dropdown("Kind", FAULT_KINDS)
            self.value_num = gui.add_number("Offset [V]", 0.3, step=0.01, hint="Only for the offset kind.")
            self.action_bg = gui.add_button_group("Action", FAULT_ACTIONS)
            self.fault_md = gui.add_markdown("No faults.")
        self.driver_inputs = [self.sensor_dd, self.kind_dd, self.value_num, self.action_bg]
        self.button_groups = [self.action_bg]

    def bind(self, on: Gate) -> None:
        app = self.app

        def fault(event) -> None:
            idx = app.sim.skin.names.index(self.sensor_dd.value)
            app.faults.post_action(self.action_bg.value, idx, self.kind_dd.value, float(self.value_num.value))

        on(self.action_bg.on_click, fault)

    def update(self, text: str | None) -> None:
        if text is not None and text != self._last_text:
            self._last_text = text
            self.fault_md.content = text
