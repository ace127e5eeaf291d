"""The exact signed distance / closest point of every obstacle kind, against known values and brute force."""

from __future__ import annotations

import numpy as np
import pytest
import support
from hypothesis import given, settings
from hypothesis import strategies as st
from support import examples

from whap_console.core.errors import ConfigError
from whap_console.core.obstacles import (
    Obstacle,
    ObstacleArrays,
    distance_details,
    rotation_with_z_along,
    signed_distance_and_closest_point,
)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


# --- brute force: a dense sample of each surface, in the obstacle's local frame ------------------------


def surface_samples(o: Obstacle, n: int = 90) -> np.ndarray:
    """``(N, 3)`` points on the obstacle's surface in world coordinates."""
    if o.kind == "sphere":
        k = 6 * n * n
        i = np.arange(k) + 0.5
        phi = np.arccos(1 - 2 * i / k)
        th = np.pi * (1 + 5 ** 0.5) * i
        loc = o.radius * np.column_stack([np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)])
    elif o.kind == "cylinder":
        r, hl = o.radius, 0.5 * o.length
        th, z = np.meshgrid(np.linspace(0, 2 * np.pi, 4 * n, endpoint=False), np.linspace(-hl, hl, 2 * n))
        side = np.column_stack([r * np.cos(th).ravel(), r * np.sin(th).ravel(), z.ravel()])
        g = np.linspace(-r, r, 2 * n)
        x, y = np.meshgrid(g, g)
        keep = x ** 2 + y ** 2 <= r ** 2
        rim = np.column_stack([r * np.cos(th[0]), r * np.sin(th[0])])
        disc = np.vstack([np.column_stack([x[keep], y[keep]]), rim])
        caps = np.vstack([np.column_stack([disc, np.full(len(disc), hl)]),
                          np.column_stack([disc, np.full(len(disc), -hl)])])
        loc = np.vstack([side, caps])
    else:
        h = 0.5 * o.extents
        faces = []
        for ax in range(3):
            a, b = [i for i in range(3) if i != ax]
            u, v = np.meshgrid(np.linspace(-h[a], h[a], 2 * n), np.linspace(-h[b], h[b], 2 * n))
            for sgn in (-1.0, 1.0):
                f = np.zeros((u.size, 3))
                f[:, a], f[:, b], f[:, ax] = u.ravel(), v.ravel(), sgn * h[ax]
                faces.append(f)
        loc = np.vstack(faces)
    return loc @ o.rotation_obstacle_to_world.T + o.position_in_world


def inside(o: Obstacle, p: np.ndarray) -> np.ndarray:
    loc = (p - o.position_in_world) @ o.rotation_obstacle_to_world
    if o.kind == "sphere":
        return np.linalg.norm(loc, axis=1) < o.radius
    if o.kind == "cylinder":
        return (np.hypot(loc[:, 0], loc[:, 1]) < o.radius) & (np.abs(loc[:, 2]) < 0.5 * o.length)
    return np.all(np.abs(loc) < 0.5 * o.extents, axis=1)


BRUTE_N = 50


def brute_signed_distance(o: Obstacle, p: np.ndarray) -> np.ndarray:
    s = surface_samples(o, BRUTE_N)
    s_sq = (s * s).sum(1)
    d = np.sqrt(np.maximum((p * p).sum(1)[:, None] - 2.0 * p @ s.T + s_sq[None, :], 0.0)).min(axis=1)
    return np.where(inside(o, p), -d, d)


def sample_spacing(o: Obstacle, n: int = BRUTE_N) -> float:
    """An upper bound of the brute-force error (half the sample spacing, diagonal)."""
    if o.kind == "sphere":
        return 2.0 * o.radius * np.sqrt(4 * np.pi / (6 * n * n))
    if o.kind == "cylinder":
        return 2.0 * max(2 * np.pi * o.radius / (4 * n), o.length / (2 * n), 2 * o.radius / (2 * n))
    return 2.0 * float(np.max(o.extents)) / (2 * n - 1)


def make(kind: str, rng: np.random.Generator) -> Obstacle:
    pos = rng.normal(size=3) * 0.1
    rot = random_rotation(rng)
    if kind == "sphere":
        return Obstacle("sphere", "s", pos, rot, radius=rng.uniform(0.03, 0.2))
    if kind == "cylinder":
        return Obstacle("cylinder", "c", pos, rot, radius=rng.uniform(0.02, 0.15), length=rng.uniform(0.05, 0.5))
    if kind == "box":
        return Obstacle("box", "b", pos, rot, extents=rng.uniform(0.03, 0.4, 3))
    return Obstacle("plate", "p", pos, rot, extents=np.r_[rng.uniform(0.1, 0.5, 2), 0.005])


# --- known values -------------------------------------------------------------------------------------


def test_sphere_known_values():
    o = Obstacle.sphere("s", [1.0, 2.0, 3.0], 0.5)
    p = np.array([[1.0, 2.0, 3.0], [1.0, 2.0, 4.0], [2.5, 2.0, 3.0], [1.0, 1.8, 3.0]])
    d, c = signed_distance_and_closest_point(p, ObstacleArrays.pack([o]))
    np.testing.assert_allclose(d[:, 0], [-0.5, 0.5, 1.0, -0.3], atol=1e-12)
    np.testing.assert_allclose(c[1, 0], [1.0, 2.0, 3.5], atol=1e-12)
    np.testing.assert_allclose(c[2, 0], [1.5, 2.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(c[3, 0], [1.0, 1.5, 3.0], atol=1e-12)
    assert np.isclose(np.linalg.norm(c[0, 0] - o.position_in_world), 0.5)  # centre: any surface point


def test_box_known_values():
    o = Obstacle.box("b", [0, 0, 0], [2.0, 4.0, 6.0])  # half extents 1, 2, 3
    p = np.array([[3.0, 0, 0], [2.0, 3.0, 0], [2.0, 3.0, 5.0], [0.5, 0, 0], [0, 0, 0], [0.9, 1.9, 2.95]])
    d, c = signed_distance_and_closest_point(p, ObstacleArrays.pack([o]))
    np.testing.assert_allclose(d[:, 0], [2.0, np.sqrt(2.0), np.sqrt(1 + 1 + 4.0), -0.5, -1.0, -0.05],
                               atol=1e-12)
    np.testing.assert_allclose(c[:, 0], [[1, 0, 0], [1, 2, 0], [1, 2, 3], [1, 0, 0], [1, 0, 0], [0.9, 1.9, 3]],
                               atol=1e-12)


def test_cylinder_known_values():
    o = Obstacle.cylinder("c", [0, 0, 0], [0, 0, 1], radius=1.0, length=4.0)  # half length 2
    p = np.array([[3.0, 0, 0], [0, 0, 5.0], [2.0, 0, 3.0], [0.5, 0, 0], [0, 0, 0], [0, 0.2, 1.9], [0, 0, 1.5]])
    d, c = signed_distance_and_closest_point(p, ObstacleArrays.pack([o]))
    np.testing.assert_allclose(d[:, 0], [2.0, 3.0, np.sqrt(2.0), -0.5, -1.0, -0.1, -0.5], atol=1e-12)
    np.testing.assert_allclose(c[0, 0], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(c[1, 0], [0, 0, 2], atol=1e-12)
    np.testing.assert_allclose(c[2, 0], [1, 0, 2], atol=1e-12)
    np.testing.assert_allclose(c[3, 0], [1, 0, 0], atol=1e-12)
    assert np.isclose(np.hypot(*c[4, 0, :2]), 1.0) and np.isclose(c[4, 0, 2], 0.0)  # on the axis
    np.testing.assert_allclose(c[5, 0], [0, 0.2, 2.0], atol=1e-12)
    np.testing.assert_allclose(c[6, 0], [0, 0, 2.0], atol=1e-12)


def test_rotated_cylinder_matches_the_axis_aligned_one():
    rng = np.random.default_rng(3)
    for _ in range(20):
        axis = rng.normal(size=3)
        pos = rng.normal(size=3)
        rot = rotation_with_z_along(axis)
        o = Obstacle.cylinder("c", pos, axis, radius=0.07, length=0.6)
        ref = Obstacle.cylinder("c", [0, 0, 0], [0, 0, 1], radius=0.07, length=0.6)
        p_local = rng.normal(size=(200, 3)) * 0.3
        p_world = p_local @ rot.T + pos
        d, c = signed_distance_and_closest_point(p_world, ObstacleArrays.pack([o]))
        d0, c0 = signed_distance_and_closest_point(p_local, ObstacleArrays.pack([ref]))
        np.testing.assert_allclose(d, d0, atol=1e-12)
        np.testing.assert_allclose(c[:, 0], c0[:, 0] @ rot.T + pos, atol=1e-12)
        # the axis really is along `axis`
        np.testing.assert_allclose(rot[:, 2], axis / np.linalg.norm(axis), atol=1e-12)


def test_plate_is_a_thin_box_facing_its_normal():
    o = Obstacle.plate("p", [0, 0, 1.0], [0, 0, -1], width=2.0, height=2.0, thickness=0.01)
    d, c = signed_distance_and_closest_point(np.array([[0.3, 0.2, 0.0], [0.3, 0.2, 2.0]]),
                                             ObstacleArrays.pack([o]))
    np.testing.assert_allclose(d[:, 0], [0.995, 0.995], atol=1e-12)
    np.testing.assert_allclose(c[0, 0], [0.3, 0.2, 0.995], atol=1e-12)
    np.testing.assert_allclose(c[1, 0], [0.3, 0.2, 1.005], atol=1e-12)


# --- brute force, every kind, random poses, inside and outside -------------------------------------------


@pytest.mark.parametrize("kind", ["sphere", "cylinder", "box", "plate"])
def test_against_brute_force(kind):
    rng = np.random.default_rng({"sphere": 1, "cylinder": 2, "box": 3, "plate": 4}[kind])
    for _ in range(1 if support.FAST_LANE else 3):  # the fast lane checks one random obstacle per kind
        o = make(kind, rng)
        scale = 0.5 * float(np.max(o.half_sizes())) + 0.05
        p = o.position_in_world + rng.normal(size=(120, 3)) * scale
        d, c = signed_distance_and_closest_point(p, ObstacleArrays.pack([o]))
        d, c = d[:, 0], c[:, 0]
        ref = brute_signed_distance(o, p)
        tol = sample_spacing(o)
        assert np.any(ref < 0) or kind == "plate"
        # the sign agrees (away from the surface) and the magnitude is within the sampling resolution
        far = np.abs(ref) > tol
        assert np.all(np.sign(d[far]) == np.sign(ref[far]))
        np.testing.assert_allclose(d, ref, atol=tol)
        # exact value never exceeds the brute force minimum in magnitude (samples lie on the surface)
        assert np.all(np.abs(d) <= np.abs(ref) + 1e-9)
        # |p - closest| == |d| and the closest point lies on the surface
        np.testing.assert_allclose(np.linalg.norm(p - c, axis=1), np.abs(d), atol=1e-12)
        d_c, _ = signed_distance_and_closest_point(c, ObstacleArrays.pack([o]))
        np.testing.assert_allclose(d_c[:, 0], 0.0, atol=1e-12)


def test_mixed_kinds_match_single_kind_evaluation():
    rng = np.random.default_rng(11)
    obs = [make(k, rng) for k in ("plate", "sphere", "box", "cylinder", "sphere", "box")]
    p = rng.normal(size=(60, 3)) * 0.3
    d, c = signed_distance_and_closest_point(p, ObstacleArrays.pack(obs))
    assert d.shape == (60, 6) and c.shape == (60, 6, 3)
    for k, o in enumerate(obs):
        dk, ck = signed_distance_and_closest_point(p, ObstacleArrays.pack([o]))
        np.testing.assert_allclose(d[:, k], dk[:, 0], atol=1e-12)
        np.testing.assert_allclose(c[:, k], ck[:, 0], atol=1e-12)


@settings(max_examples=examples(60), deadline=None)
@given(kind=st.sampled_from(["sphere", "cylinder", "box", "plate"]), seed=st.integers(0, 2 ** 31 - 1))
def test_property_closest_point_is_on_surface_and_nearest(kind, seed):
    rng = np.random.default_rng(seed)
    o = make(kind, rng)
    arr = ObstacleArrays.pack([o])
    p = o.position_in_world + rng.normal(size=(40, 3)) * 0.3
    d, c = signed_distance_and_closest_point(p, arr)
    assert np.all(np.isfinite(d)) and np.all(np.isfinite(c))
    np.testing.assert_allclose(np.linalg.norm(p - c[:, 0], axis=1), np.abs(d[:, 0]), atol=1e-10)
    assert np.all(np.abs(signed_distance_and_closest_point(c[:, 0], arr)[0]) < 1e-10)
    # no surface sample is nearer than the exact distance
    s = surface_samples(o, n=25)
    nearest = np.sqrt(((p[:, None, :] - s[None]) ** 2).sum(-1)).min(axis=1)
    assert np.all(np.abs(d[:, 0]) <= nearest + 1e-10)
    # inside <=> negative
    assert np.all((d[:, 0] < -1e-9) <= inside(o, p))


# --- details, packing, validation ----------------------------------------------------------------------


def test_empty_obstacle_list():
    d, c = signed_distance_and_closest_point(np.zeros((5, 3)), ObstacleArrays.pack([]))
    assert d.shape == (5, 0) and c.shape == (5, 0, 3)
    det = distance_details(np.zeros((5, 3)), ObstacleArrays.pack([]))
    assert det.distance.shape == (0, 5) and det.closest_in_obstacle.shape == (0, 3, 5)


def test_distance_details_face_group():
    box = Obstacle.box("b", [0, 0, 0], [2.0, 2.0, 2.0])
    cyl = Obstacle.cylinder("c", [0, 0, 0], [0, 0, 1], radius=1.0, length=2.0)
    p = np.array([[3.0, 0.1, 0.2], [0.1, 0.2, 3.0], [0.1, 3.0, 0.2]])
    det = distance_details(p, ObstacleArrays.pack([box, cyl]))
    assert det.face_group[0].tolist() == [0, 2, 1]  # box: the face-normal axis
    assert det.face_group[1].tolist() == [0, 1, 0]  # cylinder: side, cap, side
    np.testing.assert_allclose(det.closest_in_world.transpose(2, 0, 1),
                               signed_distance_and_closest_point(p, ObstacleArrays.pack([box, cyl]))[1])


def test_packed_shape_arrays_are_read_only_and_cache_is_invalidated():
    arr = ObstacleArrays.pack([Obstacle.sphere("s", [0, 0, 0], 0.1)])
    with pytest.raises(ValueError):
        arr.half_sizes[0, 0] = 1.0
    p = np.array([[1.0, 0, 0]])
    assert np.isclose(signed_distance_and_closest_point(p, arr)[0][0, 0], 0.9)
    arr.half_sizes = np.array([[0.5, 0.0, 0.0]])
    assert np.isclose(signed_distance_and_closest_point(p, arr)[0][0, 0], 0.5)
    arr.position_in_world[0] = [0.5, 0, 0]  # moving obstacles: positions are writable
    assert np.isclose(signed_distance_and_closest_point(p, arr)[0][0, 0], 0.0)


@pytest.mark.parametrize("kwargs, field", [
    ({"kind": "cone"}, "type"),
    ({"kind": "sphere", "radius": -1.0}, "radius"),
    ({"kind": "cylinder", "length": 0.0}, "length"),
    ({"kind": "box", "extents": [1.0, 0.0, 1.0]}, "extents"),
    ({"kind": "sphere", "position_in_world": [0.0, np.nan, 0.0]}, "position"),
])
def test_bad_obstacles_raise_config_error(kwargs, field):
    with pytest.raises(ConfigError) as e:
        Obstacle(name="x", **kwargs)
    assert field in str(e.value)


def test_points_exactly_on_the_surface():
    obs = [Obstacle.sphere("s", [0, 0, 0], 0.5), Obstacle.box("b", [0, 0, 0], [1.0, 2.0, 3.0]),
           Obstacle.cylinder("c", [0, 0, 0], [0, 0, 1], 0.5, 2.0)]
    p = np.array([[0, 0, 0.5], [0.5, 0.3, 1.5], [0.5, 0.0, 0.2]])
    for o, pt in zip(obs, p, strict=False):
        arr = ObstacleArrays.pack([o])
        d, c = signed_distance_and_closest_point(pt[None], arr)
        assert abs(d[0, 0]) < 1e-15
        np.testing.assert_allclose(c[0, 0], pt, atol=1e-15)
        det = distance_details(pt[None], arr)
        assert det.any_inside and det.inside[0, 0]


def test_inside_flags_match_the_sign():
    rng = np.random.default_rng(5)
    obs = [make(k, rng) for k in ("sphere", "cylinder", "box", "plate")]
    p = rng.normal(size=(300, 3)) * 0.15
    det = distance_details(p, ObstacleArrays.pack(obs))
    assert det.any_inside == bool(det.inside.any())
    np.testing.assert_array_equal(det.inside, det.distance <= 0)
    np.testing.assert_allclose(det.distance_sq, det.distance ** 2, rtol=1e-12, atol=1e-30)
    np.testing.assert_allclose(det.offset_in_obstacle, det.closest_in_obstacle - det.point_in_obstacle)
