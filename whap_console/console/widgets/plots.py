"""The dockable **Live plots** panel of one browser: the four uPlots (:class:`~whap_console.console.plots.PlotPanel`),
**Pause plots** and a time slider over the console's 60 s history, and **Highlight** buttons, one per named
readings line.

Pause and the time slider change only what this browser shows (any browser may use them; the loop keeps
running and the history keeps filling). Paused, the plots show the :data:`~whap_console.console.plots.VIEW_S`
seconds before ``t_pause + offset`` (``offset`` in [-60, 0] s, the slider). Highlight: viser's uPlot reports no
clicks, so the buttons stand next to the plot; a highlighted sensor gets a ring in this browser's 3-D view
and ★ on its line name, and clicking a sensor disk in 3-D highlights it the same way.
"""

from __future__ import annotations

from whap_console.console.plots import N_ACTIVE, VIEW_S, PlotPanel
from whap_console.console.widgets.base import Gate, Widget

NO_HIGHLIGHT = "none"


class PlotsWidget(Widget):
    def build(self, gui) -> None:
        self.paused_at: float | None = None  #: simulated time [s] of the newest sample when paused, else None
        self.panel_handle = None
        try:
            panel = gui.add_panel()
            with panel.add_tab("Live plots"):
                self._build_contents(gui)
            panel.dock_right()
            panel.set_width(400)
            self.panel_handle = panel
        except Exception:  # older viser without standalone panels: plots in the main panel
            with gui.add_folder("Plots", order=8):
                self._build_contents(gui)

    def _build_contents(self, gui) -> None:
        app = self.app
        span = float(app.history.window_s)
        self.pause_cb = gui.add_checkbox("Pause plots", False,
                                         hint=f"Freeze the plots (the arm keeps running) and scrub the last "
                                              f"{span:.0f} s with the time slider.")
        self.time_sl = gui.add_slider("Plot time [s]", -span + VIEW_S, 0.0, 0.1, 0.0, disabled=True,
                                      hint="Paused: the end of the plotted window, seconds before the pause.")
        self.highlight_bg = gui.add_button_group(
            "Highlight", tuple(f"#{k + 1}" for k in range(min(N_ACTIVE, app.sim.skin.count))) + (NO_HIGHLIGHT,),
            hint="Ring that line's sensor in the 3-D view (clicking a sensor disk does the same).")
        self.highlight_md = gui.add_markdown("")
        cal = app.calibration
        self.plots = PlotPanel(gui, app.sim.robot.joint_names, app.sim.skin.names, cal.c_max, cal.c_min, app.v_far,
                               cal.d_min, cal.d_max, qd_max=app.sim.robot.qd_max)

    def bind(self, on: Gate) -> None:
        app, p = self.app, self.panel

        def pause(event) -> None:
            self.set_paused(bool(self.pause_cb.value))

        on(self.pause_cb.on_update, pause, driver_only=False)
        on(self.time_sl.on_update, lambda e: p.request_sync(), driver_only=False)

        def highlight(event) -> None:
            label = self.highlight_bg.value
            if label == NO_HIGHLIGHT:
                app.highlight(p, None)
                return
            k = int(label.lstrip("#")) - 1
            if 0 <= k < len(self.plots.active):
                app.highlight(p, self.plots.active[k])

        on(self.highlight_bg.on_click, highlight, driver_only=False)

    def set_paused(self, paused: bool) -> None:
        if paused and self.paused_at is None:
            self.paused_at = self.app.history.latest_t()
            if self.paused_at is None:  # nothing plotted yet: nothing to freeze
                self.paused_at = 0.0
        elif not paused:
            self.paused_at = None
            if self.time_sl.value != 0.0:
                self.time_sl.value = 0.0
        self.time_sl.disabled = not paused
        if self.pause_cb.value != paused:
            self.pause_cb.value = paused

    def view_end(self) -> float | None:
        """Simulated time [s] the plotted window ends at (None: live, the newest sample)."""
        if self.paused_at is None:
            return None
        return self.paused_at + float(self.time_sl.value)

    def set_highlight(self, index: int | None) -> None:
        self.plots.set_highlight(index)
        name = None if index is None else self.app.sim.skin.names[index]
        text = "" if name is None else f"<small>★ highlighted: <b>{name}</b> (ringed in the 3-D view)</small>"
        if self.highlight_md.content != text:
            self.highlight_md.content = text

    def update(self, history, replay=None) -> None:
        """Refresh from the live ``history`` (or the ``replay``'s window); paused, only when the window moved."""
        if replay is not None:
            self.plots.update(replay.plot_arrays(), None)
            return
        end = self.view_end()
        if end is None:
            self.plots.update(history.window(None), ("live", history.version))
        else:
            self.plots.update(history.window(end), ("paused", round(end, 3)))
