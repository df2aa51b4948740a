"""Discretization of the AV navigation domain (paper Section VI-A-2), grounded in highway-env.

The paper gives the state tuple (id, o, pr, s, x, theta) and the action set
(direction x speed modulation) but no numbers. The numbers here come from the
installed highway-env (1.12) so that a later step can replay an MB-CLPF policy on
highway-env's ``MDPVehicle``:

* ``highway_env/envs/common/abstract.py``: ``policy_frequency = 1`` [Hz], so one MDP
  step is one decision period of 1 s (``simulation_frequency = 15`` [Hz] substeps);
* ``highway_env/envs/intersection_env.py``: ``intersection-v0`` uses
  ``DiscreteMetaAction`` with ``target_speeds = [0, 4.5, 9]`` [m/s], which are our speed
  levels (9 m/s ~ 32 km/h, an urban approach speed; higher SUMO limits are not used, so
  every approach of the bundled networks has the same top level and a stop needs no
  precursor braking, see :mod:`av_clpf.road.domain`). ``MDPVehicle``'s
  ``FASTER``/``SLOWER`` meta-actions move one index up/down, which is our accelerate /
  soft brake (-4.5 m/s^2); a hard brake moves two indices (-9 m/s^2, about 1 g);
* ``highway_env/vehicle/controller.py``: ``ControlledVehicle.TAU_ACC = 0.6`` [s]
  (first-order speed tracking, so the target speed is mostly reached within one
  decision period); we therefore integrate a step with the mean of the old and
  the new level's speed.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from av_clpf.errors import InputError
from av_clpf.road.actions import DIRECTIONS, MODULATIONS, SUMO_DIRECTION
from av_clpf.road.network import MAX_SIGNAL_PHASE

HIGHWAY_ENV_POLICY_FREQUENCY = 1.0
"""``AbstractEnv.default_config()['policy_frequency']`` in highway-env 1.12 [Hz]."""
HIGHWAY_ENV_TARGET_SPEEDS = (0.0, 4.5, 9.0)
"""``IntersectionEnv.default_config()['action']['target_speeds']`` in highway-env 1.12 [m/s]."""
HIGHWAY_ENV_TAU_ACC = 0.6
"""``ControlledVehicle.TAU_ACC`` in highway-env 1.12 [s]."""


CALIBRATION_WORLDS = ("highway-env", "sumo")
"""The continuous worlds a calibration of the MDP's dynamics can come from."""
FEATURE_SETS = ("paper", "compact")
"""Feature maps phi(s, a) of the AV domain: ``paper`` (default) and the ``compact`` diagnostic."""


@dataclass(frozen=True)
class AVConfig:
    """Every constant of the AV domain; scenario TOML files may override fields in ``[config]``."""

    decision_period: float = 1.0 / HIGHWAY_ENV_POLICY_FREQUENCY
    """Duration of one MDP step, highway-env's 1 / policy_frequency [s]; the nominal reward is
    minus this per step (travel time)."""
    speed_levels: tuple[float, ...] = HIGHWAY_ENV_TARGET_SPEEDS
    """Discrete speeds s, highway-env ``MDPVehicle.target_speeds`` [m/s]; level 0 must be 0."""
    speed_limit_tolerance: float = 1.1
    """A level is allowed on an approach if its speed <= tolerance * the SUMO speed limit [-];
    level 1 is always allowed."""
    hard_brake_levels: int = 2
    """Speed levels removed by one hard brake (soft brake: 1, accelerate: +1) [levels]."""
    position_bins: int = 8
    """Position bins x per approach, equal lengths from far (0) to at the stop line [bins]; with
    13 m bins on a 106 m block, about one bin per step at 9 m/s, so an approach outlasts the
    human's 4-step horizon."""
    near_bins: int = 3
    """The near zone: the last ``near_bins`` bins (stop line included), from which the
    intersection, and an obstruction, can be seen [bins]; must leave bin 0 outside."""
    obstructed_speed_level: int = 1
    """Highest speed level allowed in the near zone of an intersection that appears obstructed,
    unknown constraint (1), and the crawl speed the human brakes to [level]."""
    obstruction_max: float = 0.5
    """Saturation of the probability that an approach's intersection appears obstructed when
    its near zone is entered [probability]."""
    obstruction_foe_scale: float = 6.0
    """Foe links at which the obstruction probability reaches 63 % of its saturation [links]."""
    obstruction_scale: float = 1.0
    """Scenario multiplier on the obstruction probability [-] (result clipped to [0, 1])."""
    obstruction_clear: float = 0.2
    """Probability that an apparent obstruction clears during one step [1/step]."""
    intervention_brake_levels: int = 1
    """How hard the human brakes when they intervene: the speed levels their brake removes in
    one decision period before the stop line (1: a soft brake, 4.5 m/s^2), never below
    ``obstructed_speed_level``; at the stop line they brake to a stop. The AV then goes on from
    the same or the next position bin [levels]."""
    max_signal_phase: float = MAX_SIGNAL_PHASE
    """Traffic-light phases are cut to at most this long, the same in the MDP's signal dynamics,
    highway-env and SUMO (:func:`~av_clpf.road.network.signal_plan`) [s]."""
    max_goals: int = 8
    """Size of the goal set; networks with at most this many intersections use all of them
    [intersections]."""
    max_states: int = 600_000
    """State budget: large networks get fewer goals (at least one) so that goals x states per
    goal stays below it [states]."""
    goal_seed: int = 0
    """Seed of the deterministic draw of the goal set on larger networks [-]."""
    discount: float = 0.99
    """Discount factor gamma of the nominal MDP [-]."""
    max_steps: int = 0
    """Episode cap T; 0 derives it from the network (twice the slowest shortest trip) [steps]."""
    calibration_world: str = "highway-env"
    """Which world's calibration the MDP uses when a network has one (``highway-env`` or
    ``sumo``; :mod:`av_clpf.road.calibration`)."""
    line_dwell: bool = True
    """Whether a car leaving the stop-line bin moving may still be short of the line a step later,
    with the calibration's per-approach ``dwell`` (:mod:`av_clpf.road.calibration`); off: it
    crosses in that step, the MDP's original motion. Needs a calibration that counted the dwell
    (every bundled one does). On by default with ``line_roll`` since session 28: measured with
    the U(1,4) and reactive runs of ``reproduce av`` (seed 0) on test2 and test3, 100 episodes per
    world (docs/av.md), the model's violations agree with the world's (within max(0.1, 25 %)) in 4
    of 8 rows with both flags and in 0 of 8 without; the runs deployed with them also violate less
    in both worlds (test3 highway-env 0.56-0.62 -> 0.26-0.30 per episode)."""
    line_roll: bool = True
    """With ``line_dwell``: whether a stop ordered in the stop-line bin while moving may roll over
    the line into the junction (the calibration's ``overshoot``, by the level at the start) and
    the speed level reached depends on the level at the start too (``speed_from``); off: such a
    stop stays at the line and the level reached follows ``speed``. Measured on train (highway-env,
    U(1,4) and reactive, 100 episodes; the table in docs/av.md): with the dwell alone the model's
    travel time is 25-31 % above the world's (reward -69.4 against -55.7 for U(1,4)), where after a
    dwell the stop-sign rule stops the car at the line again (in the world 38 % of those stops
    rolled over it) and a standing start's lag was charged to crawling cars; with this flag too
    17-26 % (-61.1 against -52.2), violations within max(0.1, 25 %) of the world's either way.
    Needs ``line_dwell`` and a calibration that counted both (every bundled one does since
    session 28; an older file is refused, re-make it with ``av-clpf calibrate``)."""
    pace: bool = False
    """Whether the motion before the stop line follows the calibration's ``pace`` (bins advanced per
    bin of the (v(s) + v(s')) / 2 rule, by approach and levels; 1 without one). Off by default:
    measured on test3 (200 episodes per world, the seed-0 runs of session 29, both calibrations of
    session 33), it moved the ignorant agent's tabular violations from 4.99 to 5.26 per episode
    against highway-env's 3.99-4.10 (no longer within max(0.1, 25 %)) and from 3.34 to 3.79 against
    SUMO's 4.18-4.40, and lengthened the model's episodes where they were already longer than
    the worlds' (reactive, highway-env: 154.7 -> 155.7 steps against 124-127; the excess is
    standing in the near zone before the line, not the pace of motion); those runs keyed the pace
    by the level read at the period's end, it is now keyed by the level reached as the speed
    counts read it (at most the command), not re-measured with the flag on. The counts are in
    every calibration of format version 2 or later."""
    arrival_hold: bool = True
    """Whether a car that arrives in the stop-line bin at its commanded level as the junction
    appears obstructed is held back a level with the calibration's ``arrival`` probability (a
    world's car brakes for the obstruction within the period; the MDP's yield rule acts only at
    the next decision; it holds whoever brakes, the human's brake too). No effect without a
    calibration that counted it (format version 3). The calibration estimates it under the motion
    rule without ``pace`` (the default). Measured in session 34 (docs/av.md)."""
    features: str = "paper"
    """Feature map phi(s, a) of the constraint model: ``paper`` (the paper's state tuple without
    ids, and the action) or ``compact`` (a diagnostic: the constraints' own predicates)."""

    def __post_init__(self) -> None:
        levels = tuple(float(v) for v in self.speed_levels)
        object.__setattr__(self, "speed_levels", levels)
        problems = []
        if (
            len(levels) < 2
            or levels[0] != 0.0
            or any(b <= a for a, b in zip(levels, levels[1:], strict=False))
        ):
            problems.append("speed_levels must start at 0 and increase strictly")
        if self.decision_period <= 0:
            problems.append("decision_period must be positive")
        if self.position_bins < 2 or not 1 <= self.near_bins < self.position_bins:
            problems.append("need position_bins >= 2 and 1 <= near_bins < position_bins")
        if not 0 <= self.obstructed_speed_level < len(levels):
            problems.append("obstructed_speed_level must index speed_levels")
        if self.hard_brake_levels < 1 or self.intervention_brake_levels < 1:
            problems.append("hard_brake_levels and intervention_brake_levels must be >= 1")
        if self.max_signal_phase <= 0:
            problems.append("max_signal_phase must be positive")
        for name in ("obstruction_max", "obstruction_clear"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                problems.append(f"{name} must lie in [0, 1]")
        if self.obstruction_scale < 0 or self.obstruction_foe_scale <= 0 or self.speed_limit_tolerance <= 0:
            problems.append("obstruction_scale >= 0, obstruction_foe_scale > 0, speed_limit_tolerance > 0")
        if self.max_goals < 1 or self.max_steps < 0 or self.max_states < 1:
            problems.append("max_goals >= 1, max_states >= 1 and max_steps >= 0")
        if not 0.0 < self.discount < 1.0:
            problems.append("discount must lie in (0, 1)")
        if self.calibration_world not in CALIBRATION_WORLDS:
            problems.append(f"calibration_world must be one of {', '.join(CALIBRATION_WORLDS)}")
        if not isinstance(self.line_dwell, bool):
            problems.append("line_dwell must be true or false")
        if not isinstance(self.line_roll, bool):
            problems.append("line_roll must be true or false")
        elif self.line_roll and not self.line_dwell:
            problems.append("line_roll needs line_dwell (it rolls the stops a dwell leaves at the line)")
        for flag in ("pace", "arrival_hold"):
            if not isinstance(getattr(self, flag), bool):
                problems.append(f"{flag} must be true or false")
        if self.features not in FEATURE_SETS:
            problems.append(f"features must be {' or '.join(map(repr, FEATURE_SETS))}, got {self.features!r}")
        if problems:
            raise ValueError("; ".join(problems))

    @property
    def num_speeds(self) -> int:
        return len(self.speed_levels)

    def with_overrides(self, overrides: dict[str, Any], source: str) -> AVConfig:
        """This config with the fields of a TOML ``[config]`` table; unknown keys are an InputError."""
        known = {f.name: f for f in fields(self)}
        clean: dict[str, Any] = {}
        for key, value in overrides.items():
            if key not in known:
                raise InputError(f"{source}: unknown AV config key {key!r} (known: {', '.join(known)})")
            default = getattr(self, key)
            if isinstance(default, tuple):
                if not isinstance(value, list) or not all(isinstance(v, int | float) for v in value):
                    raise InputError(f"{source}: config key {key!r} must be a list of numbers")
                value = tuple(float(v) for v in value)
            elif isinstance(default, float):
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise InputError(f"{source}: config key {key!r} must be a number")
                value = float(value)
            elif isinstance(default, bool):
                if not isinstance(value, bool):
                    raise InputError(f"{source}: config key {key!r} must be true or false")
            elif isinstance(default, int) and (isinstance(value, bool) or not isinstance(value, int)):
                raise InputError(f"{source}: config key {key!r} must be an integer")
            clean[key] = value
        try:
            return replace(self, **clean)
        except ValueError as exc:
            raise InputError(f"{source}: bad AV config: {exc}") from None


def speed_context(x, o, o_next, config: AVConfig):
    """Index into :data:`~av_clpf.road.calibration.SPEED_CONTEXTS` of a period: before the near
    zone; in it, by the obstruction at its start and at its end (an obstruction that appears is
    what makes a world's car brake for the yield rule); at the stop line, clear or obstructed."""
    x, o, o_next = np.asarray(x), np.asarray(o), np.asarray(o_next)
    line = config.position_bins - 1
    zone = 1 + 2 * (o == 1) + (o_next == 1)
    return np.where(x < zone_start(config), 0, np.where(x < line, zone, 5 + (o == 1)))


def zone_start(config: AVConfig) -> int:
    """First bin of the near zone, where the junction (and an obstruction) is seen [bin]."""
    return config.position_bins - config.near_bins


__all__ = ["speed_context", "zone_start", "DIRECTIONS", "MODULATIONS", "SUMO_DIRECTION", "AVConfig"]
