"""Nonlinear physics of drones + box + ropes + ground: pure, batched over drones, compiled with numba.

Bodies
    drone i: rigid body, state layout in cooplift.state (pos, vel world ENU; quaternion body FLU -> world; body rates)
        m v' = R e_z sum(F) + f_rope + f_ext - m g e_z                    (paper eq. 1, with the 1/m it omits)
        q'   = q (x) (0, w) / 2
        J w' = M - w x J w,  M = sum S_i x (0, 0, F_i) + (0, 0, kappa sum (-1)^(i-1) F_i)   (eq. 3; body frame)
    box, a point ([payload] shape = "point"): m_b v_b' = sum f_rope_on_box - m_b g e_z
    box, a rigid body ("box"): state in cooplift.layout (centre of mass, quaternion body -> world, body rates),
        m_b v_b' = sum f + f_ground - m_b g e_z,   q' = q (x) (0, w) / 2,   J w' = R^T tau - w x J w,
        each rope acting at its hook r_i (body frame): tau = sum (R r_i) x f_i (world, about the centre of mass)
    rope i (drone centre to its hook; a point box: its centre): tension-only spring-damper along the rope,
        T = max(0, k (L - l0_i) + c (v_drone - v_hook) . e) when L > l0_i, else 0;  e = (p_drone - p_hook) / L
        force on the box at the hook +T e, on the drone -T e (equal and opposite)
    ground z = 0 (drones and a point box): a body at or below the ground whose free vertical acceleration is not
        upward rests: it is held in place (position z = 0, zero velocity and body rates) until the pull exceeds its
        weight. A rigid box's corners: each below the ground pushes up with a spring-damper N = k d - c v_z (d its
        depth, N >= 0), and sticks to where it touched with a tangential one, up to Coulomb's mu N (then slides).
Integrator: classical RK4 on the smooth dynamics per substep, quaternion renormalised, then the ground projection.
The kernels loop over substeps inside one compiled call so that per-call overhead is paid once per control tick, and
over drones in SIMD blocks (see the substep loop's notes).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from cooplift.state import BODY_DIM, BODY_QUAT0, BODY_RATE0, DRONE_DIM, POS0, QUAT0, RATE0, VEL0

_GROUND_EPS_M = 1e-12  # a body this close to z = 0 counts as touching


@njit(cache=True, error_model="numpy")
def _thrust_dir(q0, q1, q2, q3):
    """Third column of R(q): the body z axis in world ENU."""
    return 2.0 * (q1 * q3 + q0 * q2), 2.0 * (q2 * q3 - q0 * q1), 1.0 - 2.0 * (q1 * q1 + q2 * q2)


@njit(cache=True, error_model="numpy")
def _pull(dx, dy, dz, dvx, dvy, dvz, l0, k, c, tied):
    """A rope's pull on its hook, +T e [N; world ENU], from the drone's offset from the hook d [m] and its velocity
    relative to it dv [m/s]: exactly zero when the rope is slack, would push, or is not tied. (Selects, not
    branches: the loop over drones stays one straight path.)"""
    length = np.sqrt(dx * dx + dy * dy + dz * dz)
    inverse = 1.0 / length  # (one division, not three: the divider is what a drone's substep waits on)
    ex, ey, ez = dx * inverse, dy * inverse, dz * inverse
    tension = k * (length - l0) + c * (dvx * ex + dvy * ey + dvz * ez)
    taut = tied & (length > l0) & (tension > 0.0)
    return (tension * ex if taut else 0.0), (tension * ey if taut else 0.0), (tension * ez if taut else 0.0)


@njit(cache=True, error_model="numpy")
def rope_forces(drones, box, hooked, l0, k, c, out_force):
    """Rope force on each drone [N; world ENU] into out_force (N, 3); returns the total force on the box (fx, fy, fz).

    drones (N, 13) states, box (6+,) state, hooked (N,) bool; l0 (N,) [m], k [N/m], c [N s/m]."""
    fb0, fb1, fb2 = 0.0, 0.0, 0.0
    for i in range(drones.shape[0]):
        px, py, pz = _pull(drones[i, POS0] - box[0], drones[i, POS0 + 1] - box[1], drones[i, POS0 + 2] - box[2],
                           drones[i, VEL0] - box[3], drones[i, VEL0 + 1] - box[4], drones[i, VEL0 + 2] - box[5],
                           l0[i], k, c, hooked[i])
        out_force[i, 0], out_force[i, 1], out_force[i, 2] = -px, -py, -pz
        fb0, fb1, fb2 = fb0 + px, fb1 + py, fb2 + pz
    return fb0, fb1, fb2


@njit(cache=True, error_model="numpy")
def _rotate(q0, q1, q2, q3, x, y, z):
    """R(q) (x, y, z): a body vector in the world (q unit, w first)."""
    tx, ty, tz = 2.0 * (q2 * z - q3 * y), 2.0 * (q3 * x - q1 * z), 2.0 * (q1 * y - q2 * x)
    return x + q0 * tx + (q2 * tz - q3 * ty), y + q0 * ty + (q3 * tx - q1 * tz), z + q0 * tz + (q1 * ty - q2 * tx)


# --- the payload: row r of B (rows, 13) is one of its states (cooplift.layout's body layout) -----------------------
# (Rows of one array, indexed, rather than arrays passed around: an array handed from function to function or put in
# a tuple costs two atomic reference counts in numba, and those were half a substep at 3 drones.)

@njit(cache=True, error_model="numpy", inline="always")
def _body_frame(B, r):
    """The payload's attitude quaternion and its body rates turned into the world."""
    q0, q1, q2, q3 = B[r, BODY_QUAT0], B[r, BODY_QUAT0 + 1], B[r, BODY_QUAT0 + 2], B[r, BODY_QUAT0 + 3]
    wx, wy, wz = _rotate(q0, q1, q2, q3, B[r, BODY_RATE0], B[r, BODY_RATE0 + 1], B[r, BODY_RATE0 + 2])
    return q0, q1, q2, q3, wx, wy, wz


@njit(cache=True, error_model="numpy")
def _point_velocity(v0, v1, v2, wx, wy, wz, rx, ry, rz):
    """The velocity of a rigid body's point at the offset r from its centre of mass, which moves at v (world ENU)."""
    return v0 + wy * rz - wz * ry, v1 + wz * rx - wx * rz, v2 + wx * ry - wy * rx


@njit(cache=True, error_model="numpy", inline="always")
def _corner(B, r, q0, q1, q2, q3, wx, wy, wz, vertices, j):
    """Corner j of the payload: its offset from the centre (world ENU), its position and its velocity."""
    rx, ry, rz = _rotate(q0, q1, q2, q3, vertices[j, 0], vertices[j, 1], vertices[j, 2])
    vx, vy, vz = _point_velocity(B[r, 3], B[r, 4], B[r, 5], wx, wy, wz, rx, ry, rz)
    return rx, ry, rz, B[r, 0] + rx, B[r, 1] + ry, B[r, 2] + rz, vx, vy, vz


@njit(cache=True, error_model="numpy")
def _ground_forces(B, r, vertices, contact, anchors):
    """The ground's push and friction on a rigid payload's corners: (fx, fy, fz, tx, ty, tz), world ENU, the
    torque about the centre of mass. vertices (V, 3) [m; body frame]; contact (k [N/m], c [N s/m], mu) per corner;
    anchors (V, 3): where each corner in contact sticks to the ground (x, y [m], and 1 when it does).

    Each corner below the ground: a normal spring-damper N = k d - c v_z (N >= 0); and friction as a tangential
    spring-damper to its anchor, -k (p - a) - c v, at most mu N (beyond, it slides: _update_anchors moves the
    anchor). A stuck corner does not creep; regularised Coulomb friction (-mu N v / sqrt(v^2 + eps^2)) did, and at
    1 ms its stiffness at rest (mu N / eps) made RK4 unstable for any eps that kept the creep small."""
    q0, q1, q2, q3, wx, wy, wz = _body_frame(B, r)
    k, c, mu = contact[0], contact[1], contact[2]
    f0, f1, f2, t0, t1, t2 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    for j in range(vertices.shape[0]):
        rx, ry, rz, px, py, pz, vx, vy, vz = _corner(B, r, q0, q1, q2, q3, wx, wy, wz, vertices, j)
        if pz >= 0.0:
            continue
        normal = -k * pz - c * vz
        if normal <= 0.0:
            continue  # (the ground cannot pull)
        ax, ay = (anchors[j, 0], anchors[j, 1]) if anchors[j, 2] > 0.0 else (px, py)
        fx, fy = -k * (px - ax) - c * vx, -k * (py - ay) - c * vy
        limit, size = mu * normal, np.sqrt(fx * fx + fy * fy)
        if size > limit:
            fx, fy = fx * limit / size, fy * limit / size
        fz = normal
        f0, f1, f2 = f0 + fx, f1 + fy, f2 + fz
        t0, t1, t2 = t0 + ry * fz - rz * fy, t1 + rz * fx - rx * fz, t2 + rx * fy - ry * fx
    return f0, f1, f2, t0, t1, t2


@njit(cache=True, error_model="numpy")
def _update_anchors(B, r, vertices, contact, anchors):
    """After a substep: a corner that touches the ground sticks where it is (if it did not), one whose spring
    pulls harder than mu k d lets its anchor slide to that limit, and one in the air lets go."""
    q0, q1, q2, q3, wx, wy, wz = _body_frame(B, r)
    k, c, mu = contact[0], contact[1], contact[2]
    for j in range(vertices.shape[0]):
        _, _, _, px, py, pz, _, _, vz = _corner(B, r, q0, q1, q2, q3, wx, wy, wz, vertices, j)
        normal = -k * pz - c * vz
        if pz >= 0.0 or normal <= 0.0:
            anchors[j, 2] = 0.0
            continue
        if anchors[j, 2] <= 0.0:
            anchors[j, 0], anchors[j, 1], anchors[j, 2] = px, py, 1.0
            continue
        dx, dy = px - anchors[j, 0], py - anchors[j, 1]
        stretch, reach = np.sqrt(dx * dx + dy * dy), mu * normal / k
        if stretch > reach:
            anchors[j, 0], anchors[j, 1] = px - dx * reach / stretch, py - dy * reach / stretch


@njit(cache=True, error_model="numpy", inline="always")
def _body_derivative(B, r, mass, inertia, f0, f1, f2, t0, t1, t2, g, out):
    """d/dt of the rigid payload's state B[r] into B[out] under a force and a torque about its centre (world ENU)."""
    q0, q1, q2, q3 = B[r, BODY_QUAT0], B[r, BODY_QUAT0 + 1], B[r, BODY_QUAT0 + 2], B[r, BODY_QUAT0 + 3]
    wx, wy, wz = B[r, BODY_RATE0], B[r, BODY_RATE0 + 1], B[r, BODY_RATE0 + 2]
    for j in range(3):
        B[out, j] = B[r, 3 + j]
    B[out, 3] = f0 / mass
    B[out, 4] = f1 / mass
    B[out, 5] = f2 / mass - g
    B[out, BODY_QUAT0] = 0.5 * (-q1 * wx - q2 * wy - q3 * wz)
    B[out, BODY_QUAT0 + 1] = 0.5 * (q0 * wx + q2 * wz - q3 * wy)
    B[out, BODY_QUAT0 + 2] = 0.5 * (q0 * wy - q1 * wz + q3 * wx)
    B[out, BODY_QUAT0 + 3] = 0.5 * (q0 * wz + q1 * wy - q2 * wx)
    mx, my, mz = _rotate(q0, -q1, -q2, -q3, t0, t1, t2)  # the torque in body axes
    jx, jy, jz = inertia[0], inertia[1], inertia[2]
    B[out, BODY_RATE0] = (mx - (wy * jz * wz - wz * jy * wy)) / jx
    B[out, BODY_RATE0 + 1] = (my - (wz * jx * wx - wx * jz * wz)) / jy
    B[out, BODY_RATE0 + 2] = (mz - (wx * jy * wy - wy * jx * wx)) / jz


@njit(cache=True, error_model="numpy")
def _wrench(f1, f2, f3, f4, arm, kappa):
    """The rotors' total thrust [N] and torque (body FLU) [N m] from their forces f1..f4 (paper eq. 3)."""
    return f1 + f2 + f3 + f4, arm * (f1 - f2 - f3 + f4), arm * (-f1 - f2 + f3 + f4), kappa * (f1 - f2 + f3 - f4)


@njit(cache=True, error_model="numpy")
def _drone_rates(q0, q1, q2, q3, wx, wy, wz, thrust, mx, my, mz, fx, fy, fz, inv_mass, jx, jy, jz, inv_jx, inv_jy,
                 inv_jz, g):
    """A drone's acceleration [m/s^2; world ENU], quaternion rate and body angular acceleration [rad/s^2] under its
    rotors' thrust and torque (_wrench) and an external force (fx, fy, fz) [N; world ENU]: (ax, ay, az, dq0..dq3,
    dwx, dwy, dwz).
    (1 / mass and 1 / J given: a multiplication where a division would make every drone wait on the divider.)"""
    bx, by, bz = _thrust_dir(q0, q1, q2, q3)
    return ((thrust * bx + fx) * inv_mass, (thrust * by + fy) * inv_mass, (thrust * bz + fz) * inv_mass - g,
            0.5 * (-q1 * wx - q2 * wy - q3 * wz), 0.5 * (q0 * wx + q2 * wz - q3 * wy),
            0.5 * (q0 * wy - q1 * wz + q3 * wx), 0.5 * (q0 * wz + q1 * wy - q2 * wx),
            (mx - (wy * jz * wz - wz * jy * wy)) * inv_jx, (my - (wz * jx * wx - wx * jz * wz)) * inv_jy,
            (mz - (wx * jy * wy - wy * jx * wx)) * inv_jz)


@njit(cache=True, error_model="numpy")
def drone_derivative(x, rotor_n, mass, inertia, arm, kappa, force_n, g, out):
    """Time derivative (13,) of one drone state x (13,) under rotor forces (4,) and an external force (3,) [N]."""
    for j in range(3):
        out[POS0 + j] = x[VEL0 + j]
    (out[VEL0], out[VEL0 + 1], out[VEL0 + 2], out[QUAT0], out[QUAT0 + 1], out[QUAT0 + 2], out[QUAT0 + 3], out[RATE0],
     out[RATE0 + 1], out[RATE0 + 2]) = _drone_rates(
        x[QUAT0], x[QUAT0 + 1], x[QUAT0 + 2], x[QUAT0 + 3], x[RATE0], x[RATE0 + 1], x[RATE0 + 2],
        *_wrench(rotor_n[0], rotor_n[1], rotor_n[2], rotor_n[3], arm, kappa), force_n[0], force_n[1], force_n[2],
        1.0 / mass, inertia[0], inertia[1], inertia[2], 1.0 / inertia[0], 1.0 / inertia[1], 1.0 / inertia[2], g)


@njit(cache=True, error_model="numpy")
def _drag(v0, v1, v2, wind0, wind1, wind2, rho, cd_area):
    """Aerodynamic drag 0.5 rho CdA |w - v| (w - v) of a body moving at v in the wind w [N; world ENU] (zero
    without air; no branch, so that a loop over drones stays one straight path)."""
    r0, r1, r2 = wind0 - v0, wind1 - v1, wind2 - v2
    q = 0.5 * rho * cd_area * np.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    return q * r0, q * r1, q * r2


# --- the substep loop: the drones in blocks of _LANES, each quantity a row of the block ---------------------------
# step_system copies the drones' states and parameters once a call into one flat array w: block b of _LANES drones
# holds _ROWS rows of _LANES numbers, row r of lane i at w[b * _BLOCK + r * _LANES + i]. A loop over a block's lanes
# then reads and writes rows at distances the compiler knows (the rows of a stage are constants in the function that
# runs it), so that it runs the lanes in SIMD registers; the arithmetic is selects, not branches, for the same
# reason, and no helper that takes an array is called inside a loop over drones (an array handed to a function costs
# two atomic reference counts in numba: per drone, and per stage, they were half a substep at 3 drones). Each RK4
# stage is one pass over the drones (the derivative, the sum of the k's and the next stage's state together). Lanes
# beyond the last drone fly a still, untied unit body whose results are dropped. `cooplift bench sim` against the
# per-drone AoS loop this replaced (interleaved in one process): 1.6x at 3 drones, 2.1x at 16, 2.4x at 64; 8 lanes
# beat 4 (1.3x at 64) and 16 or 32 (the spare lanes at 3 drones). The arithmetic is that of
# x + h/6 (k1 + 2 k2 + 2 k3 + k4), each k at its stage's state; 1 / mass and 1 / length multiply instead of dividing.
_LANES = 8
_X, _S1, _S2, _ACC = 0, DRONE_DIM, 2 * DRONE_DIM, 3 * DRONE_DIM  # the states, two stage states, sum of the k's
_CMD, _ROTOR, _FLOWN = 52, 56, 60  # (4 rows each) rotor forces [N]: commanded, the lagging rotors', flown this substep
_EXT, _PULL, _HOOK_AT, _DRAG, _ROPE_SUM, _DRAG_SUM = 64, 67, 70, 73, 76, 79  # (3 rows each) [N; world ENU] / [m]
_INV_MASS, _INERTIA, _INV_INERTIA, _ARM, _KAPPA, _CD_AREA = 82, 83, 86, 89, 90, 91  # parameters (3 rows: inertias)
_TIED, _HOOK, _L0, _DECAY, _MEAN = 92, 93, 96, 97, 98  # the ropes (3 rows: the hook), the rotors' lag factors
_K1_VZ, _WRENCH, _ROWS = 99, 100, 104  # k1's vertical acceleration (the ground projection's); (4 rows) the flown
# forces' thrust [N] and torque [N m; body FLU], the same over a substep's four stages: found once, not in each
# (6-10 % of a substep at 64 drones, the same numbers)
_BLOCK = _ROWS * _LANES
_B_X, _B_S1, _B_S2, _B_ACC, _B_DOT = 0, 1, 2, 3, 4  # the payload's rows in B: its state, stage states, sums, d/dt


@njit(cache=True, error_model="numpy")
def _ix(o, r, i):
    """Where row r of lane i of the block at o is in w."""
    return o + r * _LANES + i


@njit(cache=True, error_model="numpy", inline="always")
def _pulls(w, nb, s, B, bs, rigid, k, c):
    """Each rope's pull on the payload into the _PULL rows [N; world ENU] (its drone feels the opposite), from the
    drones' states at rows s and the payload's at B[bs]; a rigid payload's hook offsets into the _HOOK_AT rows.
    Returns the total force and the torque about a rigid payload's centre of mass (world ENU), in drone order."""
    f0, f1, f2, t0, t1, t2 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    b0, b1, b2, b3, b4, b5 = B[bs, 0], B[bs, 1], B[bs, 2], B[bs, 3], B[bs, 4], B[bs, 5]
    if rigid:
        q0, q1, q2, q3, wx, wy, wz = _body_frame(B, bs)
        for b in range(nb):
            o = b * _BLOCK
            for i in range(_LANES):
                rx, ry, rz = _rotate(q0, q1, q2, q3, w[_ix(o, _HOOK, i)], w[_ix(o, _HOOK + 1, i)],
                                     w[_ix(o, _HOOK + 2, i)])
                hvx, hvy, hvz = _point_velocity(b3, b4, b5, wx, wy, wz, rx, ry, rz)
                w[_ix(o, _PULL, i)], w[_ix(o, _PULL + 1, i)], w[_ix(o, _PULL + 2, i)] = _pull(
                    w[_ix(o, s + POS0, i)] - b0 - rx, w[_ix(o, s + POS0 + 1, i)] - b1 - ry,
                    w[_ix(o, s + POS0 + 2, i)] - b2 - rz, w[_ix(o, s + VEL0, i)] - hvx,
                    w[_ix(o, s + VEL0 + 1, i)] - hvy, w[_ix(o, s + VEL0 + 2, i)] - hvz, w[_ix(o, _L0, i)], k, c,
                    w[_ix(o, _TIED, i)] > 0.0)
                w[_ix(o, _HOOK_AT, i)], w[_ix(o, _HOOK_AT + 1, i)], w[_ix(o, _HOOK_AT + 2, i)] = rx, ry, rz
        for b in range(nb):  # (the sums in drone order; a spare lane adds zeros)
            o = b * _BLOCK
            for i in range(_LANES):
                fx, fy, fz = w[_ix(o, _PULL, i)], w[_ix(o, _PULL + 1, i)], w[_ix(o, _PULL + 2, i)]
                rx, ry, rz = w[_ix(o, _HOOK_AT, i)], w[_ix(o, _HOOK_AT + 1, i)], w[_ix(o, _HOOK_AT + 2, i)]
                f0, f1, f2 = f0 + fx, f1 + fy, f2 + fz
                t0, t1, t2 = t0 + ry * fz - rz * fy, t1 + rz * fx - rx * fz, t2 + rx * fy - ry * fx
        return f0, f1, f2, t0, t1, t2
    for b in range(nb):
        o = b * _BLOCK
        for i in range(_LANES):
            w[_ix(o, _PULL, i)], w[_ix(o, _PULL + 1, i)], w[_ix(o, _PULL + 2, i)] = _pull(
                w[_ix(o, s + POS0, i)] - b0, w[_ix(o, s + POS0 + 1, i)] - b1, w[_ix(o, s + POS0 + 2, i)] - b2,
                w[_ix(o, s + VEL0, i)] - b3, w[_ix(o, s + VEL0 + 1, i)] - b4, w[_ix(o, s + VEL0 + 2, i)] - b5,
                w[_ix(o, _L0, i)], k, c, w[_ix(o, _TIED, i)] > 0.0)
    for b in range(nb):
        o = b * _BLOCK
        for i in range(_LANES):
            f0, f1, f2 = f0 + w[_ix(o, _PULL, i)], f1 + w[_ix(o, _PULL + 1, i)], f2 + w[_ix(o, _PULL + 2, i)]
    return f0, f1, f2, t0, t1, t2


@njit(cache=True, error_model="numpy")
def _box_rates(B, bs, rigid, box_mass, f0, f1, f2, t0, t1, t2, g, air, body):
    """The payload's derivative into B[_B_DOT] at its state B[bs] under the ropes' pull and torque and the drag: a
    rigid one's with its corners' contact and a push on it; a point one held at rest on the ground as a drone is."""
    d0, d1, d2 = _drag(B[bs, 3], B[bs, 4], B[bs, 5], air[0], air[1], air[2], air[3], air[4])
    if rigid:
        inertia_b, _, vertices, contact, push, anchors = body
        g0, g1, g2, s0, s1, s2 = _ground_forces(B, bs, vertices, contact, anchors)
        _body_derivative(B, bs, box_mass, inertia_b, f0 + g0 + d0 + push[0], f1 + g1 + d1 + push[1],
                         f2 + g2 + d2 + push[2], t0 + s0, t1 + s1, t2 + s2, g, _B_DOT)
        return
    for j in range(3):
        B[_B_DOT, j] = B[bs, 3 + j]
    B[_B_DOT, 3] = (f0 + d0) / box_mass
    B[_B_DOT, 4] = (f1 + d1) / box_mass
    B[_B_DOT, 5] = (f2 + d2) / box_mass - g
    if B[bs, 2] <= _GROUND_EPS_M and B[_B_DOT, 5] <= 0.0 and B[bs, 5] <= 0.0:
        for j in range(BODY_DIM):
            B[_B_DOT, j] = 0.0


@njit(cache=True, error_model="numpy", inline="always")
def _advance(w, at, d, s_next, a, wk, first, last):
    """One component of a drone's RK4 stage at w[at] (its row of the states): its derivative d into the sum of the
    k's (wk d in the first stage, then sum + wk d) and the next stage's state X + a d; in the last stage (a = h/6)
    the state itself moves on, X + h/6 (k1 + 2 k2 + 2 k3 + k4), and the sum is not written back. (first and last
    are constants in each stage's function: the compiler drops what a stage does not do.)"""
    acc = wk * d if first else w[at + _ACC * _LANES] + wk * d
    if last:
        w[at] = w[at] + a * acc
    else:
        w[at + _ACC * _LANES] = acc
        w[at + s_next * _LANES] = w[at] + a * d


@njit(cache=True, error_model="numpy", inline="always")
def _drone_stage(w, nb, s, s_next, a, wk, first, last, g, air):
    """One RK4 stage of every drone: the derivative d at the states in rows s under the flown rotor forces, the
    external forces, the ropes' pulls and the wind's drag (into the _DRAG rows), folded into the sum of the k's and
    into the next stage's states, or in the last stage into the states themselves (_advance). A drone at rest on the
    ground whose free vertical acceleration is not upward is held: its derivative is zero (the normal force and
    friction). (Each component its own line: a loop over a tuple of the thirteen took the SIMD away, 2.4x slower at
    64 drones; the derivative through 13 more rows and one flat loop over them, 7 % slower.)"""
    wind0, wind1, wind2, rho = air[0], air[1], air[2], air[3]
    if rho != 0.0:  # (in still air the _DRAG rows stay the zeros _pack left: no square root per drone)
        for b in range(nb):
            o = b * _BLOCK
            for i in range(_LANES):
                w[_ix(o, _DRAG, i)], w[_ix(o, _DRAG + 1, i)], w[_ix(o, _DRAG + 2, i)] = _drag(
                    w[_ix(o, s + VEL0, i)], w[_ix(o, s + VEL0 + 1, i)], w[_ix(o, s + VEL0 + 2, i)], wind0, wind1,
                    wind2, rho, w[_ix(o, _CD_AREA, i)])
    for b in range(nb):
        o = b * _BLOCK
        for i in range(_LANES):
            vx, vy, vz = w[_ix(o, s + VEL0, i)], w[_ix(o, s + VEL0 + 1, i)], w[_ix(o, s + VEL0 + 2, i)]
            dx, dy, dz = w[_ix(o, _DRAG, i)], w[_ix(o, _DRAG + 1, i)], w[_ix(o, _DRAG + 2, i)]
            ax, ay, az, dq0, dq1, dq2, dq3, dwx, dwy, dwz = _drone_rates(
                w[_ix(o, s + QUAT0, i)], w[_ix(o, s + QUAT0 + 1, i)], w[_ix(o, s + QUAT0 + 2, i)],
                w[_ix(o, s + QUAT0 + 3, i)], w[_ix(o, s + RATE0, i)], w[_ix(o, s + RATE0 + 1, i)],
                w[_ix(o, s + RATE0 + 2, i)], w[_ix(o, _WRENCH, i)], w[_ix(o, _WRENCH + 1, i)],
                w[_ix(o, _WRENCH + 2, i)], w[_ix(o, _WRENCH + 3, i)], -w[_ix(o, _PULL, i)] + w[_ix(o, _EXT, i)] + dx,
                -w[_ix(o, _PULL + 1, i)] + w[_ix(o, _EXT + 1, i)] + dy,
                -w[_ix(o, _PULL + 2, i)] + w[_ix(o, _EXT + 2, i)] + dz, w[_ix(o, _INV_MASS, i)],
                w[_ix(o, _INERTIA, i)], w[_ix(o, _INERTIA + 1, i)], w[_ix(o, _INERTIA + 2, i)],
                w[_ix(o, _INV_INERTIA, i)], w[_ix(o, _INV_INERTIA + 1, i)], w[_ix(o, _INV_INERTIA + 2, i)], g)
            held = (w[_ix(o, s + POS0 + 2, i)] <= _GROUND_EPS_M) & (az <= 0.0) & (vz <= 0.0)
            _advance(w, _ix(o, POS0, i), 0.0 if held else vx, s_next, a, wk, first, last)
            _advance(w, _ix(o, POS0 + 1, i), 0.0 if held else vy, s_next, a, wk, first, last)
            _advance(w, _ix(o, POS0 + 2, i), 0.0 if held else vz, s_next, a, wk, first, last)
            _advance(w, _ix(o, VEL0, i), 0.0 if held else ax, s_next, a, wk, first, last)
            _advance(w, _ix(o, VEL0 + 1, i), 0.0 if held else ay, s_next, a, wk, first, last)
            _advance(w, _ix(o, VEL0 + 2, i), 0.0 if held else az, s_next, a, wk, first, last)
            _advance(w, _ix(o, QUAT0, i), 0.0 if held else dq0, s_next, a, wk, first, last)
            _advance(w, _ix(o, QUAT0 + 1, i), 0.0 if held else dq1, s_next, a, wk, first, last)
            _advance(w, _ix(o, QUAT0 + 2, i), 0.0 if held else dq2, s_next, a, wk, first, last)
            _advance(w, _ix(o, QUAT0 + 3, i), 0.0 if held else dq3, s_next, a, wk, first, last)
            _advance(w, _ix(o, RATE0, i), 0.0 if held else dwx, s_next, a, wk, first, last)
            _advance(w, _ix(o, RATE0 + 1, i), 0.0 if held else dwy, s_next, a, wk, first, last)
            _advance(w, _ix(o, RATE0 + 2, i), 0.0 if held else dwz, s_next, a, wk, first, last)


@njit(cache=True, error_model="numpy", inline="always")
def _stage(w, nb, s, s_next, B, bs, has_box, rigid, k, c, a, wk, first, last, g, air):
    """One RK4 stage of the drones (rows s -> s_next) with their ropes' pulls on the payload at B[bs]; returns the
    pulls' total force and torque (see _pulls, _drone_stage)."""
    pull = _pulls(w, nb, s, B, bs, rigid, k, c) if has_box else (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    _drone_stage(w, nb, s, s_next, a, wk, first, last, g, air)
    return pull


# Each stage's rows and weights are constants in the function that runs it, so that its loops run in SIMD and drop
# what the stage does not do (the first reads no sum, the last writes no next stage: 10 % at 64 drones over three
# functions with the weights as arguments): four functions (the four stages inlined into step_system took two
# minutes to compile; these, with the rest of the kernel, 38 s, against 23 s before _advance).
@njit(cache=True, error_model="numpy")
def _stage_1(w, nb, B, bs, has_box, rigid, k, c, a, g, air):
    return _stage(w, nb, _X, _S1, B, bs, has_box, rigid, k, c, a, 1.0, True, False, g, air)


@njit(cache=True, error_model="numpy")
def _stage_2(w, nb, B, bs, has_box, rigid, k, c, a, g, air):
    return _stage(w, nb, _S1, _S2, B, bs, has_box, rigid, k, c, a, 2.0, False, False, g, air)


@njit(cache=True, error_model="numpy")
def _stage_3(w, nb, B, bs, has_box, rigid, k, c, a, g, air):
    return _stage(w, nb, _S2, _S1, B, bs, has_box, rigid, k, c, a, 2.0, False, False, g, air)


@njit(cache=True, error_model="numpy")
def _stage_4(w, nb, B, bs, has_box, rigid, k, c, a, g, air):
    return _stage(w, nb, _S1, _X, B, bs, has_box, rigid, k, c, a, 1.0, False, True, g, air)


@njit(cache=True, error_model="numpy")
def _finish_substep(w, nb, B, h, has_box, rigid, body):
    """After the last stage (which moved the drones' states on): the quaternions renormalised, the payload's state
    moved on (a rigid one's anchors too), then the ground projection: no drone below z = 0 nor sinking into it, and
    one resting (its free vertical acceleration at the substep's start not upward) held still."""
    for b in range(nb):
        o = b * _BLOCK
        for i in range(_LANES):  # (selects, not branches: one straight path for the block's drones)
            inverse = 1.0 / np.sqrt(w[_ix(o, QUAT0, i)] ** 2 + w[_ix(o, QUAT0 + 1, i)] ** 2
                                    + w[_ix(o, QUAT0 + 2, i)] ** 2 + w[_ix(o, QUAT0 + 3, i)] ** 2)
            for j in range(4):
                w[_ix(o, QUAT0 + j, i)] *= inverse
            on = w[_ix(o, POS0 + 2, i)] <= _GROUND_EPS_M
            still = on & (w[_ix(o, _K1_VZ, i)] <= 0.0)  # not lifting off: at rest on the ground
            sinking = on & (w[_ix(o, VEL0 + 2, i)] < 0.0)
            w[_ix(o, POS0 + 2, i)] = 0.0 if on else w[_ix(o, POS0 + 2, i)]
            w[_ix(o, VEL0 + 2, i)] = 0.0 if still | sinking else w[_ix(o, VEL0 + 2, i)]
            for j in range(2):
                w[_ix(o, VEL0 + j, i)] = 0.0 if still else w[_ix(o, VEL0 + j, i)]
            for j in range(3):
                w[_ix(o, RATE0 + j, i)] = 0.0 if still else w[_ix(o, RATE0 + j, i)]
    if has_box:
        for j in range(BODY_DIM):
            B[_B_X, j] += (h / 6.0) * B[_B_ACC, j]
    if has_box and rigid:
        norm = np.sqrt(B[_B_X, BODY_QUAT0] ** 2 + B[_B_X, BODY_QUAT0 + 1] ** 2 + B[_B_X, BODY_QUAT0 + 2] ** 2
                       + B[_B_X, BODY_QUAT0 + 3] ** 2)
        for j in range(4):
            B[_B_X, BODY_QUAT0 + j] /= norm
        _update_anchors(B, _B_X, body[2], body[3], body[5])


@njit(cache=True, error_model="numpy")
def _ground_point_box(B, b1_vz):
    """The ground projection of a point payload (as of a drone in _finish_substep)."""
    if B[_B_X, 2] <= _GROUND_EPS_M:
        B[_B_X, 2] = 0.0
        if B[_B_X, 5] < 0.0:
            B[_B_X, 5] = 0.0
        if b1_vz <= 0.0:
            B[_B_X, 3] = 0.0
            B[_B_X, 4] = 0.0
            B[_B_X, 5] = 0.0


@njit(cache=True, error_model="numpy")
def _pack(drones, rotor_n, rotor_state, ext_n, mass, inertia, arm, kappa, cd_area, hooked, hooks, l0, lag_decay,
          lag_mean):
    """w: each drone's state and parameters in its block's rows (see the row constants); spare lanes a still,
    untied unit body 1 m up."""
    n = drones.shape[0]
    nb = (n + _LANES - 1) // _LANES
    w = np.zeros(nb * _BLOCK)
    for m in range(nb * _LANES):
        o, i = (m // _LANES) * _BLOCK, m % _LANES
        if m >= n:
            w[_ix(o, QUAT0, i)], w[_ix(o, POS0 + 2, i)], w[_ix(o, _INV_MASS, i)] = 1.0, 1.0, 1.0
            for j in range(3):
                w[_ix(o, _INERTIA + j, i)], w[_ix(o, _INV_INERTIA + j, i)] = 1.0, 1.0
            continue
        for j in range(DRONE_DIM):
            w[_ix(o, _X + j, i)] = drones[m, j]
        for j in range(4):
            w[_ix(o, _CMD + j, i)], w[_ix(o, _ROTOR + j, i)] = rotor_n[m, j], rotor_state[m, j]
            w[_ix(o, _FLOWN + j, i)] = rotor_n[m, j]
        for j in range(3):
            w[_ix(o, _EXT + j, i)], w[_ix(o, _INERTIA + j, i)] = ext_n[m, j], inertia[m, j]
            w[_ix(o, _HOOK + j, i)], w[_ix(o, _INV_INERTIA + j, i)] = hooks[m, j], 1.0 / inertia[m, j]
        w[_ix(o, _INV_MASS, i)], w[_ix(o, _ARM, i)], w[_ix(o, _KAPPA, i)] = 1.0 / mass[m], arm[m], kappa[m]
        w[_ix(o, _CD_AREA, i)], w[_ix(o, _TIED, i)], w[_ix(o, _L0, i)] = cd_area[m], 1.0 if hooked[m] else 0.0, l0[m]
        w[_ix(o, _DECAY, i)], w[_ix(o, _MEAN, i)] = lag_decay[m], lag_mean[m]
    return w, nb


@njit(cache=True, error_model="numpy")
def _lag_rotors(w, nb):
    """Each rotor's force a substep on (first order toward its command, exactly) and its mean over the substep."""
    for b in range(nb):
        o = b * _BLOCK
        for j in range(4):
            for i in range(_LANES):
                command = w[_ix(o, _CMD + j, i)]
                gap = w[_ix(o, _ROTOR + j, i)] - command
                w[_ix(o, _FLOWN + j, i)] = command + gap * w[_ix(o, _MEAN, i)]
                w[_ix(o, _ROTOR + j, i)] = command + gap * w[_ix(o, _DECAY, i)]


@njit(cache=True, error_model="numpy")
def _wrenches(w, nb):
    """The _WRENCH rows from the flown rotor forces (once a substep with lagging rotors, else once a call)."""
    for b in range(nb):
        o = b * _BLOCK
        for i in range(_LANES):
            (w[_ix(o, _WRENCH, i)], w[_ix(o, _WRENCH + 1, i)], w[_ix(o, _WRENCH + 2, i)],
             w[_ix(o, _WRENCH + 3, i)]) = _wrench(w[_ix(o, _FLOWN, i)], w[_ix(o, _FLOWN + 1, i)],
                                                  w[_ix(o, _FLOWN + 2, i)], w[_ix(o, _FLOWN + 3, i)],
                                                  w[_ix(o, _ARM, i)], w[_ix(o, _KAPPA, i)])


@njit(cache=True, error_model="numpy")
def _after_first_stage(w, nb):
    """The rope and drag forces of the substep's start, summed over the call, and k1's vertical acceleration (the
    ground projection asks whether each drone was lifting off)."""
    for b in range(nb):
        o = b * _BLOCK
        for j in range(3):
            for i in range(_LANES):
                w[_ix(o, _ROPE_SUM + j, i)] += -w[_ix(o, _PULL + j, i)]
                w[_ix(o, _DRAG_SUM + j, i)] += w[_ix(o, _DRAG + j, i)]
        for i in range(_LANES):
            w[_ix(o, _K1_VZ, i)] = w[_ix(o, _ACC + VEL0 + 2, i)]


@njit(cache=True, error_model="numpy")
def clip_rotor_forces(rotor_n, max_n, out):
    """out = rotor_n (N, 4) [N] clipped to each drone's [0, max_n]; False (out unfinished) if one is not finite.
    (numpy's isfinite, all and clip take 15 us on 12 numbers: a tenth of a 3-drone tick.)"""
    for i in range(rotor_n.shape[0]):
        for j in range(4):
            f = rotor_n[i, j]
            if not np.isfinite(f):
                return False
            out[i, j] = min(max(f, 0.0), max_n[i])
    return True


@njit(cache=True, error_model="numpy")
def step_system(drones, box, rotor_n, ext_n, mass, inertia, arm, kappa, has_box, box_mass, hooked,
                l0, k, c, g, air, cd_area, dt, substeps, rope_mean_out, rope_end_out, drag_mean_out,
                has_lag, lag_decay, lag_mean, rotor_state, rigid, body):
    """Advance every body in place by `substeps` RK4 substeps of dt [s].

    drones (N, 13), box (13,) (cooplift.layout's payload body), rotor_n (N, 4) [N] commanded, ext_n (N, 3) [N; world
    ENU], per-drone params (N,) / (N, 3), hooked (N,) bool, l0 (N,) each rope's length [m].
    rigid: the box is a rigid body, body = (its principal inertia (3,) [kg m^2], each drone's hook (N, 3) [m; body
    frame], its hull's corners (V, 3) [m; body frame], the contact (k, c, mu) per corner, an external force on it
    (3,) [N; world ENU], where its corners stick (V, 3), updated in place); a point box ignores body, and its
    quaternion and rates stay as they are.
    rope_mean_out (N, 3) receives the rope force on each drone averaged over the interval,
    rope_end_out (N, 3) the rope force at its end [N; world ENU].
    has_lag: the rotors lag their commands (first order, per drone); rotor_state (N, 4) [N] is then each rotor's
    force, advanced in place exactly (lag_decay = exp(-dt / tau)), and each substep flies its exact mean over the
    substep (lag_mean = tau / dt (1 - lag_decay)), so no impulse is lost to the discretisation.
    """
    w, nb = _pack(drones, rotor_n, rotor_state, ext_n, mass, inertia, arm, kappa, cd_area, hooked, body[1], l0,
                  lag_decay, lag_mean)
    B = np.zeros((5, BODY_DIM))
    for j in range(BODY_DIM):
        B[_B_X, j] = B[_B_S1, j] = B[_B_S2, j] = box[j]
    h, b1_vz = dt, 0.0
    _wrenches(w, nb)
    for _ in range(substeps):
        if has_lag:
            _lag_rotors(w, nb)
            _wrenches(w, nb)
        for st in range(4):  # k1..k4: each stage's rows, step and weight in x + h/6 (k1 + 2 k2 + 2 k3 + k4)
            bs, bs_next = (_B_X if st == 0 else (_B_S1 if st % 2 else _B_S2)), (_B_S2 if st % 2 else _B_S1)
            a, wk = (0.5 * h if st < 2 else h), (2.0 if st == 1 or st == 2 else 1.0)
            if st == 0:
                pull = _stage_1(w, nb, B, bs, has_box, rigid, k, c, a, g, air)
                _after_first_stage(w, nb)
            elif st == 1:
                pull = _stage_2(w, nb, B, bs, has_box, rigid, k, c, a, g, air)
            elif st == 2:
                pull = _stage_3(w, nb, B, bs, has_box, rigid, k, c, a, g, air)
            else:  # (the drones' states move on in it: h / 6 their step)
                pull = _stage_4(w, nb, B, bs, has_box, rigid, k, c, h / 6.0, g, air)
            if has_box:
                f0, f1, f2, t0, t1, t2 = pull
                _box_rates(B, bs, rigid, box_mass, f0, f1, f2, t0, t1, t2, g, air, body)
                for j in range(BODY_DIM):
                    B[_B_ACC, j] = B[_B_DOT, j] if st == 0 else B[_B_ACC, j] + wk * B[_B_DOT, j]
                    B[bs_next, j] = B[_B_X, j] + a * B[_B_DOT, j]
                if st == 0:
                    b1_vz = B[_B_ACC, 5]
        _finish_substep(w, nb, B, h, has_box, rigid, body)
        if has_box and not rigid:
            _ground_point_box(B, b1_vz)
    if has_box:
        _pulls(w, nb, _X, B, _B_X, rigid, k, c)  # the ropes at the end of the call
    for m in range(drones.shape[0]):
        o, i = (m // _LANES) * _BLOCK, m % _LANES
        for j in range(DRONE_DIM):
            drones[m, j] = w[_ix(o, _X + j, i)]
        for j in range(4):
            rotor_state[m, j] = w[_ix(o, _ROTOR + j, i)]
        for j in range(3):
            rope_mean_out[m, j] = w[_ix(o, _ROPE_SUM + j, i)] / substeps
            drag_mean_out[m, j] = w[_ix(o, _DRAG_SUM + j, i)] / substeps
            rope_end_out[m, j] = -w[_ix(o, _PULL + j, i)] if has_box else 0.0
    for j in range(BODY_DIM):
        box[j] = B[_B_X, j]
