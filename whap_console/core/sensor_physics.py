"""Simulated WHAP sensor readings [V], sensor noise, and the per-sensor calibration of Eq. 9.

The real sensor (paper §2–3) is a 20 mm disc inside a 30 mm i.d., 4 mm wide ring on a PCB over a grounded
layer. The disc is driven, the ring feeds a charge amplifier; the output ``V_c`` is proportional to the
mutual capacitance ``C12``. An obstacle entering the fringing field *shields* part of it and lowers
``C12``, so **the reading decreases as an obstacle approaches**. Measured facts the model reproduces:
noise 2–5 mV rms; range ≈ 330 mm for a flat metal plate; a 60 mm steel pipe is seen less far; the
response is nonlinear overall, with the "knee" closer than ``d_min`` = 30 mm and an approximately linear
region between 30 and 100 mm (Fig. 3, Fig. 6, §5); a pipe midway between two sensors 50 mm apart gives
both a response like the "25 mm off centre" curve.

Physical model (phenomenological fringing-field shielding)
-----------------------------------------------------------
For sensor ``i`` (position ``p``, outward unit normal ``n``) and obstacle ``k`` with exact signed distance
``d`` and closest surface point ``c`` (:func:`whap_console.core.obstacles.distance_details`), the obstacle
shields a fraction

    s_ik = A(d) · G(ρ, h) · Φ(c, d)                  ∈ [0, 1]

of the field, where (``d⁺ = max(d, 0)``):

* amplitude ``A(d) = (1 − f) / (1 + (d⁺/d_half)^p) + f·exp(−d⁺/λ_n)`` — how strongly a surface at distance
  ``d`` intercepts field lines that could reach it. The first term is the far field: flat near the face and
  falling as a power law far away (fringing fields of a small electrode pair decay like a multipole,
  ``∝ d^-p``); it makes the 30–100 mm band nearly linear. The second is the near field of the electrode gap
  (the disc–ring gap is a few mm; its field is shielded only by a surface within about one gap width): it
  adds a steep rise below ~20 mm — the "knee" of Fig. 3 — up to ``A(0) = 1`` at contact. It matters for
  safety: the calibrated stop reading ``c_min`` (the on-axis pipe at 30 mm) then uses only about half of the
  achievable change, so an obstacle seen off-axis (between sensors, at a face's end) still reaches ``c_min``
  before it touches instead of saturating short of it.
* directivity ``G = exp(−ρ² / (2 γ² w(d)²) − max(−h, 0)/ℓ_b)`` — the field fans out from the sensor
  axis: ``ρ`` is the lateral offset of the closest point from the sensor axis and ``h = n·(c − p)`` its
  height above the sensor plane (``ρ² = d² − h²``); ``w(d)`` is the footprint half-width below. An
  obstacle whose closest point is behind the sensor plane (the robot side, shielded by the grounded
  middle layer) fades out with the e-folding depth ``ℓ_b``: 50 mm behind, the response is ~4e-6 of the
  front one. Because the closest point of an off-centre pipe moves toward the sensor axis as the pipe
  approaches, the off-centre curves of Fig. 3 stay monotone (closer is never read as farther). At
  contact ``ρ, h → 0`` and ``G → 1``.
* coverage ``Φ`` — the fraction of the field's footprint that the obstacle's lateral extent covers. The
  footprint has a logistic (``sech²``) lateral profile of half-width ``w(d) = sqrt(w0² + (κ d⁺)²)``,
  which grows with distance; the fraction of it inside ``[−a, b]`` is ``(tanh(a/w) + tanh(b/w))/2``.
  Centred on the closest point and seen along the view direction ``u = (c − p)/|d|`` (in the obstacle's
  frame), each straight-edged local axis ``i`` with half-extent ``e_i`` contributes
  ``u_i² + (1 − u_i²) F_i`` with ``F_i = (tanh((e_i − c_i)/w) + tanh((e_i + c_i)/w))/2``: an axis along
  the view is depth, not width (factor 1), an axis across it limits the coverage (at a face's edge
  ``F ≈ 1/2``). Round cross-sections contribute ``T = tanh(r/w)``: a cylinder ``T·(1 − u_z²(1 − T))``
  (``T`` from the side, ``T²`` end-on, times the factor of its axis), a sphere ``T²`` with
  ``r → 0.886 r`` (its disc as the square of equal area). A large plate covers the whole footprint
  (``Φ ≈ 1``), a 60 mm pipe only part of it, increasingly so with distance — which is why the pipe's
  range is shorter than the plate's. Everything is continuous in the sensor pose (no switching between
  faces).

Several obstacles shield independently: ``S_i = 1 − Π_k (1 − s_ik)``, so adding an obstacle never raises
any reading (never makes anything look farther away). The reading is

    V_i = v_bias − full_scale · S_i                  [V]

plus Gaussian noise ``N(0, noise_rms²)`` drawn from a caller-supplied ``numpy.random.Generator``
(reproducible from a seed). Contact or penetration (``d ≤ 0``) saturates at ``A = G = 1``: readings stay
finite. Assumptions / limits: obstacles are grounded conductors (the sensor is insensitive to their
potential, §2); no mutual shadowing between obstacles beyond the product rule; the robot's own links are
not obstacles; edge, corner and end-on views are approximations (separable per-axis factors, a disc as a
square); exactly at contact (``|d| < 1 nm``) the view falls back to the nearest face's normal.

Everything is vectorised over sensors × obstacles: a fixed number of numpy operations on ``(K, m)`` /
``(K, 3, m)`` arrays, no Python loop over sensors or obstacles.

Default parameters (:class:`SensorPhysicsParams`) and what they are tuned to: ``v_bias`` 3.0 V,
``full_scale`` 2.05 V (far-field share 0.55 × 2.05 V = 1.13 V: the flat plate changes the reading by 3σ = 9 mV
at ≈ 331 mm), near field ``f`` 0.45 with ``λ_n`` 7 mm (knee below 20 mm), ``d_half`` 100 mm and
``p`` = 4 (on-axis 60 mm pipe: R² = 0.9986 for a line through 30–100 mm, knee 20 mm, range 225 mm),
``w0`` 15 mm (the electrodes are 38 mm across), ``κ`` 0.6, ``γ`` 1.0 (the 25/50 mm off-centre curves
weaker than on-centre at every distance, and monotone), ``ℓ_b`` 4 mm, ``noise_rms`` 3 mV.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, fields
from threading import get_ident as _get_ident
from typing import Any, Protocol, runtime_checkable

import numpy as np

from whap_console.core.constants import D_MAX, D_MIN, DEFAULT_NOISE_RMS, PIPE_RADIUS
from whap_console.core.errors import ConfigError
from whap_console.core.obstacles import KIND_CODE, Obstacle, ObstacleArrays, _distance_groups, distance_details

PIPE60_RADIUS = PIPE_RADIUS  #: [m] the paper's 60 mm diameter steel pipe (Fig. 3, Fig. 6)
PIPE60_LENGTH = 1.0  #: [m] long compared with the field footprint
PLATE_SIZE = 1.0  #: [m] side of the square flat metal plate (range test, §3)
PLATE_THICKNESS = 0.005  #: [m]
TARGETS = ("pipe60", "plate")

_ONES_ROW = np.ones((1, 3))
_SPHERE_SQUARE = 0.5 * math.sqrt(math.pi)  # half-side of the square with the area of a unit disc
_CONTACT = 1e-9  # [m] below this |d| the view direction falls back to the nearest face's normal
# Coverage tables by kind code (sphere, cylinder, box, plate); see _coverage_constants.
_AXIS_INDEX = np.array([[0, 0, 0], [0, 0, 1], [0, 1, 2], [0, 1, 2]], dtype=np.intp)  # half_sizes entry
_AXIS_MASK = np.array([[0, 0, 0], [0, 0, 1], [1, 1, 1], [1, 1, 1]], dtype=float)  # straight-edged axes
assert KIND_CODE == {"sphere": 0, "cylinder": 1, "box": 2, "plate": 3}


def _coverage_constants(obstacles: ObstacleArrays):
    """Per-obstacle constants of the coverage factor Φ.

    Returns:
        extent: ``(K, 3, 1)`` half-extent along each local axis that has straight edges [m] (box/plate:
            all three; cylinder: z, ``L/2``); ``inf`` elsewhere (that axis' factor is then 1).
        round_radius: ``(K, 1)`` radius of the round cross-section [m] (cylinder ``r``, sphere ``0.886 r``
            — its disc as the square of equal area; box: ``inf``, i.e. no round factor).
        round_select: ``(K, 1)``; ``b = 1 − round_select · lat_z`` (``lat = (1 − u²)/2``) is the weight of
            the second round factor: cylinder ``u_z²`` (1 when seen end-on), sphere 1.
    """
    kc = obstacles.kind_code
    hs = obstacles.half_sizes
    k = kc.shape[0]
    is_cyl = kc == KIND_CODE["cylinder"]
    is_sph = kc == KIND_CODE["sphere"]
    extent = np.where(_AXIS_MASK[kc] > 0, hs[np.arange(k)[:, None], _AXIS_INDEX[kc]], np.inf)
    round_radius = np.where(is_cyl, hs[:, 0], np.where(is_sph, _SPHERE_SQUARE * hs[:, 0], np.inf))
    select = np.where(is_cyl, 2.0, 0.0)[:, None]
    return extent[:, :, None], round_radius[:, None], select


def _coverage_flat(obstacles: ObstacleArrays):
    """:func:`_coverage_constants` as contiguous ``(K, 3)``, ``(K,)``, ``(K,)`` arrays (the compiled kernel's)."""
    extent, round_radius, select = _coverage_constants(obstacles)
    return (np.ascontiguousarray(extent[:, :, 0]), np.ascontiguousarray(round_radius[:, 0], dtype=float),
            np.ascontiguousarray(select[:, 0], dtype=float))


def _fast_sensor_table(obstacles: ObstacleArrays) -> np.ndarray:
    """The per-obstacle constants of the distance pass and of Φ as one ``(K, 16)`` array
    (:func:`whap_console.core.fast_sensor_kernels.obstacle_table`) and its number of tanh arguments per sensor."""
    _, _, half, axis_group = _distance_groups(obstacles)
    extent, round_radius, round_select = _coverage_flat(obstacles)
    fsk = _fast_sensor_kernels()
    table = fsk.obstacle_table(axis_group, half[:, :, 0], extent, round_radius, round_select)
    return table, fsk.tanh_slots(table)


def _kind_i64(obstacles: ObstacleArrays) -> np.ndarray:
    return np.ascontiguousarray(obstacles.kind_code, dtype=np.int64)


_F64 = np.dtype(np.float64)
_kernels = None
_sensor_kernels = None
_sensor_kernels_warm = False
_sensor_kernels_exact = False  # set by SensorPhysics.warm_up: numba is there and the self-check passed


def _kernels_reproduce_the_reference() -> bool:
    """The self-check behind :meth:`SensorPhysics.measure`'s compiled path: on a fixed scene (every obstacle
    kind, 4 × 64 sensor × obstacle pairs at all distances and angles) the compiled readings and distances equal
    the numpy model's bit for bit. Its exactness rests on how this machine's numpy and BLAS round (SIMD
    ``exp``/``tanh`` independent of an element's position, 3-term BLAS sums with 0/1 matrices added left to right;
    :mod:`~whap_console.core.fast_sensor_kernels`); where they round otherwise, the check fails and the numpy
    model runs."""
    rng = np.random.default_rng(20260)
    rot = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    rot = rot * np.sign(np.linalg.det(rot))
    obstacles = ObstacleArrays.pack([
        Obstacle.sphere("s", [0.3, 0.0, 0.1], 0.06),
        Obstacle.cylinder("c", [0.0, 0.3, 0.2], [0.2, 0.5, 1.0], 0.03, 0.6),
        Obstacle.box("b", [-0.3, 0.0, 0.0], [0.2, 0.3, 0.1], rot),
        Obstacle.plate("p", [0.0, -0.35, 0.1], [0.3, -1.0, 0.2], 0.5, 0.4, 0.01)])
    pos = rng.uniform(-0.5, 0.5, (64, 3))
    nrm = rng.normal(size=(64, 3))
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    physics = SensorPhysics()
    got = physics._measure_compiled_unchecked(pos, nrm, obstacles, None)
    if got is None:
        return False
    want = physics.noiseless_readings(pos, nrm, obstacles), distance_details(pos, obstacles).distance.min(axis=0)
    return bool(np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1]))


def _fast_sensor_kernels():
    """:mod:`whap_console.core.fast_sensor_kernels`, imported on first use (numba takes ~1 s to import)."""
    global _sensor_kernels
    if _sensor_kernels is None:
        from whap_console.core import fast_sensor_kernels

        _sensor_kernels = fast_sensor_kernels
    return _sensor_kernels


def _fast_kernels():
    """:mod:`whap_console.core.fast_kernels`, imported on first use (numba takes ~1 s to import)."""
    global _kernels
    if _kernels is None:
        from whap_console.core import fast_kernels

        _kernels = fast_kernels
    return _kernels


def _power(exponent: float):
    """``x ** exponent`` for ``x >= 0``, by multiplications for the small integer exponents."""
    if exponent == 1.0:
        return lambda x: x
    if exponent == 2.0:
        return lambda x: x * x
    if exponent == 3.0:
        return lambda x: x * x * x
    if exponent == 4.0:
        def pow4(x):
            x2 = x * x
            return x2 * x2
        return pow4
    return lambda x: np.power(x, exponent)


@dataclass(frozen=True)
class SensorPhysicsParams:
    """Parameters of the simulated WHAP sensor (all SI; readings in volts). See the module docstring.

    Attributes:
        v_bias: reading with nothing near, ``v_far`` [V].
        full_scale: reading drop when the whole field is shielded (``S = 1``) [V]; ``≤ v_bias``.
        half_shield_distance: ``d_half``, distance where the amplitude ``A`` is 1/2 [m].
        decay_exponent: ``p``, power of the amplitude's far-field decay [-].
        near_field_fraction: ``f``, share of the amplitude carried by the near-field term [-] in [0, 1).
        near_field_length: ``λ_n``, e-folding distance of the near-field term [m].
        footprint_halfwidth: ``w0``, lateral half-width of the field footprint at the sensor face [m]
            (the electrode pair is 38 mm across).
        footprint_growth: ``κ``, growth of the footprint half-width per metre of distance [m/m].
        directivity_width: ``γ``, width of the lateral directivity in footprint half-widths [-].
        rear_cutoff_length: ``ℓ_b``, e-folding depth of the response behind the sensor plane [m].
        noise_rms: standard deviation of the Gaussian reading noise [V] (paper: 2–5 mV rms).
    """

    v_bias: float = 3.0
    full_scale: float = 2.05
    half_shield_distance: float = 0.100
    decay_exponent: float = 4.0
    near_field_fraction: float = 0.45
    near_field_length: float = 0.007
    footprint_halfwidth: float = 0.015
    footprint_growth: float = 0.6
    directivity_width: float = 1.0
    rear_cutoff_length: float = 0.004
    noise_rms: float = DEFAULT_NOISE_RMS

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) \
                    or not math.isfinite(float(v)):
                raise ConfigError(None, f"sensor_physics.{f.name}", f"must be a finite number, got {v!r}")
            object.__setattr__(self, f.name, float(v))
        positive = ("v_bias", "full_scale", "half_shield_distance", "decay_exponent", "footprint_halfwidth",
                    "directivity_width", "rear_cutoff_length")
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise ConfigError(None, f"sensor_physics.{name}", f"must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.near_field_fraction < 1.0:
            raise ConfigError(None, "sensor_physics.near_field_fraction",
                              f"must be in [0, 1), got {self.near_field_fraction}")
        if self.near_field_length <= 0.0:
            raise ConfigError(None, "sensor_physics.near_field_length",
                              f"must be > 0, got {self.near_field_length}")
        for name in ("footprint_growth", "noise_rms"):
            if getattr(self, name) < 0.0:
                raise ConfigError(None, f"sensor_physics.{name}", f"must be >= 0, got {getattr(self, name)}")
        if self.full_scale > self.v_bias:
            raise ConfigError(None, "sensor_physics.full_scale",
                              f"{self.full_scale} V exceeds v_bias {self.v_bias} V", "full_scale <= v_bias")

    @staticmethod
    def from_mapping(values: Mapping[str, object], file: str | None = None) -> SensorPhysicsParams:
        """Build from a mapping (e.g. a TOML table); unknown keys raise :class:`ConfigError`."""
        known = {f.name for f in fields(SensorPhysicsParams)}
        for key in values:
            if key not in known:
                raise ConfigError(file, f"sensor_physics.{key}", "unknown parameter", " | ".join(sorted(known)))
        try:
            return SensorPhysicsParams(**dict(values))
        except ConfigError as e:
            raise ConfigError(file, e.field, e.problem, e.expected) from None


SENSOR_MODELS = ("whap", "ideal")  #: the names :func:`make_sensor_model` knows (``SimConfig.sensor``)


@runtime_checkable
class SensorModel(Protocol):
    """What the simulation needs from a sensor model: readings [V] ``(m,)`` from sensor poses and obstacles.

    Two implementations: :class:`SensorPhysics` (``"whap"``, the paper's capacitive sensor, a fringing-field
    model) and :class:`~whap_console.core.ideal_sensor.IdealRangeSensor` (``"ideal"``, an exact range sensor —
    beyond the paper, an oracle that separates the filter from the sensing). Selected by ``SimConfig.sensor``
    and the scenario's ``[sensors] model``; :meth:`describe` is what a recording stores to rebuild it.
    """

    name: str
    params: SensorPhysicsParams

    @property
    def v_far(self) -> float: ...

    def noiseless_readings(self, position_in_world: np.ndarray, normal_in_world: np.ndarray,
                           obstacles: ObstacleArrays) -> np.ndarray: ...

    def readings(self, position_in_world: np.ndarray, normal_in_world: np.ndarray, obstacles: ObstacleArrays,
                 rng: np.random.Generator | None, noise_rms: float | None = None) -> np.ndarray: ...

    def on_axis_reading(self, target: str, distance: float | np.ndarray, offset: float = 0.0) -> np.ndarray: ...

    def describe(self) -> dict[str, Any]: ...


def make_sensor_model(name: str = "whap", params: SensorPhysicsParams | None = None,
                      **options) -> SensorModel:
    """The sensor model called ``name`` (:data:`SENSOR_MODELS`) with ``params``; ``options``: model-specific
    (``range_m`` [m] for ``"ideal"``)."""
    params = SensorPhysicsParams() if params is None else params
    if name == "whap":
        if options:
            raise ConfigError(None, "sensor", f"options {sorted(options)} do not apply to the 'whap' model")
        return SensorPhysics(params)
    if name == "ideal":
        from whap_console.core.ideal_sensor import IdealRangeSensor

        return IdealRangeSensor(params, **options)
    raise ConfigError(None, "sensor", f"unknown sensor model {name!r}", " | ".join(SENSOR_MODELS))


def sensor_model_from_description(d: Mapping[str, Any], file: str | None = None) -> SensorModel:
    """Rebuild a sensor model from :meth:`SensorModel.describe` output (as stored in recordings)."""
    if not isinstance(d, Mapping) or not isinstance(d.get("model"), str):
        raise ConfigError(file, "sensor_model", f"got {d!r}", "{model = whap | ideal, params = {...}}")
    options = {k: v for k, v in d.items() if k not in ("model", "params")}
    try:
        return make_sensor_model(d["model"], SensorPhysicsParams.from_mapping(d.get("params", {}), file), **options)
    except ConfigError as e:
        raise ConfigError(file, f"sensor_model.{e.field}" if e.field else "sensor_model", e.problem,
                          e.expected) from None
    except TypeError as e:
        raise ConfigError(file, "sensor_model", str(e), "the options of the model") from None


class SensorPhysics:
    """The simulated WHAP sensor: noiseless and noisy readings [V] for sensor poses and obstacles
    (the ``"whap"`` :class:`SensorModel`)."""

    name = "whap"

    def __init__(self, params: SensorPhysicsParams = SensorPhysicsParams()):
        if not isinstance(params, SensorPhysicsParams):
            raise ConfigError(None, "sensor_physics", f"expected SensorPhysicsParams, got {type(params).__name__}")
        self.params = params
        p = params
        self._inv_d_half_sq = 1.0 / p.half_shield_distance ** 2
        self._far_share = 1.0 - p.near_field_fraction
        self._near_share = p.near_field_fraction
        self._neg_inv_near = -1.0 / p.near_field_length
        self._w0_sq = p.footprint_halfwidth ** 2
        self._kappa_sq = p.footprint_growth ** 2
        self._neg_half_inv_gamma_sq = -0.5 / p.directivity_width ** 2
        self._neg_inv_rear = -1.0 / p.rear_cutoff_length
        self._pow_half_p = _power(0.5 * p.decay_exponent)
        self._kernel_consts = np.array([self._far_share, self._near_share, self._inv_d_half_sq,
                                        0.5 * p.decay_exponent, self._neg_inv_near, self._w0_sq, self._kappa_sq,
                                        self._neg_half_inv_gamma_sq, self._neg_inv_rear, p.v_bias, p.full_scale])
        # fast_sensor_kernels reproduces _power's multiplications only
        self._half_p_multiplies = 0.5 * p.decay_exponent in (1.0, 2.0, 3.0, 4.0)
        # the model the compiled sensing reproduces: this class (not a subclass) with such an exponent
        self._compiled_model = type(self) is SensorPhysics and self._half_p_multiplies
        self._workspaces: dict = {}  # (thread, K, tanh slots, m) -> fast_sensor_kernels.Workspace

    @property
    def v_far(self) -> float:
        """Reading with no obstacle in range [V] (``v_bias``)."""
        return self.params.v_bias

    def describe(self) -> dict[str, Any]:
        """``{"model": name, "params": {...}}``: enough to rebuild it (:func:`sensor_model_from_description`)."""
        params = {f.name: float(getattr(self.params, f.name)) for f in fields(self.params)}
        return {"model": self.name, "params": params}

    # --- the model -------------------------------------------------------------------------------
    def shielding(self, position_in_world: np.ndarray, normal_in_world: np.ndarray,
                  obstacles: ObstacleArrays) -> np.ndarray:
        """Shielded fraction ``s_ik ∈ [0, 1]`` of sensor ``i``'s field by obstacle ``k``, returned ``(K, m)``.

        Args:
            position_in_world: ``(m, 3)`` sensor centres [m].
            normal_in_world: ``(m, 3)`` outward unit normals (approach vectors).
            obstacles: ``K`` packed obstacles.
        """
        det = distance_details(position_in_world, obstacles)  # component-major (K, 3, m)
        d = det.distance  # (K,m) [m]
        if d.shape[0] == 0:
            return d
        d_sq = det.distance_sq
        k, m = d.shape

        # directivity G: lateral offset ρ of the closest point from the sensor axis, relative to the
        # footprint, and the rear fade-out on its height h above the sensor plane (inside: h = ρ = 0)
        normal_local = (det.rotation_flat_t @ np.asarray(normal_in_world, float).T).reshape(k, 3, m)  # R^T n
        height = (_ONES_ROW @ (det.offset_in_obstacle * normal_local))[:, 0, :]  # h = n·(c - p) [m]
        if det.any_inside:  # d⁺² = max(d, 0)²; inside: h = 0
            dpos_sq = np.where(det.inside, 0.0, d_sq)
            height = np.where(det.inside, 0.0, height)
        else:
            dpos_sq = d_sq
        lateral_sq = np.maximum(dpos_sq - height * height, 0.0)  # ρ² = |c - p|² - h² [m²]
        w_sq = dpos_sq * self._kappa_sq + self._w0_sq  # footprint half-width² w(d)² [m²]
        g = np.exp(lateral_sq * (self._neg_half_inv_gamma_sq / w_sq)
                   - np.maximum(height * self._neg_inv_rear, 0.0))

        # amplitude A(d) = (1 − f) / (1 + (d/d_half)^p) + f exp(−d/λ_n)
        amp = self._far_share / (1.0 + self._pow_half_p(dpos_sq * self._inv_d_half_sq)) \
            + self._near_share * np.exp(np.sqrt(dpos_sq) * self._neg_inv_near)

        # coverage Φ with a footprint of half-width w(d) across the view direction u = (c - p)/|d|
        extent, round_radius, round_select = obstacles.derived("whap_coverage", _coverage_constants)
        inv_w = 1.0 / np.sqrt(w_sq)  # (K,m) [1/m]
        inv_w3 = inv_w[:, None, :]
        # lat = (1 - u_i²)/2 per local axis, (K,3,m)
        if det.any_inside and d_sq.min() < _CONTACT * _CONTACT:  # touching: the nearest face's normal is u
            lat = 0.5 - det.offset_sq * (0.5 / np.maximum(d_sq, _CONTACT * _CONTACT))[:, None, :]
            touching = (d_sq < _CONTACT * _CONTACT)[:, None, :]
            face = det.axis_group[:, :, None] == det.face_group[:, None, :]
            lat = np.where(touching, np.where(face, 0.0, 0.5), lat)
        else:
            lat = 0.5 - det.offset_sq * (0.5 / d_sq)[:, None, :]
        e = extent * inv_w3
        c = det.closest_in_obstacle * inv_w3
        # straight edges: u_i² + (1 - u_i²) F_i = 1 - (1 - u_i²)(1 - F_i), 2(1 - F_i) = 2 - tanh - tanh
        edge = 1.0 - lat * ((2.0 - np.tanh(e - c)) - np.tanh(e + c))
        t = np.tanh(round_radius * inv_w)  # round factor T
        b = 1.0 - round_select * lat[:, 2, :]  # weight of the second round factor (cylinder: u_z²)
        cov = edge[:, 0] * edge[:, 1] * edge[:, 2] * (t * (1.0 - b * (1.0 - t)))  # Φ

        return amp * g * cov

    def noiseless_readings(self, position_in_world: np.ndarray, normal_in_world: np.ndarray,
                           obstacles: ObstacleArrays) -> np.ndarray:
        """Noiseless readings ``V_i = v_bias − full_scale · (1 − Π_k (1 − s_ik))`` [V], shape ``(m,)``.

        Args:
            position_in_world: ``(m, 3)`` sensor centres [m].
            normal_in_world: ``(m, 3)`` outward unit normals.
            obstacles: ``K`` packed obstacles (``K = 0`` gives ``v_far`` everywhere).
        """
        position_in_world = np.asarray(position_in_world, dtype=float)
        s = self.shielding(position_in_world, normal_in_world, obstacles)
        if s.shape[0] == 0:
            return np.full(position_in_world.shape[0], self.params.v_bias)
        unshielded = np.multiply.reduce(1.0 - s, axis=0)
        return (self.params.v_bias - self.params.full_scale) + self.params.full_scale * unshielded

    def readings(self, position_in_world: np.ndarray, normal_in_world: np.ndarray, obstacles: ObstacleArrays,
                 rng: np.random.Generator | None, noise_rms: float | None = None) -> np.ndarray:
        """Readings with Gaussian noise ``N(0, noise_rms²)`` [V], shape ``(m,)``.

        Args:
            rng: the noise source (same seed → identical readings); ``None`` → no noise.
            noise_rms: [V]; ``None`` → ``params.noise_rms``.
        """
        return self._add_noise(self.noiseless_readings(position_in_world, normal_in_world, obstacles), rng,
                               noise_rms)

    def measure(self, position_in_world: np.ndarray, normal_in_world: np.ndarray, obstacles: ObstacleArrays,
                rng: np.random.Generator | None, noise_rms: float | None = None,
                stacked: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The simulation's sensing step: :meth:`readings` ``(m,)`` [V] and the true signed distance of each
        sensor centre to the nearest obstacle ``(m,)`` [m] (``inf`` without obstacles), **bit for bit** the
        readable form (:meth:`noiseless_readings`, then the noise, and the minimum over obstacles of
        :func:`~whap_console.core.obstacles.distance_details`).

        Beyond the paper (a speed path, ~5× cheaper at 49 sensors × 4 obstacles): for this model, the same
        numpy products, one ``np.exp`` and one ``np.tanh`` call over all sensor × obstacle pairs and two
        compiled loops that do the rest of the arithmetic in the reference's order
        (:mod:`whap_console.core.fast_sensor_kernels`, which says why that is exact). It falls back to the
        readable form where the loops do not apply (a sensor centre inside an obstacle, an exponent ``p``
        other than 2, 4, 6 or 8, another model, numba missing, or a machine whose numpy/BLAS rounding fails the
        self-check of :meth:`warm_up`); the noise is the same draw from ``rng``.

        ``stacked``: optionally ``(2, m, 3)``, the positions and normals as one array whose ``[0]`` and ``[1]``
        *are* ``position_in_world`` and ``normal_in_world``
        (:meth:`~whap_console.core.sensor_skin.SensorSkin.stacked_world_poses`): both rotations into the obstacle
        frames are then one matmul call (the same two BLAS products).
        """
        pos, nrm = position_in_world, normal_in_world
        if type(pos) is not np.ndarray or pos.dtype != _F64:
            pos = np.asarray(pos, dtype=float)
        if type(nrm) is not np.ndarray or nrm.dtype != _F64:
            nrm = np.asarray(nrm, dtype=float)
        if not _sensor_kernels_warm:
            SensorPhysics.warm_up()
        fast = self._measure_compiled_unchecked(pos, nrm, obstacles, stacked) if _sensor_kernels_exact else None
        if fast is not None:
            v, true_d = fast
            return self._add_noise(v, rng, noise_rms), true_d
        v = self.readings(pos, nrm, obstacles, rng, noise_rms)
        if obstacles.count:
            true_d = distance_details(pos, obstacles).distance.min(axis=0)
        else:
            true_d = np.full(pos.shape[0], np.inf)
        return v, true_d

    @staticmethod
    def warm_up() -> None:
        """Load (or, the first time on a machine, compile) :meth:`measure`'s kernels now, once per process, so
        that a simulation's first step does not pay for it (the :class:`~whap_console.sim.simulation.Simulation`
        calls it when it is built)."""
        global _sensor_kernels_warm, _sensor_kernels_exact
        if not _sensor_kernels_warm:
            _sensor_kernels_warm = True
            fsk = _fast_sensor_kernels()
            if fsk.AVAILABLE:
                fsk.warm_up()
                _sensor_kernels_exact = _kernels_reproduce_the_reference()

    @staticmethod
    def compiled_sensing_is_exact() -> bool:
        """Whether :meth:`measure` runs its compiled path in this process: numba is there and the self-check at
        :meth:`warm_up` found it bit for bit the numpy model on this machine's numpy and BLAS."""
        SensorPhysics.warm_up()
        return _sensor_kernels_exact

    def _measure_compiled(self, pos: np.ndarray, nrm: np.ndarray, obstacles: ObstacleArrays, stacked=None):
        """Noiseless readings and true distances by :mod:`~whap_console.core.fast_sensor_kernels`, or None where
        it does not apply (then the reference runs)."""
        if not _sensor_kernels_warm:
            SensorPhysics.warm_up()
        if not _sensor_kernels_exact:
            return None
        return self._measure_compiled_unchecked(pos, nrm, obstacles, stacked)

    def _measure_compiled_unchecked(self, pos: np.ndarray, nrm: np.ndarray, obstacles: ObstacleArrays, stacked):
        if not self._compiled_model:
            return None
        # the per-scene part (obstacle poses' products, the kernels' table) is kept on the obstacle arrays while
        # their pose arrays are the same objects holding the same bytes (they may be moved in place)
        derived = obstacles.__dict__.get("_derived")
        plan = derived.get("_fast_sensor_plan") if derived is not None else None
        rot = obstacles.rotation_obstacle_to_world
        opos = obstacles.position_in_world
        if plan is None or plan[0] is not rot or plan[1] is not opos or plan[2] != rot.tobytes() \
                or plan[3] != opos.tobytes():
            plan = self._compiled_plan(obstacles)
            if plan is None:
                return None
        if pos.ndim != 2 or pos.shape[1] != 3 or nrm.shape != pos.shape:
            return None
        k, rot_flat_t, obstacle_rot, table, n_tanh = plan[4:]
        m = pos.shape[0]
        # numpy's products, the same expressions on the same arrays as in distance_details and shielding
        if stacked is not None:  # (2, m, 3): the products with pos.T and nrm.T in one call
            rotated = np.matmul(rot_flat_t, stacked.transpose(0, 2, 1))
        else:
            rotated = np.empty((2, 3 * k, m))
            rotated[0] = rot_flat_t @ pos.T
            rotated[1] = rot_flat_t @ nrm.T
        key = (_get_ident(), k, n_tanh, m)
        ws = self._workspaces.get(key)
        if ws is None:
            ws = self._workspaces[key] = _fast_sensor_kernels().Workspace(k, n_tanh, m)
        fsk = _sensor_kernels
        consts = self._kernel_consts
        if not fsk.stage_arguments(rotated, obstacle_rot, table, consts, ws.work):
            return None  # a sensor centre inside or on an obstacle: the reference's nearest-face branch
        np.exp(ws.exp, out=ws.exp)
        np.tanh(ws.tanh, out=ws.tanh)
        out = np.empty((2, m))
        fsk.stage_readings(table, consts, ws.work, out)
        return out[0], out[1]

    def _compiled_plan(self, obstacles: ObstacleArrays):
        """What :meth:`_measure_compiled_unchecked` keeps per scene: ``(rotation array, position array, their
        bytes, K, R_kᵀ stacked (3K, 3), R_kᵀ p_k (K, 3), the kernels' obstacle table, its tanh slots)``, stored
        with the obstacle arrays' derived data; None where the compiled path does not apply (no obstacle,
        another model or exponent, numba missing, inconsistent arrays)."""
        k = obstacles.count
        fsk = _fast_sensor_kernels()
        rot = obstacles.rotation_obstacle_to_world
        opos = obstacles.position_in_world
        if not (k and fsk.AVAILABLE and self._compiled_model) or opos.shape[0] != k:
            return None
        rot_t = rot.transpose(0, 2, 1)
        rot_flat_t = rot_t.reshape(3 * k, 3)
        obstacle_rot = (rot_t @ opos[:, :, None]).reshape(k, 3)
        table, n_tanh = obstacles.derived("fast_sensor_table", _fast_sensor_table)
        plan = (rot, opos, rot.tobytes(), opos.tobytes(), k, rot_flat_t, obstacle_rot, table, n_tanh)
        obstacles.__dict__.setdefault("_derived", {})["_fast_sensor_plan"] = plan
        return plan

    def readings_and_distance(self, position_in_world: np.ndarray, normal_in_world: np.ndarray,
                              obstacles: ObstacleArrays, rng: np.random.Generator | None,
                              noise_rms: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`readings` ``(m,)`` [V] and the true signed distance of each sensor centre to the nearest
        obstacle ``(m,)`` [m] (``inf`` without obstacles) — the simulation's sensing step, in one pass.

        Beyond the readable form above (a speed path): for this model with numba installed, the distance
        pass and the shielding run fused in one compiled loop
        (:func:`whap_console.core.fast_kernels.whap_readings`), equal to :meth:`readings` to round-off (its
        sums and ``exp``/``tanh`` are libm's and left to right where numpy's are BLAS products and SIMD
        functions); the noise is the same draw from ``rng``. Otherwise (another model, no numba) it is
        :meth:`readings` and the minimum of the memoised distance pass.
        """
        kernels = _fast_kernels()
        if type(self) is SensorPhysics and kernels.AVAILABLE and obstacles.count \
                and obstacles.kind_code.shape[0] == obstacles.position_in_world.shape[0]:
            pos = np.ascontiguousarray(position_in_world, dtype=float)
            nrm = np.ascontiguousarray(normal_in_world, dtype=float)
            m = pos.shape[0]
            extent, round_radius, round_select = obstacles.derived("whap_coverage_flat", _coverage_flat)
            v = np.empty(m)
            true_d = np.empty(m)
            kernels.whap_readings(pos, nrm, obstacles.rotation_obstacle_to_world, obstacles.position_in_world,
                                  obstacles.derived("kind_code_i64", _kind_i64), obstacles.half_sizes, extent,
                                  round_radius, round_select, self._kernel_consts, v, true_d)
            return self._add_noise(v, rng, noise_rms), true_d
        v = self.readings(position_in_world, normal_in_world, obstacles, rng, noise_rms)
        if obstacles.count:
            true_d = distance_details(position_in_world, obstacles).distance.min(axis=0)
        else:
            true_d = np.full(np.asarray(position_in_world).shape[0], np.inf)
        return v, true_d

    def sense(self, skin, kin, obstacles: ObstacleArrays, rng: np.random.Generator | None,
              noise_rms: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`readings_and_distance` for the sensors of ``skin`` at the kinematic state ``kin``: readings
        ``(m,)`` [V] and true distances ``(m,)`` [m]. On the compiled path the sensor poses are computed inside
        the kernel from the links' placements (:func:`whap_console.core.fast_kernels.whap_readings_on_links`,
        :meth:`SensorSkin.world_poses <whap_console.core.sensor_skin.SensorSkin.world_poses>` to round-off)."""
        kernels = _fast_kernels()
        if type(self) is SensorPhysics and kernels.AVAILABLE and obstacles.count \
                and obstacles.kind_code.shape[0] == obstacles.position_in_world.shape[0]:
            links = skin.links
            rts = [kin.rotation_translation(link) for link in links]
            link_rotation = np.array([rt[0] for rt in rts])
            link_translation = np.array([rt[1] for rt in rts])
            m = skin.count
            extent, round_radius, round_select = obstacles.derived("whap_coverage_flat", _coverage_flat)
            v = np.empty(m)
            true_d = np.empty(m)
            kernels.whap_readings_on_links(
                skin.link_index, skin.position_in_link, skin.normal_in_link, link_rotation, link_translation,
                obstacles.rotation_obstacle_to_world, obstacles.position_in_world,
                obstacles.derived("kind_code_i64", _kind_i64), obstacles.half_sizes, extent, round_radius,
                round_select, self._kernel_consts, v, true_d)
            return self._add_noise(v, rng, noise_rms), true_d
        pos, nrm = skin.world_poses(kin)
        return self.readings_and_distance(pos, nrm, obstacles, rng, noise_rms)

    def _add_noise(self, v: np.ndarray, rng, noise_rms) -> np.ndarray:
        if rng is None:
            return v
        sigma = self.params.noise_rms if noise_rms is None else float(noise_rms)
        if not math.isfinite(sigma) or sigma < 0.0:
            raise ConfigError(None, "noise_rms", f"must be a finite number >= 0, got {noise_rms!r}")
        if sigma == 0.0:
            return v
        noisy = rng.normal(0.0, sigma, size=v.shape)
        noisy += v  # v + noise (the same sum, into the draw's array)
        return noisy

    # --- the bench setups of Fig. 3 ---------------------------------------------------------------
    def on_axis_reading(self, target: str, distance: float | np.ndarray, offset: float = 0.0) -> np.ndarray:
        """Noiseless reading [V] of one sensor facing a bench target (Fig. 3 / §3).

        Args:
            target: ``"pipe60"`` — the 60 mm diameter steel pipe (1 m long), axis parallel to the sensor
                plane, displaced by ``offset`` perpendicular to its axis; or ``"plate"`` — a 1 m × 1 m flat
                plate facing the sensor, displaced by ``offset`` in its plane.
            distance: gap [m] along the sensor normal from the sensor face to the obstacle's nearest surface
                (pipe: axis height − radius); scalar or any shape.
            offset: lateral offset [m] of the pipe axis / plate centre from the sensor axis.

        Returns:
            readings [V], same shape as ``distance``.
        """
        if target not in TARGETS:
            raise ConfigError(None, "target", f"unknown bench target {target!r}", " | ".join(TARGETS))
        dist = np.asarray(distance, dtype=float)
        if not np.all(np.isfinite(dist)) or not math.isfinite(float(offset)):
            raise ConfigError(None, "distance", "must be finite numbers")
        flat = dist.reshape(-1)
        if target == "pipe60":
            # axis along world y at height R: its surface nearest the sensors is the line x = 0, z = 0
            obstacle = Obstacle.cylinder("pipe60", [0.0, 0.0, PIPE60_RADIUS], [0.0, 1.0, 0.0], PIPE60_RADIUS,
                                         PIPE60_LENGTH)
        else:
            obstacle = Obstacle.plate("plate", [0.0, 0.0, 0.5 * PLATE_THICKNESS], [0.0, 0.0, 1.0], PLATE_SIZE,
                                      PLATE_SIZE, PLATE_THICKNESS)
        positions = np.zeros((flat.shape[0], 3))
        positions[:, 0] = -float(offset)
        positions[:, 2] = -flat
        normals = np.zeros_like(positions)
        normals[:, 2] = 1.0
        out = self.noiseless_readings(positions, normals, ObstacleArrays.pack([obstacle]))
        return out.reshape(dist.shape)


# --- calibration (Eq. 9) --------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Calibration:
    """Per-sensor breakpoints of the linear sensor model, Eq. 9.

    ``c_i = (c_max,i − c_min,i)/(d_max − d_min) · (d_i − d_min) + c_min,i``

    Attributes:
        c_min: ``(m,)`` reading at ``d_min`` [V].
        c_max: ``(m,)`` reading at ``d_max`` [V]; ``c_max > c_min`` (readings drop as obstacles approach).
        d_min: distance where motion toward an obstacle must stop [m] (paper: 30 mm).
        d_max: distance where the slowdown begins [m] (paper: 100 mm).
        d_far: ceiling of :meth:`distance_estimate` [m].
    """

    c_min: np.ndarray
    c_max: np.ndarray
    d_min: float
    d_max: float
    d_far: float = 1.0

    def __post_init__(self) -> None:
        c_min = np.array(self.c_min, dtype=float).reshape(-1)
        c_max = np.array(self.c_max, dtype=float).reshape(-1)
        if c_min.shape != c_max.shape:
            raise ConfigError(None, "calibration.c_min", f"shape {c_min.shape} differs from c_max {c_max.shape}")
        if not (np.all(np.isfinite(c_min)) and np.all(np.isfinite(c_max))):
            raise ConfigError(None, "calibration.c_max", "must be finite")
        if np.any(c_max <= c_min):
            bad = int(np.flatnonzero(c_max <= c_min)[0])
            raise ConfigError(None, f"calibration.c_max[{bad}]",
                              f"{c_max[bad]} V is not above c_min {c_min[bad]} V", "c_max > c_min")
        d_min, d_max, d_far = float(self.d_min), float(self.d_max), float(self.d_far)
        if not (math.isfinite(d_min) and d_min >= 0.0):
            raise ConfigError(None, "calibration.d_min", f"must be >= 0, got {self.d_min}")
        if not (math.isfinite(d_max) and d_max > d_min):
            raise ConfigError(None, "calibration.d_max", f"must be > d_min ({d_min}), got {self.d_max}")
        if not (math.isfinite(d_far) and d_far >= d_max):
            raise ConfigError(None, "calibration.d_far", f"must be >= d_max ({d_max}), got {self.d_far}")
        c_min.setflags(write=False)
        c_max.setflags(write=False)
        object.__setattr__(self, "c_min", c_min)
        object.__setattr__(self, "c_max", c_max)
        object.__setattr__(self, "d_min", d_min)
        object.__setattr__(self, "d_max", d_max)
        object.__setattr__(self, "d_far", d_far)
        slope = (d_max - d_min) / (c_max - c_min)  # Eq. 9 inverted: [m/V] per sensor, computed once
        slope.setflags(write=False)
        object.__setattr__(self, "_slope", slope)

    @property
    def count(self) -> int:
        return int(self.c_min.shape[0])

    def distance_estimate(self, readings: np.ndarray) -> np.ndarray:
        """Distance [m] from readings [V] by inverting Eq. 9, shape ``(m,)``.

        ``d_i = d_min + (c_i − c_min,i) (d_max − d_min) / (c_max,i − c_min,i)``, clipped to ``[0, d_far]``;
        readings above ``c_max`` map beyond ``d_max`` along the same line.
        """
        c = np.asarray(readings, dtype=float)
        d = self.d_min + (c - self.c_min) * self._slope
        return np.minimum(np.maximum(d, 0.0), self.d_far)  # np.clip's values, fewer Python layers


def calibrate(physics: SensorPhysics, m: int, d_min: float = D_MIN, d_max: float = D_MAX,
              d_far: float = 1.0, stop_offset: np.ndarray | None = None) -> Calibration:
    """Calibrate ``m`` sensors as in §5 (Eq. 9): ``c_max`` = reading with the 60 mm pipe on the sensor axis at
    ``d_max``, ``c_min`` the same at ``d_min``. Distances [m].

    ``stop_offset``: optional ``(m,)`` [m] ``s_i ≥ 0`` that moves sensor ``i``'s breakpoints out along its axis
    (``c_min,i`` at ``d_min + s_i``, ``c_max,i`` at ``d_max + s_i``): the estimate of Eq. 9 then reaches
    ``d_min`` — and the filter of Eq. 13 zero — with the pipe still ``d_min + s_i`` away on the axis. The
    coverage-aware calibration (:func:`whap_console.core.skin_faces.coverage_stop_offsets`) sets ``s_i`` so the stop
    holds over the sensor's whole cell of the face, not only on its axis. ``None``: the paper's calibration.
    """
    if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 0:
        raise ConfigError(None, "calibration.m", f"must be an integer >= 0, got {m!r}")
    if not (math.isfinite(d_min) and d_min >= 0.0):
        raise ConfigError(None, "calibration.d_min", f"must be >= 0, got {d_min}")
    if not (math.isfinite(d_max) and d_max > d_min):
        raise ConfigError(None, "calibration.d_max", f"must be > d_min ({d_min}), got {d_max}")
    if stop_offset is None:
        c_min, c_max = physics.on_axis_reading("pipe60", np.array([d_min, d_max]))
        return Calibration(np.full(int(m), c_min), np.full(int(m), c_max), d_min, d_max, d_far)
    offset = np.asarray(stop_offset, dtype=float).reshape(-1)
    if offset.shape[0] != int(m) or not np.all(np.isfinite(offset)) or np.any(offset < 0.0):
        raise ConfigError(None, "calibration.stop_offset", f"got shape {offset.shape}",
                          f"{int(m)} finite distances >= 0 [m]")
    c_min = physics.on_axis_reading("pipe60", d_min + offset)
    c_max = physics.on_axis_reading("pipe60", d_max + offset)
    return Calibration(c_min, c_max, d_min, d_max, d_far)


def median_cost_us(physics: SensorPhysics, positions: np.ndarray, normals: np.ndarray,
                   obstacles: ObstacleArrays, repeats: int = 2000, with_noise: bool = True) -> float:
    """Median wall time [µs] of one :meth:`SensorPhysics.readings` call (noise from a fixed-seed rng)."""
    rng = np.random.default_rng(0) if with_noise else None
    for _ in range(min(50, repeats)):
        physics.readings(positions, normals, obstacles, rng)
    times = np.empty(max(1, int(repeats)))
    for i in range(times.shape[0]):
        t0 = time.perf_counter()
        physics.readings(positions, normals, obstacles, rng)
        times[i] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)
