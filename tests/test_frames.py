"""bridge.frames: ENU/FLU <-> NED/FRD conversions, thrust normalisation and the attitude setpoint (pure math)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cooplift.bridge.frames import (
    IGNORE_BODY_RATES,
    AttitudeSetpoint,
    attitude_setpoint,
    enu_to_ned,
    euler_enu_to_ned,
    euler_ned_to_enu,
    flu_to_frd,
    frd_to_flu,
    ned_to_enu,
    normalized_thrust,
    quat_enu_flu_to_ned_frd,
    quat_ned_frd_to_enu_flu,
    setpoint_to_enu,
    thrust_force_n,
)
from cooplift.state import euler_to_quat, quat_to_rotation

PROPS = settings(max_examples=200, deadline=None)

T_ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
B_FRD_TO_FLU = np.diag([1.0, -1.0, -1.0])
X_BODY = np.array([1.0, 0.0, 0.0])

finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
unit = st.floats(-1.0, 1.0)
quat = (
    st.tuples(unit, unit, unit, unit)
    .filter(lambda q: np.linalg.norm(q) > 0.1)
    .map(lambda q: np.array(q) / np.linalg.norm(q))
)
angle = st.floats(-math.pi, math.pi, exclude_max=True)
tilt = st.floats(-math.radians(80), math.radians(80))  # away from gimbal lock
rpy_enu = st.tuples(angle, tilt, angle).map(np.array)
mass = st.floats(1e-3, 1e3)
gravity = st.floats(1.0, 30.0)
hover = st.floats(0.05, 1.0)


def wrap(a):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def same_rotation(q1, q2, tol=1e-9) -> bool:
    """q1 and q2 are the same rotation: equal up to sign."""
    return abs(abs(float(np.dot(q1, q2))) - 1.0) < tol


def rot_zyx(rpy) -> np.ndarray:
    """Rz(yaw) @ Ry(pitch) @ Rx(roll), written out independently of cooplift.state."""
    r, p, y = rpy
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def euler_of_rotation(R) -> np.ndarray:
    """(roll, pitch, yaw) of a Z-Y-X rotation matrix (the standard formula)."""
    return np.array([math.atan2(R[2, 1], R[2, 2]), -math.asin(np.clip(R[2, 0], -1, 1)), math.atan2(R[1, 0], R[0, 0])])


# --- round trips -------------------------------------------------------------------------------------------------


@PROPS
@given(vec3)
def test_vector_round_trips_are_exact(v):
    assert np.array_equal(ned_to_enu(enu_to_ned(v)), v)
    assert np.array_equal(enu_to_ned(ned_to_enu(v)), v)
    assert np.array_equal(frd_to_flu(flu_to_frd(v)), v)
    assert np.array_equal(flu_to_frd(frd_to_flu(v)), v)


@PROPS
@given(vec3)
def test_vectors_agree_with_the_frame_matrices(v):
    assert np.allclose(enu_to_ned(v), T_ENU_TO_NED @ v, rtol=0, atol=0)
    assert np.allclose(flu_to_frd(v), B_FRD_TO_FLU.T @ v, rtol=0, atol=0)


@PROPS
@given(quat)
def test_quaternion_round_trips_up_to_sign(q):
    assert same_rotation(quat_ned_frd_to_enu_flu(quat_enu_flu_to_ned_frd(q)), q)
    assert same_rotation(quat_enu_flu_to_ned_frd(quat_ned_frd_to_enu_flu(q)), q)


@PROPS
@given(quat, st.floats(0.5, 2.0), st.booleans())
def test_quaternion_out_is_unit_with_w_nonnegative(q, scale, negate):
    q_in = (-scale if negate else scale) * q  # near-unit and negated inputs
    for convert in (quat_enu_flu_to_ned_frd, quat_ned_frd_to_enu_flu):
        out = convert(q_in)
        assert abs(np.linalg.norm(out) - 1.0) < 1e-12
        assert out[0] >= 0
        assert same_rotation(out, convert(q))
        if out[0] > 1e-9:  # away from w = 0, q and -q, scaled or not, give one quaternion
            assert np.allclose(out, convert(q), atol=1e-12)


@PROPS
@given(rpy_enu)
def test_euler_round_trips_within_wrap(rpy):
    for there, back in ((euler_enu_to_ned, euler_ned_to_enu), (euler_ned_to_enu, euler_enu_to_ned)):
        out = back(there(rpy))
        assert np.allclose(wrap(out - rpy), 0.0, atol=1e-12)
        assert -math.pi <= there(rpy)[2] < math.pi


@PROPS
@given(mass, gravity, hover, st.floats(0.0, 1.0))
def test_thrust_round_trips_inside_the_unclamped_range(m, g, h, frac):
    force = frac * m * g / h  # 0 .. the force that normalises to 1
    assert math.isclose(thrust_force_n(normalized_thrust(force, m, g, h), m, g, h), force, rel_tol=1e-12, abs_tol=1e-15)
    assert math.isclose(normalized_thrust(thrust_force_n(frac, m, g, h), m, g, h), frac, rel_tol=1e-12, abs_tol=1e-15)


# --- independent derivations -------------------------------------------------------------------------------------


@PROPS
@given(quat)
def test_quaternion_closed_form_matches_the_rotation_matrices(q):
    R_enu_flu = quat_to_rotation(q)
    R_ned_frd = T_ENU_TO_NED @ R_enu_flu @ B_FRD_TO_FLU
    assert np.allclose(quat_to_rotation(quat_enu_flu_to_ned_frd(q)), R_ned_frd, atol=1e-12)
    # and back: T and B are their own inverses
    assert np.allclose(
        quat_to_rotation(quat_ned_frd_to_enu_flu(q)), T_ENU_TO_NED @ quat_to_rotation(q) @ B_FRD_TO_FLU, atol=1e-12
    )


@PROPS
@given(rpy_enu)
def test_euler_mapping_agrees_with_the_quaternion_mapping(rpy):
    q_ned = quat_enu_flu_to_ned_frd(euler_to_quat(rpy))
    from_quat = euler_of_rotation(quat_to_rotation(q_ned))
    from_euler = euler_enu_to_ned(rpy)
    assert np.allclose(wrap(from_quat - from_euler), 0.0, atol=1e-9)
    # the NED Euler angles build the NED rotation (matrices written out here, not cooplift.state's)
    assert np.allclose(rot_zyx(from_euler), T_ENU_TO_NED @ rot_zyx(rpy) @ B_FRD_TO_FLU, atol=1e-12)


# --- known cases, as physical checks -----------------------------------------------------------------------------


def test_level_nose_east_is_ned_yaw_a_quarter_turn():
    assert np.allclose(euler_enu_to_ned([0.0, 0.0, 0.0]), [0.0, 0.0, math.pi / 2])
    q_ned = quat_enu_flu_to_ned_frd(euler_to_quat(np.zeros(3)))
    assert np.allclose(q_ned, [math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)])
    assert np.allclose(quat_to_rotation(q_ned) @ X_BODY, [0.0, 1.0, 0.0])  # nose east = NED +y
    assert np.allclose(euler_ned_to_enu([0.0, 0.0, 0.0]), [0.0, 0.0, math.pi / 2])  # nose north = ENU yaw 90 deg


def test_nose_down_is_nose_down_in_both_frames():
    rpy = np.array([0.0, 0.3, 0.0])  # nose east, some pitch
    nose_enu = quat_to_rotation(euler_to_quat(rpy)) @ X_BODY
    assert nose_enu[0] > 0 and nose_enu[2] < 0, "positive FLU pitch should point the nose east and down"
    q_ned = quat_enu_flu_to_ned_frd(euler_to_quat(rpy))
    nose_ned = quat_to_rotation(q_ned) @ X_BODY
    assert nose_ned[1] > 0 and nose_ned[2] > 0  # east and down (D is positive downwards)
    assert np.allclose(nose_ned, enu_to_ned(nose_enu))
    rpy_ned = euler_enu_to_ned(rpy)
    assert np.allclose(rot_zyx(rpy_ned) @ X_BODY, nose_ned)
    assert rpy_ned[1] < 0  # so PX4's nose-down is negative pitch, as the rotation shows


def test_right_wing_down_and_turning_left_in_both_frames():
    rpy = np.array([0.2, 0.0, 0.0])
    R_enu = quat_to_rotation(euler_to_quat(rpy))
    R_ned = quat_to_rotation(quat_enu_flu_to_ned_frd(euler_to_quat(rpy)))
    left_enu, right_ned = R_enu @ [0.0, 1.0, 0.0], R_ned @ [0.0, 1.0, 0.0]  # FLU y is left, FRD y is right
    assert left_enu[2] > 0, "positive FLU roll should lift the left wing"
    assert right_ned[2] > 0  # the right wing goes down (D positive): the same physical roll
    assert np.allclose(right_ned, -enu_to_ned(left_enu))
    assert euler_enu_to_ned(rpy)[0] > 0  # right wing down is positive roll in FRD too
    # turning left (counter-clockwise seen from above) is a +z rate in FLU and a -z rate in FRD
    assert flu_to_frd([0.0, 0.0, 1.0])[2] < 0


def test_thrust_known_values():
    m, g = 0.032, 9.81
    assert normalized_thrust(m * g, m, g, 0.5) == pytest.approx(0.5)
    assert normalized_thrust(2 * m * g, m, g, 0.5) == 1.0
    assert normalized_thrust(-1.0, m, g, 0.5) == 0.0
    assert thrust_force_n(0.5, m, g, 0.5) == pytest.approx(m * g)


@pytest.mark.parametrize("bad", [0.0, -0.1, 1.5, math.nan, math.inf])
def test_hover_thrust_is_validated(bad):
    with pytest.raises(ValueError, match="hover_thrust"):
        normalized_thrust(1.0, 1.0, 9.81, bad)
    with pytest.raises(ValueError, match="hover_thrust"):
        thrust_force_n(0.5, 1.0, 9.81, bad)


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf])
def test_mass_is_validated(bad):
    with pytest.raises(ValueError, match="mass_kg"):
        normalized_thrust(1.0, bad, 9.81, 0.5)
    with pytest.raises(ValueError, match="mass_kg"):
        thrust_force_n(0.5, bad, 9.81, 0.5)


def test_quaternion_with_w_zero_is_canonical():
    # a half turn: q and -q both have w = 0; the result is the same for both and its first non-zero entry positive
    for q in ([0.0, 0.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]):
        a, b = quat_enu_flu_to_ned_frd(q), quat_enu_flu_to_ned_frd(-np.array(q))
        assert np.array_equal(a, b) and a[np.flatnonzero(a)[0]] > 0 and not np.signbit(a[0])


def test_quaternion_conversion_refuses_bad_input():
    for bad in ([0, 0, 0, 0], [1, 0, 0], [math.nan, 0, 0, 1], "wxyz"):
        with pytest.raises(ValueError, match="q_enu_flu"):
            quat_enu_flu_to_ned_frd(bad)


# --- the attitude setpoint ---------------------------------------------------------------------------------------

GOOD = dict(
    rotor_forces_n=np.full(4, 0.032 * 9.81 / 4),
    next_rpy_enu_rad=np.array([0.01, -0.02, 0.3]),
    next_rates_flu_rad_s=np.array([0.1, 0.2, -0.3]),
    mass_kg=0.032,
    gravity_m_s2=9.81,
    hover_thrust=0.5,
)


def call(**overrides) -> AttitudeSetpoint:
    return attitude_setpoint(**{**GOOD, **overrides})


def test_good_setpoint_and_masks():
    sp = call()
    assert sp.thrust == pytest.approx(0.5) and sp.type_mask == 0
    assert np.allclose(sp.body_rates_frd_rad_s, [0.1, -0.2, 0.3])
    sp7 = attitude_setpoint(**GOOD, rate_feedforward=False)
    assert sp7.type_mask == IGNORE_BODY_RATES == 7 and sp7.body_rates_frd_rad_s == (0.0, 0.0, 0.0)
    assert sp7.q_ned_frd == sp.q_ned_frd and sp7.thrust == sp.thrust


@PROPS
@given(st.sampled_from(list(GOOD)), st.sampled_from([math.nan, math.inf, -math.inf]), st.integers(0, 3))
def test_setpoint_refuses_non_finite_inputs(name, bad, index):
    value = np.array(GOOD[name], dtype=float)
    if value.ndim:
        value[index % value.size] = bad
    else:
        value = bad
    with pytest.raises(ValueError, match=name):
        call(**{name: value})


@pytest.mark.parametrize(
    "name, value",
    [
        ("rotor_forces_n", np.ones(3)),
        ("rotor_forces_n", np.ones((2, 2))),
        ("rotor_forces_n", 1.0),
        ("next_rpy_enu_rad", np.zeros(4)),
        ("next_rpy_enu_rad", np.zeros((1, 3))),
        ("next_rates_flu_rad_s", np.zeros(2)),
        ("next_rates_flu_rad_s", "abc"),
        ("mass_kg", np.ones(2)),
    ],
)
def test_setpoint_refuses_wrong_shapes(name, value):
    with pytest.raises(ValueError, match=name):
        call(**{name: value})


def test_setpoint_refuses_an_overflowing_collective_force():
    with pytest.raises(ValueError, match="rotor_forces_n"):
        call(rotor_forces_n=np.array([1e308, 1e308, -1e308, -1e308]))


any_float = st.floats(-1e300, 1e300, allow_nan=False, allow_infinity=False)


@PROPS
@given(
    st.tuples(*[any_float] * 4),
    st.tuples(*[any_float] * 3),
    st.tuples(*[any_float] * 3),
    st.floats(1e-6, 1e6),
    st.floats(1e-3, 1e3),
    st.floats(1e-6, 1.0),
    st.booleans(),
)
def test_setpoint_from_any_finite_input_is_finite_and_in_range(forces, rpy, rates, m, g, h, ff):
    sp = attitude_setpoint(np.array(forces), np.array(rpy), np.array(rates), m, g, h, rate_feedforward=ff)
    assert np.all(np.isfinite(sp.q_ned_frd)) and np.all(np.isfinite(sp.body_rates_frd_rad_s))
    assert abs(np.linalg.norm(sp.q_ned_frd) - 1.0) < 1e-12
    assert 0.0 <= sp.thrust <= 1.0 and math.isfinite(sp.thrust)


@PROPS
@given(
    st.tuples(*[st.floats(0.01, 1.0)] * 4),
    st.floats(0.0, 1.0),
    st.tuples(angle, st.floats(-1.5, 1.5), angle).map(np.array),
    vec3,
    mass,
    gravity,
    hover,
)
def test_setpoint_to_enu_inverts_attitude_setpoint(weights, frac, rpy, rates, m, g, h):
    collective = frac * m * g / h  # inside the unclamped range
    forces = collective * np.array(weights) / sum(weights)
    sp = attitude_setpoint(forces, rpy, rates, m, g, h)
    q_enu, force_n, rates_flu = setpoint_to_enu(sp, m, g, h)
    assert same_rotation(q_enu, euler_to_quat(rpy))
    assert math.isclose(force_n, collective, rel_tol=1e-9, abs_tol=1e-12)
    assert np.array_equal(rates_flu, rates)
    _, _, ignored = setpoint_to_enu(attitude_setpoint(forces, rpy, rates, m, g, h, rate_feedforward=False), m, g, h)
    assert np.array_equal(ignored, np.zeros(3))


@pytest.mark.parametrize(
    "field, kwargs",
    [
        ("q_ned_frd", dict(q_ned_frd=(1.0, 1.0, 0.0, 0.0))),
        ("q_ned_frd", dict(q_ned_frd=(math.nan, 0.0, 0.0, 1.0))),
        ("thrust", dict(thrust=1.5)),
        ("thrust", dict(thrust=math.nan)),
        ("body_rates_frd_rad_s", dict(body_rates_frd_rad_s=(0.0, math.inf, 0.0))),
        ("type_mask", dict(type_mask=8)),
    ],
)
def test_setpoint_dataclass_validates(field, kwargs):
    base = dict(q_ned_frd=(1.0, 0.0, 0.0, 0.0), thrust=0.5, body_rates_frd_rad_s=(0.0, 0.0, 0.0), type_mask=0)
    with pytest.raises(ValueError, match=field):
        AttitudeSetpoint(**{**base, **kwargs})


def test_setpoint_to_enu_reads_ignored_rates_as_zero_and_refuses_ignored_attitude_or_throttle():
    base = dict(q_ned_frd=(1.0, 0.0, 0.0, 0.0), thrust=0.5, body_rates_frd_rad_s=(0.1, 0.2, 0.3))
    _, _, rates = setpoint_to_enu(AttitudeSetpoint(**base, type_mask=IGNORE_BODY_RATES), 1.0, 9.81, 0.5)
    assert np.array_equal(rates, np.zeros(3))
    _, _, rates = setpoint_to_enu(AttitudeSetpoint(**base, type_mask=4), 1.0, 9.81, 0.5)  # yaw rate ignored
    assert np.allclose(rates, [0.1, -0.2, 0.0])
    for mask in (64, 128):
        with pytest.raises(ValueError, match="type_mask"):
            setpoint_to_enu(AttitudeSetpoint(**base, type_mask=mask), 1.0, 9.81, 0.5)
