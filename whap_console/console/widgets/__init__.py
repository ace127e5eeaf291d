"""The panel's widgets, one per folder of a browser's panel (:class:`~whap_console.console.panel.ClientPanel`).

Each widget has ``build(gui)`` (create its GUI handles inside its folder), ``bind(on)`` (attach its callbacks
through the panel's gate, see :meth:`ClientPanel._on`) and ``sync(role)`` (mirror the shared state into its
handles, UI thread). Callbacks only post commands to the control loop or the input arbiter.

* :mod:`.status` — Status: the status text, CONTACT / Acknowledge, the colour legend, the sensor read-out.
* :mod:`.control` — Control: the "view only" banner, role, token, Take / Release control, input source.
* :mod:`.motion` — Motion: Enable motion, STOP and its latch, frame, speeds, the six twist sliders.
* :mod:`.pose` — Pose & strategy: poses, resets, Play Fig. 6, strategy, estimate, Show what the filter does.
* :mod:`.obstacles` — Obstacles: select, add, remove, position, orientation, size, clearance line, download.
* :mod:`.faults` — Faults: inject / clear / bypass.
* :mod:`.record` — Record / replay.
* :mod:`.plots` — the dockable Live plots panel: Pause, the 60 s time slider, the sensor highlight.
* :mod:`.input_page` — the embedded gamepad / keyboard page.
"""
