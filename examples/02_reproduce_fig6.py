"""02 — Fig. 6 of the paper from Python: approach the 60 mm pipe at 50, 200 and 500 mm/s.

Run:  python examples/02_reproduce_fig6.py

The same scene as ``whap-console reproduce fig6``: the forearm's inner face swung straight at the pipe by a
waist rotation (a constant tool-frame twist). For each speed we record, per step, the distance of the nearest
sensor to the pipe and the WHAP filter value of the joint driving it there (Fig. 6b), and report where the
filter starts to act (paper: ~100 mm) and where it reaches zero (paper: ~30 mm).
"""

import numpy as np

from whap_console.sim.scenes import waist_rotation_twist
from whap_console.tools.reproduce_fig6 import fig6_scene

for k, speed_mm_s in enumerate((50.0, 200.0, 500.0)):
    sim = fig6_scene(seed=k)  # pipe ~200 mm from the Fig. 6 sensor row, noise 3 mV rms
    twist = waist_rotation_twist(sim.robot, speed_mm_s / 1000.0)  # tool frame, |v| = speed
    onset = zero = None
    steps = int(round((0.9 / (speed_mm_s / 1000.0) + 1.0) / sim.config.dt))
    for _ in range(steps):
        snap = sim.step(twist)
        i = int(np.argmin(snap.sensor_distance))  # the sensor nearest to the pipe
        J_i = sim.controller.sensor_jacobian.compute(sim.kinematics())[i]  # Eq. 15, row i
        toward = J_i * snap.qd_ref > 1e-9  # joints whose command drives sensor i toward the pipe
        value = float(snap.gain[toward].min()) if toward.any() else 1.0
        d_mm = snap.sensor_distance[i] * 1000
        if onset is None and value < 0.99:
            onset = d_mm
        if zero is None and value <= 0.01:
            zero = d_mm
    print(f"{speed_mm_s:5.0f} mm/s: filter starts at {onset:5.1f} mm, reaches zero at {zero:4.1f} mm, "
          f"arm rests {snap.clearance * 1000:4.1f} mm from the pipe")
