"""Write the shipped example scenarios (assets/scenarios/*.toml) and check them.

    python scripts/generate_scenarios.py          # (re)write the files, print the start clearances
    python scripts/generate_scenarios.py --check  # only check that the files on disk are up to date

The Fig. 6 pipe and the two forearm pipes are computed from the robot model (``scenes.pipe_facing_sensors``,
exactly as ``scenes.default_obstacles`` / ``reproduce_fig6`` place them); the hazardous-waste cell is laid
out by hand in round numbers. Every scenario is checked with the exact clearance model: nothing may touch
the arm at the start pose.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from whap_console.core.clearance import ClearanceModel  # noqa: E402
from whap_console.core.obstacles import Obstacle  # noqa: E402
from whap_console.core.paths import SCENARIO_DIR  # noqa: E402
from whap_console.core.robot_model import RobotModel  # noqa: E402
from whap_console.core.sensor_skin import load_skin  # noqa: E402
from whap_console.core.strategies.registry import DEFAULT_STRATEGY  # noqa: E402
from whap_console.io.scenario import Scenario, load_scenario, same_scene, scenario_to_toml  # noqa: E402
from whap_console.sim.scenes import fig6_pipe as fig6_pipe_obstacle  # noqa: E402
from whap_console.sim.scenes import fig6_sensors  # noqa: E402
from whap_console.sim.simulation import SimConfig  # noqa: E402

S45 = math.sqrt(0.5)


def fig6_pipe() -> tuple[Scenario, str]:
    robot = RobotModel.puma560()
    pipe = fig6_pipe_obstacle(robot, load_skin(), 0.20)
    sc = Scenario(
        name="fig6_pipe",
        description=("The paper's Fig. 6 set-up: the 60 mm steel pipe standing about 200 mm from the forearm's "
                     "inner face, on the path of the sensor row " + ", ".join(fig6_sensors(load_skin()))
                     + " when the waist (joint 1) turns; PUMA at home, 3 mV rms noise. Turn the waist toward the "
                     "pipe (a constant tool-frame twist, as `whap-console reproduce fig6` does): the WHAP filter "
                     "slows the arm from d_max = 100 mm and stops it at d_min = 30 mm."),
        config=SimConfig(noise_rms=0.003, seed=0, strategy="whap", d_min=0.030, d_max=0.100, twist_frame="tool"),
        obstacles=[pipe], start_pose=robot.home, start_pose_name="home")
    notes = ("Same pipe as `whap-console reproduce fig6` (scenes.fig6_pipe, 200 mm; position and axis computed\n"
             "from the robot model and the default skin by scripts/generate_scenarios.py).")
    return sc, notes


def _pipe_across(kin, skin, sensors, gap, name, radius=0.030, length=0.40):
    """A horizontal pipe across the forearm (world x projected into the face plane), ``gap`` [m] from the
    face of ``sensors``, on their axis (high on the forearm, clear of the upper arm)."""
    idx = [skin.names.index(s) for s in sensors]
    pos, nrm = skin.world_poses(kin)
    centre, normal = pos[idx].mean(axis=0), nrm[idx].mean(axis=0)
    normal /= np.linalg.norm(normal)
    across = np.array([1.0, 0.0, 0.0]) - normal * normal[0]
    return Obstacle.cylinder(name, centre + normal * (gap + radius), across, radius, length)


def _nearest_two(skin, point, normal) -> list[str]:
    """The two link-3 sensors facing ``normal`` nearest ``point`` (link frame [m])."""
    idx = [i for i in range(skin.count) if skin.link_names[i] == "link3"
           and skin.normal_in_link[i] @ np.asarray(normal) > 0.99]
    idx.sort(key=lambda i: float(np.linalg.norm(skin.position_in_link[i] - np.asarray(point))))
    return [skin.names[i] for i in idx[:2]]


def both_sides_forearm() -> tuple[Scenario, str]:
    # each pipe across the top of the forearm over the two sensors of its face nearest a fixed point (link-3
    # frame: the middle of the face, 240 mm / 340 mm up the forearm) — on their axes, whatever the skin
    robot, skin = RobotModel.puma560(), load_skin()
    kin = robot.kinematics(robot.home)
    inner = _pipe_across(kin, skin, _nearest_two(skin, (0.0203, 0.24, 0.10505), (0.0, 0.0, -1.0)), 0.12, "pipe_inner")
    outer = _pipe_across(kin, skin, _nearest_two(skin, (0.0203, 0.34, 0.19505), (0.0, 0.0, 1.0)), 0.12, "pipe_outer")
    sc = Scenario(
        name="both_sides_forearm",
        description=("Two horizontal 60 mm pipes across the top of the forearm, one 120 mm from its inner "
                     "face and one 120 mm from its outer face: a corridor. Motion toward either pipe is filtered "
                     "(each face's sensors limit the joints that drive them toward their pipe) while motion along "
                     "the corridor stays free."),
        config=SimConfig(noise_rms=0.003, seed=0, strategy=DEFAULT_STRATEGY),
        obstacles=[inner, outer], start_pose=robot.home, start_pose_name="home")
    return sc, ("Pipe poses computed from the default skin's sensor poses at home (over " + " and ".join(
        ", ".join(_nearest_two(skin, p, n)) for p, n in (((0.0203, 0.24, 0.10505), (0, 0, -1.0)),
                                                         ((0.0203, 0.34, 0.19505), (0, 0, 1.0))))
                + ")\nby scripts/generate_scenarios.py.")


def hazardous_waste_cell() -> tuple[Scenario, str]:
    robot = RobotModel.puma560()
    obstacles = [
        # 55-gallon drums (Ø 572 mm, 880 mm high) standing on the floor beside and behind the arm
        Obstacle("cylinder", "drum_1", [0.30, 0.80, 0.44], np.eye(3), radius=0.286, length=0.88),
        Obstacle("cylinder", "drum_2", [-0.40, 0.75, 0.44], np.eye(3), radius=0.286, length=0.88),
        # a drum tipped over behind the robot, lying along y (90° about x)
        Obstacle("cylinder", "drum_tipped", [-0.75, -0.10, 0.286], np.eye(3), radius=0.286, length=0.88),
        # process pipes: an overhead line across the cell and a 60 mm riser beside the forearm
        Obstacle("cylinder", "pipe_overhead", [0.30, 0.0, 1.55], np.eye(3), radius=0.05, length=2.4),
        Obstacle("cylinder", "pipe_riser", [0.60, 0.30, 1.0], np.eye(3), radius=0.03, length=2.0),
        # the cell wall on the arm's outer (-y) side
        Obstacle.plate("wall", [0.30, -0.70, 1.25], [0.0, 1.0, 0.0], width=3.0, height=2.5, thickness=0.02),
        # a work table in front of the robot and a waste container on it
        Obstacle.box("table", [1.00, 0.0, 0.375], [0.6, 1.2, 0.75]),
        Obstacle.box("container", [0.95, 0.20, 0.90], [0.40, 0.30, 0.30]),
    ]
    return (Scenario(
        name="hazardous_waste_cell",
        description=("A remote waste-handling cell as in §1 of the paper: drums (one tipped over), process "
                     "pipes, a wall and a work table with a waste container, around the PUMA at home. Nothing "
                     "touches the arm at the start pose; everything is 0.15-0.45 m from it, within its reach."),
        config=SimConfig(noise_rms=0.003, seed=0, strategy=DEFAULT_STRATEGY, command_delay=0.028),
        obstacles=obstacles, start_pose=robot.home, start_pose_name="home"),
        "Laid out by hand in round numbers (sizes [m]); command_delay = 28 ms as the paper's SLAVE link.")


# orientations written in the forms a person would (set after construction so the file shows them)
_ORIENT = {
    "drum_tipped": ("quaternion_wxyz", [S45, S45, 0.0, 0.0]),
    "pipe_overhead": ("axis", [0.0, 1.0, 0.0]),
    "container": ("rpy", [0.0, 0.0, 0.35]),
}


def _text(sc: Scenario, notes: str) -> str:
    from whap_console.io.scenario import _orientation_matrix, _remember

    for o in sc.obstacles:
        if o.name in _ORIENT:
            key, values = _ORIENT[o.name]
            o.rotation_obstacle_to_world = _orientation_matrix(key, values)
            _remember(key, np.array(values), o.rotation_obstacle_to_world)
    head = "".join(f"# {line}\n" if line else "#\n" for line in
                   [f"{sc.name}.toml — generated by scripts/generate_scenarios.py; edit that script, not this file."]
                   + notes.splitlines()) + "#\n"
    return head + scenario_to_toml(sc)


def check_clearance(sc: Scenario) -> dict[str, float]:
    robot = RobotModel(sc.config.urdf)
    cm = ClearanceModel(robot)
    cm.set_obstacles(sc.obstacles)
    res = cm.compute(np.asarray(sc.start_pose if sc.start_pose is not None else robot.home))
    return {o.name: float(res.distance[:, k].min()) for k, o in enumerate(sc.obstacles)}


def main(argv: list[str]) -> int:
    check_only = "--check" in argv
    SCENARIO_DIR.mkdir(parents=True, exist_ok=True)
    ok = True
    for make in (fig6_pipe, both_sides_forearm, hazardous_waste_cell):
        sc, notes = make()
        text = _text(sc, notes)
        path = SCENARIO_DIR / f"{sc.name}.toml"
        clear = check_clearance(sc)
        print(f"{path.name}: start clearance per obstacle [mm]: "
              + ", ".join(f"{k} {v * 1000:.0f}" for k, v in clear.items()))
        if min(clear.values()) <= 0.0:
            print("  error: an obstacle touches the arm at the start pose")
            ok = False
        if check_only:
            if not path.is_file() or path.read_text(encoding="utf-8") != text:
                print(f"  {path} is out of date: run scripts/generate_scenarios.py")
                ok = False
            continue
        path.write_text(text, encoding="utf-8")
        back = load_scenario(path)
        back.source = None
        sc.source = None
        if not same_scene(back, sc):
            print(f"  error: {path.name} does not reload to the generated scene")
            ok = False
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
