"""Frame conversions between cooplift (world ENU, body FLU) and MAVLink/PX4 (LOCAL_NED, body FRD). Pure numpy.

Quaternions are (w, x, y, z). cooplift's q_enu_flu rotates body FLU vectors into world ENU (cooplift.state); MAVLink's
SET_ATTITUDE_TARGET q_ned_frd rotates body FRD vectors into LOCAL_NED (the spec words it as the rotation "from
LOCAL_NED to BODY_FRD", which is the same quaternion: the body attitude expressed in NED). A quaternion and its
negative are the same rotation; every quaternion returned here is unit and has w >= 0 (if w == 0 exactly, its first
non-zero component is positive), so one rotation gives one quaternion.

With T = [[0, 1, 0], [1, 0, 0], [0, 0, -1]] (ENU -> NED) and B = diag(1, -1, -1) (FRD -> FLU), both proper rotations
and their own inverses: R_ned_frd = T @ R_enu_flu @ B, R_enu_flu = T @ R_ned_frd @ B. In Z-Y-X Euler angles,
T @ Rz(yaw) Ry(pitch) Rx(roll) @ B = Rz(pi/2 - yaw) Ry(-pitch) Rx(roll), because T @ B = Rz(pi/2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cooplift.state import euler_to_quat

# SET_ATTITUDE_TARGET type_mask bits (MAVLink ATTITUDE_TARGET_TYPEMASK).
IGNORE_BODY_ROLL_RATE = 1
IGNORE_BODY_PITCH_RATE = 2
IGNORE_BODY_YAW_RATE = 4
IGNORE_THROTTLE = 64
IGNORE_ATTITUDE = 128
IGNORE_BODY_RATES = IGNORE_BODY_ROLL_RATE | IGNORE_BODY_PITCH_RATE | IGNORE_BODY_YAW_RATE  # 7
_KNOWN_MASK_BITS = IGNORE_BODY_RATES | IGNORE_THROTTLE | IGNORE_ATTITUDE
_UNIT_TOL = 1e-6  # |q| must be within this of 1 in an AttitudeSetpoint


def _array(v, shape: tuple[int, ...], name: str) -> np.ndarray:
    """v as a float64 array of the given shape, or ValueError naming `name`."""
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: not a numeric array ({e})") from None
    if a.shape != shape:
        raise ValueError(f"{name}: shape {a.shape}, expected {shape}")
    return a


def _finite_array(v, shape: tuple[int, ...], name: str) -> np.ndarray:
    a = _array(v, shape, name)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: non-finite value in {a.tolist()}")
    return a


def _finite_float(v, name: str) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: not a number ({e})") from None
    if not math.isfinite(f):
        raise ValueError(f"{name}: non-finite value {f}")
    return f


def _wrap_pi(a: float) -> float:
    """Angle a [rad] wrapped to [-pi, pi)."""
    w = (a + math.pi) % (2 * math.pi) - math.pi
    return w - 2 * math.pi if w >= math.pi else w  # the modulo can round up to exactly 2 pi


# --- vectors -----------------------------------------------------------------------------------------------------


def enu_to_ned(v) -> np.ndarray:
    """(3,) world vector (position, velocity, force) [world ENU] -> (3,) [world NED]: (y, x, -z)."""
    x, y, z = _array(v, (3,), "v")
    return np.array([y, x, -z])


def ned_to_enu(v) -> np.ndarray:
    """(3,) world vector [world NED] -> (3,) [world ENU]: (y, x, -z) (the same swap, its own inverse)."""
    n, e, d = _array(v, (3,), "v")
    return np.array([e, n, -d])


def flu_to_frd(v) -> np.ndarray:
    """(3,) body vector or body rate [body FLU] -> (3,) [body FRD]: (x, -y, -z)."""
    x, y, z = _array(v, (3,), "v")
    return np.array([x, -y, -z])


def frd_to_flu(v) -> np.ndarray:
    """(3,) body vector or body rate [body FRD] -> (3,) [body FLU]: (x, -y, -z)."""
    x, y, z = _array(v, (3,), "v")
    return np.array([x, -y, -z])


# --- attitude ----------------------------------------------------------------------------------------------------


def _quat_swap(q, name: str) -> np.ndarray:
    """sqrt(1/2) * (w + z, x + y, x - y, w - z) of the normalised q, normalised, sign chosen so w >= 0 (w == 0: the
    first non-zero component > 0).

    The map is orthogonal and its own inverse, so it serves both directions.
    """
    q = _finite_array(q, (4,), name)
    norm = float(np.linalg.norm(q))
    if norm == 0.0:
        raise ValueError(f"{name}: zero quaternion")
    w, x, y, z = q / norm
    out = math.sqrt(0.5) * np.array([w + z, x + y, x - y, w - z])
    out /= np.linalg.norm(out)
    lead = out[np.flatnonzero(out)[0]]  # w, or when w == 0 exactly the first non-zero component, made positive
    return (-out if lead < 0 else out) + 0.0  # + 0.0 turns -0.0 into 0.0


def quat_enu_flu_to_ned_frd(q) -> np.ndarray:
    """(4,) (w, x, y, z) body FLU -> world ENU -> (4,) unit (w, x, y, z) body FRD -> LOCAL_NED, w >= 0.

    q need not be exactly unit (it is normalised first); q and -q give the same result.
    """
    return _quat_swap(q, "q_enu_flu")


def quat_ned_frd_to_enu_flu(q) -> np.ndarray:
    """(4,) (w, x, y, z) body FRD -> LOCAL_NED -> (4,) unit (w, x, y, z) body FLU -> world ENU, w >= 0."""
    return _quat_swap(q, "q_ned_frd")


def euler_enu_to_ned(rpy) -> np.ndarray:
    """(3,) (roll, pitch, yaw) [rad], Z-Y-X, ENU/FLU -> (3,) NED/FRD: (roll, -pitch, pi/2 - yaw), yaw in [-pi, pi).

    Positive FLU pitch is nose down, positive FRD pitch nose up; yaw 0 is nose east in ENU, nose north in NED.
    """
    roll, pitch, yaw = _array(rpy, (3,), "rpy")
    return np.array([roll, -pitch, _wrap_pi(math.pi / 2 - yaw)])


def euler_ned_to_enu(rpy) -> np.ndarray:
    """(3,) (roll, pitch, yaw) [rad], Z-Y-X, NED/FRD -> (3,) ENU/FLU: (roll, -pitch, pi/2 - yaw), yaw in [-pi, pi)."""
    roll, pitch, yaw = _array(rpy, (3,), "rpy")
    return np.array([roll, -pitch, _wrap_pi(math.pi / 2 - yaw)])


# --- thrust ------------------------------------------------------------------------------------------------------


def _weight_n(mass_kg: float, gravity_m_s2: float, hover_thrust: float) -> tuple[float, float]:
    """Validated (m g [N], hover_thrust)."""
    mass_kg = _finite_float(mass_kg, "mass_kg")
    gravity_m_s2 = _finite_float(gravity_m_s2, "gravity_m_s2")
    hover_thrust = _finite_float(hover_thrust, "hover_thrust")
    if mass_kg <= 0:
        raise ValueError(f"mass_kg: {mass_kg} must be > 0")
    if gravity_m_s2 <= 0:
        raise ValueError(f"gravity_m_s2: {gravity_m_s2} must be > 0")
    if not 0 < hover_thrust <= 1:
        raise ValueError(f"hover_thrust: {hover_thrust} must be in (0, 1]")
    weight_n = mass_kg * gravity_m_s2
    if not (math.isfinite(weight_n) and weight_n > 0):
        raise ValueError(f"mass_kg: weight mass_kg * gravity_m_s2 = {weight_n} is not a positive finite force")
    return weight_n, hover_thrust


def normalized_thrust(force_n: float, mass_kg: float, gravity_m_s2: float, hover_thrust: float) -> float:
    """Collective force [N] -> MAVLink normalised thrust hover_thrust * F / (m g), clamped to [0, 1].

    hover_thrust is the normalised thrust that holds the vehicle's weight (PX4 MPC_THR_HOVER).
    """
    weight_n, hover_thrust = _weight_n(mass_kg, gravity_m_s2, hover_thrust)
    force_n = _finite_float(force_n, "force_n")
    return float(min(max(hover_thrust * force_n / weight_n, 0.0), 1.0))


def thrust_force_n(thrust: float, mass_kg: float, gravity_m_s2: float, hover_thrust: float) -> float:
    """MAVLink normalised thrust in [0, 1] -> collective force [N]: thrust * m g / hover_thrust."""
    weight_n, hover_thrust = _weight_n(mass_kg, gravity_m_s2, hover_thrust)
    thrust = _finite_float(thrust, "thrust")
    if not 0 <= thrust <= 1:
        raise ValueError(f"thrust: {thrust} must be in [0, 1]")
    return thrust * weight_n / hover_thrust


# --- the attitude setpoint ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AttitudeSetpoint:
    """The fields of one SET_ATTITUDE_TARGET, validated: never non-finite."""

    q_ned_frd: tuple[float, float, float, float]  # (w, x, y, z) unit, body FRD -> LOCAL_NED
    thrust: float  # normalised collective thrust, 0..1
    body_rates_frd_rad_s: tuple[float, float, float]  # [rad/s; body FRD] roll, pitch, yaw rate feed-forward
    type_mask: int  # SET_ATTITUDE_TARGET type_mask: 0 with rate feed-forward, 7 (IGNORE_BODY_RATES) without

    def __post_init__(self) -> None:
        q = _finite_array(self.q_ned_frd, (4,), "q_ned_frd")
        if abs(float(np.linalg.norm(q)) - 1.0) > _UNIT_TOL:
            raise ValueError(f"q_ned_frd: |q| = {np.linalg.norm(q)}, expected 1")
        thrust = _finite_float(self.thrust, "thrust")
        if not 0 <= thrust <= 1:
            raise ValueError(f"thrust: {thrust} must be in [0, 1]")
        _finite_array(self.body_rates_frd_rad_s, (3,), "body_rates_frd_rad_s")
        if not isinstance(self.type_mask, int) or isinstance(self.type_mask, bool):
            raise ValueError(f"type_mask: {self.type_mask!r} is not an int")
        if self.type_mask & ~_KNOWN_MASK_BITS or self.type_mask < 0:
            raise ValueError(f"type_mask: {self.type_mask} has bits other than {_KNOWN_MASK_BITS}")


def attitude_setpoint(
    rotor_forces_n,
    next_rpy_enu_rad,
    next_rates_flu_rad_s,
    mass_kg: float,
    gravity_m_s2: float,
    hover_thrust: float,
    *,
    rate_feedforward: bool = True,
) -> AttitudeSetpoint:
    """The controller's next tick as a SET_ATTITUDE_TARGET.

    rotor_forces_n (4,) [N]: their sum is the collective thrust, normalised by normalized_thrust (clamped to [0, 1]).
    next_rpy_enu_rad (3,): planned (roll, pitch, yaw) [rad] of the next tick, Z-Y-X, body FLU in world ENU.
    next_rates_flu_rad_s (3,): planned body rates [rad/s; body FLU], sent as FRD with type_mask 0; with
    rate_feedforward False, zeros are sent and type_mask is IGNORE_BODY_RATES (7).
    Raises ValueError naming the field for a wrong shape or a non-finite input.
    """
    forces = _finite_array(rotor_forces_n, (4,), "rotor_forces_n")
    rpy = _finite_array(next_rpy_enu_rad, (3,), "next_rpy_enu_rad")
    rates = _finite_array(next_rates_flu_rad_s, (3,), "next_rates_flu_rad_s")
    with np.errstate(over="ignore", invalid="ignore"):
        collective_n = float(np.sum(forces))
    if not math.isfinite(collective_n):
        raise ValueError(f"rotor_forces_n: their sum {collective_n} overflows")
    thrust = normalized_thrust(collective_n, mass_kg, gravity_m_s2, hover_thrust)
    q = quat_enu_flu_to_ned_frd(euler_to_quat(rpy))
    if rate_feedforward:
        rates_frd, mask = flu_to_frd(rates), 0
    else:
        rates_frd, mask = np.zeros(3), IGNORE_BODY_RATES
    return AttitudeSetpoint(
        q_ned_frd=tuple(float(c) for c in q),
        thrust=thrust,
        body_rates_frd_rad_s=tuple(float(c) for c in rates_frd),
        type_mask=mask,
    )


def setpoint_to_enu(
    sp: AttitudeSetpoint, mass_kg: float, gravity_m_s2: float, hover_thrust: float
) -> tuple[np.ndarray, float, np.ndarray]:
    """What a vehicle does with a received setpoint, in cooplift's frames.

    Returns (q_enu_flu (4,) unit w >= 0, collective force [N], body rates (3,) [rad/s; body FLU]); a rate whose
    type_mask bit says ignore reads as 0. Raises ValueError if the mask ignores the attitude or the throttle.
    """
    if sp.type_mask & (IGNORE_ATTITUDE | IGNORE_THROTTLE):
        raise ValueError(f"type_mask: {sp.type_mask} ignores the attitude or the throttle")
    q_enu_flu = quat_ned_frd_to_enu_flu(sp.q_ned_frd)
    force_n = thrust_force_n(sp.thrust, mass_kg, gravity_m_s2, hover_thrust)
    rates_frd = np.array(sp.body_rates_frd_rad_s, dtype=np.float64)
    for i, bit in enumerate((IGNORE_BODY_ROLL_RATE, IGNORE_BODY_PITCH_RATE, IGNORE_BODY_YAW_RATE)):
        if sp.type_mask & bit:
            rates_frd[i] = 0.0
    return q_enu_flu, force_n, frd_to_flu(rates_frd)
