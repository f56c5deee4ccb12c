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
The kernels loop over substeps inside one compiled call so that per-call overhead is paid once per control tick.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from cooplift.state import BODY_DIM, BODY_QUAT0, BODY_RATE0, DRONE_DIM, POS0, QUAT0, RATE0, VEL0

_GROUND_EPS_M = 1e-12  # a body this close to z = 0 counts as touching


@njit(cache=True, error_model="numpy", inline="always")
def _thrust_dir(q0, q1, q2, q3):
    """Third column of R(q): the body z axis in world ENU."""
    return 2.0 * (q1 * q3 + q0 * q2), 2.0 * (q2 * q3 - q0 * q1), 1.0 - 2.0 * (q1 * q1 + q2 * q2)


@njit(cache=True, error_model="numpy")
def rope_forces(drones, box, hooked, l0, k, c, out_force):
    """Rope force on each drone [N; world ENU] into out_force (N, 3); returns the total force on the box (fx, fy, fz).

    drones (N, 13) states, box (6+,) state, hooked (N,) bool; l0 (N,) [m], k [N/m], c [N s/m].
    (body_rope_forces does this at hooks on a rigid body; called for a point payload with zero hooks it gives the
    same numbers, but 15 % slower physics at 3-64 drones in `bench sim`: the point keeps its own loop.)
    """
    fb0, fb1, fb2 = 0.0, 0.0, 0.0
    for i in range(drones.shape[0]):
        out_force[i, 0] = 0.0
        out_force[i, 1] = 0.0
        out_force[i, 2] = 0.0
        if not hooked[i]:
            continue
        dx = drones[i, POS0] - box[0]
        dy = drones[i, POS0 + 1] - box[1]
        dz = drones[i, POS0 + 2] - box[2]
        length = np.sqrt(dx * dx + dy * dy + dz * dz)
        if length <= l0[i]:
            continue  # slack: exactly zero
        ex, ey, ez = dx / length, dy / length, dz / length
        rate = ((drones[i, VEL0] - box[3]) * ex + (drones[i, VEL0 + 1] - box[4]) * ey
                + (drones[i, VEL0 + 2] - box[5]) * ez)
        tension = k * (length - l0[i]) + c * rate
        if tension <= 0.0:
            continue  # a rope cannot push
        out_force[i, 0] = -tension * ex
        out_force[i, 1] = -tension * ey
        out_force[i, 2] = -tension * ez
        fb0 += tension * ex
        fb1 += tension * ey
        fb2 += tension * ez
    return fb0, fb1, fb2


@njit(cache=True, error_model="numpy", inline="always")
def _rotate(q0, q1, q2, q3, x, y, z):
    """R(q) (x, y, z): a body vector in the world (q unit, w first)."""
    tx, ty, tz = 2.0 * (q2 * z - q3 * y), 2.0 * (q3 * x - q1 * z), 2.0 * (q1 * y - q2 * x)
    return x + q0 * tx + (q2 * tz - q3 * ty), y + q0 * ty + (q3 * tx - q1 * tz), z + q0 * tz + (q1 * ty - q2 * tx)


@njit(cache=True, error_model="numpy")
def body_rope_forces(drones, body, hooked, hooks, l0, k, c, out_force):
    """The ropes of a rigid payload: the force on each drone [N; world ENU] into out_force (N, 3); returns the
    total force on the body and its torque about the centre of mass, both world ENU: (fx, fy, fz, tx, ty, tz).

    body (13,) state (cooplift.layout), hooks (N, 3) each drone's hook [m; body frame], l0 (N,) [m]."""
    q0, q1, q2, q3 = body[BODY_QUAT0], body[BODY_QUAT0 + 1], body[BODY_QUAT0 + 2], body[BODY_QUAT0 + 3]
    wx, wy, wz = _rotate(q0, q1, q2, q3, body[BODY_RATE0], body[BODY_RATE0 + 1], body[BODY_RATE0 + 2])
    f0, f1, f2, t0, t1, t2 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    for i in range(drones.shape[0]):
        out_force[i, 0] = 0.0
        out_force[i, 1] = 0.0
        out_force[i, 2] = 0.0
        if not hooked[i]:
            continue
        rx, ry, rz = _rotate(q0, q1, q2, q3, hooks[i, 0], hooks[i, 1], hooks[i, 2])
        dx = drones[i, POS0] - body[0] - rx
        dy = drones[i, POS0 + 1] - body[1] - ry
        dz = drones[i, POS0 + 2] - body[2] - rz
        length = np.sqrt(dx * dx + dy * dy + dz * dz)
        if length <= l0[i]:
            continue
        ex, ey, ez = dx / length, dy / length, dz / length
        hvx, hvy, hvz = body[3] + wy * rz - wz * ry, body[4] + wz * rx - wx * rz, body[5] + wx * ry - wy * rx
        rate = (drones[i, VEL0] - hvx) * ex + (drones[i, VEL0 + 1] - hvy) * ey + (drones[i, VEL0 + 2] - hvz) * ez
        tension = k * (length - l0[i]) + c * rate
        if tension <= 0.0:
            continue
        fx, fy, fz = tension * ex, tension * ey, tension * ez
        out_force[i, 0], out_force[i, 1], out_force[i, 2] = -fx, -fy, -fz
        f0, f1, f2 = f0 + fx, f1 + fy, f2 + fz
        t0, t1, t2 = t0 + ry * fz - rz * fy, t1 + rz * fx - rx * fz, t2 + rx * fy - ry * fx
    return f0, f1, f2, t0, t1, t2


@njit(cache=True, error_model="numpy", inline="always")
def _corner(body, q0, q1, q2, q3, wx, wy, wz, vertex):
    """A corner of the body: its offset from the centre (world ENU), its position and its velocity."""
    rx, ry, rz = _rotate(q0, q1, q2, q3, vertex[0], vertex[1], vertex[2])
    vx, vy, vz = body[3] + wy * rz - wz * ry, body[4] + wz * rx - wx * rz, body[5] + wx * ry - wy * rx
    return rx, ry, rz, body[0] + rx, body[1] + ry, body[2] + rz, vx, vy, vz


@njit(cache=True, error_model="numpy")
def body_ground_forces(body, vertices, contact, anchors):
    """The ground's push and friction on a rigid payload's corners: (fx, fy, fz, tx, ty, tz), world ENU, the
    torque about the centre of mass. vertices (V, 3) [m; body frame]; contact (k [N/m], c [N s/m], mu) per corner;
    anchors (V, 3): where each corner in contact sticks to the ground (x, y [m], and 1 when it does).

    Each corner below the ground: a normal spring-damper N = k d - c v_z (N >= 0); and friction as a tangential
    spring-damper to its anchor, -k (p - a) - c v, at most mu N (beyond, it slides: update_anchors moves the anchor).
    A stuck corner does not creep; regularised Coulomb friction (-mu N v / sqrt(v^2 + eps^2)) did, and at 1 ms
    its stiffness at rest (mu N / eps) made RK4 unstable for any eps that kept the creep small."""
    q0, q1, q2, q3 = body[BODY_QUAT0], body[BODY_QUAT0 + 1], body[BODY_QUAT0 + 2], body[BODY_QUAT0 + 3]
    wx, wy, wz = _rotate(q0, q1, q2, q3, body[BODY_RATE0], body[BODY_RATE0 + 1], body[BODY_RATE0 + 2])
    k, c, mu = contact[0], contact[1], contact[2]
    f0, f1, f2, t0, t1, t2 = 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    for j in range(vertices.shape[0]):
        rx, ry, rz, px, py, pz, vx, vy, vz = _corner(body, q0, q1, q2, q3, wx, wy, wz, vertices[j])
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
def update_anchors(body, vertices, contact, anchors):
    """After a substep: a corner that touches the ground sticks where it is (if it did not), one whose spring
    pulls harder than mu k d lets its anchor slide to that limit, and one in the air lets go."""
    q0, q1, q2, q3 = body[BODY_QUAT0], body[BODY_QUAT0 + 1], body[BODY_QUAT0 + 2], body[BODY_QUAT0 + 3]
    wx, wy, wz = _rotate(q0, q1, q2, q3, body[BODY_RATE0], body[BODY_RATE0 + 1], body[BODY_RATE0 + 2])
    k, c, mu = contact[0], contact[1], contact[2]
    for j in range(vertices.shape[0]):
        _, _, _, px, py, pz, _, _, vz = _corner(body, q0, q1, q2, q3, wx, wy, wz, vertices[j])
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
def _body_derivative(body, mass, inertia, f0, f1, f2, t0, t1, t2, g, out):
    """d/dt of a rigid payload's state (13,) under a force and a torque about its centre (world ENU)."""
    q0, q1, q2, q3 = body[BODY_QUAT0], body[BODY_QUAT0 + 1], body[BODY_QUAT0 + 2], body[BODY_QUAT0 + 3]
    wx, wy, wz = body[BODY_RATE0], body[BODY_RATE0 + 1], body[BODY_RATE0 + 2]
    for j in range(3):
        out[j] = body[3 + j]
    out[3] = f0 / mass
    out[4] = f1 / mass
    out[5] = f2 / mass - g
    out[BODY_QUAT0] = 0.5 * (-q1 * wx - q2 * wy - q3 * wz)
    out[BODY_QUAT0 + 1] = 0.5 * (q0 * wx + q2 * wz - q3 * wy)
    out[BODY_QUAT0 + 2] = 0.5 * (q0 * wy - q1 * wz + q3 * wx)
    out[BODY_QUAT0 + 3] = 0.5 * (q0 * wz + q1 * wy - q2 * wx)
    mx, my, mz = _rotate(q0, -q1, -q2, -q3, t0, t1, t2)  # the torque in body axes
    jx, jy, jz = inertia[0], inertia[1], inertia[2]
    out[BODY_RATE0] = (mx - (wy * jz * wz - wz * jy * wy)) / jx
    out[BODY_RATE0 + 1] = (my - (wz * jx * wx - wx * jz * wz)) / jy
    out[BODY_RATE0 + 2] = (mz - (wx * jy * wy - wy * jx * wx)) / jz


@njit(cache=True, error_model="numpy")
def drone_derivative(x, rotor_n, mass, inertia, arm, kappa, force_n, g, out):
    """Time derivative (13,) of one drone state x (13,) under rotor forces (4,) and an external force (3,) [N]."""
    _drone_derivative(x, rotor_n, mass, inertia, arm, kappa, force_n[0], force_n[1], force_n[2], g, out)


@njit(cache=True, error_model="numpy", inline="always")
def _drone_derivative(x, rotor_n, mass, inertia, arm, kappa, fx, fy, fz, g, out):
    q0, q1, q2, q3 = x[QUAT0], x[QUAT0 + 1], x[QUAT0 + 2], x[QUAT0 + 3]
    wx, wy, wz = x[RATE0], x[RATE0 + 1], x[RATE0 + 2]
    f1, f2, f3, f4 = rotor_n[0], rotor_n[1], rotor_n[2], rotor_n[3]
    thrust = f1 + f2 + f3 + f4
    bx, by, bz = _thrust_dir(q0, q1, q2, q3)
    for j in range(3):
        out[POS0 + j] = x[VEL0 + j]
    out[VEL0] = (thrust * bx + fx) / mass
    out[VEL0 + 1] = (thrust * by + fy) / mass
    out[VEL0 + 2] = (thrust * bz + fz) / mass - g
    out[QUAT0] = 0.5 * (-q1 * wx - q2 * wy - q3 * wz)
    out[QUAT0 + 1] = 0.5 * (q0 * wx + q2 * wz - q3 * wy)
    out[QUAT0 + 2] = 0.5 * (q0 * wy - q1 * wz + q3 * wx)
    out[QUAT0 + 3] = 0.5 * (q0 * wz + q1 * wy - q2 * wx)
    mx = arm * (f1 - f2 - f3 + f4)
    my = arm * (-f1 - f2 + f3 + f4)
    mz = kappa * (f1 - f2 + f3 - f4)
    jx, jy, jz = inertia[0], inertia[1], inertia[2]
    out[RATE0] = (mx - (wy * jz * wz - wz * jy * wy)) / jx
    out[RATE0 + 1] = (my - (wz * jx * wx - wx * jz * wz)) / jy
    out[RATE0 + 2] = (mz - (wx * jy * wy - wy * jx * wx)) / jz


@njit(cache=True, error_model="numpy", inline="always")
def _drag(v0, v1, v2, air, cd_area):
    """Aerodynamic drag 0.5 rho CdA |w - v| (w - v) of a body moving at v in the wind air[0:3] [N; world ENU]."""
    if air[3] == 0.0 or cd_area == 0.0:  # (no air, or nothing for it to act on: no square root per body)
        return 0.0, 0.0, 0.0
    r0, r1, r2 = air[0] - v0, air[1] - v1, air[2] - v2
    q = 0.5 * air[3] * cd_area * np.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    return q * r0, q * r1, q * r2


@njit(cache=True, error_model="numpy", inline="always")
def _system_derivative(drones, box, rotor_n, ext_n, mass, inertia, arm, kappa, has_box, box_mass, hooked,
                       l0, k, c, g, air, cd_area, rigid, body, d_out, b_out, rope_out, drag_out):
    """Derivative of every body; ground contact holds resting bodies. rope_out (N, 3) receives the rope forces,
    drag_out (N, 3) the wind's drag on each drone. air: wind velocity (3) [m/s], air density [kg/m^3], the box's
    drag area [m^2]; cd_area (N,) the drones' drag areas [m^2]. rigid: the box is a rigid body, `body` its
    parameters (see step_system)."""
    n = drones.shape[0]
    fb0, fb1, fb2 = 0.0, 0.0, 0.0
    if has_box and rigid:
        inertia_b, hooks, vertices, contact, push, anchors = body
        fb0, fb1, fb2, t0, t1, t2 = body_rope_forces(drones, box, hooked, hooks, l0, k, c, rope_out)
        g0, g1, g2, s0, s1, s2 = body_ground_forces(box, vertices, contact, anchors)
        d0, d1, d2 = _drag(box[3], box[4], box[5], air, air[4])
        _body_derivative(box, box_mass, inertia_b, fb0 + g0 + d0 + push[0], fb1 + g1 + d1 + push[1],
                         fb2 + g2 + d2 + push[2], t0 + s0, t1 + s1, t2 + s2, g, b_out)
    elif has_box:
        fb0, fb1, fb2 = rope_forces(drones, box, hooked, l0, k, c, rope_out)
        d0, d1, d2 = _drag(box[3], box[4], box[5], air, air[4])
        fb0, fb1, fb2 = fb0 + d0, fb1 + d1, fb2 + d2
    else:
        rope_out[:, :] = 0.0
    for i in range(n):
        drag_out[i, 0], drag_out[i, 1], drag_out[i, 2] = _drag(drones[i, VEL0], drones[i, VEL0 + 1],
                                                               drones[i, VEL0 + 2], air, cd_area[i])
        _drone_derivative(drones[i], rotor_n[i], mass[i], inertia[i], arm[i], kappa[i],
                          rope_out[i, 0] + ext_n[i, 0] + drag_out[i, 0], rope_out[i, 1] + ext_n[i, 1] + drag_out[i, 1],
                          rope_out[i, 2] + ext_n[i, 2] + drag_out[i, 2], g, d_out[i])
        if drones[i, POS0 + 2] <= _GROUND_EPS_M and d_out[i, VEL0 + 2] <= 0.0 and drones[i, VEL0 + 2] <= 0.0:
            d_out[i, :] = 0.0  # resting on the ground: the normal force and friction hold the drone
    if has_box and not rigid:
        for j in range(3):
            b_out[j] = box[3 + j]
        b_out[3] = fb0 / box_mass
        b_out[4] = fb1 / box_mass
        b_out[5] = fb2 / box_mass - g
        if box[2] <= _GROUND_EPS_M and b_out[5] <= 0.0 and box[5] <= 0.0:
            b_out[:] = 0.0


@njit(cache=True, error_model="numpy")
def _ground(drones, box, has_box, d_dot, b_dot):  # (has_box: a point box; a rigid one has its corners' contact)
    """Project onto z >= 0: no penetration, no sinking velocity; bodies that rest are held still."""
    for i in range(drones.shape[0]):
        if drones[i, POS0 + 2] <= _GROUND_EPS_M:
            drones[i, POS0 + 2] = 0.0
            if drones[i, VEL0 + 2] < 0.0:
                drones[i, VEL0 + 2] = 0.0
            if d_dot[i, VEL0 + 2] <= 0.0:  # not lifting off: at rest on the ground
                for j in range(3):
                    drones[i, VEL0 + j] = 0.0
                    drones[i, RATE0 + j] = 0.0
    if has_box and box[2] <= _GROUND_EPS_M:
        box[2] = 0.0
        if box[5] < 0.0:
            box[5] = 0.0
        if b_dot[5] <= 0.0:
            box[3] = 0.0
            box[4] = 0.0
            box[5] = 0.0


@njit(cache=True, error_model="numpy", inline="always")
def _axpy(x, a, d, out):
    """out = x + a d, elementwise over arrays of the same shape, without temporaries."""
    xf, df, of = x.reshape(-1), d.reshape(-1), out.reshape(-1)
    for j in range(xf.size):
        of[j] = xf[j] + a * df[j]


@njit(cache=True, error_model="numpy", inline="always")
def _rk4_combine(x, h, k1, k2, k3, k4):
    """x += h/6 (k1 + 2 k2 + 2 k3 + k4) in place."""
    xf, f1, f2, f3, f4 = x.reshape(-1), k1.reshape(-1), k2.reshape(-1), k3.reshape(-1), k4.reshape(-1)
    for j in range(xf.size):
        xf[j] += (h / 6.0) * (f1[j] + 2.0 * f2[j] + 2.0 * f3[j] + f4[j])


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
    n = drones.shape[0]
    k1 = np.empty((n, DRONE_DIM))
    k2 = np.empty_like(k1)
    k3 = np.empty_like(k1)
    k4 = np.empty_like(k1)
    tmp = np.empty_like(k1)
    b1 = np.zeros(BODY_DIM)
    b2 = np.zeros(BODY_DIM)
    b3 = np.zeros(BODY_DIM)
    b4 = np.zeros(BODY_DIM)
    btmp = box.copy()
    rope = np.zeros((n, 3))
    drag = np.zeros((n, 3))
    rope_mean_out[:, :] = 0.0
    drag_mean_out[:, :] = 0.0
    h = dt
    flown = rotor_n.copy() if has_lag else rotor_n
    for _ in range(substeps):
        if has_lag:
            for i in range(n):
                for j in range(4):
                    gap = rotor_state[i, j] - rotor_n[i, j]
                    flown[i, j] = rotor_n[i, j] + gap * lag_mean[i]
                    rotor_state[i, j] = rotor_n[i, j] + gap * lag_decay[i]
        _system_derivative(drones, box, flown, ext_n, mass, inertia, arm, kappa, has_box, box_mass, hooked,
                           l0, k, c, g, air, cd_area, rigid, body, k1, b1, rope, drag)
        rope_mean_out += rope
        drag_mean_out += drag
        _axpy(drones, 0.5 * h, k1, tmp)
        _axpy(box, 0.5 * h, b1, btmp)
        _system_derivative(tmp, btmp, flown, ext_n, mass, inertia, arm, kappa, has_box, box_mass, hooked,
                           l0, k, c, g, air, cd_area, rigid, body, k2, b2, rope, drag)
        _axpy(drones, 0.5 * h, k2, tmp)
        _axpy(box, 0.5 * h, b2, btmp)
        _system_derivative(tmp, btmp, flown, ext_n, mass, inertia, arm, kappa, has_box, box_mass, hooked,
                           l0, k, c, g, air, cd_area, rigid, body, k3, b3, rope, drag)
        _axpy(drones, h, k3, tmp)
        _axpy(box, h, b3, btmp)
        _system_derivative(tmp, btmp, flown, ext_n, mass, inertia, arm, kappa, has_box, box_mass, hooked,
                           l0, k, c, g, air, cd_area, rigid, body, k4, b4, rope, drag)
        _rk4_combine(drones, h, k1, k2, k3, k4)
        if has_box:
            _rk4_combine(box, h, b1, b2, b3, b4)
        for i in range(n):
            norm = np.sqrt(drones[i, QUAT0] ** 2 + drones[i, QUAT0 + 1] ** 2 + drones[i, QUAT0 + 2] ** 2
                           + drones[i, QUAT0 + 3] ** 2)
            for j in range(4):
                drones[i, QUAT0 + j] /= norm
        if has_box and rigid:
            norm = np.sqrt(box[BODY_QUAT0] ** 2 + box[BODY_QUAT0 + 1] ** 2 + box[BODY_QUAT0 + 2] ** 2
                           + box[BODY_QUAT0 + 3] ** 2)
            for j in range(4):
                box[BODY_QUAT0 + j] /= norm
            update_anchors(box, body[2], body[3], body[5])
        _ground(drones, box, has_box and not rigid, k1, b1)
    rope_mean_out /= substeps
    drag_mean_out /= substeps
    if has_box and rigid:
        body_rope_forces(drones, box, hooked, body[1], l0, k, c, rope_end_out)
    elif has_box:
        rope_forces(drones, box, hooked, l0, k, c, rope_end_out)
    else:
        rope_end_out[:, :] = 0.0
