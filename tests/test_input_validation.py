"""Frame validation: every bad frame raises InputRejected (and only that), nothing bad is ever passed on."""

from __future__ import annotations

import json
import math
import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support import examples

from whap_console.console.input.validation import (
    MAX_AXES,
    MAX_BUTTONS,
    MAX_FRAME_BYTES,
    MAX_KEYS,
    REASONS,
    SOURCES,
    FrameValidator,
    GamepadFrame,
    HelloFrame,
    InputRejected,
    KeyboardFrame,
    SelectSourceFrame,
    TakeControlFrame,
    parse_frame,
)
from whap_console.core.errors import WhapError


def gp(**over):
    d = {"type": "gamepad", "seq": 1, "id": "Xbox (STANDARD GAMEPAD)", "mapping": "standard",
         "axes": [0.0, -0.5, 1, -1], "buttons": [0, 1, 0.25] + [0] * 14}
    d.update(over)
    return d


def js(obj) -> str:
    return json.dumps(obj)


def assert_frame_sane(f) -> None:
    """The invariants every accepted frame satisfies."""
    if isinstance(f, GamepadFrame):
        assert isinstance(f.seq, int) and not isinstance(f.seq, bool) and 0 <= f.seq <= 2**53
        assert len(f.axes) <= MAX_AXES and len(f.buttons) <= MAX_BUTTONS
        for v in f.axes:
            assert type(v) is float and math.isfinite(v) and -1.0 <= v <= 1.0
        for v in f.buttons:
            assert type(v) is float and math.isfinite(v) and 0.0 <= v <= 1.0
        assert isinstance(f.id, str) and f.id.isprintable() and len(f.id) <= 128
    elif isinstance(f, KeyboardFrame):
        assert len(f.keys) <= MAX_KEYS
        assert all(isinstance(k, str) and k.isascii() and k.isalnum() and 1 <= len(k) <= 24 for k in f.keys)
    elif isinstance(f, SelectSourceFrame):
        assert f.source in SOURCES


def test_valid_frames():
    f = parse_frame(js(gp()))
    assert isinstance(f, GamepadFrame) and f.axes == (0.0, -0.5, 1.0, -1.0) and f.buttons[1] == 1.0
    assert all(type(v) is float for v in f.axes + f.buttons)
    assert parse_frame(js({"type": "keyboard", "keys": ["KeyW", "ShiftLeft", "KeyW"]})).keys == ("KeyW", "ShiftLeft")
    assert parse_frame(js({"type": "hello", "token": None})) == HelloFrame(None)
    assert parse_frame(js({"type": "take_control", "token": "abc"})) == TakeControlFrame("abc")
    assert parse_frame(js({"type": "select_source", "source": "keyboard"})).source == "keyboard"
    parse_frame(js({"type": "stop"}))
    parse_frame(js({"type": "release_control"}))
    parse_frame(js(gp(axes=[0.0] * 16, buttons=[1] * 32)))  # exactly at the limits


BAD = [
    (b'{"type":"stop"}', "binary"),
    (bytearray(b"\x00\xff"), "binary"),
    (12, "not_text"),
    ("x" * (MAX_FRAME_BYTES + 1), "oversize"),
    ('{"type":"hello","token":"' + "\u00e9" * 2100 + '"}', "oversize"),  # < 4096 chars but > 4096 UTF-8 bytes
    ("", "not_json"),
    ("{", "not_json"),
    ("hello", "not_json"),
    ('{"type":"stop"} trailing', "not_json"),
    ("[" * 2040 + "]" * 2040, "not_json"),         # pathological nesting within 4 KiB
    ('{"a":' * 680 + "1" + "}" * 680, "unknown_type"),  # nested junk
    ("[1,2]", "not_object"),
    ('"gamepad"', "not_object"),
    ("null", "not_object"),
    (js(gp()).replace('"axes": [0.0', '"axes": [NaN'), "non_finite"),
    (js(gp()).replace('"axes": [0.0', '"axes": [Infinity'), "non_finite"),
    (js(gp()).replace('"axes": [0.0', '"axes": [-Infinity'), "non_finite"),
    (js(gp()).replace('"axes": [0.0', '"axes": [1e999'), "non_finite"),
    (js(gp()).replace('"axes": [0.0', '"axes": [' + "9" * 400), "non_finite"),   # int too big for a float
    (js(gp()).replace('"seq": 1', '"seq": NaN'), "non_finite"),
    (js({"type": "gamepad", "seq": 1, "id": "x", "axes": [], "buttons": [], "seq2": 1}), "unknown_field"),
    (js({"type": "gamepad", "seq": 1, "id": "x", "axes": [], "buttons": [], "t": 123.0}), "unknown_field"),
    (js({"type": "gamepad", "seq": 1, "id": "x", "axes": []}), "missing_field"),
    (js({"seq": 1}), "unknown_type"),
    (js({"type": "GAMEPAD"}), "unknown_type"),
    (js({"type": ["gamepad"]}), "unknown_type"),
    ('{"type":"stop","type":"stop"}', "duplicate_field"),
    ('{"type":"gamepad","seq":1,"id":"x","axes":[0],"axes":[NaN],"buttons":[]}', "non_finite"),
    ('{"type":"gamepad","seq":1,"id":"x","axes":[0],"axes":[0],"buttons":[]}', "duplicate_field"),
    (js(gp(axes=[1.5])), "out_of_range"),
    (js(gp(axes=[-1.0000001])), "out_of_range"),
    (js(gp(buttons=[-0.1])), "out_of_range"),
    (js(gp(buttons=[2])), "out_of_range"),
    (js(gp(axes=[True])), "wrong_type"),
    (js(gp(buttons=[False])), "wrong_type"),
    (js(gp(axes=["0.5"])), "wrong_type"),
    (js(gp(axes=[None])), "wrong_type"),
    (js(gp(axes=[[0.5]])), "wrong_type"),
    (js(gp(axes={"0": 0.5})), "wrong_type"),
    (js(gp(axes="0.5")), "wrong_type"),
    (js(gp(axes=[0.0] * 17)), "too_many"),
    (js(gp(buttons=[0.0] * 33)), "too_many"),
    (js(gp(seq=True)), "wrong_type"),
    (js(gp(seq=1.0)), "wrong_type"),
    (js(gp(seq=-1)), "out_of_range"),
    (js(gp(seq=2**60)), "out_of_range"),
    (js(gp(id=7)), "wrong_type"),
    (js(gp(id="a\nb")), "wrong_type"),
    ('{"type":"gamepad","seq":1,"id":"\\ud800","axes":[],"buttons":[]}', "wrong_type"),  # lone surrogate
    (js(gp(id="x" * 129)), "out_of_range"),
    (js(gp(mapping=None)), "wrong_type"),
    (js({"type": "keyboard", "keys": "KeyW"}), "wrong_type"),
    (js({"type": "keyboard", "keys": ["Key W"]}), "wrong_type"),
    (js({"type": "keyboard", "keys": [""]}), "wrong_type"),
    (js({"type": "keyboard", "keys": [1]}), "wrong_type"),
    (js({"type": "keyboard", "keys": ["\u00c9"]}), "wrong_type"),
    (js({"type": "keyboard", "keys": ["KeyA"] * 33}), "too_many"),
    (js({"type": "hello", "token": 5}), "wrong_type"),
    (js({"type": "hello", "token": "t" * 300}), "out_of_range"),
    (js({"type": "select_source", "source": "joystick"}), "out_of_range"),
    (js({"type": "select_source", "source": None}), "wrong_type"),
    (js({"type": "stop", "now": True}), "unknown_field"),
]


@pytest.mark.parametrize("data, reason", BAD, ids=[f"{i}-{r}" for i, (_, r) in enumerate(BAD)])
def test_bad_frames_rejected_with_reason(data, reason):
    with pytest.raises(InputRejected) as ei:
        parse_frame(data)
    assert ei.value.reason == reason, str(ei.value)
    assert isinstance(ei.value, WhapError)


def test_huge_json_is_rejected_fast():
    huge = js(gp(axes=[0.0] * 300_000))  # ~1.5 MB
    with pytest.raises(InputRejected) as ei:
        parse_frame(huge)
    assert ei.value.reason == "oversize"


def test_validator_counts_by_reason():
    v = FrameValidator()
    v.parse(js(gp()))
    for data in (b"\x01", "nope", js(gp(axes=[2])), js(gp(axes=[2]))):
        with pytest.raises(InputRejected):
            v.parse(data)
    assert v.accepted == 1
    assert v.rejected() == {"binary": 1, "not_json": 1, "out_of_range": 2}
    assert v.rejected_total == 4
    assert set(v.rejected()) <= set(REASONS)


def _check(data) -> None:
    """parse_frame must return a sane frame or raise InputRejected, nothing else."""
    try:
        f = parse_frame(data)
    except InputRejected as e:
        assert e.reason in REASONS
        return
    assert_frame_sane(f)


@pytest.mark.slow  # long fuzz; the fast lane keeps the bytes and mutation fuzzers
@settings(max_examples=examples(400), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.text(max_size=300))
def test_fuzz_random_text(s):
    _check(s)


@settings(max_examples=examples(200), deadline=None)
@given(st.binary(max_size=300))
def test_fuzz_random_bytes(b):
    with pytest.raises(InputRejected):
        parse_frame(b)
    _check(b.decode("latin-1"))


JSON_SCALARS = st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=True, allow_infinity=True) \
    | st.text(max_size=20)
JSON_VALUES = st.recursive(JSON_SCALARS, lambda c: st.lists(c, max_size=6) | st.dictionaries(st.text(max_size=8), c,
                                                                                            max_size=5), max_leaves=30)
FIELD_NAMES = st.sampled_from(["seq", "id", "axes", "buttons", "mapping", "keys", "token", "source", "t", "type"])


@settings(max_examples=examples(250), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(t=st.sampled_from(["gamepad", "keyboard", "hello", "take_control", "select_source", "stop", "x"]),
       fields=st.dictionaries(FIELD_NAMES, JSON_VALUES, max_size=6),
       axes=st.lists(st.floats(allow_nan=True, allow_infinity=True) | st.integers(-3, 3) | st.booleans(), max_size=20),
       buttons=st.lists(st.floats(allow_nan=True, allow_infinity=True) | st.integers(-3, 3), max_size=40))
@pytest.mark.slow  # long fuzz; the fast lane keeps the bytes and mutation fuzzers
def test_fuzz_structured_near_valid(t, fields, axes, buttons):
    d = {"type": t, "seq": 3, "id": "pad", "axes": axes, "buttons": buttons, "keys": ["KeyW"]}
    d.update(fields)
    if t != "gamepad":
        for k in ("axes", "buttons", "id"):
            d.pop(k, None)
    _check(json.dumps(d, allow_nan=True))  # allow_nan writes NaN/Infinity literals


def test_fuzz_mutated_valid_frames():
    """Byte-level mutations of a valid frame: never anything but InputRejected or a sane frame."""
    rng = random.Random(1234)
    base = js(gp())
    alphabet = '{}[]",:.-+eE0123456789NaIfinty \\u'
    for _ in range(3000):
        s = list(base)
        for _ in range(rng.randint(1, 4)):
            op = rng.random()
            i = rng.randrange(len(s))
            if op < 0.4:
                s[i] = rng.choice(alphabet)
            elif op < 0.7:
                del s[i]
            else:
                s.insert(i, rng.choice(alphabet))
        _check("".join(s))


def test_page_state_frame():
    from whap_console.console.input.validation import PageStateFrame

    f = parse_frame(json.dumps({"type": "page", "hidden": True, "focused": False, "gamepad": True}))
    assert f == PageStateFrame(hidden=True, focused=False, gamepad=True)
    for bad, reason in [({"hidden": 1, "focused": False, "gamepad": False}, "wrong_type"),
                        ({"hidden": False, "focused": "yes", "gamepad": False}, "wrong_type"),
                        ({"hidden": False, "focused": False}, "missing_field"),
                        ({"hidden": False, "focused": False, "gamepad": False, "x": 1}, "unknown_field")]:
        with pytest.raises(InputRejected) as ei:
            parse_frame(json.dumps({"type": "page", **bad}))
        assert ei.value.reason == reason
