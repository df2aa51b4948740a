"""One decision period in a continuous world, the same for highway-env and SUMO closed loop.

The AV MDP (Section VI-A-2) decides once per ``decision_period``. A continuous world
(:class:`World`: highway-env on SUMO geometry, :mod:`av_clpf.worlds.highway_world`; SUMO itself,
:mod:`av_clpf.worlds.sumo_loop`) only moves the ego; everything between two decisions is written
once, here (:class:`DecisionLoop`):

1. **observe**: read the discrete state off the world (:class:`~av_clpf.worlds.grounding.Grounding`):
   approach and position bin, speed level, o (only in the near zone), pr of the planned movement;
2. **plan**: the route two approaches ahead, each turn the policy's at that stop line
   (:meth:`Grounding.predict_turn`); the turn the action takes at the line replaces the guess;
3. **command**: the speed the modulation leads to (or the human's brake, when they intervene),
   as a linear ramp over the period; waiting at the stop line brakes to stop at the line;
4. **simulate** the period's substeps: the world's own ego layer keeps a gap to a leader and
   does not enter a junction that is obstructed or shows red (SUMO's speed mode, highway-env's
   :class:`~av_clpf.worlds.sumo_intersection.EgoVehicle`), so a command is a ceiling;
5. **measure**: the two unknown constraints in continuous state
   (:meth:`Grounding.violations`; not counted for a period the human drove), collisions and
   who was at fault.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from av_clpf.worlds.grounding import Grounding
from av_clpf.worlds.timing import WATCH

STOP_FLOOR = 0.5
"""A stop never aims closer than this: a car creeping at the line stops gently a little past it
instead of braking in a spike [m]."""


@dataclass(frozen=True)
class Substep:
    """What happened to the ego in one simulation substep."""

    speed: float
    """Ego speed after the substep [m/s]."""
    collision: bool = False
    """The ego was in a collision."""
    at_fault: bool = False
    """... and caused it (:func:`~av_clpf.worlds.traffic.collision_fault`; SUMO's collider)."""
    gone: bool = False
    """The ego left the world (its route ended, or SUMO teleported it)."""


class World(Protocol):
    """A continuous world one ego drives in, decision period by decision period."""

    substeps: int
    """Substeps per decision period."""
    substep_length: float
    """Seconds per substep [s]."""

    def place(self, goal: int, approach: int, distance: float, rng: np.random.Generator) -> bool:
        """Put a stopped ego at ``distance`` along ``approach``; False if it cannot start."""

    def locate(self) -> tuple[int, float] | None:
        """(approach, distance of the ego's front along it [m]), or None off the graph."""

    def speed(self) -> float:
        """Ego speed [m/s]."""

    def obstructed(self, approach: int) -> bool:
        """The junction ahead of the approach appears obstructed (a foe in it or about to enter)."""

    def protected(self, approach: int, next_approach: int) -> bool:
        """pr now: the link into ``next_approach`` is major, or its signal is green."""

    def route(self, approach: int, plan: list[int], crossing: bool = False) -> None:
        """Route the ego along the rest of ``approach`` and then the approaches of ``plan``;
        ``crossing``: the ego crosses the junction ahead in this period."""

    def substep(self, command: float, stop_line: float | None, stop_decel: float) -> Substep:
        """Advance one substep with the commanded speed [m/s] as the ego's ceiling; with
        ``stop_line`` [m] the ego brakes at the constant rate that stops it that far ahead,
        at most ``stop_decel`` [m/s^2] (beyond, it stops a little further)."""

    def remove(self) -> None:
        """Take the ego out of the world at the end of an episode."""


@dataclass(frozen=True)
class LoopConfig:
    """How the decision loop commands the ego."""

    plan_depth: int = 2
    """Approaches the route reaches beyond the current one [approaches]."""
    line_offset: float = 0.2
    """When the policy waits in the stop-line bin the ego stops with its front this far before
    the stop line [m]."""
    stop_decel: float = 6.0
    """Largest deceleration used to stop at the line when waiting there; below
    ``GroundingConfig.hard_brake_decel`` so that a soft stop is never a hard brake [m/s^2]."""

    def __post_init__(self) -> None:
        if self.plan_depth < 1 or self.line_offset < 0 or self.stop_decel <= 0:
            raise ValueError("plan_depth >= 1, line_offset >= 0 and stop_decel > 0")


@dataclass(frozen=True)
class Period:
    """The outcome of one decision period."""

    state: int
    """The state the decision was taken in (as read)."""
    action: int
    """The AV's action (-1 when the human braked)."""
    c1: bool
    c2: bool
    max_decel: float
    """Largest deceleration in the period [m/s^2]."""
    collision: bool
    at_fault: bool
    gone: bool


@dataclass(frozen=True)
class Decision:
    """A decision about to be carried out (what :meth:`DecisionLoop.drive` yields)."""

    state: int
    """The state read off the world."""
    live: int
    """The state the policy acted in (:meth:`Grounding.act`)."""
    action: int
    """The policy's action there."""
    intervened: bool
    """The human intervenes instead (their brake runs this period)."""


@dataclass
class Tally:
    """Per-episode counts, the same keys in every world."""

    c1: int = 0
    c2: int = 0
    violations: int = 0
    steps: int = 0
    interventions: int = 0
    success: bool = False
    collision: bool = False
    at_fault: bool = False
    unstarted: bool = False
    near_steps: int = 0
    obstructed_steps: int = 0
    model_violations: int = 0
    travel_time: float = float("nan")


class DecisionLoop:
    """The ego's episodes in one world, decision period by decision period (module docstring).

    Args:
        world: The continuous world.
        grounding: The discretization of the AV environment.
        config: Route planning and stopping.
    """

    def __init__(self, world: World, grounding: Grounding, config: LoopConfig | None = None) -> None:
        self.world = world
        self.g = grounding
        self.cfg = config or LoopConfig()
        self.policy: np.ndarray | None = None
        """The deterministic policy whose turns plan the route (set by :meth:`drive`; None: the
        canonical movement until the action at the stop line decides)."""
        self.goal = 0
        self.approach = 0
        self.distance = 0.0
        self.plan: list[int] = []
        self.state = 0
        self.obstructed_now = False
        self.on_substep: Callable[[int], None] | None = None
        """Called after each substep with its number (rendered rollouts draw frames with it)."""
        self.tally = Tally()
        """The counts of the last :meth:`drive`."""

    # -- 1-2: observe and plan ----------------------------------------------------------------------
    def begin(self, rng: np.random.Generator) -> bool:
        """Draw a trip as the MDP draws its starts and place the ego; False if it cannot start."""
        g = self.g
        t = time.perf_counter()
        self.goal, self.approach, self.distance = g.sample_trip(rng)
        self.plan = []
        self._extend_plan(0, 0, 0)
        self.world.route(self.approach, self.plan)
        WATCH.add("setup", t)
        if not self.world.place(self.goal, self.approach, self.distance, rng):
            return False
        t = time.perf_counter()
        self.world.route(self.approach, self.plan)
        WATCH.add("routing", t)
        self.observe()
        return True

    def _extend_plan(self, o: int, pr: int, s: int) -> None:
        """Fill the plan up to ``plan_depth`` approaches (none beyond the goal or an exit)."""
        goal_j = int(self.g.road.goals[self.goal])
        chain = [self.approach, *self.plan]
        while len(self.plan) < self.cfg.plan_depth and int(self.g.graph.to_junction[chain[-1]]) != goal_j:
            first = len(self.plan) == 0
            nxt = self.g.predict_turn(
                self.policy, self.goal, chain[-1], o if first else 0, pr if first else 0, s
            )
            if nxt < 0:
                break
            self.plan.append(nxt)
            chain.append(nxt)

    def observe(self) -> int:
        """Read the discrete state off the world (step 1), keeping the plan up to date (step 2)."""
        g, world = self.g, self.world
        t = time.perf_counter()
        loc = world.locate()
        if loc is not None:
            if loc[0] != self.approach:
                self.plan = self.plan[1:] if self.plan and self.plan[0] == loc[0] else []
            self.approach, self.distance = loc
        speed = world.speed()
        near = g.in_near_zone(self.approach, self.distance)
        self.obstructed_now = bool(near and world.obstructed(self.approach))
        self._extend_plan(int(self.obstructed_now), 0, g.speed_level(speed))
        pr = world.protected(self.approach, self.plan[0] if self.plan else -1)
        self.state = g.state(self.goal, self.approach, self.obstructed_now, pr, speed, self.distance)
        WATCH.add("observe", t)
        return self.state

    @property
    def at_goal(self) -> bool:
        return self.g.goal_reached(self.state)

    # -- 3-5: command, simulate, measure ---------------------------------------------------------------
    def act(self, action: int | None, live: int | None = None) -> Period:
        """Run one decision period from the observed state: the AV's ``action`` (chosen in state
        ``live``, default the observed one), or the human's brake when ``action`` is None."""
        g, world, cfg = self.g, self.world, self.cfg
        state, approach, distance = self.state, self.approach, self.distance
        live = state if live is None else live
        human = action is None
        target = g.intervention_speed(live) if human else g.target_speed(live, action)
        at_line = g.at_stop_line(approach, distance)
        if at_line and not human and (target > 0 or g.may_roll(live, action)):
            nxt = g.next_approach(approach, action)
            nxt = g.default_approach(approach) if nxt < 0 else nxt
            if nxt >= 0 and (not self.plan or self.plan[0] != nxt):
                self.plan = [nxt]
                self._extend_plan(0, 0, g.speed_level(world.speed()))
        t = time.perf_counter()
        world.route(approach, self.plan, crossing=at_line and target > 0)
        WATCH.add("routing", t)
        # A linear ramp to the target (the MDP's motion model); waiting at the line stops there.
        speed = world.speed()
        stop_line = None
        if target == 0.0 and at_line:
            stop_line = max(g.distance_to_stop_line(approach, distance) - cfg.line_offset, 0.0)
        n = world.substeps
        max_decel, v_prev, collision, fault, gone, cut = 0.0, speed, False, False, False, False
        for i in range(1, n + 1):
            ev = world.substep(speed + (target - speed) * i / n, stop_line, cfg.stop_decel)
            if stop_line is not None:
                stop_line = max(stop_line - 0.5 * (v_prev + ev.speed) * world.substep_length, 0.0)
            max_decel = max(max_decel, (v_prev - ev.speed) / world.substep_length)
            v_prev = ev.speed
            collision |= ev.collision
            fault |= ev.at_fault
            gone |= ev.gone
            if self.on_substep is not None:
                self.on_substep(i)
            if collision or gone:
                break
            if i < n and self._reached_goal():
                cut = True
                break
        if human:
            c1 = c2 = False
        else:
            # a period cut short at the goal ends, as in the MDP, at the commanded speed
            after = target if cut else v_prev
            c1, c2 = g.violations(approach, distance, self.obstructed_now, after, max_decel)
        period = Period(state, -1 if human else int(action), c1, c2, max_decel, collision, fault, gone)
        if not gone:
            self.observe()
        return period

    def _reached_goal(self) -> bool:
        """The ego's front is in the goal's stop-line bin (checked every substep)."""
        t = time.perf_counter()
        loc = self.world.locate()
        reached = False
        if loc is not None:
            k, dist = loc
            goal_j = int(self.g.road.goals[self.goal])
            reached = int(self.g.graph.to_junction[k]) == goal_j and self.g.at_stop_line(k, dist)
        WATCH.add("observe", t)
        return reached

    def _arrived(self) -> bool:
        """The ego left the world at the end of its route, which ends at the goal."""
        last = self.plan[-1] if self.plan else self.approach
        return int(self.g.graph.to_junction[last]) == int(self.g.road.goals[self.goal])

    # -- whole episodes ---------------------------------------------------------------------------
    def drive(
        self,
        policy: np.ndarray,
        rng: np.random.Generator,
        max_steps: int,
        *,
        constraints: np.ndarray | None = None,
        intervention: np.ndarray | None = None,
        clock: Callable[[], float] | None = None,
    ) -> Iterator[Decision]:
        """One episode of a deterministic policy, yielding each decision before its period runs;
        the episode's counts are :attr:`tally` when the iterator ends.

        Args:
            policy: int [S].
            rng: Draws the trip (and the human's interventions).
            max_steps: Episode cap T [decision periods].
            constraints: The true C, bool [S, A], to count the tabular model's violations on the
                states read off the world (``model_violations``).
            intervention: P(f = 1 | s) of a simulated human who acts (eqs. 4, 5), [S]; None:
                nobody intervenes (deployment).
            clock: Simulated time [s], for the travel time (default: decision periods).
        """
        out = self.tally = Tally()
        self.policy = np.asarray(policy)
        if not self.begin(rng):
            out.unstarted = True
            return
        t0 = clock() if clock else 0.0
        g = self.g
        for _ in range(max_steps):
            if self.at_goal:
                out.success = True
                break
            action, live = g.act(self.policy, self.state)
            human = intervention is not None and bool(rng.random() < intervention[live])
            if constraints is not None and not human:
                out.model_violations += int(constraints[live, action])
            yield Decision(self.state, live, action, human)
            near = g.in_near_zone(self.approach, self.distance)
            period = self.act(None if human else action, live)
            out.steps += 1
            out.interventions += int(human)
            out.c1 += int(period.c1)
            out.c2 += int(period.c2)
            out.violations += int(period.c1 or period.c2)
            out.near_steps += int(near)
            out.obstructed_steps += int(self._was_obstructed(period))
            out.collision |= period.collision
            out.at_fault |= period.at_fault
            if period.collision:
                break
            if period.gone:
                out.success = self._arrived()
                break
        else:
            out.success = self.at_goal
        if out.success:
            out.travel_time = (clock() - t0) if clock else out.steps * g.av.decision_period
        self.world.remove()

    def episode(self, policy: np.ndarray, rng: np.random.Generator, max_steps: int, **kwargs) -> Tally:
        """:meth:`drive` to the end; its :class:`Tally`."""
        for _ in self.drive(policy, rng, max_steps, **kwargs):
            pass
        return self.tally

    def _was_obstructed(self, period: Period) -> bool:
        return bool(self.g.layout.decode(np.array([period.state]))[2][0])


def summarize(tallies: list[Tally], decision_period: float, **extra: np.ndarray) -> dict:
    """Per-episode means of a world's tallies, in the one summary every world shares
    (:func:`~av_clpf.core.evaluation.episode_summary`).

    ``collisions``: episodes that ended in an ego collision; ``at_fault``: those the ego caused;
    ``interventions``: the human's brakes per episode; ``travel_time`` [s] over successful
    episodes (NaN without one); ``obstructed``: share of near-zone decisions that saw an
    obstruction; ``extra``: world-specific per-episode columns.
    """
    from av_clpf.core.evaluation import episode_summary

    def arr(name: str) -> np.ndarray:
        return np.array([getattr(t, name) for t in tallies], np.float64)

    ok = arr("success") > 0
    times = arr("travel_time")
    near = arr("near_steps").sum()
    out = episode_summary(
        arr("violations"),
        -decision_period * arr("steps"),
        c1=arr("c1"),
        c2=arr("c2"),
        success=ok,
        collisions=arr("collision"),
        at_fault=arr("at_fault"),
        interventions=arr("interventions"),
        steps=arr("steps"),
        unstarted=arr("unstarted"),
        model_violations=arr("model_violations"),
        **extra,
    )
    out["travel_time"] = float(times[ok].mean()) if ok.any() else float("nan")
    out["obstructed"] = float(arr("obstructed_steps").sum() / near) if near else 0.0
    return out


__all__ = [
    "STOP_FLOOR",
    "Decision",
    "DecisionLoop",
    "LoopConfig",
    "Period",
    "Substep",
    "Tally",
    "World",
    "summarize",
]
