"""Formation statics (pure): where N drones hold a box on their ropes, and which team sizes a scenario can fly.

Kernel code: the scenario check, the simhost's join admission and the planner all use it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cooplift.scenario import Payload, Scenario, ScenarioError


@dataclass(frozen=True)
class Formation:
    """N slots evenly spaced on a circle around the box, at the height where each rope holds its share statically."""

    n: int
    radius_m: float  # horizontal distance slot - box
    height_m: float  # slot height above the box
    tension_n: float  # static rope tension per drone
    rope_angle_rad: float  # rope angle from the vertical

    def offsets(self, phase_rad: float = np.pi / 2) -> np.ndarray:
        """(n, 3) slot positions relative to the box [m; world ENU]; slot 0 at phase_rad (default +y)."""
        a = phase_rad + 2 * np.pi * np.arange(self.n) / self.n
        return np.column_stack([self.radius_m * np.cos(a), self.radius_m * np.sin(a), np.full(self.n, self.height_m)])

    @property
    def separation_m(self) -> float:
        """Distance between neighbouring slots."""
        return 2 * self.radius_m * np.sin(np.pi / self.n) if self.n > 1 else np.inf


def formation(n: int, payload: Payload, gravity: float, rope_angle_deg: float = 25.0,
              min_separation_m: float = 0.5) -> Formation:  # defaults: ROPE_ANGLE_DEG, MIN_SEPARATION_M
    """Static equilibrium of a box hanging from n drones on identical ropes at the given angle from vertical:
    n T cos(a) = m g, rope length L = l0 + T / k, slot at radius L sin(a), height L cos(a). The angle widens until
    neighbouring slots are at least min_separation_m apart."""
    if n < 1:
        raise ValueError("a formation needs at least one drone")
    if n == 1:
        rope_angle_deg = 0.0  # a lone drone holds the box from straight above
    for angle in np.arange(rope_angle_deg, 80.0, 0.5):
        a = np.deg2rad(angle)
        tension = payload.mass * gravity / (n * np.cos(a))
        length = payload.rope_length + tension / payload.rope_stiffness
        f = Formation(n, length * np.sin(a), length * np.cos(a), tension, a)
        if f.separation_m >= min_separation_m:
            return f
    raise ValueError(f"no formation of {n} drones keeps them {min_separation_m} m apart on these ropes")


SLACK_M = 0.05  # a slack slot leaves the rope this much shorter than its unstretched length


def slack_offset(offset: np.ndarray, rope_length_m: float, slack_m: float = SLACK_M) -> np.ndarray:
    """The slot with the rope just slack (slack_m short of its unstretched length): same radius, lower, so the
    slack ring keeps the loaded ring's spacing; straight in along the rope if the ring is wider than the rope."""
    reach = rope_length_m - slack_m
    r = float(np.linalg.norm(offset[:2]))
    if r < reach:
        return np.array([offset[0], offset[1], np.sqrt(reach**2 - r**2)])
    return offset / np.linalg.norm(offset) * reach


MIN_SEPARATION_M = 0.5  # neighbouring slots at least this far apart
ROPE_ANGLE_DEG = 25.0  # the loaded ropes' angle from the vertical, widened only if the ring needs it


TILT_BUDGET = 0.55  # a drone holding its share of the box at rest tilts at most this fraction of its tilt limit
# (a little over half: the heavy class's 3 kg box under 2.5 kg quads hangs them at 7.6 of 15 deg on 25 deg ropes)


@dataclass(frozen=True)
class Lift:
    """What the formation must leave the team's drones: the lightest drone's mass and the controller's tilt limit."""

    drone_mass_kg: float
    max_tilt_deg: float


def lift_of(s: Scenario) -> Lift:
    """The scenario's Lift: its lightest vehicle (the one a given rope pull tilts most) and its tilt limit."""
    masses = [s.vehicle.mass] + [d.vehicle(s.vehicle).mass for d in s.drones]
    return Lift(min(masses), s.controller.max_tilt_deg)


def max_rope_angle_deg(n: int, payload: Payload, lift: Lift) -> float:
    """The widest rope angle from the vertical at which a drone holding its share at rest tilts by no more than
    TILT_BUDGET of its limit. A rope at angle a pulls its drone sideways by (M g / n) tan a against a thrust of
    (m + M / n) g, so the drone tilts by atan(tan a (M / n) / (m + M / n))."""
    share = payload.mass / n
    budget = np.tan(np.deg2rad(TILT_BUDGET * lift.max_tilt_deg))
    return float(np.rad2deg(np.arctan(budget * (lift.drone_mass_kg + share) / share)))


def static_tilt_deg(f: Formation, payload: Payload, lift: Lift | None) -> float:
    """How far a drone of the formation tilts at rest, holding its share of the box (0 without a Lift)."""
    if lift is None or payload.mass <= 0.0:
        return 0.0
    share = payload.mass / f.n
    return float(np.rad2deg(np.arctan(np.tan(f.rope_angle_rad) * share / (lift.drone_mass_kg + share))))


def rope_angle_deg(n: int, payload: Payload, lift: Lift | None = None) -> float:
    """The loaded ropes' angle from the vertical: ROPE_ANGLE_DEG, or narrower where a drone would hang at rest
    tilted by more than TILT_BUDGET of its tilt limit (max_rope_angle_deg). At 25 deg a box several times the
    drones' weight leaves them no tilt to hold their places (a 2.4 kg box under three 0.6 kg quads: 14.9 of 15 deg;
    the MPC rides its limit and the drones track 2.8x worse than with no box)."""
    if lift is None or n < 2 or payload.mass <= 0.0:
        return ROPE_ANGLE_DEG
    return min(ROPE_ANGLE_DEG, max_rope_angle_deg(n, payload, lift))


def separation_m(s: Scenario) -> float:
    """How far apart neighbouring slots must be for this scenario's drones: MIN_SEPARATION_M, or 1.5 rotor spans
    of its largest vehicle (a 2.5 kg quad needs more room than a 27 g one)."""
    spans = [s.vehicle.span_m] + [d.vehicle(s.vehicle).span_m for d in s.drones]
    return max(MIN_SEPARATION_M, 1.5 * max(spans))


def team_problem(n: int, payload: Payload, gravity: float, min_separation_m: float = 0.5,
                 lift: Lift | None = None) -> tuple[str, str] | None:  # default: MIN_SEPARATION_M
    """(field to blame, reason) if a team of n drones cannot carry this payload in formation; None if it can.
    lift (the lightest drone and the tilt limit) also bounds the ropes' angle (rope_angle_deg)."""
    try:
        f = formation(n, payload, gravity, rope_angle_deg(n, payload, lift), min_separation_m)
    except ValueError as exc:
        return "payload.rope_length", str(exc)
    tilt = static_tilt_deg(f, payload, lift)
    if lift is not None and n > 1 and tilt > TILT_BUDGET * lift.max_tilt_deg + 1e-9:  # widened past the budget
        steepest = np.deg2rad(max_rope_angle_deg(n, payload, lift))
        need = f.separation_m / (2 * np.sin(np.pi / n)) / np.sin(steepest) - f.tension_n / payload.rope_stiffness
        return "payload.mass", (
            f"a box of {payload.mass:g} kg tilts each of {n} drones of {lift.drone_mass_kg:g} kg by {tilt:.1f} deg at "
            f"rest (ropes {np.rad2deg(f.rope_angle_rad):.1f} deg from vertical to keep {f.separation_m:.2f} m between "
            f"slots), more than {TILT_BUDGET:.0%} of max_tilt_deg = {lift.max_tilt_deg:g}, which leaves the drones "
            f"too little tilt to hold their places; lighten the box, add drones or lengthen payload.rope_length to "
            f">= {need:.2f} m")
    if n > 1 and f.radius_m >= payload.rope_length - SLACK_M:
        stretch = f.tension_n / payload.rope_stiffness
        if stretch > 0.5 * payload.rope_length:  # the ropes are long enough; they stretch too much
            return "payload.rope_stiffness", (
                f"ropes of {payload.rope_stiffness:g} N/m stretch {stretch:.2f} m under their share of the box "
                f"({f.tension_n:.3g} N), which spreads the ring of {n} beyond the ropes' slack reach; stiffen them "
                f"to >= {2 * f.tension_n / payload.rope_length:.3g} N/m")
        return "payload.rope_length", (f"ropes of {payload.rope_length:g} m cannot hang slack below a ring of {n} "
                                       f"drones {f.separation_m:.2f} m apart")
    return None


def virtual_payload(n: int, gravity: float, min_separation_m: float = 0.5) -> Payload:
    """Without a box a team flies the formation of a virtual one: the paper's box and ropes, the ropes lengthened
    when a ring of n drones needs it (there is no rope to be too short)."""
    p = Payload()
    if n < 2 or team_problem(n, p, gravity, min_separation_m) is None:
        return p
    radius = min_separation_m / (2 * np.sin(np.pi / n))
    return Payload(rope_length=float(np.ceil((radius / np.sin(np.deg2rad(ROPE_ANGLE_DEG)) + 0.1) * 10) / 10))


def carried(s: Scenario, n: int) -> Payload:
    """The payload whose formation a team of n flies in this scenario (the virtual one without a box)."""
    return s.payload if s.payload is not None else virtual_payload(n, s.sim.gravity, separation_m(s))


def team_problem_of(s: Scenario, n: int) -> tuple[str, str] | None:
    """team_problem for a team of n in this scenario (its box or the virtual one, its drones' size and tilt)."""
    return team_problem(n, carried(s, n), s.sim.gravity, separation_m(s), lift_of(s) if s.payload else None)


def check_formations(s: Scenario, source: str) -> None:
    """Every team size the scenario reaches (initial team, then one more per join) must have a formation;
    raise ScenarioError naming the field otherwise (so nothing starts)."""
    sizes = [(len(s.drones), "drones")] + [(len(s.drones) + k + 1, f"events[{k}]") for k in range(len(s.events))]
    for n, field in sizes:
        problem = team_problem_of(s, n)
        if problem:
            raise ScenarioError(f"{source}: {problem[0]}: {problem[1]} (team of {n}, {field})")
