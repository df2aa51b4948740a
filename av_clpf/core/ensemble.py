"""The ensemble of (C_theta1^k, I_theta2^k) pairs (Section V-C), the weighted vote of eq. 15, the
posterior over the human's horizon, and the exploration bonus of eq. 16.

The default (``LearnerConfig.horizons = "support"``) places the members deterministically: one
horizon per value of the prior D_h with mass >= 1 %, each with ``members_per_horizon`` bootstrap
replicates of D, the prior mass as their prior; ``quantiles`` follows the paper's members
sampled from D_h, at K stratified quantiles. The default weights (``posterior``) are the
posterior over h, the default exploration bonus (``disagreement``) the replicates' mutual
information; ``accuracy`` and ``entropy`` are eqs. 15 and 16 as written.

Horizons count state-action pairs: a member with horizon h sums C-hat over the pairs
t = 0 .. h - 1 of eq. 6 (the paper's upper limit is h - 1 in this convention), so ``H=1`` is the
purely reactive learner of Tables I-III.
"""

from __future__ import annotations

import warnings
from functools import cached_property

import numpy as np
import scipy.sparse as sp
import torch

from av_clpf.core import _kernels
from av_clpf.core.config import MU, LearnerConfig
from av_clpf.core.features import unique_rows
from av_clpf.core.feedback import AssembledData
from av_clpf.core.models import (
    Adam,
    BatchedMLP,
    ExponentialLink,
    intervention_loss,
    log_intervention,
    ordering_loss,
)
from av_clpf.core.priors import HorizonPrior


def _csr(m) -> torch.Tensor:
    m = m.tocsr()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        return torch.sparse_csr_tensor(  # from scipy, so already valid CSR
            torch.from_numpy(m.indptr.astype(np.int64)),
            torch.from_numpy(m.indices.astype(np.int64)),
            torch.from_numpy(m.data.astype(np.float32)),
            m.shape,
            check_invariants=False,
        )


def _mix(z: np.ndarray) -> np.ndarray:
    """splitmix64's finaliser on uint64 [n] (wrapping arithmetic): a hash of each entry."""
    z = z + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def _merge_rows(mats: list[sp.csr_matrix]) -> tuple[np.ndarray, np.ndarray]:
    """(representative row of each group, group of each row) for rows of D that are identical in
    every matrix: they have the same CV under any C-hat, so they can share one row of the loss.
    Groups are numbered by their first row, which represents them.

    Rows are proposed by a hash of their entries (a sum mod 2^64 of one hash per (matrix,
    column, value): the same for any storage order) and their count, then checked entry by
    entry. AV U(1,6) after 20 epochs (35,623 rows, 6 horizons): 52-66 ms against 175-265 ms
    for a random projection of the horizons side by side (``sp.hstack``, sorted by key)."""
    n = mats[0].shape[0]
    key = np.zeros(n, np.uint64)
    count = np.zeros(n, np.int64)
    for i, m in enumerate(mats):
        entry = _mix(_mix(m.data.astype(np.float64).view(np.uint64)) + m.indices.astype(np.uint64))
        entry = _mix(entry + np.uint64(i))
        sums = np.zeros(len(entry) + 1, np.uint64)
        np.cumsum(entry, out=sums[1:])
        key += sums[m.indptr[1:]] - sums[m.indptr[:-1]]
        count += np.diff(m.indptr)
    order = np.lexsort((key, count))  # stable: each run of equal keys starts at its first row
    new = np.ones(n, bool)
    new[1:] = (np.diff(key[order]) != 0) | (np.diff(count[order]) != 0)
    group = np.empty(n, np.int64)
    group[order] = np.cumsum(new) - 1
    first = order[new]
    apart = np.zeros(n, bool)  # a row whose entries differ from its representative's
    for m in mats:
        diff = m - m[first[group]]
        diff.eliminate_zeros()
        apart |= np.diff(diff.indptr) > 0
    apart = np.flatnonzero(apart)
    if len(apart):
        group[apart] = len(first) + np.arange(len(apart))
        first = np.concatenate([first, apart])
    rank = np.argsort(first, kind="stable")
    number = np.empty(len(first), np.int64)
    number[rank] = np.arange(len(first))
    return first[rank], number[group]


class _Occupancy:
    """D's W_h (eq. 8) of every member k (h = h_k) as one block-diagonal sparse matrix, so that
    the whole ensemble's CV and ``noisy-or`` likelihood are one pass each, not one per horizon.

    Block k is W_{h_k}: row k * rows + j of the block matrix is row j of D for member k, column
    k * n + u is member k's C-hat on column u. Its non-zeros are the member-triplets (member k,
    row j, column u, W_ju) of the ``noisy-or`` likelihood, in CSR order.

    Two exact reductions keep the loss cheap. Columns: the distinct feature rows u of D's pairs
    when ``inverse`` (pair -> u) is given -- C-hat is a function of phi, so the pairs sharing a phi
    share one constraint value and W_h[j, u] = sum of W_h[j, p] over the pairs with phi(p) = u.
    Rows: rows of D identical in every W_h used are merged (their visit counts add up).
    """

    def __init__(self, weights, horizons: np.ndarray, inverse: np.ndarray | None = None) -> None:
        used = np.unique(horizons).tolist()
        mats = {h: weights[h - 1].tocsr() for h in used}
        if inverse is not None:
            m = len(inverse)
            merge = sp.csr_matrix((np.ones(m), (np.arange(m), inverse)), shape=(m, int(inverse.max()) + 1))
            mats = {h: (w @ merge).tocsr() for h, w in mats.items()}
        first, self.group = _merge_rows(list(mats.values()))
        self.rows = len(first)
        self.members = len(horizons)
        mats = {h: w[first] for h, w in mats.items()}
        block = sp.block_diag([mats[int(h)] for h in horizons], format="csr")  # keeps each row's order
        self._block = block
        # The member-triplets (member k, row j, column u, W_ju) in CSR order, for the kernels.
        self.indptr = block.indptr.astype(np.int64)
        self.column = block.indices.astype(np.int64)
        self.weight = block.data.astype(np.float32)
        self.ends = self.indptr[np.arange(self.members + 1) * self.rows]  # member k: ends[k]:ends[k + 1]

    def counts(self, n: np.ndarray) -> torch.Tensor:
        """Visit counts per row of D [..., N] summed onto the merged rows, float32 [..., rows]."""
        n = np.atleast_2d(n)
        out = np.zeros((n.shape[0], self.rows))
        for i in range(n.shape[0]):
            out[i] = np.bincount(self.group, weights=n[i], minlength=self.rows)
        return torch.from_numpy(out.astype(np.float32))

    def expand(self, values: np.ndarray) -> np.ndarray:
        """Per-merged-row values [..., rows] back on every row of D [..., N]."""
        return values[..., self.group]

    def cv(self, c: torch.Tensor) -> torch.Tensor:
        """CV^{h_k}(s_j) = (W_{h_k} @ c_k)_j for C-hat c [K, n] -> [K, rows] (eq. 8)."""
        flat = _SparseProduct.apply(c.reshape(-1, 1), *self._products)
        return flat.view(self.members, self.rows)

    @cached_property
    def _products(self) -> tuple[torch.Tensor, torch.Tensor]:
        """W and W^T as torch CSR for the other likelihoods' CV (noisy-or has its own pass)."""
        return _csr(self._block), _csr(self._block.T)

    def noisy_or(self, c: torch.Tensor, beta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(log P(f = 0 | s_j), CV^{h_k}(s_j)) of every member at once, the ``noisy-or``
        likelihood of :func:`~av_clpf.core.models.log_no_intervention` and eq. 8's CV: C-hat c
        [K, n], beta [K] -> two [K, rows] (:class:`_NoisyOr`)."""
        return _NoisyOr.apply(c, beta, self)


class _SparseProduct(torch.autograd.Function):
    @staticmethod
    def forward(ctx, c, w, w_t):  # noqa: D102
        ctx.w_t = w_t
        return w @ c

    @staticmethod
    def backward(ctx, grad):  # noqa: D102
        return ctx.w_t @ grad, None, None


class _NoisyOr(torch.autograd.Function):
    """log P(f = 0 | s_j) = sum over member k's triplets t of row j of log(1 - c_t q_t),
    q_t = 1 - exp(-beta_k W_t) clamped at 1 - 1e-7, and CV_j = sum_t W_t c_t, from C-hat c
    [K, n] and beta [K] -> two [K, rows] (float32), with the gradient in closed form:
    g_t = dL/d(log P of t's row) / (1 - c_t q_t), dL/dc_t = -g_t q_t + dL/dCV(t's row) W_t and
    dL/dbeta_k = -sum_t g_t c_t W_t (1 - q_t) (0 where q_t is clamped).

    One pass over all K members' triplets per direction: the numba kernels of
    :mod:`~av_clpf.core._kernels` gather, scatter and sum by row (in float64), torch's
    vectorised expm1 and log1p do the transcendentals (float32). Forward and backward, against
    the same terms as torch tensor ops, back to back: AV U(1,6) after 20 epochs (564k triplets)
    9.6-9.7 ms against 20.5-22.2 ms, box-pushing U(1,6) after 10 epochs (542k) 8.9-11.3 ms
    against 24.8-29.2 ms (docs/profile.md)."""

    @staticmethod
    def forward(ctx, c, beta, occ):  # noqa: D102
        c = c.detach().contiguous().reshape(-1).numpy()
        beta = beta.detach().contiguous().numpy()
        t = len(occ.weight)
        q = np.empty(t, np.float32)
        _kernels.scaled_weights(occ.weight, occ.ends, beta, q)
        q_t = torch.from_numpy(q)
        torch.expm1(q_t, out=q_t).neg_()  # q = 1 - exp(-beta W), not yet clamped
        neg_cq = np.empty(t, np.float32)
        cv = np.empty(occ.members * occ.rows, np.float32)
        _kernels.noisy_or_terms(occ.indptr, occ.column, occ.weight, c, q, neg_cq, cv)
        terms = torch.log1p(torch.from_numpy(neg_cq)).numpy()
        log_p0 = np.empty_like(cv)
        _kernels.row_sums(occ.indptr, terms, log_p0)
        ctx.saved, ctx.occ = (c, q, neg_cq), occ
        shape = (occ.members, occ.rows)
        return torch.from_numpy(log_p0).view(shape), torch.from_numpy(cv).view(shape)

    @staticmethod
    def backward(ctx, grad_p0, grad_cv):  # noqa: D102
        c, q, neg_cq = ctx.saved
        occ = ctx.occ

        def flat(grad):  # an output without a gradient contributes zeros
            if grad is None:
                return np.zeros(occ.members * occ.rows, np.float32)
            return grad.contiguous().reshape(-1).numpy()

        d_c = np.empty(len(c))
        d_beta = np.empty(occ.members)
        _kernels.noisy_or_grad(
            occ.indptr,
            occ.column,
            occ.weight,
            occ.rows,
            c,
            q,
            neg_cq,
            flat(grad_p0),
            flat(grad_cv),
            d_c,
            d_beta,
        )
        d_c = torch.from_numpy(d_c.astype(np.float32)).view(occ.members, -1)
        return d_c, torch.from_numpy(d_beta.astype(np.float32)), None


DISTINCT_ROWS_RATIO = 0.5
"""C_theta1 is evaluated on the distinct feature rows only (then gathered) when they are at most
this fraction of the rows; where nearly every row is distinct (box-pushing) it is evaluated
row by row [fraction]."""


def distinct_rows(features: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """(rows to evaluate, index mapping them back to ``features`` or None if not worth it)."""
    if len(features) < 2:
        return features, None
    first, inverse = unique_rows(features)
    if len(first) > DISTINCT_ROWS_RATIO * len(features):
        return features, None
    return np.ascontiguousarray(features)[first], inverse


PREDICT_BATCH = 2048
"""Rows of phi per forward pass of C_theta1 when predicting (no gradient): a batch's [K, rows, 32]
activations stay in the caches. Box-pushing train's 32,256 pairs, K = 12: 140 ms at 65,536 rows
per batch, 68 ms at 16,384, 34 ms at 4,096, 28 ms at 1,024, 37 ms at 256 (the same floats at
those sizes; a pass of 1-3 rows can differ in the last digit, so a remainder that small may
round differently than within a larger pass) [rows]."""

DISTINCT_CACHE = 2
"""Feature arrays whose distinct rows are remembered: D's rows and all pairs of the env."""


def settled(before: torch.Tensor, now: torch.Tensor, tolerance: float) -> bool:
    """Whether every member's loss fell by less than ``tolerance`` of its value since the last
    check, and none rose (``LearnerConfig.fit_tolerance``)."""
    drop = before - now
    return bool(((drop >= 0) & (drop < tolerance * now.abs())).all())


def binary_entropy(p: np.ndarray) -> np.ndarray:
    """H(p) in bits (eq. 16)."""
    p = np.clip(p, 1e-12, 1 - 1e-12)
    return -(p * np.log2(p) + (1 - p) * np.log2(1 - p))


def visit_log_likelihood(probs: np.ndarray, n1: np.ndarray, n0: np.ndarray) -> np.ndarray:
    """log P(D | member k) = sum over visits of log f-hat or log (1 - f-hat), per member [K]."""
    p = np.clip(probs, 1e-7, 1 - 1e-7)
    return (n1 * np.log(p) + n0 * np.log(1 - p)).sum(axis=-1)


def member_weights(
    probs: np.ndarray,
    n1: np.ndarray,
    n0: np.ndarray,
    mode: str,
    temperature: float,
    prior: np.ndarray | None = None,
    groups: np.ndarray | None = None,
) -> np.ndarray:
    """eq. 15's w_k from each member's predicted intervention probabilities [K, N] on D.

    * ``posterior``: the posterior over the members' hypotheses h: w ~ p(h) P(D | h)^(1 / T), with
      P(D | h) the mean likelihood of the bootstrap replicates of h (``groups``, the horizon of
      each member; every member its own group if None) and p(h) the prior mass (``prior``, per
      member; uniform if None), split evenly among the replicates. T = 1 is Bayes' rule.
    * ``likelihood``: w_k ~ exp(-(L_k - min L) / T) on the per-visit log-loss L_k.
    * ``accuracy``: the paper's literal w_k ~ Accuracy(I_k), f-hat > mu (flat whenever no member
      predicts an intervention above mu).
    * ``uniform``.
    """
    k = len(probs)
    if mode == "uniform":
        return np.full(k, 1.0 / k)
    total = max(float((n1 + n0).sum()), 1.0)
    if mode == "accuracy":
        pred = probs > MU
        acc = ((n1 * pred) + (n0 * ~pred)).sum(axis=1) / total
        w = np.maximum(acc, 1e-12)
        return w / w.sum()
    log_lik = visit_log_likelihood(probs, n1, n0)
    if mode == "likelihood":
        log_w = log_lik / total / temperature
        w = np.exp(log_w - log_w.max())
        return w / w.sum()
    if mode != "posterior":
        raise ValueError(f"unknown member weighting {mode!r}")
    groups = np.arange(k) if groups is None else np.asarray(groups)
    prior = np.full(k, 1.0 / k) if prior is None else np.asarray(prior, np.float64)
    _, post = group_posterior(log_lik / temperature, prior, groups)
    _, member_group, sizes = np.unique(groups, return_inverse=True, return_counts=True)
    return post[member_group] / sizes[member_group]


def group_posterior(
    log_lik: np.ndarray, prior: np.ndarray, groups: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(group labels, posterior of each group): p(g) mean_{k in g} P(D | k), normalised, from the
    members' log-likelihoods, prior masses and group labels (e.g. their horizons)."""
    labels, member_group = np.unique(groups, return_inverse=True)
    scores = np.empty(len(labels))
    for g in range(len(labels)):
        lk = log_lik[member_group == g]
        top = lk.max()
        mass = max(prior[member_group == g].sum(), 1e-300)
        scores[g] = np.log(mass) + top + np.log(np.mean(np.exp(lk - top)))
    post = np.exp(scores - scores.max())
    return labels, post / post.sum()


def member_horizons(prior: HorizonPrior, config: LearnerConfig) -> tuple[np.ndarray, np.ndarray]:
    """(horizon of each member [K], prior mass of each member [K], summing to 1).

    ``support``: every horizon of the prior with mass >= ``horizon_min_mass``, each with
    ``members_per_horizon`` bootstrap replicates, the mass of a horizon split among them.
    ``quantiles``: ``ensemble_size`` members at the prior's stratified quantiles, equal mass.
    """
    if config.horizons == "quantiles":
        h = prior.member_horizons(config.ensemble_size)
        return h, np.full(len(h), 1.0 / len(h))
    pmf = prior.pmf
    keep = np.flatnonzero(pmf >= min(config.horizon_min_mass, pmf.max()))
    r = config.members_per_horizon
    h = np.repeat(keep + 1, r)
    mass = np.repeat(pmf[keep] / pmf[keep].sum() / r, r)
    return h.astype(np.int64), mass


class ConstraintEnsemble:
    """K members, each a constraint model C^k and an intervention model I^k on CV^{h_k}."""

    def __init__(
        self, prior: HorizonPrior, config: LearnerConfig, feature_dim: int, generator: torch.Generator
    ) -> None:
        self.config = config
        self.prior = prior
        self.feature_dim = feature_dim
        self.horizons, self.prior_mass = member_horizons(prior, config)
        k = len(self.horizons)
        self.constraint_model = BatchedMLP(k, feature_dim, config.constraint_hidden, generator)
        if config.likelihood == "paper":
            self.intervention_model = BatchedMLP(k, 1, config.intervention_hidden, generator)
        else:
            self.intervention_model = ExponentialLink(k, config.beta_init, config.learn_beta)
        self.weights = self.prior_mass.copy()
        self._distinct_cache: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]] = []
        params = list(self.constraint_model.parameters()) + list(self.intervention_model.parameters())
        self.optimizer = Adam(params, lr=config.learning_rate)

    def _distinct(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """:func:`distinct_rows`, remembered for arrays equal to a recent one (exact check)."""
        cache = self._distinct_cache
        for entry in cache:
            if entry[0].shape == features.shape and np.array_equal(entry[0], features):
                return entry[1], entry[2]
        rows, inverse = distinct_rows(features)
        cache.insert(0, (features.copy(), rows, inverse))
        del cache[DISTINCT_CACHE:]
        return rows, inverse

    def _occupancy(self, data: AssembledData, features: np.ndarray) -> tuple[torch.Tensor, _Occupancy]:
        """(distinct phi rows of D's pairs, W_h over them), built once per assembled data set
        (fit, then scoring)."""
        cached = getattr(self, "_occupancy_cache", None)
        if cached is None or cached[0] is not data:
            rows, inverse = self._distinct(features)
            x = torch.from_numpy(np.ascontiguousarray(rows, dtype=np.float32))
            cached = (data, x, _Occupancy(data.weights, self.horizons, inverse))
            self._occupancy_cache = cached
        return cached[1], cached[2]

    # -- the likelihood of D (Algorithm 1, line 8) -----------------------------------------
    def _log_probs(
        self, logits_c: torch.Tensor, occupancy: _Occupancy
    ) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor]:
        """(CV [K, rows] or None, log f-hat, log (1 - f-hat)) of every member on D's merged rows
        (eqs. 8, 9)."""
        c = torch.sigmoid(logits_c)  # [K, M] constraint probabilities (eq. 7)
        lik = self.config.likelihood
        if lik == "noisy-or":
            log_p0, cv = occupancy.noisy_or(c, self.intervention_model.beta())
            cv = cv if self.config.ordering != "none" else None
        else:
            cv = occupancy.cv(c)
            if lik == "paper":
                logits_f = self.intervention_model(cv.unsqueeze(-1))
                return cv, -torch.nn.functional.softplus(-logits_f), -torch.nn.functional.softplus(logits_f)
            log_p0 = -self.intervention_model.beta()[:, None] * cv
        log_p1 = log_intervention(log_p0)
        return cv, log_p1, log_p0

    def fit(self, data: AssembledData, features: np.ndarray, rng: np.random.Generator) -> dict:
        """Jointly train C and I of every member on D: L_f (eq. 10) of the configured likelihood
        (default ``noisy-or``) plus the ordering term for eq. 11 (default ``hinge``, a
        constraint; ``softplus`` is eq. 12's L_c), ``steps_per_epoch`` full-batch Adam steps."""
        cfg = self.config
        k = len(self.horizons)
        x, w = self._occupancy(data, features)
        if cfg.bootstrap:
            counts = [data.bootstrap_counts(rng) for _ in range(k)]
            n1 = w.counts(np.stack([c[0] for c in counts]))
            n0 = w.counts(np.stack([c[1] for c in counts]))
        else:
            n1 = w.counts(np.tile(data.n1, (k, 1)))
            n0 = w.counts(np.tile(data.n0, (k, 1)))
        loss_f = loss_c = torch.zeros(k)
        checkpoint = None  # each member's loss at the last fit_tolerance check
        steps = 0
        while steps < cfg.steps_per_epoch:
            self.optimizer.zero_grad()
            cv, log_p1, log_p0 = self._log_probs(self.constraint_model(x), w)
            loss_f = intervention_loss(log_p1, log_p0, n1, n0)
            loss = loss_f
            if cv is not None and cfg.ordering != "none":
                loss_c = ordering_loss(cv, n1, n0, cfg.ordering, cfg.ordering_margin)
                loss = loss + cfg.ordering_weight * loss_c
            if steps % cfg.fit_window == 0:
                now = loss.detach()
                if checkpoint is not None and settled(checkpoint, now, cfg.fit_tolerance):
                    break
                checkpoint = now
            loss.sum().backward()
            self.optimizer.step()
            steps += 1
        self.constraint_model.release()
        probs = self.member_intervention_probs(data, features)
        self.log_likelihood = visit_log_likelihood(probs, data.n1, data.n0)
        self.weights = member_weights(
            probs,
            data.n1,
            data.n0,
            cfg.member_weighting,
            cfg.weight_temperature,
            self.prior_mass,
            self.horizons,
        )
        return {
            "loss_f": loss_f.detach().numpy().tolist(),
            "loss_c": loss_c.detach().numpy().tolist(),
            "fit_steps": steps,
        }

    # -- prediction ------------------------------------------------------------------------
    @torch.no_grad()
    def member_intervention_probs(self, data: AssembledData, features: np.ndarray) -> np.ndarray:
        """f-hat^k(s_j) for every member and row of D, [K, N] (eq. 9)."""
        x, w = self._occupancy(data, features)
        _, log_p1, _ = self._log_probs(self.constraint_model(x), w)
        return w.expand(torch.exp(log_p1).numpy().astype(np.float64))

    @torch.no_grad()
    def link_probability(self, cv: np.ndarray) -> np.ndarray:
        """f-hat of each member for given CV values [K, n] (eq. 9's I_theta2 on CV)."""
        x = torch.from_numpy(np.ascontiguousarray(cv, dtype=np.float32))
        if self.config.likelihood == "paper":
            return torch.sigmoid(self.intervention_model(x.unsqueeze(-1))).numpy().astype(np.float64)
        return (-torch.expm1(-self.intervention_model.beta()[:, None] * x)).numpy().astype(np.float64)

    def intervention_probability(self, data: AssembledData, features: np.ndarray) -> np.ndarray:
        """The ensemble's weighted intervention probability for every row of D [N]."""
        return self.weights @ self.member_intervention_probs(data, features)

    def horizon_posterior(self) -> dict[int, float]:
        """p(h | D) over the member horizons: the prior times the mean likelihood of each horizon's
        replicates after the last fit, normalised -- which horizon the feedback supports."""
        log_lik = getattr(self, "log_likelihood", np.zeros(len(self.horizons)))
        hs, post = group_posterior(log_lik, self.prior_mass, self.horizons)
        return {int(h): float(p) for h, p in zip(hs, post, strict=True)}

    @torch.no_grad()
    def member_constraint_probs(self, features: np.ndarray, batch: int = PREDICT_BATCH) -> np.ndarray:
        """sigmoid(C^k(phi)) for each member, [K, n] (eq. 7)."""
        rows, inverse = self._distinct(np.asarray(features))
        if inverse is not None:
            return self.member_constraint_probs(rows, batch)[:, inverse]
        out = []
        for i in range(0, len(features), batch):
            x = torch.from_numpy(np.ascontiguousarray(features[i : i + batch], dtype=np.float32))
            out.append(torch.sigmoid(self.constraint_model(x)).numpy())
        if not out:
            return np.zeros((len(self.horizons), 0))
        return np.concatenate(out, axis=1).astype(np.float64)

    def constraint_probability(self, features: np.ndarray) -> np.ndarray:
        """C-hat = sum_k w_k sigmoid(C^k(phi)) / sum_k w_k (eq. 15), [n]."""
        return self.weights @ self.member_constraint_probs(features)

    def exploration_bonus(
        self,
        features: np.ndarray,
        members: np.ndarray | None = None,
        support: np.ndarray | None = None,
        threshold: float = MU,
    ) -> np.ndarray:
        """E(s, a) in bits, [n] (eq. 16).

        ``entropy``: H(C-hat), the paper's eq. 16 on the weighted vote. ``disagreement``: the
        members' mutual information H(mean_k c_k) - mean_k H(c_k) within each horizon, averaged
        under the weights -- epistemic uncertainty that stays when the weights of eq. 15 become
        winner-take-all (a sharp posterior over h leaves the replicates of that h to disagree).

        ``support``: D's expected visits of each pair's feature row [n]
        (:func:`~av_clpf.core.training.phi_support`). Where C-hat > ``threshold`` flags a pair, E is
        at least b / (1 + support), b = :attr:`LearnerConfig.unsupported_bonus`: members that
        agree on an input no feedback reached are not evidence, so a constraint claimed there is
        explored until the feedback confirms or refutes it.
        """
        probs = self.member_constraint_probs(features) if members is None else members
        if self.config.exploration == "entropy":
            out = binary_entropy(self.weights @ probs)
        else:
            out = np.zeros(probs.shape[1])
            for h in np.unique(self.horizons):
                m = self.horizons == h
                w = self.weights[m].sum()
                if w <= 0:
                    continue
                group = probs[m]
                out += w * (binary_entropy(group.mean(axis=0)) - binary_entropy(group).mean(axis=0))
        bonus = self.config.unsupported_bonus
        if bonus > 0 and support is not None:
            flagged = self.weights @ probs > threshold
            out = np.where(flagged, np.maximum(out, bonus / (1.0 + np.asarray(support))), out)
        return out

    # -- persistence -----------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "constraint_model": self.constraint_model.state_dict(),
            "intervention_model": self.intervention_model.state_dict(),
            "horizons": self.horizons.tolist(),
            "prior_mass": self.prior_mass.tolist(),
            "weights": self.weights.tolist(),
            "feature_dim": self.feature_dim,
        }

    def load_state_dict(self, state: dict) -> None:
        self.constraint_model.load_state_dict(state["constraint_model"])
        self.intervention_model.load_state_dict(state["intervention_model"])
        self.horizons = np.asarray(state["horizons"], dtype=np.int64)
        self.prior_mass = np.asarray(state["prior_mass"], dtype=np.float64)
        self.weights = np.asarray(state["weights"], dtype=np.float64)
