"""Control folder: the "view only" banner, who drives, the token, Take / Release control, the input source."""

from __future__ import annotations

from whap_console.console.widgets.base import ROLE_DRIVER, Gate, Widget

SOURCES = ("sliders", "gamepad", "keyboard", "spacemouse")


class ControlWidget(Widget):
    def build(self, gui) -> None:
        arb = self.app.arbiter
        self.banner_md = gui.add_markdown("", order=0)  # "view only" for viewers (sync)
        # the driver's answer to a takeover request (issue 17), shown only while one is pending (sync)
        self.keep_btn = gui.add_button("Keep control", color="orange", visible=False, order=0.5,
                                       hint="Another browser asked to drive: keep driving (it may ask again later).")
        with gui.add_folder("Control", order=2):
            self.role_md = gui.add_markdown("")
            self.token_text = gui.add_text("Token", "", visible=arb.token_required,
                                           hint="The console was started with --token: enter it to drive.")
            self.take_btn = gui.add_button("Take control", color="blue", icon=None,
                                           hint="Become the one browser that drives (others become viewers).")
            self.release_btn = gui.add_button("Release control", hint="Stop driving; nobody drives then.")
            self.source_dd = gui.add_dropdown("Input source", SOURCES, initial_value=arb.active_source)
        self.driver_inputs = [self.source_dd, self.release_btn]

    def bind(self, on: Gate) -> None:
        p, app, arb = self.panel, self.app, self.app.arbiter

        def take(event) -> None:
            if p.is_driver:
                return
            result = arb.request_control(p.key, self.token_text.value or p.cookie_token)
            if result == "driving":
                p.notify("Driving", "You drive now. Switch “Enable motion” on to move.", "green")
            elif result == "pending":
                p.notify("Asked the driver", f"You drive in {arb.takeover_grace_s:.0f} s unless the driver "
                         "keeps control.", "blue", auto_close_s=arb.takeover_grace_s)
            else:
                p.notify("Refused", result.removeprefix("refused: ").capitalize() + ".", "red", throttle=True)
            app.request_sync()

        on(self.take_btn.on_click, take, driver_only=False)

        def keep(event) -> None:
            arb.keep_control(p.key)
            app.request_sync()

        on(self.keep_btn.on_click, keep)

        def release(event) -> None:
            arb.release_control(p.key)
            app.request_sync()

        on(self.release_btn.on_click, release)

        def source(event) -> None:
            if not arb.set_active_source(self.source_dd.value, p.key):
                p.request_sync(force=True)
            p.motion.zero_sliders()

        on(self.source_dd.on_update, source)

    def sync(self, role: str) -> None:
        arb = self.app.arbiter
        if self.take_btn.disabled != (role == ROLE_DRIVER):
            self.take_btn.disabled = role == ROLE_DRIVER
        driver = arb.driver
        if role == ROLE_DRIVER:
            text = "**You are driving.**"
        elif driver is None:
            text = "**Nobody is driving.** Press *Take control* to drive."
        else:
            text = "**View only** — another browser is driving. *Take control* to drive."
        if arb.token_required and role != ROLE_DRIVER:
            text += " (token required)"
        if self.role_md.content != text:
            self.role_md.content = text
        banner = "" if role == ROLE_DRIVER else (
            "### VIEW ONLY\n<small>Another browser drives: controls are disabled and there is no gizmo. "
            "*Take control* (Control) to drive.</small>" if driver is not None else
            "### VIEW ONLY\n<small>Nobody drives. *Take control* (Control) to drive.</small>")
        if self.banner_md.content != banner:
            self.banner_md.content = banner
        if self.banner_md.visible != bool(banner):
            self.banner_md.visible = bool(banner)
        tk = arb.takeover
        asked = tk is not None and role == ROLE_DRIVER and tk.driver == self.panel.key
        if self.keep_btn.visible != asked:
            self.keep_btn.visible = asked
        self.mirror(self.source_dd, arb.active_source, self.source_dd.value != arb.active_source)
