"""Scenario files: TOML in, frozen validated config out (CONTRACT.md, "Scenario file").

Every config type is a frozen msgspec Struct: decoding checks types, unknown keys and simple bounds and names the
failing field; `__post_init__` checks the rules that need more than one field. Units are SI, world frame ENU, z up.
Errors surface as one `ScenarioError` line: ``FILE: FIELD: reason``.
"""

from __future__ import annotations

import math
import random
import re
from pathlib import Path
from typing import Annotated

import msgspec

Positive = Annotated[float, msgspec.Meta(gt=0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0)]
# Every number has a physical range, so no overflow can reach the math (the bounds are generous: from a Crazyflie
# to a heavy-lift frame, from elastic cord to steel line, metres to kilometres).
SCENARIOS = Path(__file__).resolve().parent / "scenarios"  # the shipped scenarios (package data)
DEFAULT_SCENARIO = SCENARIOS / "paper.toml"  # the demo
COORD_LIMIT_M = 1e4  # every position of a scenario (and of a run-time goal) is within this of the origin
Coord = Annotated[float, msgspec.Meta(ge=-COORD_LIMIT_M, le=COORD_LIMIT_M)]  # m, world ENU
Vec3 = tuple[Coord, Coord, Coord]
Mass = Annotated[float, msgspec.Meta(gt=0, le=1000.0)]  # kg
DragArea = Annotated[float, msgspec.Meta(ge=0, le=100.0)]  # m^2, drag coefficient times frontal area
Weight = Annotated[float, msgspec.Meta(ge=1e-6, le=1e6)]  # an MPC weight (dimensionless per unit of its quantity)
DroneId = Annotated[str, msgspec.Meta(pattern=r"^[a-z0-9_-]{1,32}$")]
LIFT_MARGIN = 1.2  # the team's total rotor thrust must be at least this times the weight it carries
RK4_OMEGA_DT_MAX = 1.0  # the fastest rope mode times physics_dt; RK4 goes unstable at 2.8 (2 sqrt 2), stay well inside
INERTIA_RATIO = (0.05, 10.0)  # a quadrotor's J_ii / (m arm^2): ~0.3-1 for real frames; outside, the numbers are wrong
START_GAP_M = 0.2  # drones stand at least this far apart (and 2 rotor spans), joiners included
_STEP_RATIO_TOL = 1e-9


class ScenarioError(ValueError):
    """A scenario that cannot be used; str() is the one-line message for the user."""


def _floats(value):
    """Every float in a value, however deeply nested in tuples."""
    if isinstance(value, tuple):
        for v in value:
            yield from _floats(v)
    elif isinstance(value, float):
        yield value


def _finite(obj: msgspec.Struct) -> None:
    """Reject inf/nan in any float field, vectors and lists of vectors included."""
    for name in obj.__struct_fields__:
        for v in _floats(getattr(obj, name)):
            if not math.isfinite(v):
                raise ValueError(f"{name}: must be finite numbers (got {v})")


class _Config(msgspec.Struct, frozen=True, forbid_unknown_fields=True, kw_only=True):
    def __post_init__(self) -> None:
        _finite(self)


class SimConfig(_Config):
    # s: controller, observer and planner period; beyond 0.25 s the MPC cannot hold the paper's 10 deg/s rate limit
    # over a tick and every solve hits its iteration cap
    control_dt: Annotated[float, msgspec.Meta(gt=0, le=0.25)] = 0.1
    physics_dt: Annotated[float, msgspec.Meta(ge=1e-5, le=0.01)] = 0.001  # s: substep; control_dt a whole multiple
    duration: Annotated[float, msgspec.Meta(gt=0, le=86400.0)] = 120.0  # s: the mission fails if not done by then
    seed: Annotated[int, msgspec.Meta(ge=0, le=2**32 - 1)] = 0  # nothing random yet: the run is deterministic
    gravity: Annotated[float, msgspec.Meta(ge=0.1, le=100.0)] = 9.81  # m/s^2

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.duration < self.control_dt:
            raise ValueError(f"duration: {self.duration} s is shorter than one tick (control_dt = {self.control_dt} s)")
        ratio = self.control_dt / self.physics_dt
        if ratio < 1 - _STEP_RATIO_TOL or abs(ratio - round(ratio)) > _STEP_RATIO_TOL * ratio:
            raise ValueError(f"control_dt: must be a whole multiple of physics_dt "
                             f"({self.control_dt} / {self.physics_dt} = {ratio:g})")

    @property
    def substeps(self) -> int:
        """Physics substeps per control tick."""
        return round(self.control_dt / self.physics_dt)


Inertia = Annotated[float, msgspec.Meta(gt=0, le=1e3)]  # kg m^2
MotorTimeConstant = Annotated[float, msgspec.Meta(ge=0, le=0.5)]  # s (hobby motors 10-80 ms; beyond 0.5 s, no rotor)


class Vehicle(_Config):
    mass: Mass = 0.032  # kg
    inertia: tuple[Inertia, Inertia, Inertia] = (16e-6, 16e-6, 29e-6)  # kg m^2, diagonal of J (body FLU)
    arm: Annotated[float, msgspec.Meta(gt=0, le=5.0)] = 0.033  # m: rotor offset along body x and y (paper's l)
    kappa: Annotated[float, msgspec.Meta(gt=0, le=0.2)] = 0.01  # m: yaw moment per unit rotor thrust
    max_rotor_force: Annotated[float, msgspec.Meta(gt=0, le=1e5)] = 0.15  # N per rotor
    drag_area: DragArea | None = None  # m^2, Cd * A in the wind; None: (2 arm)^2, a frame of that size edgewise
    hover_thrust: Annotated[float, msgspec.Meta(gt=0, le=1.0)] = 0.5  # normalised MAVLink thrust that hovers the
    # drone (PX4's MPC_THR_HOVER): thrust = hover_thrust * F / (m g) on the bridge, the inverse on the vehicle
    # s: each rotor's force follows its command as a first-order lag (motor and propeller spinning up); 0: at once
    motor_time_constant_s: MotorTimeConstant = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        ref = self.mass * self.arm**2
        lo, hi = INERTIA_RATIO
        if ref <= 0.0:  # both positive, yet their product underflows
            raise ValueError(f"arm: {self.arm:g} m with a mass of {self.mass:g} kg is too small to be a quadrotor")
        for axis, j in zip("xyz", self.inertia, strict=True):
            if not lo * ref <= j <= hi * ref:
                raise ValueError(f"inertia: J_{axis}{axis} = {j:g} kg m^2 is {j / ref:.3g} x mass * arm^2; a "
                                 f"quadrotor's is {lo:g}-{hi:g} x ({lo * ref:.3g}-{hi * ref:.3g} kg m^2 for this "
                                 f"mass and arm)")

    @property
    def cd_area_m2(self) -> float:
        return self.drag_area if self.drag_area is not None else (2.0 * self.arm) ** 2

    @property
    def span_m(self) -> float:
        """Rotor to rotor across the diagonal: two drones whose centres are closer than this have collided."""
        return 2.0 * math.sqrt(2.0) * self.arm


# --- what a drone knows of itself ([sensors]) and how far its model is off ([uncertainty]) ---------------------------
Std = Annotated[float, msgspec.Meta(ge=0, le=100.0)]
Std3 = tuple[Std, Std, Std]
# Presets, each a measured system (the figures are one standard deviation; their sources):
#   mocap  Vicon / OptiTrack: sub-millimetre position, ~0.1 deg attitude, 100-360 Hz, ~10 ms from exposure to the
#          drone (the figures; Vicon Tracker and Motive specs); velocity by differentiation, 1 cm/s
#          (Molchanov et al., "Sim-to-(Multi)-Real", IROS 2019, the noise they train Crazyflies against)
#   rtk    u-blox ZED-F9P: 1 cm + 1 ppm CEP horizontal, ~1.5x that vertical, 0.05 m/s velocity, up to 20 Hz, rounded
#          up to 2 cm for a moving rover; attitude from the autopilot's EKF, 0.3 deg
#   gps    a PX4 EKF2 estimate on a u-blox M8: ~0.5 m horizontal, 0.7 m vertical, drifting with a correlation time
#          of tens of seconds (multipath and atmosphere, not white noise), 0.1 m/s velocity, 10 Hz, EKF2_GPS_DELAY's
#          110 ms; attitude 0.5 deg
#   every one: the gyro's white noise 0.05 deg/s and bias random walk 7e-4 deg/s/sqrt(s) (PX4 IEKF_GYRO_ND 9.8e-5
#          rad/s/sqrt(Hz) over a 100 Hz band; IEKF_GYRO_RW_ND 1.2e-5 rad/s^2/sqrt(Hz))
SENSOR_PRESETS: dict[str, dict] = {
    "ideal": {},
    "mocap": dict(pos_std_m=(5e-4,) * 3, vel_std_m_s=(0.01,) * 3, att_std_deg=0.1, rate_std_deg_s=0.05,
                  gyro_bias_walk_deg_s=7e-4, rate_hz=100.0, latency_s=0.01),
    "rtk": dict(pos_std_m=(0.02, 0.02, 0.03), vel_std_m_s=(0.05,) * 3, att_std_deg=0.3, rate_std_deg_s=0.05,
                gyro_bias_walk_deg_s=7e-4, rate_hz=20.0, latency_s=0.05),
    "gps": dict(pos_std_m=(0.5, 0.5, 0.7), pos_correlation_s=30.0, vel_std_m_s=(0.1,) * 3, att_std_deg=0.5,
                rate_std_deg_s=0.05, gyro_bias_walk_deg_s=7e-4, rate_hz=10.0, latency_s=0.11),
}


class Sensors(_Config):
    """What a drone's agent measures of its own state: the truth plus Gaussian noise, at a rate, with an age.

    A preset fills every field; a field given here overrides it. All noise comes from sim.seed, per drone."""

    preset: str = "ideal"  # ideal | mocap | rtk | gps (see SENSOR_PRESETS)
    pos_std_m: Std3 | None = None  # position noise [m; world ENU x, y, z]
    pos_correlation_s: Annotated[float, msgspec.Meta(ge=0, le=3600.0)] | None = None  # 0: white; else the
    # position error is a Gauss-Markov process with this correlation time (an estimate's error drifts)
    vel_std_m_s: Std3 | None = None  # velocity noise [m/s; world ENU]
    att_std_deg: Std | None = None  # attitude noise, a small rotation about each body axis [deg]
    rate_std_deg_s: Std | None = None  # body-rate (gyro) white noise [deg/s]
    gyro_bias_walk_deg_s: Std | None = None  # gyro bias random walk [deg/s per sqrt(s)]; the bias starts at 0
    rate_hz: Annotated[float, msgspec.Meta(gt=0, le=10000.0)] | None = None  # measurements per second (None:
    # every control tick); below the control rate a new one comes on the first tick it is due (1 / rate apart, the
    # phase kept), the last one again in between; the Kalman gain assumes one every round(1 / (rate dt)) ticks
    latency_s: Annotated[float, msgspec.Meta(ge=0, le=1.0)] | None = None  # the measurement's age on arrival

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.preset not in SENSOR_PRESETS:
            raise ValueError(f"preset: unknown sensor preset {self.preset!r} (known: {', '.join(SENSOR_PRESETS)})")

    def resolved(self) -> SensorSpec:
        """Every figure, the preset's where this table gives none."""
        values = dict(SENSOR_PRESETS[self.preset])
        values.update({k: getattr(self, k) for k in SensorSpec.__struct_fields__
                       if k != "preset" and getattr(self, k) is not None})
        return SensorSpec(preset=self.preset, **values)


class SensorSpec(_Config):
    """A drone's sensors, every figure known (what the simhost draws from and the agent's estimator is told)."""

    preset: str = "ideal"
    pos_std_m: Std3 = (0.0, 0.0, 0.0)
    pos_correlation_s: float = 0.0
    vel_std_m_s: Std3 = (0.0, 0.0, 0.0)
    att_std_deg: float = 0.0
    rate_std_deg_s: float = 0.0
    gyro_bias_walk_deg_s: float = 0.0
    rate_hz: float | None = None
    latency_s: float = 0.0

    @property
    def ideal(self) -> bool:
        """The truth, at once: today's behaviour to the last bit."""
        return (not any(self.pos_std_m) and not any(self.vel_std_m_s) and self.att_std_deg == 0.0
                and self.rate_std_deg_s == 0.0 and self.gyro_bias_walk_deg_s == 0.0 and self.latency_s == 0.0
                and self.rate_hz is None)

    @property
    def position_noise_m(self) -> float:
        """[m] the norm of the per-axis position noise: how far off its own position a drone is, typically."""
        return math.hypot(*self.pos_std_m)

    def every_ticks(self, control_dt: float) -> int:
        """A new measurement every this many control ticks."""
        return 1 if self.rate_hz is None else max(1, round(1.0 / (self.rate_hz * control_dt)))


Relative = Annotated[float, msgspec.Meta(ge=0, le=0.5)]


class Uncertainty(_Config):
    """How far each drone's controller model is off its true vehicle, as a fraction: each drone's model is off by
    exactly this much, the sign drawn per drone and per quantity from sim.seed."""

    mass: Relative = 0.0
    inertia: Relative = 0.0  # each axis its own sign
    thrust: Relative = 0.0  # the rotors give (1 +- thrust) times the force commanded
    arm: Relative = 0.0

    def model_of(self, vehicle: Vehicle, seed: int, drone_id: str) -> tuple[Vehicle, float]:
        """(the vehicle as this drone's controller models it, the factor its true rotors give on a command)."""
        if not (self.mass or self.inertia or self.thrust or self.arm):
            return vehicle, 1.0
        rnd = random.Random(f"uncertainty:{seed}:{drone_id}")  # (a str seed is hashed the same on every machine)
        sign = [rnd.choice((-1.0, 1.0)) for _ in range(6)]  # mass, J_xx, J_yy, J_zz, arm, thrust
        model = msgspec.structs.replace(
            vehicle, mass=vehicle.mass * (1 + sign[0] * self.mass), arm=vehicle.arm * (1 + sign[4] * self.arm),
            inertia=tuple(j * (1 + s * self.inertia) for j, s in zip(vehicle.inertia, sign[1:4], strict=True)))
        return model, 1.0 + sign[5] * self.thrust


RopeLength = Annotated[float, msgspec.Meta(ge=0.05, le=100.0)]  # m, unstretched l0
BodyLength = Annotated[float, msgspec.Meta(gt=0, le=50.0)]  # m, a payload's extent along one body axis
CONTACT_SINK_M = 2e-4  # a rigid payload's default ground contact: resting on four corners it sinks this much
# (a stiff spring, its vertical mode sqrt(g / sink) = 221 rad/s at any mass: 0.22 per substep of 1 ms), critically
# damped


class Payload(_Config):
    mass: Mass = 0.01  # kg
    start: Vec3 = (0.0, 0.0, 0.0)  # m, world ENU: where it stands (a body: its centre's x, y, its lowest point's z)
    rope_length: RopeLength = 1.0  # m, unstretched l0 ([[drones]] rope_length overrides it per drone)
    rope_stiffness: Annotated[float, msgspec.Meta(gt=0, le=1e7)] = 0.11  # N/m
    rope_damping: Annotated[float, msgspec.Meta(ge=0, le=1e5)] = 0.0222  # N s/m, along the rope
    drag_area: DragArea | None = None  # m^2, Cd * A in the wind; None: a cube of 500 kg/m^3 (Cd 1.05)
    # "point": every rope meets at its centre (the paper's box; the physics as it always was, to the last bit);
    # "box": a rigid body of `size`, its ropes acting at their hooks (force and torque), its corners on the ground
    shape: Annotated[str, msgspec.Meta(pattern=r"^(point|box)$")] = "point"
    size: tuple[BodyLength, BodyLength, BodyLength] | None = None  # m, along its body x, y, z ("box")
    inertia: tuple[Inertia, Inertia, Inertia] | None = None  # kg m^2, principal, body axes; None: a uniform solid
    # the hooks [m; body frame, from the centre of mass], at least one per drone of the largest team; None: evenly
    # spaced on the ellipse inscribed in the top face, the first on its +x axis
    attach_points: tuple[tuple[float, float, float], ...] | None = None
    friction: Annotated[float, msgspec.Meta(ge=0, le=2.0)] = 0.5  # Coulomb coefficient against the ground
    contact_stiffness: Annotated[float, msgspec.Meta(gt=0, le=1e9)] | None = None  # N/m per corner; None: see
    contact_damping: Annotated[float, msgspec.Meta(ge=0, le=1e7)] | None = None  # N s/m per corner  CONTACT_SINK_M

    @property
    def cd_area_m2(self) -> float:
        return self.drag_area if self.drag_area is not None else 1.05 * (self.mass / 500.0) ** (2.0 / 3.0)

    @property
    def rigid(self) -> bool:
        return self.shape != "point"

    @property
    def rest_height_m(self) -> float:
        """[m] its centre of mass above its lowest point, level (a point: 0): the box's height off the ground is
        its centre's z less this."""
        return self.size[2] / 2 if self.rigid else 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.start[2] < 0:
            raise ValueError("start: z must be >= 0 (the ground is z = 0)")
        if not self.rigid:
            for name in ("size", "inertia", "attach_points", "contact_stiffness", "contact_damping"):
                if getattr(self, name) is not None:
                    raise ValueError(f"{name}: only a rigid payload has one (shape = \"box\"; this one is a point)")
            return
        if self.size is None:
            raise ValueError(f"size: a {self.shape} needs its size [x, y, z] in m")
        half = [c / 2 for c in self.size]
        for k, hook in enumerate(self.attach_points or ()):
            if any(abs(h) > e + 1e-9 for h, e in zip(hook, half, strict=True)):
                raise ValueError(f"attach_points[{k}]: {list(hook)} m lies outside the {self.shape} "
                                 f"(half its size: {half} m)")
        if self.attach_points is not None and len(self.attach_points) < 1:
            raise ValueError("attach_points: needs at least one hook")

    @property
    def principal_inertia(self) -> tuple[float, float, float]:
        """[kg m^2] about its body axes: as given, or a uniform solid box's m (b^2 + c^2) / 12 ..."""
        if self.inertia is not None:
            return self.inertia
        a, b, c = self.size
        return (self.mass * (b * b + c * c) / 12, self.mass * (a * a + c * c) / 12, self.mass * (a * a + b * b) / 12)

    def hooks(self, n: int) -> tuple[tuple[float, float, float], ...]:
        """The attach points [m; body frame]: as given, or n evenly spaced on the top face's inscribed ellipse."""
        if self.attach_points is not None:
            return tuple(tuple(float(c) for c in h) for h in self.attach_points)
        a, b, c = (x / 2 for x in self.size)
        return tuple((a * math.cos(2 * math.pi * k / n), b * math.sin(2 * math.pi * k / n), c) for k in range(n))

    def vertices(self) -> tuple[tuple[float, float, float], ...]:
        """[m; body frame] the corners of its hull (those that can touch the ground)."""
        a, b, c = (x / 2 for x in self.size)
        return tuple((sx * a, sy * b, sz * c) for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1))

    def contact(self, gravity: float) -> tuple[float, float]:
        """(stiffness [N/m], damping [N s/m]) of each corner's ground contact."""
        omega = math.sqrt(gravity / CONTACT_SINK_M)
        k = self.contact_stiffness if self.contact_stiffness is not None else \
            self.mass * gravity / (4 * CONTACT_SINK_M)
        c = self.contact_damping if self.contact_damping is not None else 2.0 * self.mass * omega / 4
        return k, c


ESTIMATORS = ("observer", "kalman")


class ControllerConfig(_Config):
    horizon: Annotated[int, msgspec.Meta(ge=2, le=60)] = 25  # steps of control_dt (the QP's size grows with it)
    backend: Annotated[str, msgspec.Meta(pattern=r"^(daqp|osqp|lqr)$")] = "daqp"  # lqr: limits ignored (baseline)
    discretization: Annotated[str, msgspec.Meta(pattern=r"^(zoh|euler)$")] = "zoh"
    # |roll|, |pitch| limit: the hover model is a small-angle one, and past 60 deg a drone counts as lost
    max_tilt_deg: Annotated[float, msgspec.Meta(gt=0, le=45.0)] = 15.0
    max_rate_deg_s: Annotated[float, msgspec.Meta(gt=0, le=720.0)] = 10.0  # |roll, pitch rate| limit (paper's 10)
    q_pos: Weight = 4.0  # state weights (diagonal of Q, per unit of the state: m, m/s, rad, rad/s)
    q_vel: Weight = 2.0
    q_angle: Weight = 1.0
    q_rate: Weight = 0.1
    # input weight per (rotor force / hover rotor force)^2, Bryson-style: the same number gives the same closed loop
    # in metres and seconds on a 27 g drone and on a 2.5 kg one (0.6 is the paper drone's old 100 per N^2)
    r_hover: Weight = 0.6
    r_force: Weight | None = None  # absolute input weight per N^2; replaces r_hover when given
    # observer: the 15 poles (12 states + 3 forces) as time constants in seconds, spread evenly over this range, so
    # they keep their meaning at any control_dt (the paper's per-tick poles were for 0.1 s)
    observer_time_constants_s: tuple[Positive, Positive] = (0.1, 0.5)
    observer_poles: tuple[Positive, ...] | None = None  # discrete poles per control tick; replace the time constants
    # the observer's model of the external force: "ramp" (the force and its rate: a load taken up over seconds is
    # followed without lag) or "constant" (the paper's)
    disturbance_model: Annotated[str, msgspec.Meta(pattern=r"^(constant|ramp)$")] = "ramp"
    # the state estimator: "observer" (the paper's pole placement: the state is taken as measured) or "kalman" (a
    # steady-state Kalman filter on the same model, for noisy, late or sparse measurements); None: the observer
    # when the drone's sensors are ideal, else the Kalman filter
    estimator: str | None = None
    # the Kalman filter's process noise: how fast the external force may wander, per sqrt(s), as a fraction of
    # the drone's weight (with the ramp model this drives the force's rate, per s, and a tenth of it the force
    # itself); and the unmodelled accelerations [m/s^2, rad/s^2] (per sqrt(s))
    kalman_force_walk: Annotated[float, msgspec.Meta(gt=0, le=100.0)] = 0.01
    kalman_accel_std: Annotated[float, msgspec.Meta(gt=0, le=100.0)] = 0.05
    kalman_ang_accel_std: Annotated[float, msgspec.Meta(gt=0, le=1000.0)] = 0.5
    # with a motor lag: command each tick what makes the lagging rotors give the planned force as its mean over the
    # tick (the lag inverted over one tick; no effect on ideal rotors)
    motor_compensation: bool = True
    # with a motor lag: the MPC models it (the 4 rotor forces as states, their commands as its inputs), so that it
    # plans what to command through the lag over its whole horizon; motor_compensation's lead is then not applied
    motor_states: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.estimator not in (None, *ESTIMATORS):
            raise ValueError(f"estimator: unknown estimator {self.estimator!r} (known: {', '.join(ESTIMATORS)})")
        lo, hi = self.observer_time_constants_s
        if not lo < hi:
            raise ValueError("observer_time_constants_s: needs [shortest, longest] with shortest < longest")
        if self.observer_poles is None:
            return
        need = 18 if self.disturbance_model == "ramp" else 15
        if len(self.observer_poles) != need:
            raise ValueError(f"observer_poles: needs {need} poles (12 states + 3 forces"
                             f"{' + 3 rates' if need == 18 else ''}), got {len(self.observer_poles)}")
        if any(p >= 1.0 for p in self.observer_poles):
            raise ValueError("observer_poles: every pole must be inside the unit circle (< 1)")
        if len(set(self.observer_poles)) != len(self.observer_poles):
            raise ValueError("observer_poles: poles must be distinct")

    def input_weight(self, vehicle: Vehicle, gravity: float) -> float:
        """The absolute input weight per N^2."""
        if self.r_force is not None:
            return self.r_force
        return self.r_hover / (vehicle.mass * gravity / 4.0) ** 2

    def poles(self, control_dt: float) -> tuple[float, ...]:
        """The observer's discrete poles at this control_dt."""
        if self.observer_poles is not None:
            return self.observer_poles
        lo, hi = self.observer_time_constants_s
        n = 18 if self.disturbance_model == "ramp" else 15
        return tuple(math.exp(-control_dt / (lo + (hi - lo) * k / (n - 1))) for k in range(n))

    def estimator_for(self, sensors: SensorSpec) -> str:
        """The estimator that flies: the one asked for, or the observer on ideal sensors and the Kalman filter
        otherwise."""
        return self.estimator or ("observer" if sensors.ideal else "kalman")


RESERVED_IDS = ("box",)  # names the report and the trace use for other bodies


def _check_id(drone_id: str) -> None:
    if drone_id in RESERVED_IDS:
        raise ValueError(f"id: {drone_id!r} is reserved (the payload's name in reports and traces)")


class DroneSpec(_Config):
    id: DroneId
    start: Vec3  # m, world ENU; z = 0 on the ground
    # per-drone overrides of [vehicle]; None keeps the default
    mass: Mass | None = None
    inertia: tuple[Inertia, Inertia, Inertia] | None = None
    arm: Annotated[float, msgspec.Meta(gt=0, le=5.0)] | None = None
    kappa: Annotated[float, msgspec.Meta(gt=0, le=0.2)] | None = None
    max_rotor_force: Annotated[float, msgspec.Meta(gt=0, le=1e5)] | None = None
    drag_area: DragArea | None = None
    hover_thrust: Annotated[float, msgspec.Meta(gt=0, le=1.0)] | None = None
    motor_time_constant_s: MotorTimeConstant | None = None
    sensors: Sensors | None = None  # this drone's own, replacing the scenario's [sensors] whole
    # its rope: the payload hook it ties to (an index into [payload] attach_points; None: the planner gives it the
    # nearest free one) and its own length [m] (None: the payload's rope_length)
    hook: Annotated[int, msgspec.Meta(ge=0)] | None = None
    rope_length: RopeLength | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_id(self.id)
        if self.start[2] < 0:
            raise ValueError("start: z must be >= 0 (the ground is z = 0)")

    def vehicle(self, default: Vehicle) -> Vehicle:
        """This drone's vehicle: the scenario default with this entry's overrides."""
        overrides = {k: getattr(self, k) for k in Vehicle.__struct_fields__ if getattr(self, k) is not None}
        return msgspec.structs.replace(default, **overrides)


class Wind(_Config):
    """Wind on every drone and the box: a mean plus gusts, first-order filtered noise (a Gauss-Markov process, the
    simplest Dryden-like model), seeded by sim.seed."""

    velocity: Vec3 = (0.0, 0.0, 0.0)  # m/s, world ENU: the mean wind (where the air goes)
    gust_std: Annotated[float, msgspec.Meta(ge=0, le=20.0)] = 0.0  # m/s, per horizontal axis (vertical: half)
    gust_time_s: Annotated[float, msgspec.Meta(gt=0, le=600.0)] = 2.0  # s, how long a gust lasts (correlation)
    air_density: Annotated[float, msgspec.Meta(gt=0, le=2.0)] = 1.225  # kg/m^3

    def __post_init__(self) -> None:
        super().__post_init__()
        if math.hypot(*self.velocity) > 30.0:
            raise ValueError("velocity: over 30 m/s is a storm no multirotor flies in")


class Plan(_Config):
    waypoints: Annotated[tuple[Vec3, ...], msgspec.Meta(max_length=1000)]  # m: where the BOX goes, in order
    tolerance: Annotated[float, msgspec.Meta(gt=0, le=10.0)] = 0.15  # m: a waypoint is reached this close
    land: bool = True  # lower the box under the last waypoint, then land the drones
    speed: Annotated[float, msgspec.Meta(gt=0, le=10.0)] = 0.3  # m/s: how fast the references move
    settle_s: Annotated[float, msgspec.Meta(ge=0, le=600.0)] = 1.0  # s settled at a waypoint before advancing
    # m: settled means every drone this close to its reference on average (None: 20 % of the tolerance)
    settle_radius: Annotated[float, msgspec.Meta(gt=0, le=10.0)] | None = None
    # m: a joiner hooks its rope when this close to its slot (None: 0.1 m, or the tolerance if tighter)
    hook_radius: Annotated[float, msgspec.Meta(gt=0, le=10.0)] | None = None
    # a rigid payload's heading: "held" as it started, or "route": turned along each leg of the route (the team
    # turns it, 30 degrees a move, at each waypoint before the next leg)
    heading: Annotated[str, msgspec.Meta(pattern=r"^(held|route)$")] = "held"

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.waypoints:
            raise ValueError("waypoints: needs at least one waypoint")
        for i, w in enumerate(self.waypoints):
            if w[2] <= 0:
                raise ValueError(f"waypoints: waypoint {i} has z = {w[2]}; box waypoints must be above the ground")


class JoinEvent(_Config):
    id: DroneId
    start: Vec3

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_id(self.id)
        if self.start[2] < 0:
            raise ValueError("start: z must be >= 0 (the ground is z = 0)")


class Event(_Config):
    at: NonNegative  # s, simulation time
    join: JoinEvent


class Scenario(_Config):
    name: Annotated[str, msgspec.Meta(min_length=1)]
    drones: tuple[DroneSpec, ...]
    plan: Plan
    sim: SimConfig = SimConfig()
    vehicle: Vehicle = Vehicle()
    payload: Payload | None = None
    controller: ControllerConfig = ControllerConfig()
    events: tuple[Event, ...] = ()
    wind: Wind | None = None
    sensors: Sensors = Sensors()
    uncertainty: Uncertainty = Uncertainty()

    def __post_init__(self) -> None:
        if not self.drones:
            raise ValueError("drones: needs at least one drone")
        seen: set[str] = set()
        for i, d in enumerate(self.drones):
            if d.id in seen:
                raise ValueError(f"drones[{i}].id: duplicate id {d.id!r}")
            seen.add(d.id)
        last = 0.0
        for i, e in enumerate(self.events):
            if e.join.id in seen:
                raise ValueError(f"events[{i}].join.id: {e.join.id!r} is already in the team")
            seen.add(e.join.id)
            if e.at < last:
                raise ValueError(f"events[{i}].at: {e.at} s is earlier than the event before (keep time order)")
            if e.at >= self.sim.duration:
                raise ValueError(f"events[{i}].at: {e.at} s is not before sim.duration = {self.sim.duration} s")
            last = e.at
        vehicles = self._resolved_vehicles()
        for i, (d, v) in enumerate(zip(self.drones, vehicles, strict=True)):
            own = 4 * v.max_rotor_force / (v.mass * self.sim.gravity)
            if own < LIFT_MARGIN:
                field = (f"drones[{i}].max_rotor_force" if d.max_rotor_force is not None else
                         f"drones[{i}].mass" if d.mass is not None else "vehicle.max_rotor_force")
                raise ValueError(f"{field}: {d.id}'s rotors give {own:.3f}x its own weight; each drone "
                                 f"needs >= {LIFT_MARGIN}x (max_rotor_force >= "
                                 f"{LIFT_MARGIN * v.mass * self.sim.gravity / 4:.4g} N for {v.mass:g} kg)")
        self._check_starts(vehicles)
        if self.payload is not None:
            self._check_rope_integration(min(v.mass for v in vehicles))
        margin = self.thrust_margin
        if margin < LIFT_MARGIN:
            raise ValueError(
                f"drones: the team's total thrust is {margin:.3f}x the weight of drones plus payload; "
                f"needs >= {LIFT_MARGIN}x"
            )
        if self.payload is not None and self.payload.rigid:
            self._check_body()
        elif self.payload is not None:
            for i, d in enumerate(self.drones):
                if d.rope_length is not None or d.hook is not None:
                    field = "rope_length" if d.rope_length is not None else "hook"
                    raise ValueError(f"drones[{i}].{field}: a drone's own rope or hook needs a rigid payload "
                                     f"([payload] shape = \"box\"); a point payload's ropes are all its own")
                gap, rope = math.dist(d.start, self.payload.start), self.rope_length_of(d)
                if gap > rope:
                    raise ValueError(f"drones[{i}].start: {d.id} starts {gap:.2f} m from the payload, beyond "
                                     f"rope_length = {rope:g} m (its rope would be taut at t = 0)")

    def rope_length_of(self, d: DroneSpec) -> float:
        return d.rope_length if d.rope_length is not None else self.payload.rope_length

    @property
    def largest_team(self) -> int:
        """How many drones the team reaches: the initial ones and every scheduled joiner."""
        return len(self.drones) + len(self.events)

    def hook_points(self) -> tuple[tuple[float, float, float], ...]:
        """A rigid payload's attach points [m; body frame]: its own, or one per drone of its largest team."""
        return self.payload.hooks(self.largest_team)

    def _check_body(self) -> None:
        """A rigid payload: a hook for every drone of its largest team, each named hook one that exists and is
        nobody else's, every drone within its rope's reach of a hook at the start, and a ground contact RK4
        resolves."""
        p, team, hooks = self.payload, self.largest_team, self.hook_points()
        if len(hooks) < team:
            raise ValueError(f"payload.attach_points: {len(hooks)} hooks for a team of up to {team} drones (one "
                             f"each)")
        taken: dict[int, str] = {}
        rest = (p.start[0], p.start[1], p.start[2] + p.size[2] / 2)  # its centre, resting level
        for i, d in enumerate(self.drones):
            if d.hook is not None:
                if d.hook >= len(hooks):
                    raise ValueError(f"drones[{i}].hook: {d.hook} is not an attach point (there are {len(hooks)})")
                if d.hook in taken:
                    raise ValueError(f"drones[{i}].hook: attach point {d.hook} is taken by {taken[d.hook]}")
                taken[d.hook] = d.id
            near = [d.hook] if d.hook is not None else range(len(hooks))
            gap = min(math.dist(d.start, [r + c for r, c in zip(rest, hooks[h], strict=True)]) for h in near)
            if gap > self.rope_length_of(d):
                what = f"its hook {d.hook}" if d.hook is not None else "every hook"
                raise ValueError(f"drones[{i}].start: {d.id} starts {gap:.2f} m from {what}, beyond its rope's "
                                 f"{self.rope_length_of(d):g} m (the rope would be taut at t = 0)")
        k, c = p.contact(self.sim.gravity)
        omega, rate = math.sqrt(8 * k / p.mass), 8 * c / p.mass  # all eight corners at once: the stiffest it gets
        if max(omega, rate) * self.sim.physics_dt > RK4_OMEGA_DT_MAX:
            raise ValueError(f"sim.physics_dt: {self.sim.physics_dt:g} s is too coarse for the payload's ground "
                             f"contact (stiffness {k:.4g} N/m, damping {c:.4g} N s/m per corner: {max(omega, rate):.0f}"
                             f" rad/s on {p.mass:g} kg); RK4 needs physics_dt <= "
                             f"{RK4_OMEGA_DT_MAX / max(omega, rate):.2g} s (or a softer contact)")

    def _resolved_vehicles(self) -> list[Vehicle]:
        out = []
        for i, d in enumerate(self.drones):
            try:
                out.append(d.vehicle(self.vehicle))
            except ValueError as exc:  # an override that makes the vehicle unphysical names the drone
                raise ValueError(f"drones[{i}].{exc}") from None
        return out

    def _check_starts(self, vehicles: list[Vehicle]) -> None:
        """Drones (joiners included) stand at least START_GAP_M and two rotor spans apart."""
        gap = max(START_GAP_M, 2 * max(v.span_m for v in [*vehicles, self.vehicle]))
        places = [(f"drones[{i}].start", d.id, d.start) for i, d in enumerate(self.drones)]
        places += [(f"events[{i}].join.start", e.join.id, e.join.start) for i, e in enumerate(self.events)]
        for k, (field, who, p) in enumerate(places):
            for _, other, q in places[:k]:
                if math.dist(p, q) < gap:
                    raise ValueError(f"{field}: {who} starts {math.dist(p, q):.3f} m from {other}; drones must "
                                     f"stand at least {gap:.2f} m apart")

    def _check_rope_integration(self, lightest_drone_kg: float) -> None:
        """RK4 must resolve the fastest rope mode at physics_dt: a box held by every drone the scenario reaches,
        each rope pulling box and drone apart (stiffness: omega = sqrt(k (n / m_box + 1 / m_drone)); damping:
        the rate c (n / m_box + 1 / m_drone))."""
        p, dt = self.payload, self.sim.physics_dt
        inv_mass = (len(self.drones) + len(self.events)) / p.mass + 1.0 / lightest_drone_kg
        omega = math.sqrt(p.rope_stiffness * inv_mass)
        rate = p.rope_damping * inv_mass
        fastest = max(omega, rate)
        if fastest * dt > RK4_OMEGA_DT_MAX:
            cause = (f"rope_stiffness = {p.rope_stiffness:g} N/m gives a rope mode of {omega:.0f} rad/s"
                     if omega >= rate else f"rope_damping = {p.rope_damping:g} N s/m gives a rope rate of "
                                          f"{rate:.0f} 1/s")
            raise ValueError(f"sim.physics_dt: {dt:g} s is too coarse for these ropes: {cause} with a "
                             f"{p.mass:g} kg box; RK4 needs physics_dt <= {RK4_OMEGA_DT_MAX / fastest:.2g} s "
                             f"(or softer ropes, or a heavier box)")

    def sensors_of(self, drone_id: str) -> SensorSpec:
        """A drone's sensors: its own [[drones]] sensors, else the scenario's (joiners too)."""
        own = next((d.sensors for d in self.drones if d.id == drone_id and d.sensors is not None), None)
        return (own or self.sensors).resolved()

    @property
    def position_noise_m(self) -> float:
        """[m] the largest position noise of any drone's sensors (the norm of its per-axis standard deviations):
        how well the worst-informed drone can know where it is."""
        specs = [self.sensors_of(d.id) for d in self.drones] + [self.sensors.resolved()]
        return max(spec.position_noise_m for spec in specs)

    def vehicles(self) -> dict[str, Vehicle]:
        """Each initial drone's resolved vehicle, by id."""
        return {d.id: d.vehicle(self.vehicle) for d in self.drones}

    @property
    def thrust_margin(self) -> float:
        """Total max rotor thrust of the initial team over the weight of drones plus payload (dimensionless)."""
        vehicles = [d.vehicle(self.vehicle) for d in self.drones]
        thrust_n = sum(4 * v.max_rotor_force for v in vehicles)
        mass_kg = sum(v.mass for v in vehicles) + (self.payload.mass if self.payload else 0.0)
        return thrust_n / (mass_kg * self.sim.gravity)


_AT = re.compile(r"^(?P<reason>.*) - at `\$(?P<path>[^`]*)`$", re.DOTALL)
_UNKNOWN = re.compile(r"^Object contains unknown field `(?P<key>[^`]*)`$")
_MISSING = re.compile(r"^Object missing required field `(?P<key>[^`]*)`$")
_FIELD_REASON = re.compile(r"^(?P<key>[A-Za-z_][\w\[\].]*): (?P<reason>.*)$", re.DOTALL)


def _one_line(message: str) -> tuple[str, str]:
    """Turn a msgspec validation message into (field path, reason)."""
    m = _AT.match(message)
    path, reason = (m["path"].lstrip("."), m["reason"]) if m else ("", message)
    for pattern, text in ((_UNKNOWN, "unknown key"), (_MISSING, "required key is missing")):
        k = pattern.match(reason)
        if k:
            return (f"{path}.{k['key']}" if path else k["key"]), text
    k = _FIELD_REASON.match(reason)
    if k:
        return (f"{path}.{k['key']}" if path else k["key"]), k["reason"]
    return path or "(top level)", reason[:1].lower() + reason[1:]


def parse_scenario(text: str, source: str = "<string>") -> Scenario:
    """Decode and validate scenario TOML text; raise ScenarioError with a one-line message naming the field."""
    try:
        return msgspec.toml.decode(text.encode(), type=Scenario, strict=True)
    except msgspec.ValidationError as exc:
        field, reason = _one_line(str(exc))
        raise ScenarioError(f"{source}: {field}: {reason}".replace("\n", " ")) from None
    except msgspec.DecodeError as exc:
        raise ScenarioError(f"{source}: invalid TOML: {exc}".replace("\n", " ")) from None
    except RecursionError:
        raise ScenarioError(f"{source}: invalid TOML: nested too deeply") from None


def load_scenario(path: str | Path) -> Scenario:
    """Read, decode and validate a scenario file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
        raise ScenarioError(f"{path}: cannot read file: {reason}") from None
    return parse_scenario(text, str(path))


def summary(s: Scenario) -> str:
    """A short human summary of team, payload and thrust margin."""
    lines = [f"scenario {s.name!r}: {len(s.drones)} drones, {len(s.plan.waypoints)} box waypoints, "
             f"control {s.sim.control_dt * 1e3:g} ms / physics {s.sim.physics_dt * 1e3:g} ms, "
             f"duration {s.sim.duration:g} s"]
    for d in s.drones:
        v = d.vehicle(s.vehicle)
        lines.append(f"  drone {d.id}: {v.mass * 1e3:g} g, max thrust {4 * v.max_rotor_force:.2f} N, "
                     f"start ({d.start[0]:g}, {d.start[1]:g}, {d.start[2]:g}) m")
    for e in s.events:
        lines.append(f"  at {e.at:g} s: {e.join.id} joins from ({', '.join(f'{c:g}' for c in e.join.start)}) m")
    if s.payload:
        p = s.payload
        lines.append(f"  payload: {p.mass * 1e3:g} g on ropes l0 {p.rope_length:g} m, k {p.rope_stiffness:g} N/m, "
                     f"c {p.rope_damping:g} N s/m")
        if p.rigid:
            lines.append(f"  payload body: a {p.shape} {' x '.join(f'{c:g}' for c in p.size)} m, inertia "
                         f"{', '.join(f'{j:.3g}' for j in p.principal_inertia)} kg m^2, "
                         f"{len(s.hook_points())} hooks, friction {p.friction:g}")
    else:
        lines.append("  payload: none (drones only)")
    lines.append(f"  thrust margin: {s.thrust_margin:.2f}x the weight carried (needs >= {LIFT_MARGIN}x)")
    spec = s.sensors.resolved()
    if not spec.ideal or any(not s.sensors_of(d.id).ideal for d in s.drones):
        lines.append(f"  sensors: {spec.preset} (position noise up to {s.position_noise_m * 1e3:.3g} mm, "
                     f"latency {spec.latency_s * 1e3:g} ms), estimator {s.controller.estimator_for(spec)}")
    u = s.uncertainty
    if u.mass or u.inertia or u.thrust or u.arm:
        lines.append(f"  model error: mass {u.mass:.0%}, inertia {u.inertia:.0%}, thrust {u.thrust:.0%}, "
                     f"arm {u.arm:.0%} (signs drawn per drone from sim.seed)")
    return "\n".join(lines)
