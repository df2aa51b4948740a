"""Frozen configuration of the MB-CLPF core. Every choice the paper leaves open is a field here.

Each field's docstring says what its default does, with its units, and which option follows the
paper as written (``LearnerConfig.paper()`` gives all of those at once); the measurements behind
the defaults are in ``docs/learning.md``, ``docs/deployment.md`` and ``docs/design.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal, get_args

from av_clpf.errors import InputError

MU = 0.5
"""mu, the classification threshold for constraints and interventions (Section V): (s, a) counts
as constrained when C-hat(s, a) > mu, a state as intervened when f-hat(s) > mu [probability].
The one home of the value; configs and metrics default to it."""


@dataclass(frozen=True)
class HumanConfig:
    """The simulated human H = <eps, h, beta> (Section IV, eqs. 3-5)."""

    eps: float = 0.1
    """Corrupted-observer noise eps in (0, 1] (eq. 3) [probability]."""
    horizon: str = "H=3"
    """Horizon h, or a distribution D_h over it (eq. 5), as a prior string [state-action pairs]."""
    beta: tuple[float, ...] = (1.0,)
    """Intervention temperature(s) beta; several values are averaged uniformly (eq. 5) [1/violation]."""

    def __post_init__(self) -> None:
        if not 0.0 < self.eps <= 1.0:
            raise InputError(f"human eps must lie in (0, 1], got {self.eps}")
        if not self.beta or any(b <= 0 for b in self.beta):
            raise InputError(f"human beta must be positive, got {self.beta}")


Likelihood = Literal["noisy-or", "exponential", "paper"]
Ordering = Literal["hinge", "softplus", "none"]
HorizonMode = Literal["support", "quantiles"]
Weighting = Literal["posterior", "likelihood", "accuracy", "uniform"]
Exploration = Literal["disagreement", "entropy"]
Objective = Literal["ssp", "discounted"]
Caution = Literal["mean", "quantile"]
SupportScope = Literal["visited", "all"]
LIKELIHOODS = get_args(Likelihood)
ORDERINGS = get_args(Ordering)
HORIZON_MODES = get_args(HorizonMode)
WEIGHTINGS = get_args(Weighting)
EXPLORATIONS = get_args(Exploration)
SUPPORT_SCOPES = get_args(SupportScope)


@dataclass(frozen=True)
class LearnerConfig:
    """Constraint and intervention models, their losses and the ensemble (Sections V-B, V-C)."""

    likelihood: Likelihood = "noisy-or"
    """How f-hat follows from C-hat (eqs. 8-10). ``noisy-or`` (default): the human's link with
    each pair's constraint an unknown Bernoulli(C-hat), f-hat = 1 - prod_p (1 - C-hat_p (1 -
    exp(-beta_k W_p))), I_theta2 one learned beta_k per member. ``exponential``: the same link on
    the expected CV, f-hat = 1 - exp(-beta_k CV). ``paper``: eq. 9 as written, sigma(I_theta2(CV))
    with I_theta2 a free ReLU MLP of CV."""
    ordering: Ordering = "hinge"
    """The ordering constraint eq. 11 beside L_f. ``hinge`` (default): relu(margin - (J_1 - J_0)),
    eq. 11 as a constraint, zero once it holds. ``softplus``: eq. 12 as written (L_c). ``none``."""
    ordering_weight: float = 1.0
    """Weight of the ordering term beside L_f (eq. 10) [-]."""
    ordering_margin: float = 0.0
    """Margin of the ``hinge`` ordering term [expected violations]."""
    observer_eps: float = 0.0
    """eps of a corrupted observer (eq. 3) under which CV^h (eq. 8) is computed, the learner's
    belief of how well the human foresees the agent; 0 follows pi_i alone (eq. 8 as written).
    The human's own 0.1 gave no better C (docs/learning.md) at 3-5x the cost [probability]."""
    occupancy_floor: float = 1e-3
    """Pair occupancies of W_h (eq. 8) below this are dropped; each changes a CV by at most its
    own weight [expected visits]."""
    horizons: HorizonMode = "support"
    """Member horizons. ``support`` (default, deterministic): every horizon of D_h with mass >=
    ``horizon_min_mass``, ``members_per_horizon`` bootstrap replicates each, prior mass as the
    members' prior. ``quantiles``: the paper's horizons sampled from D_h (Section V-C), here
    ``ensemble_size`` members at D_h's stratified quantiles (i + 1/2) / K, equal mass."""
    horizon_min_mass: float = 0.01
    """``support``: horizons with less prior mass get no member [probability]."""
    members_per_horizon: int = 2
    """``support``: bootstrap replicates per horizon (their disagreement drives ``disagreement``)."""
    ensemble_size: int = 5
    """``quantiles``: K ensemble members."""
    beta_init: float = 1.0
    """Initial intervention temperature beta_k of ``exponential``/``noisy-or`` [1/violation]."""
    learn_beta: bool = True
    """Learn beta_k (else it stays ``beta_init``, a known human temperature)."""
    constraint_hidden: tuple[int, ...] = (32, 32)
    """Hidden ReLU layer widths of C_theta1 (eq. 7)."""
    intervention_hidden: tuple[int, ...] = (16,)
    """Hidden ReLU layer widths of I_theta2 (eq. 9) for ``likelihood = "paper"``."""
    learning_rate: float = 0.01
    """Adam step size [parameter units per step]."""
    steps_per_epoch: int = 50
    """Full-batch gradient steps per training epoch at most (models are warm-started across
    epochs); fewer once the loss has settled (``fit_tolerance``)."""
    fit_tolerance: float = 1e-3
    """Early stop of an epoch's fit (Algorithm 1, line 8): every ``fit_window`` steps, stop once
    every member's loss fell by less than this fraction of its value over the last window (and
    did not rise: a rise is Adam overshooting, not convergence). 0 always takes
    ``steps_per_epoch``. 1e-3: warm-started AV fits reach it from about epoch 6 of 20 (relative
    drops of 1-5e-4 per 10 steps, seed 0), box-pushing's keep falling by 2-8e-3 and run nearly
    all 50 steps (docs/profile.md) [-]."""
    fit_window: int = 10
    """Steps between ``fit_tolerance`` checks (and the fewest steps of a fit that takes any)."""
    member_weighting: Weighting = "posterior"
    """eq. 15's weights. ``posterior`` (default): the posterior over h, w_k ~ p(h_k) P(D | k)^(1/T).
    ``likelihood``: w_k ~ exp(-(L_k - min L) / T) on the per-visit log-loss. ``accuracy``: eq. 15
    as written, w_k ~ Acc(I_k). ``uniform``."""
    weight_temperature: float = 1.0
    """T of the ``posterior`` (per data set) or ``likelihood`` (nats per visit) weighting."""
    exploration: Exploration = "disagreement"
    """E(s, a) [bits]. ``disagreement`` (default): the members' mutual information within each
    horizon, averaged under eq. 15's weights (does not vanish when they become winner-take-all).
    ``entropy``: eq. 16 as written, the entropy of the weighted C-hat."""
    unsupported_bonus: float = 1.0
    """b (default 1 bit): E(s, a) (eq. 16) is at least b / (1 + n(s, a)) on the pairs that C-hat
    flags (eq. 15, C-hat > mu) within ``unsupported_scope`` (default: at states D visited), n the
    expected visits D's h-step windows (eq. 8's W_h) put on the pair's feature row phi(s, a).
    Members that agree on an input no feedback ever reached are not
    evidence: without it a constraint claimed by extrapolation there is never tested (AV,
    tN(4,0.5) seed 0: 14 never-visited feature rows, soft brake while obstructed at speed 2,
    flagged from epoch 4 on, C F1 stuck at 0.80). 1 bit is the entropy of an uninformed
    Bernoulli(1/2); 0 turns it off (eq. 16 as written) [bits]."""
    unsupported_scope: SupportScope = "visited"
    """Where ``unsupported_bonus`` applies (not the ``c_unsupported`` diagnostic, which counts
    every flagged row). ``visited`` (default): the pairs of states D visited, i.e. the untried
    actions of states the agent has been in. ``all``: every flagged pair. With
    ``all``, box-pushing's rug cells (a feature row per pair, so most flagged rows are unseen
    even where C-hat generalises correctly) pull the policy onto the rug: the 7x7 map's h = 2
    run ends at p(h = 1 | D) = 1.00 and C F1 0.71 (1.00 with ``visited``); the AV runs that
    ``all`` fixes (seed 0 tN(4,0.5), seed 2 U(1,4) and U(1,5)) reach C F1 1.00 with either."""
    bootstrap: bool = True
    """Train each member on a bootstrap resample of D (Section V-C)."""

    def __post_init__(self) -> None:
        for name, allowed in (
            ("likelihood", LIKELIHOODS),
            ("ordering", ORDERINGS),
            ("horizons", HORIZON_MODES),
            ("member_weighting", WEIGHTINGS),
            ("exploration", EXPLORATIONS),
            ("unsupported_scope", SUPPORT_SCOPES),
        ):
            if getattr(self, name) not in allowed:
                value = getattr(self, name)
                raise InputError(f"unknown {name} {value!r} (expected one of {', '.join(allowed)})")
        if not (math.isfinite(self.unsupported_bonus) and self.unsupported_bonus >= 0):
            raise InputError(f"unsupported_bonus must be finite and >= 0, got {self.unsupported_bonus}")
        if self.ensemble_size < 1 or self.members_per_horizon < 1 or self.steps_per_epoch < 0:
            raise InputError("ensemble_size and members_per_horizon must be >= 1, steps_per_epoch >= 0")
        if not (math.isfinite(self.fit_tolerance) and self.fit_tolerance >= 0) or self.fit_window < 1:
            raise InputError("fit_tolerance must be finite and >= 0, fit_window >= 1")
        if not 0.0 <= self.observer_eps <= 1.0 or self.beta_init <= 0 or self.weight_temperature <= 0:
            raise InputError("observer_eps must lie in [0, 1]; beta_init and weight_temperature must be > 0")

    @classmethod
    def paper(cls, **overrides: Any) -> LearnerConfig:
        """Eqs. 7-16 as the paper writes them: a free MLP I_theta2, L_f + L_c (eq. 12), CV under
        pi_i, horizons sampled from D_h, w_k ~ Accuracy(I_k), E the entropy of C-hat (no bonus
        on unsupported pairs)."""
        base = dict(
            likelihood="paper",
            ordering="softplus",
            observer_eps=0.0,
            horizons="quantiles",
            member_weighting="accuracy",
            exploration="entropy",
            unsupported_bonus=0.0,
        )
        return cls(**{**base, **overrides})


@dataclass(frozen=True)
class TrainConfig:
    """Algorithm 1's outer loop and the training MOMDP M^T (Section IV-A-1, V-C)."""

    epochs: int = 10
    """Training epochs (Algorithm 1 iterations); studies and the CLI take each domain's from
    :data:`av_clpf.experiments.domains.DOMAINS`."""
    episodes_per_epoch: int = 100
    """Supervised episodes per epoch (CollectInterventionFeedback, K in Algorithm 1)."""
    w_reward: float = 0.5
    """w_R: weight of the nominal reward R in R^T (w_R + w_I + w_E = 1, Section III)."""
    w_intervention: float = 0.0
    """w_I: weight of the intervention penalty I-hat (0 in the paper)."""
    w_exploration: float = 0.5
    """w_E: weight of the exploration bonus E (eq. 16); 0 for the Table III ablation. The paper
    gives no value. 0.5 (with w_R 0.5): on box-pushing with 5 supervised episodes per epoch
    (tN(3,0.25), 3 seeds) test C F1 was 0.84-0.99 at w_E 0, 0.93-0.98 at 0.2, 0.98-1.00 at 0.5;
    on AV at 100 episodes 0.5 left tN(4,0.5)'s test C F1 at 0.98-1.00 (docs/learning.md)."""
    threshold: float = MU
    """mu, the classification threshold for constraints and interventions."""
    torch_threads: int = 1
    """Torch intra-op threads (fixed so that results are bit-identical)."""
    warm_start: bool = True
    """Start each epoch's solve of M^T (Algorithm 1, line 10) from the previous epoch's values
    (R^T changes little between epochs: about half the backups and sweeps); the same accuracy
    ``training_tol`` either way, so the policy can differ only where two actions' Q are within
    that of each other. False: every solve from the lower bound on V*."""
    training_tol: float = 1e-3
    """||V - V*||_inf bound of the training solve of M^T (Algorithm 1, line 10); only its greedy
    policy is used, which can differ from the exact one only where two actions' Q are within
    2 ``training_tol`` (R^T's step reward is >= w_R in magnitude). On AV train (U(1,4), seed 0,
    20 epochs) 1e-4, 1e-3 and 1e-2 gave the 1e-6 solve's policy in every epoch, at 0.60x, 0.45x
    and 0.32x its time (docs/profile.md). Deployment solves keep 1e-6 [reward units]."""
    training_evaluation: str = "chain"
    """How the training solve evaluates each greedy policy
    (:func:`~av_clpf.core.solvers.modified_policy_iteration`'s ``evaluation``). ``chain``
    (default): exactly, component by component of the policy's chain (policy iteration; the AV
    chains are nearly acyclic, so one pass), by Jacobi sweeps where a component exceeds
    ``CHAIN_BLOCK``. ``sweeps``: partial evaluation by Jacobi sweeps (before session 30). On AV
    train and test3 (R and R plus a random bonus, 1e-3, cold) ``chain`` took 0.4-0.55x the time
    with the same policy, its values within 1e-9 of V* (sweeps: 5e-4-1e-3) (docs/profile.md)."""
    learner: LearnerConfig = field(default_factory=LearnerConfig)

    def __post_init__(self) -> None:
        if self.training_evaluation not in ("sweeps", "chain"):
            raise InputError(f"training_evaluation must be sweeps or chain, got {self.training_evaluation!r}")
        if self.epochs < 0:
            raise InputError(f"epochs must be >= 0, got {self.epochs}")
        if self.episodes_per_epoch < 1:
            raise InputError("episodes_per_epoch must be >= 1")
        if not (math.isfinite(self.training_tol) and self.training_tol > 0):
            raise InputError(f"training_tol must be finite and > 0, got {self.training_tol}")
        if min(self.w_reward, self.w_intervention, self.w_exploration) < 0:
            raise InputError("MOMDP weights must be non-negative")


OBJECTIVES = get_args(Objective)
"""Deployment objectives of :class:`DeployConfig` (see ``docs/deployment.md``)."""
CAUTIONS = get_args(Caution)
"""How deployment reads C-hat off the ensemble (:attr:`DeployConfig.caution`)."""


@dataclass(frozen=True)
class DeployConfig:
    """The deployment LMDP M^D = <S, A, T, [-C_hat, R], <delta>, [o_C, o_R]> (Section V-D)."""

    objective: Objective = "ssp"
    """``ssp``: undiscounted, over the policies that reach the goal with probability 1 (a
    stochastic shortest path): the least expected o_C cost to the goal, then the most reward
    within the slack. ``discounted``: the paper's setting as written, gamma-discounted (a policy
    that never arrives may then beat crossing one flagged pair). See ``docs/deployment.md``."""
    slack: float = 0.05
    """delta: per-state slack on o_C, A_R(s) = {a : max_a' Q_C(s, a') - Q_C(s, a) <= delta}
    (Section III); along an episode o_C loses at most delta per decision [o_C units: flagged
    pairs, expected to the goal with ``ssp``, discounted with ``discounted``]."""
    threshold: float = MU
    """mu: (s, a) counts as constrained when C_hat(s, a) > mu."""
    step_cost: float = 0.01
    """kappa: o_C's per-step cost, o_C = -1[C_hat > mu] - kappa, so that waiting (e.g. against a
    wall until slip moves the robot) is not free; with ``ssp`` one flagged pair is worth 1 / kappa
    steps to o_C [flagged pairs per step]."""
    caution: Caution = "mean"
    """The C-hat that o_C flags, read off the ensemble's members c_k(s, a) with eq. 15's weights
    w_k. ``mean`` (default): eq. 15 as written, sum_k w_k c_k. ``quantile``: the w-weighted
    ``caution_quantile`` quantile of the c_k, so a pair is flagged once members holding more than
    1 - q of the weight say it is constrained: cautious where the members disagree (pairs whose
    features training never varied). See ``docs/deployment.md`` for the measurements."""
    caution_quantile: float = 0.9
    """q of ``caution = "quantile"``, in (0, 1]: 1 flags a pair if any member of positive weight
    does, 0.5 is the weighted median [probability]."""

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise InputError(
                f"unknown deployment objective {self.objective!r} (expected one of {OBJECTIVES})"
            )
        if self.caution not in CAUTIONS:
            raise InputError(f"unknown deployment caution {self.caution!r} (expected one of {CAUTIONS})")
        if self.slack < 0 or self.step_cost < 0:
            raise InputError("deployment slack and step_cost must be non-negative")
        if not 0.0 < self.caution_quantile <= 1.0:
            raise InputError(f"caution_quantile must lie in (0, 1], got {self.caution_quantile}")


def to_dict(obj: Any) -> Any:
    """A JSON-ready dict of a (nested) config dataclass."""
    if hasattr(obj, "__dataclass_fields__"):
        return {f.name: to_dict(getattr(obj, f.name)) for f in fields(obj)}
    if isinstance(obj, tuple):
        return list(obj)
    return obj


def from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a config dataclass from :func:`to_dict` output; unknown keys are an error."""
    known = {f.name: f for f in fields(cls)}
    unknown = set(data) - set(known)
    if unknown:
        raise InputError(f"unknown {cls.__name__} keys: {', '.join(sorted(unknown))}")
    kwargs = {}
    for name, value in data.items():
        default = getattr(cls(), name) if name in known else None
        if hasattr(default, "__dataclass_fields__"):
            value = from_dict(type(default), value)
        elif isinstance(default, tuple):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


__all__ = [
    "MU",
    "HumanConfig",
    "LearnerConfig",
    "TrainConfig",
    "DeployConfig",
    "OBJECTIVES",
    "CAUTIONS",
    "to_dict",
    "from_dict",
    "replace",
]
