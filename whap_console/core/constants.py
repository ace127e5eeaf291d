"""The paper's numbers, in one place (Feddema & Novak, *Whole Arm Obstacle Avoidance for Teleoperated Robots*).

Each constant names the section of the paper it comes from; SI units (``[m]``, ``[s]``, ``[V]``). Modules that
use one of these values as a default import it from here instead of repeating the literal.
"""

from __future__ import annotations

# --- §3 Experimental methods: the WHAP sensor skin of the PUMA 560 ------------------------------------------
SENSOR_COUNT = 49  #: §3: WHAP sensors mounted on the robot
SENSORS_ON_UPPER_ARM = 27  #: §3: on the large planar region of the second link (link2)
SENSORS_ON_FOREARM = 22  #: §3: on the third link (link3)
DISC_DIAMETER = 0.020  #: [m] §3: each sensor's 20 mm diameter disc
RING_INNER_DIAMETER = 0.030  #: [m] §3: surrounded by a 30 mm i.d. ring ...
RING_WIDTH = 0.004  #: [m] §3: ... that is 4 mm wide
SENSOR_SPACING = (0.050, 0.120)  #: [m] §3: centre-to-centre distances from 50 to 120 mm
NOISE_RMS = (0.002, 0.005)  #: [V] §3: 2–5 mV rms measured during motion of the robot
DEFAULT_NOISE_RMS = 0.003  #: [V] this tool's default simulated noise: a value inside §3's measured 2–5 mV
SENSOR_RANGE_PLATE = 0.330  #: [m] §3: range ≈ 330 mm (13") with a flat metal plate as the obstacle
PIPE_DIAMETER = 0.060  #: [m] §3, Fig. 3 and §5, Fig. 6: the 60 mm diameter steel pipe
PIPE_RADIUS = PIPE_DIAMETER / 2  #: [m] 30 mm
PIPE_OFFSETS = (0.0, 0.025, 0.050)  #: [m] §3, Fig. 3: the pipe on centre, 25 mm and 50 mm off centre

# --- §5 Application to a PUMA 560: the controller ---------------------------------------------------------
D_MIN = 0.030  #: [m] §5, Fig. 6: the WHAP filter reaches zero (motion toward the obstacle stops) at ~30 mm
D_MAX = 0.100  #: [m] §5, Fig. 6: the WHAP filter begins to decrease at ~100 mm
SENSOR_PERIOD = 0.010  #: [s] §5: the WHAP sensor data is updated every 10 ms (this tool's control period)
COMMAND_EXCHANGE_PERIOD = 0.028  #: [s] §5: the SLAVE program exchanges joint positions every 28 ms

# --- beyond the paper: this tool's operator input and the sensor's specified envelope -----------------------
CONSOLE_V_MAX = 0.25  #: [m/s] the console's linear speed at full slider deflection (``OperatorState.v_max``)
CONSOLE_W_MAX = 0.5  #: [rad/s] the console's angular speed at full slider deflection (``OperatorState.w_max``)
CONSOLE_RT_PRIORITY = 10  #: SCHED_FIFO priority the console asks for its control loop's thread (1–99)
MAX_REAL_TIME_FACTOR = 50.0  #: the fastest the console's loop may be asked to run against the wall clock
#: [m] §3/§5: the smallest pipe diameter in the detection envelope — the paper calibrates the sensor on it
ENVELOPE_PIPE_DIAMETER = PIPE_DIAMETER
#: [m] the smallest ball diameter / box side in the detection envelope (beyond the paper, which specifies
#: its sensor on the 60 mm pipe and the flat plate: a 100 mm ball or box shields a sensor at least as much)
ENVELOPE_MIN_SIZE = 0.100
