"""One module of the paper's constants: the defaults everywhere are these values, and the skin matches §3."""

import inspect

from whap_console.core import constants as C
from whap_console.core.sensor_physics import PIPE60_RADIUS, SensorPhysicsParams, calibrate
from whap_console.core.sensor_skin import SensorSkin, load_skin
from whap_console.core.strategies.registry import make_strategy
from whap_console.sim import scenes
from whap_console.sim.simulation import SimConfig


def test_values_are_the_papers():
    assert (C.D_MIN, C.D_MAX) == (0.030, 0.100)  # §5
    assert C.PIPE_DIAMETER == 0.060 and C.PIPE_RADIUS == 0.030  # §3, §5
    assert C.SENSORS_ON_UPPER_ARM + C.SENSORS_ON_FOREARM == C.SENSOR_COUNT == 49  # §3
    assert (C.SENSOR_PERIOD, C.COMMAND_EXCHANGE_PERIOD) == (0.010, 0.028)  # §5
    assert C.NOISE_RMS[0] <= C.DEFAULT_NOISE_RMS <= C.NOISE_RMS[1]  # §3


def test_defaults_come_from_the_constants():
    cfg = SimConfig()
    assert (cfg.d_min, cfg.d_max, cfg.dt, cfg.noise_rms) == (C.D_MIN, C.D_MAX, C.SENSOR_PERIOD, C.DEFAULT_NOISE_RMS)
    assert PIPE60_RADIUS == scenes.PIPE_RADIUS == C.PIPE_RADIUS
    assert SensorPhysicsParams().noise_rms == C.DEFAULT_NOISE_RMS
    sig = inspect.signature(calibrate).parameters
    assert (sig["d_min"].default, sig["d_max"].default) == (C.D_MIN, C.D_MAX)
    sig = inspect.signature(make_strategy).parameters
    assert (sig["d_min"].default, sig["d_max"].default) == (C.D_MIN, C.D_MAX)
    assert (SensorSkin.disc_diameter, SensorSkin.ring_inner_diameter, SensorSkin.ring_width) == (
        C.DISC_DIAMETER, C.RING_INNER_DIAMETER, C.RING_WIDTH)


def test_the_shipped_skin_is_the_papers():
    skin = load_skin()
    assert skin.count == C.SENSOR_COUNT
    assert skin.link_names.count("link2") == C.SENSORS_ON_UPPER_ARM
    assert skin.link_names.count("link3") == C.SENSORS_ON_FOREARM
    assert (skin.disc_diameter, skin.ring_inner_diameter, skin.ring_width) == (
        C.DISC_DIAMETER, C.RING_INNER_DIAMETER, C.RING_WIDTH)
