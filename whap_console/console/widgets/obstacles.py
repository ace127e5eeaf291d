"""Obstacles folder: select (the 3-D click follows), add in view, remove, position, orientation (roll, pitch,
yaw [deg], applied through the loop like a drag), size, the rotate-gizmo toggle, the clearance line, download."""

from __future__ import annotations

from whap_console.console.services.obstacles import OBSTACLE_KINDS, rpy_deg_from_rotation
from whap_console.console.widgets.base import Gate, Widget
from whap_console.sim.loop import AddObstacle, RemoveObstacle, UpdateObstacle

NONE = "(none)"


class ObstaclesWidget(Widget):
    def build(self, gui) -> None:
        app = self.app
        self.selected: str | None = None
        self._pending_select: str | None = None
        with gui.add_folder("Obstacles", order=5):
            names = tuple(o.name for o in app.obstacles) or (NONE,)
            self.obstacle_dd = gui.add_dropdown("Obstacle", names, initial_value=names[0])
            self._names = names
            self.rotate_cb = gui.add_checkbox("Rotate gizmo", False,
                                              hint="Off: the gizmo only translates. On: rotation rings too.")
            self.add_bg = gui.add_button_group("Add", tuple(OBSTACLE_KINDS))
            self.remove_btn = gui.add_button("Remove selected")
            self.pos_vec = gui.add_vector3("Position [m]", (0.0, 0.0, 0.0), step=0.005)
            self.rpy_vec = gui.add_vector3("Orientation rpy [deg]", (0.0, 0.0, 0.0), step=1.0,
                                           hint="Roll, pitch, yaw about the world x, y, z axes (URDF rpy), "
                                                "applied like a drag. A pipe's axis is its local z.")
            self.radius_num = gui.add_number("Radius [m]", 0.03, min=0.002, max=1.0, step=0.001)
            self.length_num = gui.add_number("Length [m]", 0.6, min=0.005, max=5.0, step=0.01)
            self.extents_vec = gui.add_vector3("Extents [m]", (0.2, 0.2, 0.2), min=(0.001,) * 3, step=0.005)
            self.clearance_cb = gui.add_checkbox("Show clearance line", app.scene.show_clearance,
                                                 hint="Ground truth: the closest link and obstacle points.")
            self.save_btn = gui.add_button("Download scene as scenario")
        self.driver_inputs = [self.rotate_cb, self.add_bg, self.remove_btn, self.pos_vec, self.rpy_vec,
                              self.radius_num, self.length_num, self.extents_vec, self.clearance_cb]
        self.button_groups = [self.add_bg]

    @property
    def rotate(self) -> bool:
        return bool(self.rotate_cb.value)

    def bind(self, on: Gate) -> None:
        p, app, loop = self.panel, self.app, self.app.loop
        on(self.rotate_cb.on_update, lambda e: app.update_gizmo())

        def select(event) -> None:
            v = self.obstacle_dd.value
            self.select(None if v == NONE else v)
            app.update_gizmo()

        on(self.obstacle_dd.on_update, select, driver_only=False)

        def add(event) -> None:
            o = app.new_obstacle(self.add_bg.value, camera=p.camera())
            loop.post(AddObstacle(o))
            self._pending_select = o.name  # selected once it exists (see refresh)

        on(self.add_bg.on_click, add)

        def selected(fn):
            def cb(event) -> None:
                if self.selected:
                    loop.post(fn())
            return cb

        on(self.remove_btn.on_click, selected(lambda: RemoveObstacle(self.selected)))
        on(self.pos_vec.on_update, selected(
            lambda: UpdateObstacle(self.selected, position_in_world=tuple(self.pos_vec.value))))
        on(self.rpy_vec.on_update, lambda e: self.selected and app.editor.set_orientation(self.selected,
                                                                                          self.rpy_vec.value))
        on(self.radius_num.on_update, selected(
            lambda: UpdateObstacle(self.selected, radius=float(self.radius_num.value))))
        on(self.length_num.on_update, selected(
            lambda: UpdateObstacle(self.selected, length=float(self.length_num.value))))
        on(self.extents_vec.on_update, selected(
            lambda: UpdateObstacle(self.selected, extents=tuple(self.extents_vec.value))))

        def clearance(event) -> None:
            app.scene.show_clearance = bool(self.clearance_cb.value)
            app.request_sync()

        on(self.clearance_cb.on_update, clearance)
        on(self.save_btn.on_click, lambda e: app.download_scenario(p.client), driver_only=False)

    # --- selection -----------------------------------------------------------------------------------------
    def select(self, name: str | None) -> None:
        with self.panel._lock:
            self.selected = name
            if self.panel.is_driver or self.app.arbiter.driver is None:
                self.app.scene.select(name)
            self.fill_fields()

    def pick(self, name: str) -> None:
        """An obstacle's shape was clicked in this browser: select it (the selector follows)."""
        with self.panel._lock:
            if name not in self._names:
                return
            if self.obstacle_dd.value != name:
                self.obstacle_dd.value = name
            self.select(name)

    def fill_fields(self) -> None:
        o = self.app.editor.find(self.selected)
        for h in (self.pos_vec, self.rpy_vec, self.radius_num, self.length_num, self.extents_vec, self.remove_btn):
            h.visible = o is not None
        if o is None:
            return
        self.rpy_vec.visible = o.kind != "sphere"
        self.radius_num.visible = o.kind in ("sphere", "cylinder")
        self.length_num.visible = o.kind == "cylinder"
        self.extents_vec.visible = o.kind in ("box", "plate")
        rpy = tuple(round(v, 1) for v in rpy_deg_from_rotation(o.rotation_obstacle_to_world))
        for h, v in ((self.pos_vec, tuple(round(float(x), 4) for x in o.position_in_world)), (self.rpy_vec, rpy),
                     (self.radius_num, round(float(o.radius), 4)), (self.length_num, round(float(o.length), 4)),
                     (self.extents_vec, tuple(round(float(x), 4) for x in o.extents))):
            if not self.panel._recently_edited(h) and tuple(_flat(h.value)) != tuple(_flat(v)):
                h.value = v

    def refresh(self) -> None:
        """The obstacle list changed: update the selector and the fields of the selected obstacle."""
        with self.panel._lock:
            names = tuple(o.name for o in self.app.obstacles) or (NONE,)
            if names != self._names:
                self.obstacle_dd.options = names
                self._names = names
            pending = self._pending_select
            if pending in names:  # a just-added obstacle (a second add may arrive before the first exists)
                self._pending_select = None
                sel = pending
            else:
                sel = self.selected if self.selected in names else (names[0] if names[0] != NONE else None)
            if self.obstacle_dd.value != (sel or NONE):
                self.obstacle_dd.value = sel or NONE
            if sel != self.selected:
                self.select(sel)
            else:
                self.fill_fields()

    def sync(self, role: str) -> None:
        show = self.app.scene.show_clearance
        self.mirror(self.clearance_cb, show, self.clearance_cb.value != show)


def _flat(v):
    return v if isinstance(v, tuple) else (v,)
