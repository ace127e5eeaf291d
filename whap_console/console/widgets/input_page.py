"""The embedded gamepad / keyboard page, at the end of the panel and outside any folder: viser unmounts a
collapsed folder's content, and the page's heartbeat worker is what keeps the sliders alive."""

from __future__ import annotations

from whap_console.console.widgets.base import Widget


class InputPageWidget(Widget):
    def build(self, gui) -> None:
        with gui.add_folder("Gamepad / keyboard page", order=9, expand_by_default=False):
            gui.add_markdown("The page below streams a gamepad (hold the deadman button) or the keyboard (click "
                             "into it, hold Shift or Space + W/S A/D E/Q, I/K J/L O/U) once its source is "
                             "selected. It also proves this browser is alive: the sliders stop 0.2 s after it "
                             "falls silent (a frozen browser, a sleeping laptop, a lost network).")
        self.input_html = gui.add_html(self.app.input_iframe_html(self.panel.link), order=10)
