"""The skin's world poses in one compiled call (``fast_sensor_kernels.skin_world_poses_homogeneous``) are bit for
bit the numpy form they replace (per link ``np.matmul(stack (2, m_l, 3), R.T[None])`` and ``[0] += t``, the BLAS
products), on random configurations of the shipped skins and of a dense one; where the self-check fails the numpy
form runs."""

from __future__ import annotations

import numpy as np
import pytest

from whap_console.core import fast_sensor_kernels as fsk
from whap_console.core.paths import PUMA560_SKIN, PUMA560_SKIN_GRID
from whap_console.core.robot_model import RobotModel
from whap_console.core.sensor_skin import SensorSkin, load_skin

pytestmark = pytest.mark.skipif(not fsk.AVAILABLE, reason="numba is not installed")


@pytest.fixture(scope="module")
def robot():
    return RobotModel.puma560()


def _dense(base: SensorSkin, factor: int, seed: int = 3) -> SensorSkin:
    """``factor`` copies of every sensor, shifted along the face, grouped by link (one slice per link)."""
    rng = np.random.default_rng(seed)
    names, links, pos, nrm = [], [], [], []
    for link in base.links:
        for c in range(factor):
            for i in np.flatnonzero(np.array(base.link_names) == link):
                names.append(f"{base.names[i]}_{c}")
                links.append(link)
                pos.append(base.position_in_link[i] + rng.uniform(-0.01, 0.01, 3) * (c > 0))
                nrm.append(base.normal_in_link[i])
    return SensorSkin(names, links, np.array(pos), np.array(nrm))


def _numpy_form(skin: SensorSkin, kin) -> np.ndarray:
    """The world poses as computed before the kernel: both products of a link in one numpy matmul call."""
    both = np.empty((2, skin.count, 3))
    for link, idx, in_link in skin._stacked_in_link():
        rot, trans = kin.rotation_translation(link)
        out = both[:, idx, :]
        np.matmul(in_link, rot.T[None], out=out)
        out[0] += trans
    return both


def _skins():
    base = load_skin(PUMA560_SKIN)
    return [base, load_skin(PUMA560_SKIN_GRID), _dense(base, 7)]


def test_compiled_world_poses_are_bit_for_bit_the_numpy_form(robot):
    rng = np.random.default_rng(16)
    for skin in _skins():
        assert skin._stacks()[3] is not None, "the compiled path should run for a skin grouped by link"
        for _ in range(300):
            q = rng.uniform(robot.q_lower, robot.q_upper)
            if rng.random() < 0.2:
                q = q * rng.choice([1e-9, 1e3])  # tiny angles, and wrapped large ones
            kin = robot.kinematics(q)
            pos, nrm = skin.world_poses(kin)
            want = _numpy_form(skin, robot.kinematics(q))
            assert np.array_equal(pos, want[0]) and np.array_equal(nrm, want[1])
            stacked = skin.stacked_world_poses(kin)  # the sensing's one-array view is still the same memory
            assert stacked is not None and np.shares_memory(stacked, pos) and np.shares_memory(stacked, nrm)
            assert skin.world_poses(kin)[0] is pos  # memoised on the state


def test_the_self_check_holds_here_for_the_shipped_skins_link_sizes():
    """The compiled path runs for what the console, the bench and the campaigns use. Bit-for-bit agreement with
    numpy's product is a property of the machine's BLAS (e.g. on an AVX-512 machine with OpenBLAS 0.3.31 a link of
    one sensor differs in the last bit): sizes where it fails take the numpy form (the next test), so only the
    shipped skins' per-link sizes are asserted here and the other sizes are printed."""
    sizes = sorted({ix.stop - ix.start for skin in _skins() for ix in skin.indices_by_link.values()})
    assert fsk.world_poses_match_numpy(sizes), sizes
    other = [s for s in range(1, 80) if not fsk.world_poses_match_numpy([s])]
    print(f"link sizes 1-79 where this machine's numpy product differs from the kernel (numpy form runs): {other}")
    assert len(other) < 79  # the check is not vacuous: the kernel agrees with numpy somewhere beyond the skins


def test_where_the_self_check_fails_the_numpy_form_runs(robot, monkeypatch):
    base = load_skin(PUMA560_SKIN)
    sizes = {ix.stop - ix.start for ix in base.indices_by_link.values()}
    monkeypatch.setattr(fsk, "_poses_ok", {size: False for size in sizes})
    skin = SensorSkin(base.names, base.link_names, base.position_in_link, base.normal_in_link)
    assert skin._stacks()[3] is None and skin._stacked_in_link() is not None
    calls = []
    monkeypatch.setattr(fsk, "skin_world_poses_homogeneous", lambda *a: calls.append(a))
    kin = robot.kinematics(robot.home)
    pos, nrm = skin.world_poses(kin)
    want = _numpy_form(skin, robot.kinematics(robot.home))
    assert calls == [] and np.array_equal(pos, want[0]) and np.array_equal(nrm, want[1])


def test_reassigned_skin_arrays_rebuild_the_kernel_arguments(robot):
    skin = load_skin(PUMA560_SKIN)
    kin = robot.kinematics(robot.home)
    before = skin.world_poses(kin)[0].copy()
    skin.position_in_link = skin.position_in_link + 0.001
    after = skin.world_poses(robot.kinematics(robot.home))[0]
    assert not np.array_equal(before, after)
    assert np.array_equal(after, _numpy_form(skin, robot.kinematics(robot.home))[0])


def test_the_homogeneous_kernel_is_the_numpy_form_bit_for_bit(robot):
    """The simulation's path reads R and t from pinocchio's (4, 4) placements: the same bits as the numpy form
    (R and t per link, one matmul), link by link, on random configurations of the shipped skins."""
    rng = np.random.default_rng(5)
    for path in (PUMA560_SKIN, PUMA560_SKIN_GRID):
        skin = load_skin(path)
        links, in_link, link_start = skin._stacks()[3]
        frames = tuple(robot.frame_id(link) for link in links)
        for _ in range(100):
            kin = robot.kinematics(rng.uniform(robot.q_lower, robot.q_upper))
            want = _numpy_form(skin, kin)
            b = np.empty((2, skin.count, 3))
            fsk.skin_world_poses_homogeneous(in_link, link_start, kin.placements_homogeneous(frames), b)
            assert np.array_equal(b, want)
            pos, nrm = skin.world_poses(kin)
            assert np.array_equal(pos, want[0]) and np.array_equal(nrm, want[1])
