"""The ensemble of (C_theta1^k, I_theta2^k) pairs (Section V-C): bootstrap samples, one
horizon per member drawn from the prior D_h, the weighted vote of eq. 15 and the entropy
exploration bonus of eq. 16.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from av_clpf.core.config import LearnerConfig
from av_clpf.core.feedback import AssembledData
from av_clpf.core.models import Adam, BatchedMLP, intervention_loss, ordering_loss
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


class _Occupancy:
    """W_h and its transpose as torch CSR tensors, with a product whose gradient is W^T g."""

    def __init__(self, weights) -> None:
        self.forward = [_csr(w) for w in weights]
        self.backward = [_csr(w.T) for w in weights]
        self.rows = weights[0].shape[0]

    def matmul(self, h: int, c: torch.Tensor) -> torch.Tensor:
        """W_h @ c for c [M, n] (eq. 8)."""
        return _SparseProduct.apply(c, self.forward[h - 1], self.backward[h - 1])


class _SparseProduct(torch.autograd.Function):
    @staticmethod
    def forward(ctx, c, w, w_t):  # noqa: D102
        ctx.w_t = w_t
        return w @ c

    @staticmethod
    def backward(ctx, grad):  # noqa: D102
        return ctx.w_t @ grad, None, None


DISTINCT_ROWS_RATIO = 0.5
"""C_theta1 is evaluated on the distinct feature rows only (then gathered) when they are at most
this fraction of the rows. AV features are coarse (about a dozen distinct phi over thousands of
pairs); box-pushing's are nearly all distinct, so its computation is unchanged [fraction]."""


def distinct_rows(features: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """(rows to evaluate, index mapping them back to ``features`` or None if not worth it)."""
    if len(features) < 2:
        return features, None
    uniq, inverse = np.unique(features, axis=0, return_inverse=True)
    if len(uniq) > DISTINCT_ROWS_RATIO * len(features):
        return features, None
    return uniq, inverse.reshape(-1)


class _Features:
    """phi as a float32 tensor of distinct rows and the gather index back to every row."""

    def __init__(self, rows: np.ndarray, inverse: np.ndarray | None) -> None:
        self.x = torch.from_numpy(np.ascontiguousarray(rows, dtype=np.float32))
        self.inverse = None if inverse is None else torch.from_numpy(inverse.astype(np.int64))

    def logits(self, model: BatchedMLP) -> torch.Tensor:
        """model(phi) for every row, [K, M]: C_theta1's logits (eq. 7)."""
        out = model(self.x)
        return out if self.inverse is None else out[:, self.inverse]


DISTINCT_CACHE = 2
"""Feature arrays whose distinct rows are remembered: D's rows and all pairs of the env."""


def binary_entropy(p: np.ndarray) -> np.ndarray:
    """H(p) in bits (eq. 16)."""
    p = np.clip(p, 1e-12, 1 - 1e-12)
    return -(p * np.log2(p) + (1 - p) * np.log2(1 - p))


def member_weights(
    probs: np.ndarray, n1: np.ndarray, n0: np.ndarray, mode: str, temperature: float
) -> np.ndarray:
    """eq. 15's w_k from each member's predicted intervention probabilities [K, N] on D.

    ``accuracy`` is the paper's w_k ~ Accuracy(I_k); it is flat whenever no member predicts
    an intervention above 1/2, so ``likelihood`` (w_k ~ exp(-(L_k - min L) / T), L_k the
    per-visit log-loss) is the default.
    """
    k = len(probs)
    if mode == "uniform":
        return np.full(k, 1.0 / k)
    total = max(float((n1 + n0).sum()), 1.0)
    if mode == "accuracy":
        pred = probs > 0.5
        acc = ((n1 * pred) + (n0 * ~pred)).sum(axis=1) / total
        w = np.maximum(acc, 1e-12)
        return w / w.sum()
    p = np.clip(probs, 1e-7, 1 - 1e-7)
    loss = -(n1 * np.log(p) + n0 * np.log(1 - p)).sum(axis=1) / total
    w = np.exp(-(loss - loss.min()) / temperature)
    return w / w.sum()


class ConstraintEnsemble:
    """K members, each a constraint model C^k and an intervention model I^k on CV^{h_k}."""

    def __init__(
        self, prior: HorizonPrior, config: LearnerConfig, feature_dim: int, generator: torch.Generator
    ) -> None:
        k = config.ensemble_size
        self.config = config
        self.prior = prior
        self.feature_dim = feature_dim
        self.horizons = prior.member_horizons(k)
        self.constraint_model = BatchedMLP(k, feature_dim, config.constraint_hidden, generator)
        self.intervention_model = BatchedMLP(k, 1, config.intervention_hidden, generator)
        self.weights = np.full(k, 1.0 / k)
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

    def _features(self, features: np.ndarray) -> _Features:
        return _Features(*self._distinct(features))

    def _occupancy(self, data: AssembledData) -> _Occupancy:
        """The torch form of D's W_h, built once per assembled data set (fit, then scoring)."""
        cached = getattr(self, "_occupancy_cache", None)
        if cached is None or cached[0] is not data:
            cached = (data, _Occupancy(data.weights))
            self._occupancy_cache = cached
        return cached[1]

    # -- training (Algorithm 1, line 8) --------------------------------------------------
    def _member_cv(self, logits_c: torch.Tensor, occupancy: _Occupancy) -> torch.Tensor:
        """CV^{h_k}_{pi_i}(s_j) for every member k and row j of D, [K, N] (eq. 8)."""
        c = torch.sigmoid(logits_c)  # [K, M] constraint probabilities (eq. 7)
        parts, order = [], []
        for h in np.unique(self.horizons):
            members = np.nonzero(self.horizons == h)[0]
            parts.append(occupancy.matmul(int(h), c[torch.from_numpy(members)].T.contiguous()).T)
            order.extend(members.tolist())
        cv = torch.cat(parts, dim=0)
        return cv[torch.from_numpy(np.argsort(order))]

    def fit(self, data: AssembledData, features: np.ndarray, rng: np.random.Generator) -> dict:
        """Jointly train C and I of every member on D with L_f + lambda L_c (eqs. 10-14)."""
        cfg = self.config
        k = len(self.horizons)
        x = self._features(features)
        w = self._occupancy(data)
        if cfg.bootstrap:
            counts = [data.bootstrap_counts(rng) for _ in range(k)]
            n1 = torch.tensor(np.stack([c[0] for c in counts]), dtype=torch.float32)
            n0 = torch.tensor(np.stack([c[1] for c in counts]), dtype=torch.float32)
        else:
            n1 = torch.tensor(np.tile(data.n1, (k, 1)), dtype=torch.float32)
            n0 = torch.tensor(np.tile(data.n0, (k, 1)), dtype=torch.float32)
        loss_f = loss_c = torch.zeros(k)
        for _ in range(cfg.steps_per_epoch):
            self.optimizer.zero_grad()
            cv = self._member_cv(x.logits(self.constraint_model), w)
            logits_f = self.intervention_model(cv.unsqueeze(-1))
            loss_f = intervention_loss(logits_f, n1, n0)
            loss_c = ordering_loss(cv, n1, n0)
            (loss_f + cfg.ordering_weight * loss_c).sum().backward()
            self.optimizer.step()
        probs = self.member_intervention_probs(data, features)
        self.weights = member_weights(probs, data.n1, data.n0, cfg.member_weighting, cfg.weight_temperature)
        return {"loss_f": loss_f.detach().numpy().tolist(), "loss_c": loss_c.detach().numpy().tolist()}

    # -- prediction ------------------------------------------------------------------------
    @torch.no_grad()
    def member_intervention_probs(self, data: AssembledData, features: np.ndarray) -> np.ndarray:
        """sigmoid(I^k(CV^{h_k})) for every row of D, [K, N] (eq. 9)."""
        logits = self._features(features).logits(self.constraint_model)
        cv = self._member_cv(logits, self._occupancy(data))
        return torch.sigmoid(self.intervention_model(cv.unsqueeze(-1))).numpy().astype(np.float64)

    def intervention_probability(self, data: AssembledData, features: np.ndarray) -> np.ndarray:
        """The ensemble's weighted intervention probability for every row of D [N]."""
        return self.weights @ self.member_intervention_probs(data, features)

    @torch.no_grad()
    def member_constraint_probs(self, features: np.ndarray, batch: int = 65536) -> np.ndarray:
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

    def exploration_bonus(self, features: np.ndarray) -> np.ndarray:
        """E(s, a) = H(P(constraint | s, a)) in bits (eq. 16), [n]."""
        return binary_entropy(self.constraint_probability(features))

    # -- persistence -----------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "constraint_model": self.constraint_model.state_dict(),
            "intervention_model": self.intervention_model.state_dict(),
            "horizons": self.horizons.tolist(),
            "weights": self.weights.tolist(),
            "feature_dim": self.feature_dim,
        }

    def load_state_dict(self, state: dict) -> None:
        self.constraint_model.load_state_dict(state["constraint_model"])
        self.intervention_model.load_state_dict(state["intervention_model"])
        self.horizons = np.asarray(state["horizons"], dtype=np.int64)
        self.weights = np.asarray(state["weights"], dtype=np.float64)
