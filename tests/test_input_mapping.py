"""Gamepad / keyboard mapping: dead zone, expo, signs of the default layout, TOML round trip, bad files."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from support import examples

from whap_console.core.errors import ConfigError
from whap_console.io.mapping import (
    COMPONENTS,
    DEFAULT_MAPPING_PATH,
    AxisBinding,
    GamepadMapping,
    HalfInput,
    KeyBinding,
    KeyboardMapping,
    default_keyboard_mapping,
    default_mapping,
    load_keyboard_mapping,
    load_mapping,
    load_mappings,
    loads_keyboard_mapping,
    loads_mapping,
    mappings_to_toml,
    shape_value,
)

IDX = {c: i for i, c in enumerate(COMPONENTS)}


def pad(axes=None, **buttons):
    """A standard-layout sample: 4 axes, 17 buttons; ``b4=1`` sets button 4."""
    a = [0.0] * 4
    for i, v in (axes or {}).items():
        a[i] = v
    b = [0.0] * 17
    for k, v in buttons.items():
        b[int(k[1:])] = v
    return a, b


# ------------------------------------------------------------------ shaping

def test_dead_zone_zeroes_small_values_and_is_continuous():
    assert shape_value(0.05, 0.1, 0.0) == 0.0
    assert shape_value(-0.0999, 0.1, 0.0) == 0.0
    assert shape_value(0.1, 0.1, 0.0) == pytest.approx(0.0, abs=1e-12)
    assert shape_value(0.1 + 1e-6, 0.1, 0.0) == pytest.approx(1e-6 / 0.9, rel=1e-6)
    assert shape_value(0.55, 0.1, 0.0) == pytest.approx(0.5)
    assert shape_value(1.0, 0.1, 0.0) == pytest.approx(1.0)
    assert shape_value(-1.0, 0.1, 0.0) == pytest.approx(-1.0)


def test_expo_curve():
    # y = (1-e) x + e x^3
    assert shape_value(0.5, 0.0, 0.3) == pytest.approx(0.7 * 0.5 + 0.3 * 0.125)
    assert shape_value(1.0, 0.0, 1.0) == pytest.approx(1.0)
    assert shape_value(0.5, 0.0, 1.0) == pytest.approx(0.125)
    assert shape_value(0.5, 0.0, 0.0) == pytest.approx(0.5)


def test_non_finite_shapes_to_zero():
    for v in (math.nan, math.inf, -math.inf):
        assert shape_value(v, 0.1, 0.3) == 0.0


@settings(max_examples=examples(300), deadline=None)
@given(x=st.floats(-1, 1), y=st.floats(-1, 1), d=st.floats(0, 0.9), e=st.floats(0, 1))
def test_shape_is_odd_monotonic_bounded(x, y, d, e):
    fx, fy = shape_value(x, d, e), shape_value(y, d, e)
    assert -1.0 <= fx <= 1.0
    assert shape_value(-x, d, e) == pytest.approx(-fx, abs=1e-12)
    if x <= y:
        assert fx <= fy + 1e-12


@settings(max_examples=examples(200), deadline=None)
@given(axes=st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=20),
       buttons=st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=40))
def test_apply_output_always_bounded(axes, buttons):
    cmd = default_mapping().apply(axes, buttons)
    assert cmd.twist_fraction.shape == (6,)
    assert np.all(np.isfinite(cmd.twist_fraction)) and np.all(np.abs(cmd.twist_fraction) <= 1.0)


# ------------------------------------------------------------------ default layout signs

@pytest.mark.parametrize("sample, component, sign", [
    (pad({1: -1.0}), "vx", +1),    # left stick up    -> +vx (forward)
    (pad({1: +1.0}), "vx", -1),
    (pad({0: -1.0}), "vy", +1),    # left stick left  -> +vy (left)
    (pad({0: +1.0}), "vy", -1),
    (pad(b7=1.0), "vz", +1),       # RT               -> +vz (up)
    (pad(b6=1.0), "vz", -1),       # LT               -> -vz
    (pad(b15=1.0), "wx", +1),      # d-pad right      -> +wx (roll)
    (pad(b14=1.0), "wx", -1),
    (pad({3: -1.0}), "wy", +1),    # right stick up   -> +wy (pitch, tool tips down)
    (pad({2: -1.0}), "wz", +1),    # right stick left -> +wz (yaw CCW from above)
    (pad({2: +1.0}), "wz", -1),
])
def test_default_signs(sample, component, sign):
    cmd = default_mapping().apply(*sample)
    tw = cmd.twist_fraction
    assert np.sign(tw[IDX[component]]) == sign
    others = np.delete(tw, IDX[component])
    assert np.all(others == 0.0)
    assert not cmd.deadman


def test_default_special_buttons():
    m = default_mapping()
    assert m.deadman_button == 4 and m.toggle_frame_button == 3 and m.stop_button == 1
    assert m.apply(*pad(b4=1.0)).deadman
    assert not m.apply(*pad(b4=0.4)).deadman
    assert m.apply(*pad(b3=1.0)).toggle_frame
    assert m.apply(*pad(b1=1.0)).stop
    # a pad reporting fewer buttons: the deadman reads as released, nothing raises
    assert not m.apply([0.0, -1.0], []).deadman


def test_half_inputs_axis_and_trigger_axis():
    b = AxisBinding(plus=HalfInput("trigger_axis", 5), minus=HalfInput("axis", 4, sign=-1), dead_zone=0.0)
    axes = [0.0] * 6
    axes[5] = -1.0  # trigger at rest
    assert b.value(axes, []) == 0.0
    axes[5] = 1.0
    assert b.value(axes, []) == pytest.approx(1.0)
    axes[5], axes[4] = -1.0, -0.5
    assert b.value(axes, []) == pytest.approx(-0.5)


def test_keyboard_default():
    k = default_keyboard_mapping()
    assert set(k.deadman_keys) == {"ShiftLeft", "ShiftRight", "Space"}
    cmd = k.apply(["KeyW", "ShiftLeft"])
    assert cmd.deadman and cmd.twist_fraction[IDX["vx"]] == pytest.approx(0.5)
    assert np.all(k.apply(["KeyW", "KeyS", "Space"]).twist_fraction == 0.0)  # opposite keys cancel
    assert k.apply(["KeyA"]).twist_fraction[IDX["vy"]] > 0 and not k.apply(["KeyA"]).deadman
    assert k.apply(["KeyE"]).twist_fraction[IDX["vz"]] > 0
    assert k.apply(["KeyJ"]).twist_fraction[IDX["wz"]] > 0
    assert k.apply(["KeyI"]).twist_fraction[IDX["wy"]] > 0
    assert k.apply(["KeyO"]).twist_fraction[IDX["wx"]] > 0
    assert k.apply(["KeyT"]).toggle_frame and k.apply(["KeyX"]).stop
    assert {"KeyW", "Space", "KeyT", "KeyX"} <= k.keys_used()


# ------------------------------------------------------------------ TOML round trip

def test_default_round_trip(tmp_path):
    g, k = load_mappings(DEFAULT_MAPPING_PATH)
    text = mappings_to_toml(g, k)
    p = tmp_path / "m.toml"
    p.write_text(text)
    assert load_mapping(p) == g
    assert load_keyboard_mapping(p) == k
    assert loads_mapping(text) == default_mapping()


def test_custom_round_trip(tmp_path):
    g = GamepadMapping(
        components=(AxisBinding(axis=0, sign=-1, dead_zone=0.2, expo=0.5, scale=0.8), None,
                    AxisBinding(plus=HalfInput("trigger_axis", 5), minus=HalfInput("axis", 4, sign=-1), expo=0.1),
                    None, AxisBinding(plus=HalfInput("button", 12)), None),
        deadman_button=7, toggle_frame_button=None, stop_button=9, deadman_threshold=0.3, name='pad "x"')
    k = KeyboardMapping(components=(KeyBinding("ArrowUp", "ArrowDown", 0.25),) + (None,) * 5,
                        deadman_keys=("ControlLeft",), toggle_frame_key=None, stop_key="Escape")
    text = mappings_to_toml(g, k)
    assert loads_mapping(text) == g
    assert loads_keyboard_mapping(text) == k
    p = tmp_path / "only_pad.toml"
    p.write_text(g.to_toml())
    assert load_keyboard_mapping(p) == default_keyboard_mapping()  # absent section -> default


# ------------------------------------------------------------------ bad files

GOOD_HEAD = "[gamepad]\ndeadman_button = 4\n"


@pytest.mark.parametrize("text, field, words", [
    ("[keyboard]\n", "gamepad", "missing section"),
    ("[pad]\n", "pad", "unknown section"),
    ("[gamepad]\n", "gamepad.deadman_button", "missing"),
    ('[gamepad]\ndeadman_button = "four"\n', "gamepad.deadman_button", "integer in [0, 31]"),
    ("[gamepad]\ndeadman_button = 99\n", "gamepad.deadman_button", "integer in [0, 31]"),
    ("[gamepad]\ndeadman_button = true\n", "gamepad.deadman_button", "integer"),
    ("[gamepad]\ndedman_button = 4\n", "gamepad.dedman_button", "one of name, deadman_button"),
    (GOOD_HEAD + "[gamepad.vx]\naxis = 1\nplus = { button = 7 }\n", "gamepad.vx", "not both"),
    (GOOD_HEAD + "[gamepad.vx]\nsign = 1\n", "gamepad.vx", "either `axis`"),
    (GOOD_HEAD + "[gamepad.vx]\naxis = 16\n", "gamepad.vx.axis", "[0, 15]"),
    (GOOD_HEAD + "[gamepad.vx]\naxis = 1\ndead_zone = 1.5\n", "gamepad.vx.dead_zone", "[0.0, 0.95)"),
    (GOOD_HEAD + "[gamepad.vx]\naxis = 1\nexpo = -0.1\n", "gamepad.vx.expo", "[0.0, 1.0]"),
    (GOOD_HEAD + "[gamepad.vx]\naxis = 1\nexpo = nan\n", "gamepad.vx.expo", "number"),
    (GOOD_HEAD + "[gamepad.vx]\naxis = 1\nscale = 0\n", "gamepad.vx.scale", "(0.0, 1.0]"),
    (GOOD_HEAD + "[gamepad.vx]\naxis = 1\nsign = 2\n", "gamepad.vx.sign", "1 or -1"),
    (GOOD_HEAD + "[gamepad.vx]\naxis = 1\nspeed = 2\n", "gamepad.vx.speed", "one of axis, plus"),
    (GOOD_HEAD + "[gamepad.vz]\nplus = { button = 7, axis = 2 }\n", "gamepad.vz.plus", "exactly one of"),
    (GOOD_HEAD + "[gamepad.vz]\nplus = 7\n", "gamepad.vz.plus", "inline table"),
    (GOOD_HEAD + "[gamepad.vz]\nplus = { button = 4 }\n", "gamepad.vz", "already used by gamepad.deadman_button"),
    (GOOD_HEAD + "[gamepad.vx]\naxis = 1\n[gamepad.vy]\naxis = 1\n", "gamepad.vy", "axis 1 is already used"),
    (GOOD_HEAD + "[gamepad.vx\naxis = 1\n", "line 3", "valid TOML"),
    (GOOD_HEAD + "[keyboard]\ndeadman_keys = []\n", "keyboard.deadman_keys", "non-empty array"),
    (GOOD_HEAD + '[keyboard.vx]\nplus = "Key W"\n', "keyboard.vx.plus", "KeyboardEvent.code"),
    (GOOD_HEAD + '[keyboard.vx]\nplus = "Space"\n', "keyboard.vx", "already used by keyboard.deadman_keys"),
])
def test_bad_files_raise_config_error(tmp_path, text, field, words):
    p = tmp_path / "bad_mapping.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as ei:
        load_mappings(p)
    err = ei.value
    msg = str(err)
    assert err.file == str(p) and str(p) in msg, msg
    assert err.field == field and field in msg, msg
    assert words in msg, msg
    assert "\n" not in msg  # one clear line


def test_missing_file(tmp_path):
    p = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as ei:
        load_mapping(p)
    assert str(p) in str(ei.value) and "not found" in str(ei.value)


def test_shipped_file_is_documented():
    text = DEFAULT_MAPPING_PATH.read_text()
    for word in ("deadman", "dead_zone", "expo", "standard", "Shift", "Space", "toggle", "stop"):
        assert word in text
