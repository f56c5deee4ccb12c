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


@dataclass(frozen=True)
class BodyFormation:
    """The slots of a team holding a rigid payload level at its heading: each drone above its own hook, its rope
    leaning out along the hook's horizontal offset from the centre of mass (in proportion to it), the weight shared
    by the body's statics. Offsets are from the payload's reference point, its bottom centre (on the ground: z = 0)."""

    n: int
    anchors: dict[str, np.ndarray]  # each drone's hook [m], from the bottom centre, the body level
    ropes: dict[str, np.ndarray]  # its loaded rope, hook -> slot [m]
    tensions: dict[str, float]  # static tension [N]
    shares: dict[str, float]  # each rope's vertical pull over the payload's weight: the statics' load shares
    rope_angle_rad: float  # the widest rope's angle from the vertical

    def offsets(self) -> dict[str, np.ndarray]:
        return {i: self.anchors[i] + self.ropes[i] for i in self.anchors}

    @property
    def radius_m(self) -> float:
        return max(float(np.linalg.norm(o[:2])) for o in self.offsets().values())

    @property
    def height_m(self) -> float:
        return float(np.mean([o[2] for o in self.offsets().values()]))

    @property
    def tension_n(self) -> float:
        return max(self.tensions.values())

    @property
    def separation_m(self) -> float:
        slots = list(self.offsets().values())
        return min((float(np.linalg.norm(a - b)) for k, a in enumerate(slots) for b in slots[:k]), default=np.inf)


def body_shares(payload: Payload, hooks_b: np.ndarray, gravity: float) -> np.ndarray:
    """The vertical pull (n,) [N] of each rope on hooks hooks_b (n, 3) [m; body frame] that holds the body level
    (force and moment balance: sum V = m g, sum V x = sum V y = 0; the least-norm solution when more than three
    ropes share it). ValueError naming why when none exists with every rope pulling."""
    weight = payload.mass * gravity
    a = np.vstack([np.ones(len(hooks_b)), hooks_b[:, 0], hooks_b[:, 1]])
    pulls, *_ = np.linalg.lstsq(a, np.array([weight, 0.0, 0.0]), rcond=None)
    if np.abs(a @ pulls - (weight, 0.0, 0.0)).max() > 1e-6 * weight:
        raise ValueError(f"hooks {hooks_b[:, :2].round(3).tolist()} m cannot hold the {payload.shape} level: its "
                         f"centre of mass is not above a point the ropes can balance (outside their hooks' hull)")
    if pulls.min() < -1e-9 * weight:
        k = int(np.argmin(pulls))
        raise ValueError(f"the rope at hook {hooks_b[k].round(3).tolist()} m would have to push ({pulls[k]:.3g} N) "
                         f"to hold the {payload.shape} level")
    return np.maximum(pulls, 0.0)


def body_formation(payload: Payload, hooks_b: dict[str, np.ndarray], rope_m: dict[str, float], gravity: float,
                   rope_angle_deg: float = 25.0, min_separation_m: float = 0.5) -> BodyFormation:
    """Static equilibrium of a level rigid payload on each drone's rope (hooks_b: its hook [m; body frame], rope_m:
    its unstretched length [m]): the vertical pulls from body_shares, each rope leaning out by kappa times its hook's
    horizontal offset (so the horizontal pulls cancel as the moments do), kappa such that the widest rope leans
    rope_angle_deg, widened until the slots are min_separation_m apart. ValueError if no level hold exists."""
    ids = list(hooks_b)
    r = np.array([hooks_b[i] for i in ids], dtype=float)
    pulls = body_shares(payload, r, gravity)
    rho = np.hypot(r[:, 0], r[:, 1])
    if len(ids) > 1 and rho.max() < 1e-9:
        raise ValueError(f"every hook lies on the vertical through the {payload.shape}'s centre: {len(ids)} drones "
                         f"would stand on one another")
    rest = np.array([0.0, 0.0, payload.size[2] / 2])
    for angle in np.arange(rope_angle_deg if len(ids) > 1 else 0.0, 80.0, 0.5):
        kappa = np.tan(np.deg2rad(angle)) / max(rho.max(), 1e-9)
        lean = np.column_stack([kappa * r[:, 0], kappa * r[:, 1], np.ones(len(ids))])
        tension = pulls * np.linalg.norm(lean, axis=1)
        lengths = np.array([rope_m[i] for i in ids]) + tension / payload.rope_stiffness
        ropes = lean / np.linalg.norm(lean, axis=1)[:, None] * lengths[:, None]
        f = BodyFormation(len(ids), {i: r[k] + rest for k, i in enumerate(ids)},
                          {i: ropes[k] for k, i in enumerate(ids)}, {i: float(tension[k]) for k, i in enumerate(ids)},
                          {i: float(pulls[k] / (payload.mass * gravity)) for k, i in enumerate(ids)},
                          float(np.arctan(kappa * rho.max())))
        if f.separation_m >= min_separation_m:
            return f
    raise ValueError(f"no level hold of the {payload.shape} keeps its {len(ids)} drones {min_separation_m} m apart")


def initial_hooks(payload: Payload, hooks_b: np.ndarray, drones: dict[str, np.ndarray],
                  named: dict[str, int]) -> dict[str, int]:
    """Which hook each initial drone's rope ties to: its named one, the others by the least total squared distance
    from their starts to the free hooks of the body resting level at its start (the simulator and the planner both
    take it from here)."""
    from scipy.optimize import linear_sum_assignment

    rest = np.array(payload.start, dtype=float) + (0.0, 0.0, payload.size[2] / 2)
    out = dict(named)
    free = [h for h in range(len(hooks_b)) if h not in named.values()]
    rest_ids = [i for i in drones if i not in named]
    if rest_ids:
        cost = np.array([[float(np.sum((drones[i] - rest - hooks_b[h]) ** 2)) for h in free] for i in rest_ids])
        rows, cols = linear_sum_assignment(cost)
        out.update({rest_ids[r]: free[c] for r, c in zip(rows, cols, strict=True)})
    return out


def initial_hooks_of(s: Scenario) -> dict[str, int]:
    """initial_hooks for a scenario with a rigid payload."""
    p = s.payload
    points = np.array(s.hook_points(), dtype=float)
    return initial_hooks(p, points, {d.id: np.array(d.start, dtype=float) for d in s.drones},
                         {d.id: d.hook for d in s.drones if d.hook is not None})


def nearest_free_hook(hooks_w: np.ndarray, taken: set[int], pos_m: np.ndarray) -> int:
    """The free hook (an index into hooks_w (H, 3), world ENU) nearest to pos_m: a joiner's."""
    free = [h for h in range(len(hooks_w)) if h not in taken]
    if not free:
        raise ValueError(f"all {len(hooks_w)} hooks are taken")
    return min(free, key=lambda h: float(np.linalg.norm(hooks_w[h] - pos_m)))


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


def check_body_formations(s: Scenario, source: str) -> None:
    """A rigid payload: the initial team on its hooks, then each joiner on the free hook nearest its start, must
    hold the body level with every rope pulling (body_formation); ScenarioError naming the field otherwise."""
    p = s.payload
    points = np.array(s.hook_points(), dtype=float)
    hooks = initial_hooks_of(s)
    ropes = {d.id: s.rope_length_of(d) for d in s.drones}
    rest = np.array(p.start, dtype=float) + (0.0, 0.0, p.size[2] / 2)
    steps = [("drones", None)] + [(f"events[{k}]", e.join) for k, e in enumerate(s.events)]
    for field, join in steps:
        if join is not None:
            hooks[join.id] = nearest_free_hook(rest + points, set(hooks.values()), np.array(join.start))
            ropes[join.id] = p.rope_length
        n = len(hooks)
        try:
            body_formation(p, {i: points[h] for i, h in hooks.items()}, ropes, s.sim.gravity,
                           rope_angle_deg(n, p, lift_of(s)), separation_m(s))
        except ValueError as exc:
            raise ScenarioError(f"{source}: payload.attach_points: {exc} (team of {n}, {field})") from None


def check_formations(s: Scenario, source: str) -> None:
    """Every team size the scenario reaches (initial team, then one more per join) must have a formation;
    raise ScenarioError naming the field otherwise (so nothing starts)."""
    if s.payload is not None and s.payload.rigid:
        check_body_formations(s, source)
        return
    sizes = [(len(s.drones), "drones")] + [(len(s.drones) + k + 1, f"events[{k}]") for k in range(len(s.events))]
    for n, field in sizes:
        problem = team_problem_of(s, n)
        if problem:
            raise ScenarioError(f"{source}: {problem[0]}: {problem[1]} (team of {n}, {field})")
