"""Status folder: role-independent read-outs (status text, CONTACT + Acknowledge, legend, sensor read-out)."""

from __future__ import annotations

from whap_console.console import colors
from whap_console.console.widgets.base import Gate, Widget
from whap_console.sim.loop import AcknowledgeContact


class StatusWidget(Widget):
    def build(self, gui) -> None:
        cal = self.app.calibration
        with gui.add_folder("Status", order=1):
            self.status_md = gui.add_markdown("starting…")
            self.ack_btn = gui.add_button("Acknowledge contact", color="red", visible=False,
                                          hint="Contact is a protective stop: the arm backs off one control period "
                                               "along the reverse of its last motion and motion resumes.")
            gui.add_html(colors.legend_html(cal.d_min, cal.d_max))
            self.pick_md = gui.add_markdown("<small>Click a sensor disk to read it (and highlight its plot line); "
                                            "click an obstacle to select it.</small>")

    def bind(self, on: Gate) -> None:
        on(self.ack_btn.on_click, lambda e: self.app.loop.post(AcknowledgeContact()))

    def update(self, text: str, contact) -> None:
        """Status text; ``contact`` (a latched :class:`~whap_console.sim.simulation.Contact` or None) shows the
        **Acknowledge contact** button."""
        if self.status_md.content != text:
            self.status_md.content = text
        if self.ack_btn.visible != (contact is not None):
            self.ack_btn.visible = contact is not None

    def show_pick(self, text: str) -> None:
        if self.pick_md.content != text:
            self.pick_md.content = text
