"""Operator input path: browser gamepad/keyboard over a websocket, optional SpaceMouse, mapping, validation,
watchdog and arbitration. Independent of viser; the console embeds the input page in an iframe.

Typical wiring::

    arbiter = InputArbiter(token=args.token)
    server = InputServer(arbiter, host=args.host, allowed_origins=[viser_origin]).start()
    key = arbiter.connect(viser_client_id)              # on viser client connect
    gui.add_html(server.iframe_html(link=key))           # the input page for that client
    ...
    out = arbiter.current()                              # each control cycle
    twist = out.twist_fraction * max_speeds              # (6,), zero unless out.status == "driving"
"""

from whap_console.console.input.arbiter import (
    SOURCES,
    ArbiterOutput,
    InputArbiter,
    TakeoverRequest,
    input_status_line,
)
from whap_console.console.input.input_server import InputServer
from whap_console.console.input.spacemouse import SpaceMouseSource
from whap_console.console.input.validation import FrameValidator, InputRejected, parse_frame
from whap_console.console.input.watchdog import InputWatchdog
from whap_console.io.mapping import (
                      GamepadMapping,
                      KeyboardMapping,
                      TwistCommand,
                      default_keyboard_mapping,
                      default_mapping,
                      load_keyboard_mapping,
                      load_mapping,
                      load_mappings,
)

__all__ = [
    "ArbiterOutput", "InputArbiter", "SOURCES", "TakeoverRequest", "input_status_line", "InputServer",
    "GamepadMapping", "KeyboardMapping", "TwistCommand",
    "default_mapping", "default_keyboard_mapping", "load_mapping", "load_keyboard_mapping", "load_mappings",
    "SpaceMouseSource", "FrameValidator", "InputRejected", "parse_frame", "InputWatchdog",
]
