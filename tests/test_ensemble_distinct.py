"""C_theta1 on distinct feature rows only (AV's phi is coarse): same numbers, deterministic."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from av_clpf.core import ensemble as ens
from av_clpf.core.config import HumanConfig, LearnerConfig
from av_clpf.core.priors import parse_prior


def test_distinct_rows_round_trip():
    rng = np.random.default_rng(0)
    base = rng.normal(size=(4, 3))
    features = base[rng.integers(0, 4, size=50)]
    rows, inverse = ens.distinct_rows(features)
    assert len(rows) <= 4 and inverse is not None and np.array_equal(rows[inverse], features)
    distinct = rng.normal(size=(50, 3))
    assert ens.distinct_rows(distinct)[1] is None  # not worth it: evaluated as before


def test_constraint_probs_match_the_full_evaluation(monkeypatch):
    rng = np.random.default_rng(1)
    features = rng.normal(size=(5, 6))[rng.integers(0, 5, size=400)]
    model = ens.ConstraintEnsemble(
        parse_prior("U(1,4)"), LearnerConfig(), 6, torch.Generator().manual_seed(0)
    )
    fast = model.member_constraint_probs(features)
    monkeypatch.setattr(ens, "DISTINCT_ROWS_RATIO", 0.0)
    model._distinct_cache.clear()
    full = model.member_constraint_probs(features)
    np.testing.assert_allclose(fast, full, rtol=0, atol=1e-6)


def test_av_training_is_deterministic_and_matches_full_rows(monkeypatch, tiny_train_config):
    from av_clpf.core.training import train_agent
    from av_clpf.experiments.domains import load_environment

    human = HumanConfig(horizon="H=4")
    env = load_environment("av", "train", human=human)

    def run() -> list[dict]:
        return train_agent(env, "tN(4,0.5)", human, tiny_train_config, 3, progress=False).epochs

    a, b = run(), run()
    assert [e["loss_f"] for e in a] == [e["loss_f"] for e in b]
    monkeypatch.setattr(ens, "DISTINCT_ROWS_RATIO", 0.0)
    full = run()
    for e_fast, e_full in zip(a, full, strict=True):
        assert e_fast["loss_f"] == pytest.approx(e_full["loss_f"], rel=1e-3)


def test_noisy_or_by_sparse_products_equals_the_gather_and_index_add():
    """The ensemble's noisy-or likelihood (gather and row sums as sparse products) gives the
    same value and gradients, bit for bit, as the triplet form of ``models.log_no_intervention``."""
    import scipy.sparse as sp

    from av_clpf.core.models import log_no_intervention

    w = sp.random(60, 9, density=0.3, random_state=2, format="csr")
    occupancy = ens._Occupancy([w, w], np.array([2, 2]))
    coo = occupancy.forward[2].to_dense().numpy()
    row, col = (torch.from_numpy(i.astype(np.int64)) for i in np.nonzero(coo))
    weights = torch.from_numpy(coo[np.nonzero(coo)])
    gen = torch.Generator().manual_seed(4)
    logits = torch.randn(3, 9, generator=gen, requires_grad=True)
    raw = torch.randn(3, generator=gen, requires_grad=True)
    grad = torch.randn(3, occupancy.rows, generator=gen)
    outs = []
    for fn in (
        lambda c, b: occupancy.log_no_intervention(2, c.T.contiguous(), b).T,
        lambda c, b: log_no_intervention(c[:, col], weights, b, row, occupancy.rows),
    ):
        value = fn(torch.sigmoid(logits), torch.nn.functional.softplus(raw))
        outs.append((value.detach(), *torch.autograd.grad((value * grad).sum(), (logits, raw))))
    for ours, ref in zip(*outs, strict=True):
        assert torch.equal(ours, ref)
    assert (outs[0][0] < 0).any()
