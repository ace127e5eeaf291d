"""The browser console: control loop + viser server + input server, and ``run_console`` for the CLI.

Threads (all stopped and joined by :meth:`Console.stop`):

* ``whap-control-loop`` (:class:`~whap_console.sim.loop.ControlLoop`) — owns the simulation, steps it at the
  control rate (100 Hz default). Its snapshot subscriber here is cheap: it copies the plotted signals into ring
  buffers (:class:`~.plots.PlotHistory`), keeps the scene events and feeds the recorder (the loop itself applies
  the arbiter's twist frame: one owner).
* ``whap-console-ui`` — the UI thread: at ``scene_hz`` (40 Hz) it reads ``loop.latest()`` and updates the 3-D
  scene inside ``server.atomic()`` (link poses from pinocchio, 49 sensor colours; ~0.25 ms), applies scene
  events (obstacles), and at ``plot_hz`` (10 Hz) refreshes the plots and the status text of every browser.
  Keeping the viser work off the loop thread keeps the control period free of websocket jitter.
* viser's server thread (+ its callback thread pool) and the input server's thread
  (:class:`~whap_console.console.input.InputServer`, the gamepad/keyboard page).

GUI callbacks are ``async`` (viser awaits them on its websocket event loop, not in its shared thread pool) and
cheap: they only post commands to the loop (or to the thread-safe input arbiter) and ask the UI thread to
re-sync; file work (record / replay) runs on the ``whap-console-jobs`` thread.

Under attack (issue 13):

* **STOP** runs first on viser's event loop, unconditionally: the arbiter's stop at once, then a priority
  command the loop applies ahead of its queue (:meth:`ControlLoop.post_priority`); the loop logs the receipt
  and application times (``loop.stop_log``, server clock).
* **GUI floods**: every other GUI message passes a per-browser budget (:attr:`Console.gui_limiter`, 100/s,
  bursts of 200; beyond it a value update is applied later by the UI thread with the element's latest value,
  a click is dropped) and a viewer's driving message is refused before any work; refusals notify at most once
  a second. Nothing a browser sends lands in viser's thread pool. A client sending more than
  ``GUI_KICK_PER_S`` GUI, camera or gizmo messages within one second (no person does; a slider drag is ~60/s)
  is disconnected: viser decodes every message before any callback sees it, so a flood can only be bounded by
  closing its connection. Panels are built at most ``PANEL_BUILDS`` per second (a reconnect flood).
* **Origin**: a browser page whose ``Origin`` is not this console's own is disconnected at connect (a
  non-browser client without an Origin may view; it could forge any header anyway, so driving needs the token).
* **Token** (``run_console`` makes a per-launch one unless ``--no-token``): printed as a link to the input
  server's ``/open?token=…``, which sets an HttpOnly SameSite=Strict cookie and redirects to the console; a
  browser whose viser handshake carries that cookie may drive (the first one takes control at connect), any
  other may view, or drive after typing the token. Token attempts are rate limited.
* **Recordings** named in the GUI are file names inside one folder (``recordings_dir``); a name that is not
  a plain file name, leaves the folder (symlinks included) or does not exist gets the same answer.
* **Takeover**: the loop switches Enable motion off in the cycle that sees a new driver.
* **Liveness**: the sliders count only while the driver's embedded input page beats (>= 20 Hz; 0.2 s).

What this relies on in viser 1.1 (tested in ``tests/test_attack_*.py``): async GUI callbacks are awaited on
the event loop; ``server._websock_server._live_connections[client_id]`` is the client's websockets
``ServerConnection`` (its ``request.headers`` give Origin and Cookie) and ``server._event_loop`` its loop.

Parts (issue 14): this module is the app — lifecycle, threads, the UI loop, clients and the status text. What
it does is in services (:mod:`whap_console.console.services`): :class:`~.services.driver.DriverPolicy` (origins,
token cookie, budgets, flood cut-off), :class:`~.services.recording.RecordingService`,
:class:`~.services.faults.FaultService`, :class:`~.services.obstacles.ObstacleEditor` and
:func:`~.services.fig6.stage_fig6`. Each browser's panel (:class:`~.panel.ClientPanel`) is made of one widget
per folder (:mod:`whap_console.console.widgets`), each with ``build`` / ``bind`` / ``sync``.

Who drives: one :class:`~whap_console.console.input.InputArbiter` decides. Each browser is an arbiter client
(``viser-<id>``, its embedded input page shares the identity through a link key). Without ``--token`` the first
browser to connect drives; with a token nobody drives until someone presses *Take control* with it. Others are
viewers; a driver's disconnect zeroes the twist (the arbiter reports "no driver").
"""

from __future__ import annotations

import contextlib
import queue
import secrets
import signal
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from whap_console.console import camera as camera_mod
from whap_console.console.ghost import FilterView
from whap_console.console.input import InputArbiter, InputServer, SpaceMouseSource
from whap_console.console.input.input_server import CONSOLE_LIMITS
from whap_console.console.panel import ClientPanel
from whap_console.console.plots import PlotHistory
from whap_console.console.priority import raise_threads, restore_threads, thread_ids
from whap_console.console.scene import SceneView
from whap_console.console.services.driver import (
    COOKIE_NAME,
    GUI_KICK_PER_S,
    GUI_RATE,
    PANEL_BUILDS,
    WILDCARD,
    DriverPolicy,
    arbiter_key,
    is_loopback,
    lan_address,
)
from whap_console.console.services.faults import FaultService
from whap_console.console.services.fig6 import FIG6_SPEED, stage_fig6
from whap_console.console.services.obstacles import ObstacleEditor
from whap_console.console.services.recording import RecordingPathError, RecordingService
from whap_console.console.ui_thread import UiThread
from whap_console.console.viser_threads import guard_client, guard_server
from whap_console.core.constants import CONSOLE_RT_PRIORITY, MAX_REAL_TIME_FACTOR
from whap_console.core.errors import ConfigError
from whap_console.core.obstacles import Obstacle
from whap_console.io import scenario as scenario_io
from whap_console.sim.loop import ControlLoop
from whap_console.sim.simulation import Simulation

__all__ = ["COOKIE_NAME", "GUI_KICK_PER_S", "GUI_RATE", "PANEL_BUILDS", "SLIDER_TIMEOUT_S", "Console",
           "MAX_REAL_TIME_FACTOR", "RecordingPathError", "is_loopback", "lan_address", "run_console"]

SLIDER_TIMEOUT_S = 0.2  #: [s] the driver's page heartbeat may be silent this long before the sliders stop
PLOT_HISTORY_S = 60.0  #: [s] of plotted signals kept (Pause + the time slider scrub them)
#: [s] the interpreter's thread switch interval while a console runs (Python's default is 5 ms): the control
#: loop's thread, woken for its period, waits at most this long for the GIL while the UI or viser's event-loop
#: thread encodes a scene update (measured: fewer overruns, see ``python -m whap_console.console.bench_scene``)
SWITCH_INTERVAL_S = 0.0005


class Console:
    """The whole console, startable and stoppable from tests without blocking.

    Args:
        host, port: viser bind address (default loopback; ``port=0`` = any free port, see :attr:`port`).
        input_port: port of the gamepad/keyboard input page (0 = free).
        token: secret needed to take control (recommended when binding beyond loopback).
        scenario: scenario TOML file (:mod:`whap_console.io.scenario`), else the built-in PUMA + pipe scene.
        record: record the session to this file (:mod:`whap_console.io.recording`).
        rate: control rate [Hz] (default: the scenario's, else 100 Hz): the simulation's period is ``1/rate``.
        real_time_factor: simulated seconds per wall-clock second (default 1: real time, as the operator's
            hand needs). Above 1 the loop steps faster than the wall clock (demos, sim-time tests), below 1 slower
            (a slow-motion look at an approach); the simulated period and every result stay the same.
        sim: an already built :class:`Simulation` (tests); overrides ``scenario``.
        realtime: run the control loop's thread under ``SCHED_FIFO`` (priority ``CONSOLE_RT_PRIORITY``) and the
            threads the console starts under ``SCHED_FIFO`` below it (``CONSOLE_THREAD_RT_PRIORITY``; refused:
            nice ``CONSOLE_NICE``) while it runs (:mod:`~whap_console.console.priority`), when the OS allows it
            (default True; the status line says what it got): on a busy machine the loop is then not woken late
            nor kept waiting for a preempted thread's interpreter lock. False: normal scheduling.
        scene_hz, plot_hz: UI refresh rates [Hz].
        recordings_dir: the one folder GUI recordings are written to and replayed from (default
            ``./recordings``, created when first recording).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, input_port: int = 0, token: str | None = None,
                 scenario: str | Path | None = None, record: str | Path | None = None, rate: float | None = None,
                 sim: Simulation | None = None, scene_hz: float = 40.0, plot_hz: float = 10.0,
                 verbose: bool = False, recordings_dir: str | Path = "recordings", real_time_factor: float = 1.0,
                 realtime: bool = True):
        if not 0.0 < float(real_time_factor) <= MAX_REAL_TIME_FACTOR:
            raise ConfigError(None, "real_time_factor", f"{real_time_factor!r} is out of range",
                              f"a number in (0, {MAX_REAL_TIME_FACTOR:g}]")
        self.real_time_factor = float(real_time_factor)
        self.host = host
        self.requested_port = int(port)
        self.input_port = int(input_port)
        self.token = token or None
        self.scenario_path = Path(scenario) if scenario else None
        self.record_path = Path(record) if record else None
        self.rate = rate
        self.scene_hz = float(scene_hz)
        self.plot_hz = float(plot_hz)
        self.verbose = verbose
        self.start_q = None
        self.scenario = None
        self.sim = sim if sim is not None else self._build_sim()
        # read once, before the loop owns the simulation (the UI threads read snapshots only)
        self.calibration = self.sim.calibration
        self.v_far = float(self.sim.physics.v_far)
        self._q0 = self.sim.q.copy()
        self.initial_strategy = self.sim.config.strategy
        self.faults = FaultService(self, self.sim)
        self.arbiter = InputArbiter(token=self.token, auto_driver=self.token is None,
                                    slider_timeout_s=SLIDER_TIMEOUT_S)
        self.arbiter.on_takeover_request = self.on_takeover_request  # issue 17: the driver's tab is told
        self.arbiter.on_takeover_resolved = self.on_takeover_resolved
        self.policy = DriverPolicy(self.arbiter)
        self.arbiter.set_frame(self.sim.config.twist_frame)  # from now on the arbiter owns the frame
        self.loop = ControlLoop(self.sim, rate_hz=self.real_time_factor / self.sim.config.dt,
                                input_source=self.arbiter,
                                realtime_priority=CONSOLE_RT_PRIORITY if realtime else None)
        self._reniced: dict = {}  # thread id -> its scheduling before start (priority.raise_threads)
        self.priority_refused: str | None = None  # why the threads' priority could not be raised
        self.history = PlotHistory(self.sim.robot.n, self.sim.skin.count, window_s=PLOT_HISTORY_S)
        self.editor = ObstacleEditor(self, self.sim.obstacles)
        self.recordings = RecordingService(self, Path(recordings_dir))
        self.server = None
        self.input_server = None
        self.spacemouse = None
        self.scene: SceneView | None = None
        self.filter_view: FilterView | None = None
        self.panels: dict[int, ClientPanel] = {}
        self.panels_lock = threading.RLock()
        self._sync_requested = threading.Event()
        self._jobs: queue.Queue = queue.Queue(maxsize=8)
        self._jobs_thread: threading.Thread | None = None
        self.ui = UiThread(self)
        self._stop = threading.Event()
        self.ui_stats: dict = {"scene_hz": 0.0, "scene_update_ms": 0.0}
        self.errors: list[str] = []
        self.saved_recording: Path | None = None
        self._started = False
        self._switch_interval: float | None = None  # the interpreter's, while start() has lowered it

    # --- construction ---------------------------------------------------------------------------------------
    def _build_sim(self) -> Simulation:
        if self.scenario_path is not None:
            sc = scenario_io.load_scenario(self.scenario_path)
            if self.rate:
                sc.config = replace(sc.config, dt=1.0 / float(self.rate))
            self.start_q = None if sc.start_pose is None else tuple(float(v) for v in sc.start_pose)
            self.scenario = sc
            return scenario_io.build_simulation(sc)
        changes = {"dt": 1.0 / float(self.rate)} if self.rate else {}
        return Simulation.default(**changes)

    # --- the services' state under the names tests and tools know -------------------------------------------
    arbiter_key = staticmethod(arbiter_key)

    @property
    def obstacles(self) -> list[Obstacle]:
        """The obstacles as the loop last reported them (:class:`~.services.obstacles.ObstacleEditor`)."""
        return self.editor.obstacles

    @property
    def recorder(self):
        return self.recordings.recorder

    @property
    def replay(self):
        return self.recordings.replay

    @property
    def recording(self) -> bool:
        return self.recordings.recording

    @property
    def recordings_dir(self) -> Path:
        return self.recordings.folder

    def recording_path(self, name: str, for_writing: bool = False) -> Path:
        return self.recordings.path(name, for_writing)

    @property
    def injector(self):
        return self.faults.injector

    @property
    def monitor(self):
        return self.faults.monitor

    @property
    def faults_available(self) -> bool:
        return self.faults.available

    @property
    def gui_limiter(self):
        return self.policy.gui_limiter

    @property
    def gui_edits(self) -> dict[str, float]:
        return self.policy.gui_edits

    @property
    def kicked(self) -> int:
        return self.policy.kicked

    @property
    def messages_counted(self) -> int:
        return self.policy.messages_counted

    @property
    def origins_refused(self) -> int:
        return self.policy.origins_refused

    def start_configuration(self) -> np.ndarray:
        """The joint configuration the simulation had when the console was built (before any step)."""
        return self._q0.copy()

    # --- addresses ------------------------------------------------------------------------------------------
    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url_host(self) -> str:
        if self.host in WILDCARD:
            return "127.0.0.1"
        return f"[{self.host}]" if ":" in self.host and not self.host.startswith("[") else self.host

    @property
    def url(self) -> str:
        return f"http://{self.url_host}:{self.port}"

    @property
    def public_host(self) -> str:
        """The host name browsers use for the embedded input page: the bind address, or on a wildcard bind
        this machine's LAN address (so that remote browsers reach it too)."""
        if self.host in WILDCARD:
            if not hasattr(self, "_lan"):
                self._lan = lan_address()
            return self._lan
        return self.url_host

    def open_url(self, host: str | None = None) -> str:
        """The link to print when a token is set: the input server's ``/open?token=…`` (sets the cookie, then
        redirects to the console)."""
        from urllib.parse import quote

        return (f"http://{host or self.url_host}:{self.input_server.port}/open?token="
                f"{quote(self.token or '', safe='')}")

    def input_iframe_html(self, link: str) -> str:
        """The ``<iframe>`` of the gamepad/keyboard page, acting as the browser's arbiter identity (link key;
        the token is never put in the URL: the page asks for it when taking control)."""
        if self.input_server is None:
            return "<small>input page unavailable</small>"
        return self.input_server.iframe_html(link=link, host=self.public_host, height_px=330)

    # --- lifecycle ------------------------------------------------------------------------------------------
    def start(self) -> Console:
        if self._started:
            return self
        import viser

        self._stop.clear()
        self._threads_before = thread_ids()  # the caller's threads: their priority is not the console's to raise
        try:
            self.server = viser.ViserServer(host=self.host, port=self.requested_port, verbose=self.verbose)
            self.ui_stats["viser_thread_guard"] = guard_server(self.server)
            port = self.server.get_port()
            origins = {f"http://127.0.0.1:{port}", f"http://localhost:{port}", f"http://{self.public_host}:{port}"}
            self.policy.attach(self.server, origins)
            self.input_server = InputServer(self.arbiter, host=self.host, port=self.input_port,
                                            allowed_origins=sorted(origins), open_redirect=self.url,
                                            cookie_name=COOKIE_NAME, **CONSOLE_LIMITS).start()
            self.spacemouse = SpaceMouseSource(self.arbiter)
            if not self.spacemouse.start():  # no pyspacemouse / no device: the source stays silent
                self.spacemouse = None
            self._build_scene()
            self.loop.subscribe(self._on_snapshot)
            if self.record_path is not None:
                self.recordings.start(self.record_path)
            import viser._messages as viser_messages

            for cls in (viser_messages.GuiUpdateMessage, viser_messages.ViewerCameraMessage,
                        viser_messages.TransformControlsUpdateMessage, viser_messages.GuiButtonHoldMessage):
                self.server._websock_server.register_handler(cls, self.policy.count_message)
            self.server.on_client_connect(self._on_connect)
            self.server.on_client_disconnect(self._on_disconnect)
            self.ui.start()
            self._jobs_thread = threading.Thread(target=self._jobs_run, name="whap-console-jobs", daemon=True)
            self._jobs_thread.start()
            if self._switch_interval is None:
                self._switch_interval = sys.getswitchinterval()
                sys.setswitchinterval(min(SWITCH_INTERVAL_S, self._switch_interval))
            self.loop.start()
            if self.loop.realtime_priority is not None and not self._reniced:
                self._reniced, self.priority_refused = raise_threads(self._own_threads())
        except BaseException:
            self.stop()
            raise
        self._started = True
        return self

    def _own_threads(self) -> set[int]:
        """The threads this console started (all but the control loop's, which schedules itself)."""
        loop_thread = self.loop._thread
        return thread_ids() - self._threads_before - {getattr(loop_thread, "native_id", None)}

    def _build_scene(self) -> None:
        s = self.server
        s.gui.configure_theme(dark_mode=False, show_share_button=False, brand_color=(40, 90, 160),
                              control_width="medium")
        with contextlib.suppress(Exception):
            s.gui.set_panel_label("whap-console")
        position, look_at = self.initial_camera()
        s.initial_camera.position = tuple(float(v) for v in position)
        s.initial_camera.look_at = tuple(float(v) for v in look_at)
        # viser's default 75° fov is kept: at the default view a pixel of gizmo drag moves an obstacle ~2.5 mm
        # (tests/test_console_drag_browser.py measures it); 50° gives ~1.5 mm but the larger on-screen arm starves
        # software-rendered browsers (SwiftShader): the embedded page's heartbeat stalls and the sliders re-arm
        try:  # controls docked left, plots docked right (ClientPanel), the 3-D view in between
            s.gui.main_panel.dock_left()
            s.gui.main_panel.set_width(330)
        except Exception:
            pass
        self.scene = SceneView(s, self.sim.robot, self.sim.skin, self.calibration, self.v_far,
                               sim_joint_names=self.sim.robot.joint_names)
        self.scene.build()
        self.scene.on_drag = self.editor.on_drag
        self.scene.on_pick = self._on_pick
        self.filter_view = FilterView(self.scene)
        self.filter_view.build()
        self.scene.set_obstacles(self.obstacles)
        self.scene.update(self._q0, None)

    def initial_camera(self) -> tuple[np.ndarray, np.ndarray]:
        """``(position, look_at)`` [m]: the scenario's ``[camera]``; else, for a scenario, a camera that fits the
        arm and every obstacle (:func:`~whap_console.console.camera.fit_camera`); else the built-in scene's view
        from the side the forearm's sensed inner face and the default pipe are seen from."""
        sc = self.scenario
        if sc is not None and getattr(sc, "camera", None) is not None:
            return np.asarray(sc.camera[0], float), np.asarray(sc.camera[1], float)
        if sc is not None:
            return camera_mod.fit_camera(self.sim.robot, self._q0, self.editor.initial)
        return camera_mod.DEFAULT_POSITION.copy(), camera_mod.DEFAULT_LOOK_AT.copy()

    def stop(self) -> None:
        """Stop everything (idempotent): UI thread, control loop, recorder, input server, viser server."""
        self._stop.set()
        restore_threads(self._reniced, started_since=self._own_threads() if self._reniced else ())
        self._reniced = {}
        self.ui.join(3.0)
        if self._jobs_thread is not None:
            self._jobs.put(None)
            self._jobs_thread.join(3.0)
            self._jobs_thread = None
        self.loop.stop()
        saved = self.recordings.stop()
        self.saved_recording = saved if saved is not None else self.saved_recording
        if self.spacemouse is not None:
            self.spacemouse.stop()
            self.spacemouse = None
        if self.input_server is not None:
            self.input_server.stop()
            self.input_server = None
        if self.server is not None:
            self.server.stop()
        if self._switch_interval is not None:
            sys.setswitchinterval(self._switch_interval)
            self._switch_interval = None
        self._started = False

    def __enter__(self) -> Console:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # --- clients --------------------------------------------------------------------------------------------
    def _on_connect(self, client) -> None:
        guard_client(client)  # before this client's first handle write (viser_threads)
        if self._stop.is_set():
            return
        admitted, headers = self.policy.admit(client.client_id)
        if not admitted:
            return
        with contextlib.suppress(Exception):
            client.camera.up_direction = (0.0, 0.0, 1.0)
        cookie_token = self.policy.cookie_token(headers)
        panel = ClientPanel(self, client, cookie_token=cookie_token)  # lists itself in self.panels
        if cookie_token is not None and self.arbiter.driver is None:
            self.arbiter.take_control(panel.key, cookie_token)  # the browser that opened the printed link drives
        self.sync_panels()

    def _on_disconnect(self, client) -> None:
        self.policy.forget(client.client_id)
        if self.scene is not None:
            self.scene.forget_client(client.client_id)
        with self.panels_lock:
            panel = self.panels.pop(client.client_id, None)
        if panel is not None:
            panel.close()  # the arbiter zeroes the twist if it was the driver
        else:
            self.arbiter.disconnect(self.arbiter_key(client.client_id))
        if not self._stop.is_set():
            self.sync_panels()

    def panel_list(self) -> list[ClientPanel]:
        with self.panels_lock:
            return [p for p in self.panels.values() if p.ready and not p.removed]

    def panel_of(self, key: str) -> ClientPanel | None:
        """The panel of the browser the arbiter calls ``key`` (``viser-<id>``), or None."""
        return next((p for p in self.panel_list() if p.key == key), None)

    def notify(self, key: str, title: str, body: str, color: str = "blue", seconds: float = 4.0) -> bool:
        """A notification in the tab of the browser the arbiter calls ``key`` — the hook for the input side's
        notices (e.g. "another browser asks to drive", issue 17). False when that browser has no panel."""
        p = self.panel_of(key)
        if p is None:
            return False
        p.notify(title, body, color, auto_close_s=seconds)
        return True

    # --- takeover etiquette (the arbiter decides; these only tell the browsers) ------------------------------
    def on_takeover_request(self, driver_id, requester_id) -> None:
        """The arbiter's callback: ``requester_id`` asked to drive; tell the driver how to answer."""
        grace = self.arbiter.takeover_grace_s
        self.notify(driver_id, "Another browser asks to drive",
                    f"It takes control in {grace:.0f} s. Press “Keep control” (top of the panel) to keep "
                    "driving, or “Release control” to hand over now.", "orange", grace)
        self.request_sync()

    def on_takeover_resolved(self, driver_id, requester_id, outcome: str) -> None:
        """The arbiter's callback: the takeover request ended (``outcome``, see the arbiter)."""
        if outcome in ("timeout", "released", "driver_left"):
            self.notify(driver_id, "Control taken", "Another browser drives now; you view.", "yellow")
            self.notify(requester_id, "Driving", "You drive now. Switch “Enable motion” on to move.", "green")
        elif outcome == "refused":
            self.notify(driver_id, "You kept control", "The other browser was refused.", "green")
            self.notify(requester_id, "Refused", "The driver kept control.", "red")
        self.request_sync()

    def request_sync(self) -> None:
        """Ask the UI thread to mirror the state into every panel soon (GUI callbacks never sync inline)."""
        self._sync_requested.set()

    def run_job(self, fn) -> bool:
        """Run ``fn()`` on the job thread (file work from GUI callbacks); False when the queue is full."""
        try:
            self._jobs.put_nowait(fn)
            return True
        except queue.Full:
            return False

    def _jobs_run(self) -> None:
        while True:
            fn = self._jobs.get()
            if fn is None or self._stop.is_set():
                return
            try:
                fn()
            except Exception as exc:
                self.report_error(f"job: {type(exc).__name__}: {exc}")

    def sync_panels(self) -> None:
        """Mirror the loop/arbiter state into every panel (the UI thread; a new driver's motion-off is the
        loop's own takeover rule)."""
        for p in self.panel_list():
            try:
                p.flush_pending()
                p.sync()
            except Exception as exc:  # a browser that just left
                self.report_error(f"panel sync: {exc}")
        self.update_gizmo()

    def driver_panel(self) -> ClientPanel | None:
        driver = self.arbiter.driver
        return None if driver is None else self.panel_of(driver)

    def update_gizmo(self) -> None:
        """The one gizmo: in the driver's browser, on the driver's selected obstacle (none while replaying or
        when nobody drives)."""
        if self.scene is None:
            return
        p = self.driver_panel() if self.replay is None else None
        try:
            if p is None:
                self.scene.set_gizmo(None, None)
            else:
                self.scene.set_gizmo(p.client, p.selected, p.obstacles_widget.rotate)
        except Exception as exc:  # the driver's browser just left
            self.report_error(f"gizmo: {exc}")

    def _on_pick(self, client_id: int, kind: str, name: str, index: int | None) -> None:
        """A click in the 3-D view (viser's thread pool): an obstacle selects it in that browser's panel, a
        sensor disk shows its name, reading and estimate there and highlights it (3-D and plot line)."""
        with self.panels_lock:
            panel = self.panels.get(client_id)
        if panel is None or not panel.ready:
            return
        if kind == "obstacle":
            panel.pick_obstacle(name)
            self.update_gizmo()
        elif kind == "sensor" and index is not None:
            panel.show_pick(self.sensor_readout(index))
            self.highlight(panel, index)

    def highlight(self, panel: ClientPanel, index: int | None) -> None:
        """Highlight sensor ``index`` (None: none) in ``panel``'s browser: a ring around its disk in that
        browser's 3-D view and ★ on its readings line (the sensor is kept on a line). Any browser may do this:
        it changes what that browser shows, not the simulation."""
        if index is not None and not 0 <= int(index) < self.sim.skin.count:
            return
        index = None if index is None else int(index)
        panel.set_highlight(index)
        if self.scene is not None:
            try:
                self.scene.set_highlight(panel.client, index)
            except Exception as exc:  # the browser just left
                self.report_error(f"highlight: {exc}")

    def sensor_readout(self, index: int) -> str:
        """Markdown: sensor ``index``'s name, link, reading [V] and distance estimate (Eq. 9 inverted) [mm]."""
        skin, cal = self.sim.skin, self.calibration
        snap = self.current_snapshot()
        text = f"**Sensor {skin.names[index]}** on {skin.link_names[index]}"
        if snap is None:
            return text + " — no reading yet"
        reading = float(snap.readings[index])
        est = float(snap.distance_estimate[index]) if len(snap.distance_estimate) > index else float("nan")
        valid = bool(np.asarray(getattr(snap, "valid", np.ones(skin.count, bool)))[index])
        if not valid:
            est_txt = "invalid (fault)"
        elif np.isfinite(est) and est <= cal.d_max:
            est_txt = f"{est * 1000:.0f} mm"
        else:
            est_txt = f"nothing within d_max ({cal.d_max * 1000:.0f} mm)"
        return (f"{text}: reading {reading:.3f} V (c_max {float(cal.c_max[index]):.3f}, c_min "
                f"{float(cal.c_min[index]):.3f}) · estimate {est_txt}")

    def current_frame(self) -> str:
        return self.arbiter.frame

    def current_strategy(self) -> str:
        snap = self.loop.latest()
        return snap.strategy if snap is not None else self.initial_strategy

    def current_estimate(self) -> str:
        """The distance estimate in use (``single`` / ``fusion``), as the loop last reported it."""
        return self.ui.estimate

    def may_drive(self, client_id: int | None) -> bool:
        return self.policy.is_driver(client_id) and self.replay is None

    # --- what the panels ask for ------------------------------------------------------------------------------
    def reset_scene(self) -> None:
        self.editor.reset_scene()

    def play_fig6(self, key: str, speed: float = FIG6_SPEED) -> bool:
        """Stage the paper's Fig. 6 experiment for the driver ``key`` (:func:`~.services.fig6.stage_fig6`)."""
        return stage_fig6(self, key, speed)

    def new_obstacle(self, label: str, camera: tuple | None = None) -> Obstacle:
        return self.editor.new_obstacle(label, camera)

    def download_scenario(self, client) -> None:
        self.editor.download_scenario(client)

    def post_fault_action(self, action: str, index: int, kind: str, value: float) -> None:
        self.faults.post_action(action, index, kind, value)

    def start_recording(self, path) -> None:
        self.recordings.start(path)

    def stop_recording(self) -> Path | None:
        return self.recordings.stop()

    # --- loop thread ----------------------------------------------------------------------------------------
    def _on_snapshot(self, snap) -> None:
        """Control-loop subscriber: cheap book-keeping only (the UI thread does the viser work)."""
        self.ui_stats["loop_thread_cpu_s"] = time.thread_time()
        self.history.push(snap)
        if snap.events:
            self.ui.post_events(snap.events)
        self.recordings.on_snapshot(snap)

    # --- UI thread ------------------------------------------------------------------------------------------
    def stopping(self) -> bool:
        """Whether :meth:`stop` has been called (the UI thread's loop condition)."""
        return self._stop.is_set()

    def wait_stop(self, timeout: float) -> bool:
        """Sleep up to ``timeout`` [s], waking at once on :meth:`stop`; True if stopping."""
        return self._stop.wait(max(timeout, 0.0))

    def take_sync_request(self) -> bool:
        """Whether a panel sync was requested since the last call (and clear the request)."""
        if self._sync_requested.is_set():
            self._sync_requested.clear()
            return True
        return False

    def report_error(self, text: str) -> None:
        """Keep ``text`` in :attr:`errors` (the first 200): a callback's or the UI thread's failure."""
        if len(self.errors) < 200:
            self.errors.append(text)

    def current_snapshot(self):
        if self.replay is not None:
            return self.replay.current()
        return self.loop.latest()

    def status_text(self, snap) -> str:
        """The status line every panel shows (:meth:`UiThread.status_text`)."""
        return self.ui.status_text(snap)


# --- CLI entry ------------------------------------------------------------------------------------------------
SLOW_START_NOTICE_S = 3.0  #: [s] a start that takes longer says why (a cold install compiles the kernels)
SLOW_START_NOTICE = ("whap-console: preparing: the first start after an install compiles the control kernels and "
                     "builds the skin's edge guard (about a minute on 2 cores); later starts load both from the cache")


def run_console(host: str = "127.0.0.1", port: int = 8080, input_port: int = 0, token: str | None = None,
                scenario=None, record=None, rate: float | None = None, no_token: bool = False,
                recordings: str | Path = "recordings", real_time_factor: float = 1.0, realtime: bool = True) -> int:
    """Start the console, print its address, block until Ctrl-C (or SIGTERM), stop cleanly, return 0.

    Driving needs a token, as in Jupyter: ``token`` (``--token``) or else a fresh one per launch, printed in
    the link to open; ``no_token`` (``--no-token``) keeps the first browser driving without one.
    """
    if no_token:
        token = None
    elif not token:
        token = secrets.token_urlsafe(18)
    if not is_loopback(host):
        sys.stderr.write(f"whap-console: warning: binding {host!r} exposes the console beyond this machine"
                         + ("" if token else "; anyone who can reach it may drive the arm — drop --no-token")
                         + "\n")
    notice = threading.Timer(SLOW_START_NOTICE_S, lambda: sys.stderr.write(SLOW_START_NOTICE + "\n"))
    notice.daemon = True
    notice.start()
    try:
        console = Console(host=host, port=port, input_port=input_port, token=token, scenario=scenario, record=record,
                          rate=rate, recordings_dir=recordings, real_time_factor=real_time_factor,
                          realtime=realtime)
    finally:
        notice.cancel()
    stop = threading.Event()

    def on_signal(signum, frame) -> None:
        stop.set()

    old = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError, OSError):  # not the main thread
            old[sig] = signal.signal(sig, on_signal)
    try:
        console.start()
        if port and console.port != port:
            sys.stderr.write(f"whap-console: port {port} is busy, using {console.port}\n")
        sc = getattr(console, "scenario", None)
        scene = f"scenario {sc.name} ({sc.source})" if sc is not None else "the built-in PUMA 560 + 60 mm pipe scene"
        if token:
            print(f"whap-console: {scene} — open {console.open_url()}  (to drive: it sets the token and shows the "
                  f"console at {console.url}; without it a browser may only view; Ctrl-C stops)", flush=True)
        else:
            print(f"whap-console: {scene} — open {console.url}  (no token: the first browser drives; Ctrl-C stops)",
                  flush=True)
        if host in WILDCARD:
            print(f"whap-console: from other machines: "
                  f"{console.open_url(console.public_host) if token else f'http://{console.public_host}:{console.port}'}",
                  flush=True)
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        recording = console.recorder.path if console.recorder is not None else None
        console.stop()
        for sig, h in old.items():
            signal.signal(sig, h)
    if recording is not None and getattr(console, "saved_recording", None) is not None:
        print(f"whap-console: recording saved to {console.saved_recording}", flush=True)
    print("whap-console: stopped", flush=True)
    return 0
