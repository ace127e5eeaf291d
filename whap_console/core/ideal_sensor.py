"""An ideal range sensor: the oracle that separates the avoidance filter from the sensing.

Each sensor reports the *exact* Euclidean distance ``δ_i`` [m] from its centre to the nearest obstacle
surface in its front half-space (the closest point ``c`` has ``n_i·(c − p_i) ≥ 0``; an obstacle whose
closest point lies behind the sensor plane is not seen), in volts on a straight line:

    V_i = v_bias − full_scale · (1 − min(δ_i, range) / range)                 [V]

plus the same seeded Gaussian noise as :class:`~whap_console.core.sensor_physics.SensorPhysics`. Because the
reading is linear in ``δ``, the on-axis calibration of Eq. 9 (:func:`~whap_console.core.sensor_physics.calibrate`)
inverts it exactly: the controller's distance estimate *is* ``δ_i`` (to the noise). Nothing about the
obstacle's size, shape, orientation or lateral offset changes the reading — the sensing errors that the
fringing-field model has (off-axis obstacles read farther away than they are, thin rods are faint) are gone.

What it cannot remove is the skin's geometry: a point sensor only knows how far the obstacle is *from its
centre*. An obstacle touching the face at a point whose nearest sensor centre is farther than ``d_min`` away
still reads above ``d_min`` — the filter (Eq. 13) never reaches zero there. The largest such distance over
a face is the skin's *covering radius*; a skin protects its faces only if it is below ``d_min``. Running the
stress campaign with this sensor therefore measures the filter and the layout, not the sensor physics.

Use it with ``whap-console stress --sensor ideal``, ``SimConfig(sensor="ideal")``, ``[sensors] model = "ideal"`` in
a scenario, or ``Simulation(physics=IdealRangeSensor(...))``.
"""

from __future__ import annotations

import math

import numpy as np

from whap_console.core.errors import ConfigError
from whap_console.core.obstacles import ObstacleArrays, distance_details
from whap_console.core.sensor_physics import SensorPhysics, SensorPhysicsParams

DEFAULT_RANGE = 0.5  #: [m] beyond this the ideal sensor reads ``v_bias`` (well past d_max = 0.1 m)
_DEFAULT_PARAMS = SensorPhysicsParams()  # frozen: one shared default instance, as the call in the signature was


class IdealRangeSensor(SensorPhysics):
    """Exact per-sensor distance, linear in volts (see the module docstring).

    ``params`` supplies ``v_bias``, ``full_scale`` and ``noise_rms`` (the fault monitor and the recorder read
    them as for the physical model); the shape parameters of the fringing-field model are unused.
    A :class:`~whap_console.core.sensor_physics.SensorModel` called ``"ideal"`` (``SimConfig.sensor = "ideal"``).
    """

    name = "ideal"

    def __init__(self, params: SensorPhysicsParams = _DEFAULT_PARAMS, range_m: float = DEFAULT_RANGE):
        super().__init__(params)
        if isinstance(range_m, bool) or not isinstance(range_m, (int, float)) or not math.isfinite(range_m) \
                or range_m <= 0.0:
            raise ConfigError(None, "ideal_sensor.range", f"got {range_m!r}", "a number > 0 [m]")
        self.range = float(range_m)

    def describe(self) -> dict:
        """The base description plus ``range_m`` [m]."""
        return {**super().describe(), "range_m": self.range}

    def distances(self, position_in_world: np.ndarray, normal_in_world: np.ndarray,
                  obstacles: ObstacleArrays) -> np.ndarray:
        """``δ_i`` [m], ``(m,)``: distance from each sensor centre to the nearest obstacle surface in its front
        half-space, capped at ``range`` (inside an obstacle: 0).

        Args:
            position_in_world: ``(m, 3)`` sensor centres [m].
            normal_in_world: ``(m, 3)`` outward unit normals.
        """
        position_in_world = np.asarray(position_in_world, dtype=float)
        m = position_in_world.shape[0]
        if obstacles.count == 0:
            return np.full(m, self.range)
        det = distance_details(position_in_world, obstacles)  # (K, m), component-major (K, 3, m)
        k = det.distance.shape[0]
        normal_local = (det.rotation_flat_t @ np.asarray(normal_in_world, float).T).reshape(k, 3, m)
        height = np.einsum("kim,kim->km", det.offset_in_obstacle, normal_local)  # n·(c − p) [m]
        d = np.maximum(det.distance, 0.0)
        seen = (height >= 0.0) | det.inside
        d = np.where(seen, d, self.range)
        return np.minimum(d.min(axis=0), self.range)

    def noiseless_readings(self, position_in_world: np.ndarray, normal_in_world: np.ndarray,
                           obstacles: ObstacleArrays) -> np.ndarray:
        """``V_i = v_bias − full_scale (1 − min(δ_i, range)/range)`` [V], ``(m,)``."""
        delta = self.distances(position_in_world, normal_in_world, obstacles)
        p = self.params
        return (p.v_bias - p.full_scale) + p.full_scale * (delta / self.range)
