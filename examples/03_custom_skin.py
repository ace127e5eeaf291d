"""03 — a custom sensor skin: write one in TOML, load it, and see what the layout changes.

Run:  python examples/03_custom_skin.py

A skin is a TOML file of ``[[sensor]]`` tables (name, link, position and outward normal in the link frame).
Here we take the default 49 sensors, remove the row on the forearm's inner face that the Fig. 6 pipe runs
over (``scenes.fig6_sensors``: L3_in_s1, s3, s5, s6), save the result as TOML, load it back (validated, like
any skin file) and drive the same approach with both skins. The remaining row sees the pipe off its axis and
reads it as much farther away than it is: with the paper's filter (``whap``, Eq. 14 on the real sensors) the arm
runs into it — the filter only knows what its sensors see. The default strategy (``whap_hold``) adds virtual
sensors on the faces' bare edges whose distance is the nearest obstacle over or beside the edge that explains
the readings (beyond the paper): with the sparse skin it stops the arm farther from the pipe than the paper's
skin does, but short of it.
"""

import tempfile
from pathlib import Path

import numpy as np

from whap_console.core.sensor_skin import SensorSkin, load_skin
from whap_console.sim.scenes import fig6_sensors, waist_rotation_twist
from whap_console.sim.simulation import SimConfig, Simulation
from whap_console.tools.reproduce_fig6 import fig6_scene

paper = load_skin()  # assets/urdf/puma560_skin.toml: 27 sensors on link2, 22 on link3
row = fig6_sensors(paper)  # the sensors under the Fig. 6 pipe's path
keep = [i for i, n in enumerate(paper.names) if n not in row]
sparse = SensorSkin([paper.names[i] for i in keep], [paper.link_names[i] for i in keep],
                    paper.position_in_link[keep], paper.normal_in_link[keep])

pipe = fig6_scene().obstacles  # the Fig. 6 pipe, ~200 mm from the face
with tempfile.TemporaryDirectory() as tmp:
    path = Path(tmp) / "sparse_skin.toml"
    path.write_text(sparse.to_toml())  # the shipped skin's format: edit it by hand if you like
    print("one entry:", path.read_text().split("[[sensor]]")[1].strip().replace("\n", "; "))
    runs = (("paper skin ", SimConfig.skin, "whap"), ("sparse skin", str(path), "whap"),
            ("sparse skin", str(path), SimConfig.strategy))  # the paper's filter, then the default strategy
    for label, skin_file, strategy in runs:
        sim = Simulation(SimConfig(skin=skin_file, twist_frame="tool", strategy=strategy), obstacles=pipe)
        twist = waist_rotation_twist(sim.robot, 0.2)  # the Fig. 6 approach at 200 mm/s
        closest = np.inf
        for _ in range(600):
            snap = sim.step(twist)
            closest = min(closest, snap.clearance)
        outcome = f"stops {closest * 1000:.1f} mm from the pipe" if closest > 0 else \
            f"CONTACT: the arm goes {-closest * 1000:.0f} mm into the pipe"
        print(f"{label}: {sim.skin.count} sensors ({sim.skin.link_names.count('link3')} on the forearm), "
              f"{strategy}: {outcome}")
