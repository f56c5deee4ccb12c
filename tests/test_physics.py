"""The physics (cooplift/physics.py): hover, free fall, signs, quaternion norm, ropes, ground, linear-model mismatch."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cooplift.agents.model import hover_input, hover_model
from cooplift.physics import drone_derivative, rope_forces
from cooplift.scenario import Payload, Vehicle
from cooplift.state import POS, QUAT, RATE, VEL, drone_at_rest, from_linear, to_linear
from cooplift.world import World

G = 9.81
V = Vehicle()


def lone_drone(z=1.0, vehicle=V, payload=None, dt=0.1):
    world = World(dt, 0.001, G, payload)
    world.add_drone("a", vehicle, (0.0, 0.0, z))
    return world


def test_hover_is_still():
    world = lone_drone()
    for _ in range(100):  # 10 s
        world.step(world.hover_forces_n())
    x = world.state("a")
    assert np.abs(x[POS] - (0, 0, 1)).max() < 1e-9
    assert np.abs(x[VEL]).max() < 1e-9 and np.abs(x[RATE]).max() < 1e-12


def test_free_fall_matches_half_g_t_squared():
    world = lone_drone(z=100.0)
    for k in range(1, 31):
        world.step(np.zeros((1, 4)))
        t = 0.1 * k
        assert world.state("a")[2] == pytest.approx(100.0 - 0.5 * G * t * t, abs=1e-9)
        assert world.state("a")[5] == pytest.approx(-G * t, abs=1e-9)


@pytest.mark.parametrize("rotors,axis", [((0, 3), 0), ((2, 3), 1), ((0, 2), 2)], ids=["roll", "pitch", "yaw"])
def test_more_thrust_on_paper_rotors_gives_expected_angular_acceleration(rotors, axis):
    """Eq. (3): rotors 1 & 4 (+y side) roll +, rotors 3 & 4 (-x side) pitch +, rotors 1 & 3 yaw + (kappa)."""
    u = hover_input(V, G)
    du = 0.01
    for r in rotors:
        u[r] += du
    out = np.zeros(13)
    drone_derivative(drone_at_rest((0, 0, 1)), u, V.mass, np.array(V.inertia), V.arm, V.kappa, np.zeros(3), G, out)
    lever = V.kappa if axis == 2 else V.arm
    expected = np.zeros(3)
    expected[axis] = 2 * lever * du / V.inertia[axis]
    np.testing.assert_allclose(out[RATE], expected, rtol=1e-12, atol=1e-12)


def test_positive_roll_pushes_towards_minus_y_and_pitch_towards_plus_x():
    for euler, expect in (((0.1, 0.0, 0.0), (0, -1)), ((0.0, 0.1, 0.0), (1, 0))):
        x = from_linear(np.r_[0, 0, 1, 0, 0, 0, euler, 0, 0, 0])
        out = np.zeros(13)
        drone_derivative(x, hover_input(V, G), V.mass, np.array(V.inertia), V.arm, V.kappa, np.zeros(3), G, out)
        assert np.sign(out[3]) == expect[0] and np.sign(out[4]) == expect[1]


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.0, 0.15), min_size=4, max_size=4), st.lists(st.floats(-20, 20), min_size=3, max_size=3))
def test_quaternion_stays_unit_under_random_inputs(rotor, rates):
    world = lone_drone(z=50.0)
    x = world.states[0]
    x[RATE] = rates
    for _ in range(5):
        world.step(np.array([rotor]))
        assert abs(np.linalg.norm(world.states[0, QUAT]) - 1.0) < 1e-12
        assert np.all(np.isfinite(world.states))


def _rope(drone_pos, drone_vel, box_pos, box_vel, l0=1.0, k=0.11, c=0.0222):
    d = np.zeros((1, 13))
    d[0, POS], d[0, VEL], d[0, 6] = drone_pos, drone_vel, 1.0
    box = np.r_[box_pos, box_vel].astype(float)
    out = np.zeros((1, 3))
    fb = np.array(rope_forces(d, box, np.array([True]), np.array([l0]), k, c, out))
    return out[0], fb


def test_slack_rope_gives_exactly_zero():
    f, fb = _rope((0, 0, 1.5), (0, 0, 3.0), (0, 0, 0.6), (0, 0, -2.0))
    assert np.all(f == 0.0) and np.all(fb == 0.0)


def test_taut_rope_is_hooke_plus_damping_along_the_rope_equal_and_opposite():
    drone, box = np.array([0.3, 0.4, 2.0]), np.array([0.0, 0.0, 0.8])
    vd, vb = np.array([0.5, -0.2, 0.3]), np.array([0.1, 0.4, -0.1])
    f, fb = _rope(drone, vd, box, vb)
    d = drone - box
    length = np.linalg.norm(d)
    e = d / length
    tension = 0.11 * (length - 1.0) + 0.0222 * np.dot(vd - vb, e)
    np.testing.assert_allclose(f, -tension * e, rtol=1e-13)
    np.testing.assert_allclose(fb, -f, rtol=1e-13)
    # damping acts only along the rope: a relative velocity across the rope changes nothing
    across = np.cross(e, [0, 0, 1.0])
    f2, _ = _rope(drone, vd + across, box, vb)
    np.testing.assert_allclose(f2, f, rtol=1e-12)


def test_rope_never_pushes():
    f, _ = _rope((0, 0, 2.05), (0, 0, -10.0), (0, 0, 1.0), (0, 0, 0))
    assert np.all(f == 0.0)


@pytest.mark.parametrize("stiffness", [0.11, 1.1], ids=["paper", "10x stiffer"])
def test_bouncing_box_keeps_its_energy_without_damping(stiffness):
    """A box on an undamped rope below a fixed anchor (a drone of 1000 kg hovering): energy within 0.5 % over 10 s."""
    payload = Payload(mass=0.01, start=(0.0, 0.0, 1.0), rope_length=1.0, rope_stiffness=stiffness, rope_damping=0.0)
    anchor = Vehicle(mass=1000.0, inertia=(1.0, 1.0, 2.0), max_rotor_force=1e4)
    world = World(0.1, 0.001, G, payload)
    world.add_drone("anchor", anchor, (0.0, 0.0, 3.0), hooked=True)
    world.box[2] = 1.5  # start stretched 0.5 m: it bounces, going slack near the top

    def energy():
        stretch = max(np.linalg.norm(world.states[0, POS] - world.box[:3]) - 1.0, 0.0)
        return 0.5 * 0.01 * world.box[3:].dot(world.box[3:]) + 0.01 * G * world.box[2] + 0.5 * stiffness * stretch**2

    e0 = energy()
    zs = []
    for _ in range(100):
        world.step(world.hover_forces_n())
        zs.append(world.box[2])
        assert abs(energy() - e0) <= 0.005 * abs(e0)
    assert max(zs) - min(zs) > 0.1  # it really bounced


def test_drone_with_zero_thrust_rests_on_the_ground():
    world = lone_drone(z=0.0)
    for _ in range(20):
        world.step(np.zeros((1, 4)))
    x = world.state("a")
    assert x[2] == 0.0 and np.all(x[VEL] == 0.0) and np.all(x[RATE] == 0.0)


def test_falling_drone_lands_without_penetrating_or_sinking():
    world = lone_drone(z=0.5)
    for _ in range(20):
        world.step(np.zeros((1, 4)))
        assert world.state("a")[2] >= 0.0
    x = world.state("a")
    assert x[2] == 0.0 and np.all(x[VEL] == 0.0)


def test_box_leaves_the_ground_only_once_the_ropes_carry_its_weight():
    payload = Payload(mass=0.01, start=(0.0, 0.0, 0.0))
    lifter = Vehicle(mass=1.0, inertia=(1e-3, 1e-3, 2e-3), max_rotor_force=100.0)  # rises at a steady 0.05 m/s^2
    world = World(0.1, 0.001, G, payload)
    world.add_drone("lift", lifter, (0.0, 0.0, 0.9), hooked=True)
    forces = np.full((1, 4), lifter.mass * (G + 0.05) / 4)
    weight = payload.mass * G
    lifted_at = None
    for _ in range(200):
        r = world.step(forces)
        pull = -r.rope_force_mean_n[0, 2]  # the rope's upward pull on the box
        if lifted_at is None and world.box[2] > 0.0:
            lifted_at = pull
        if lifted_at is None:
            assert world.box[2] == 0.0 and world.box[5] == 0.0
            assert pull < weight * 1.01
    assert lifted_at is not None and lifted_at == pytest.approx(weight, rel=0.05)


def test_world_add_and_remove_between_ticks():
    world = World(0.1, 0.001, G, Payload())
    world.add_drone("a", V, (0.0, 0.0, 1.0))
    world.step(world.hover_forces_n())
    world.add_drone("b", V, (1.0, 0.0, 0.0))
    assert world.ids == ["a", "b"] and world.states.shape == (2, 13)
    world.step(world.hover_forces_n())
    assert world.state("a")[2] == pytest.approx(1.0, abs=1e-9) and world.state("b")[2] == 0.0
    last = world.remove_drone("a")
    assert last[2] == pytest.approx(1.0, abs=1e-9) and world.ids == ["b"]
    with pytest.raises(ValueError):
        world.add_drone("b", V, (0.0, 0.0, 0.0))
    world.hook("b")
    assert world.is_hooked("b")


def _open_loop_mismatch(method: str) -> tuple[float, float, float]:
    """3 s of one input sequence (roll then pitch doublets while climbing) through the nonlinear world and the
    linear model; returns (max position error [m], max angle error [rad], max tilt [rad])."""
    dt = 0.1
    model = hover_model(V, G, dt, method)
    world = lone_drone(z=1.0, dt=dt)
    u0 = hover_input(V, G)
    x_lin = to_linear(world.state("a"))
    err_pos = err_ang = tilt = 0.0
    for k in range(30):
        phase = k // 5
        d = 4e-5 * (1, -1, -1, 1, 0, 0)[phase]
        e = 4e-5 * (0, 0, 1, -1, -1, 1)[phase]
        u = u0 + np.array([d - e, -d - e, -d + e, d + e]) + 0.001
        world.step(u[None, :])
        x_lin = model.step(x_lin, u)
        x_nl = to_linear(world.state("a"))
        tilt = max(tilt, np.abs(x_nl[6:8]).max())
        err_pos = max(err_pos, np.linalg.norm(x_nl[0:3] - x_lin[0:3]))
        err_ang = max(err_ang, np.abs(x_nl[6:9] - x_lin[6:9]).max())
    return err_pos, err_ang, tilt


def test_linear_model_tracks_nonlinear_while_angles_are_small():
    """Paper II-C, same 3 s input from hover through both models (dt 0.1).

    The small-angle model drops the second-order terms of the tilt th: the thrust loses (1 - cos th) <= th^2 / 2 of g
    vertically (the lateral term sin th - th is third order). Over T = 3 s that bounds the position error by
    0.5 * g * th_max^2 / 2 * T^2 (0.15 m at the ~4.7 deg this sequence reaches); the angles themselves are exact up
    to the Euler-rate vs body-rate difference, second order as well (assert 0.5 deg). Exact ZOH must also beat the
    paper's forward Euler, which misses by 11-13 cm in its own figure.
    """
    err_pos, err_ang, tilt = _open_loop_mismatch("zoh")
    assert np.rad2deg(tilt) > 4  # the sequence really tilts the drone
    assert err_pos <= 0.5 * G * tilt**2 / 2 * 3.0**2
    assert err_ang < np.deg2rad(0.5)
    euler_pos, _, _ = _open_loop_mismatch("euler")
    assert err_pos < 0.5 * euler_pos


def test_a_lagging_rotor_follows_its_command_as_a_first_order_lag_and_loses_no_impulse():
    """[vehicle] motor_time_constant_s: from still rotors, a step command gives F (1 - exp(-t / tau)) exactly, and a
    level drone in the air gains the velocity of that force's integral (the substeps fly its exact mean)."""
    import math

    from cooplift.scenario import Vehicle
    from cooplift.state import VEL0

    tau, u, t = 0.04, 0.12, 0.3
    w, v = World(0.1, 0.001), Vehicle(motor_time_constant_s=tau)
    x = np.zeros(13)
    x[2], x[6] = 5.0, 1.0
    w.add_drone("a", v, (0.0, 0.0, 5.0), state=x)
    assert w.rotor_forces_n[0] == pytest.approx([v.mass * 9.81 / 4] * 4)  # a drone added in the air: holding up
    w.rotor_forces_n[:] = 0.0
    for _ in range(3):
        w.step(np.full((1, 4), u))
    assert w.rotor_forces_n[0] == pytest.approx([u * (1 - math.exp(-t / tau))] * 4, rel=1e-12)
    impulse_n_s = 4 * u * (t - tau * (1 - math.exp(-t / tau)))
    assert w.states[0, VEL0 + 2] == pytest.approx(impulse_n_s / v.mass - 9.81 * t, rel=1e-12)


def test_without_a_motor_lag_the_rotors_give_their_command_at_once_and_a_mixed_team_lags_only_where_asked():
    from cooplift.scenario import Vehicle

    w = World(0.1, 0.001)
    w.add_drone("fast", Vehicle(), (0.0, 0.0, 0.0))
    w.add_drone("slow", Vehicle(motor_time_constant_s=0.05), (1.0, 0.0, 0.0))
    w.step(np.full((2, 4), 0.1))
    assert list(w.rotor_forces_n[0]) == [0.1] * 4 and 0.0 < w.rotor_forces_n[1, 0] < 0.1
    alone = World(0.1, 0.001)
    alone.add_drone("fast", Vehicle(), (0.0, 0.0, 0.0))
    alone.step(np.full((1, 4), 0.1))
    assert np.array_equal(alone.states[0], w.states[0])  # the lagging neighbour changes nothing of the other's


# --- the compiled kernel against the equations written plainly ----------------------------------------------------
# The kernel runs the drones in SIMD blocks of eight (cooplift/physics.py): eleven drones span two blocks and leave
# five spare lanes, so that a drone read from a neighbour's lane, a block's offset off by one or a spare lane's
# result kept would show here.

def _plain_rk4(drones, box, rotors_n, ext_n, vehicles, payload, tied, wind, rho, substeps, dt, g):
    """The system of cooplift/physics.py's docstring, one substep at a time with drone_derivative and rope_forces
    (a point payload, every body in the air): the reference the kernel must agree with."""
    n = len(drones)
    l0, k, c = np.full(n, payload.rope_length), payload.rope_stiffness, payload.rope_damping

    def rates(x, b):
        rope, dx, db = np.zeros((n, 3)), np.zeros_like(x), np.zeros(6)
        pull = -np.array(rope_forces(x, b, tied, l0, k, c, rope))
        for i, v in enumerate(vehicles):
            air = wind - x[i, VEL]
            drag = 0.5 * rho * v.cd_area_m2 * np.linalg.norm(air) * air
            drone_derivative(x[i], rotors_n[i], v.mass, np.array(v.inertia), v.arm, v.kappa, rope[i] + ext_n[i] + drag,
                             g, dx[i])
        box_air = wind - b[3:6]
        db[:3], db[3:6] = b[3:6], (-pull + 0.5 * rho * payload.cd_area_m2 * np.linalg.norm(box_air) * box_air) \
            / payload.mass - np.array([0.0, 0.0, g])
        return dx, db

    x, b = drones.copy(), box[:6].copy()
    for _ in range(substeps):
        k1 = rates(x, b)
        k2 = rates(x + 0.5 * dt * k1[0], b + 0.5 * dt * k1[1])
        k3 = rates(x + 0.5 * dt * k2[0], b + 0.5 * dt * k2[1])
        k4 = rates(x + dt * k3[0], b + dt * k3[1])
        x = x + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        b = b + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        x[:, QUAT] /= np.linalg.norm(x[:, QUAT], axis=1, keepdims=True)
    return x, b


def _eleven_in_the_wind(payload):
    rng = np.random.default_rng(7)
    world = World(0.1, 0.001, G, payload, air_density=1.2, hooks=11)
    vehicles = [Vehicle(mass=0.03 + 0.002 * i, arm=0.033 + 0.001 * i) for i in range(11)]
    for i, v in enumerate(vehicles):
        a = 2 * np.pi * i / 11
        state = drone_at_rest((1.1 * np.cos(a), 1.1 * np.sin(a), 1.5 + 0.05 * i))
        state[VEL] = 0.2 * rng.standard_normal(3)
        state[RATE] = 0.3 * rng.standard_normal(3)
        world.add_drone(f"d{i}", v, state[POS], state=state, hooked=payload is not None and i % 4 != 3)
    rotors = np.array([v.mass * G / 4 * (1.0 + 0.1 * rng.standard_normal(4)) for v in vehicles])
    return world, vehicles, rotors, 0.01 * rng.standard_normal((11, 3)), np.array([1.5, -0.5, 0.2])


def test_the_kernel_flies_the_equations_of_motion_as_a_plain_rk4_does():
    payload = Payload(mass=0.05, start=(0.0, 0.0, 0.9))
    world, vehicles, rotors, ext, wind = _eleven_in_the_wind(payload)
    world.body[3:6] = (0.1, -0.2, 0.05)
    tied = np.array([world.is_hooked(i) for i in world.ids])
    expected_x, expected_box = _plain_rk4(world.states, world.body, rotors, ext, vehicles, payload, tied, wind, 1.2,
                                          world.substeps, world.physics_dt, G)
    result = world.step(rotors, external_force_n=ext, wind_m_s=wind)
    np.testing.assert_allclose(world.states, expected_x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(world.box, expected_box, rtol=0, atol=1e-12)
    end_rope = np.zeros((11, 3))
    rope_forces(world.states, world.body, tied, np.full(11, payload.rope_length), payload.rope_stiffness,
                payload.rope_damping, end_rope)
    np.testing.assert_allclose(result.rope_force_n, end_rope, rtol=0, atol=1e-15)
    assert np.abs(result.rope_force_n[tied]).min() > 0 and not result.rope_force_n[~tied].any()  # taut, and untied


def test_a_drone_in_a_team_flies_exactly_as_it_would_alone():
    """Without a payload the drones do not meet: each one's lane in its block gives what a world of its own gives,
    to the last bit."""
    world, vehicles, rotors, ext, wind = _eleven_in_the_wind(None)
    starts = world.states.copy()
    for _ in range(3):
        world.step(rotors, external_force_n=ext, wind_m_s=wind)
    for i, v in enumerate(vehicles):
        alone = World(0.1, 0.001, G, None, air_density=1.2)
        alone.add_drone("solo", v, starts[i, POS], state=starts[i])
        for _ in range(3):
            alone.step(rotors[i:i + 1], external_force_n=ext[i:i + 1], wind_m_s=wind)
        np.testing.assert_array_equal(alone.states[0], world.states[i])
