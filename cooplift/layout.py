"""The state layouts, defined once (plain numbers: the wire imports them without numpy; cooplift.state re-exports
them with the state math). Nothing else in cooplift indexes a state vector by number.

Drone (simulator truth, 13 floats, float64):
    pos_m      [0:3]   world ENU
    vel_m_s    [3:6]   world ENU
    quat       [6:10]  (w, x, y, z), rotates body FLU into world ENU, unit norm
    rate_rad_s [10:13] body FLU angular velocity
Box (6 floats): pos_m [0:3], vel_m_s [3:6], world ENU (its centre of mass: the wire's and the planner's box).
Payload body (13 floats, the simulator's payload; its first 6 are the Box): pos_m [0:3], vel_m_s [3:6] world ENU,
    quat [6:10] (w, x, y, z) body -> world, rate_rad_s [10:13] body axes. A point payload keeps quat (1, 0, 0, 0)
    and no rates.
Linear hover model (paper eq. 6, 12 floats): pos [0:3], vel [3:6], (roll, pitch, yaw) [6:9] Z-Y-X Euler angles,
    body rates [9:12].
"""

from __future__ import annotations

# Drone truth state: integer offsets (usable inside numba kernels) and the slices built from them.
POS0, VEL0, QUAT0, RATE0, DRONE_DIM = 0, 3, 6, 10, 13
POS, VEL, QUAT, RATE = slice(POS0, VEL0), slice(VEL0, QUAT0), slice(QUAT0, RATE0), slice(RATE0, DRONE_DIM)

BOX_POS, BOX_VEL, BOX_DIM = slice(0, 3), slice(3, 6), 6
BODY_QUAT0, BODY_RATE0, BODY_DIM = 6, 10, 13
BODY_QUAT, BODY_RATE = slice(BODY_QUAT0, BODY_RATE0), slice(BODY_RATE0, BODY_DIM)

# Linear model state (paper eq. 6).
L_POS, L_VEL, L_ANG, L_RATE, LIN_DIM = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), 12
ROLL, PITCH, YAW = 6, 7, 8
ROLL_RATE, PITCH_RATE, YAW_RATE = 9, 10, 11
N_INPUTS = 4  # rotor forces F1..F4 [N], rotors where cooplift/airframe.py puts them
N_DIST = 3  # disturbance force [N; world ENU]
