"""01 — the headless step loop: drive the PUMA 560 toward the paper's 60 mm pipe and watch WHAP stop it.

Run:  python examples/01_headless_step_loop.py

The built-in scene (``Simulation.default()``) is the arm at home with the pipe 150 mm from the forearm's
inner face. A constant world-frame twist (0.2 m/s along +y) swings that face onto the pipe; the WHAP filter
(Eq. 10-14) slows the arm from d_max = 100 mm and holds the nearest sensor's estimate at d_min = 30 mm while
the operator keeps pushing. (Push for longer and the true clearance creeps a few mm lower: Eq. 14 lets the
wrist keep compensating the blocked waist joint; see the README, "What the numbers say".)
"""

import numpy as np

from whap_console.sim.simulation import Simulation

sim = Simulation.default(seed=0)  # PUMA 560 + its 49-sensor skin + the pipe; 10 ms period, 3 mV noise
twist = np.array([0.0, 0.2, 0.0, 0.0, 0.0, 0.0])  # world frame: v [m/s], then ω [rad/s]

closest = np.inf
for k in range(200):  # 2 s
    snap = sim.step(twist)  # sense -> controller (Eq. 4, 15-16, 14) -> integrate -> ground truth
    closest = min(closest, snap.clearance)
    if k % 25 == 0:
        print(f"t = {snap.t:4.2f} s   clearance {snap.clearance * 1000:6.1f} mm   "
              f"smallest filter value {snap.gain.min():.2f}   nearest sensor estimate "
              f"{snap.distance_estimate.min() * 1000:6.1f} mm")

# the sensors' own distance (what the controller knows) and the true arm-pipe gap (what we can check)
print(f"final: nearest sensor {snap.sensor_distance.min() * 1000:.1f} mm from the pipe, "
      f"clearance {snap.clearance * 1000:.1f} mm, closest ever {closest * 1000:.1f} mm, "
      f"joint speed {np.abs(snap.qd_applied).max():.4f} rad/s")
