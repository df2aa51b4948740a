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


def test_noisy_or_of_all_members_equals_autograd_member_by_member():
    """The ensemble's noisy-or likelihood and CV (every member's W_h in one block-diagonal pass,
    the gradient in closed form) against autograd through ``models.log_no_intervention`` and
    W_h @ c member by member: two horizons, members in mixed order, some q clamped at 1 - 1e-7."""
    import scipy.sparse as sp

    from av_clpf.core.models import log_no_intervention

    w2 = sp.random(60, 9, density=0.3, random_state=2, format="csr")
    w3 = sp.random(60, 9, density=0.5, random_state=3, format="csr")
    w3.data[::4] *= 1e4  # beta W > 16: q rounds to 1 and is clamped (its gradient is 0)
    horizons = np.array([2, 3, 2, 3, 3])
    occupancy = ens._Occupancy([w2, w2, w3], horizons)
    block = occupancy.block.to_dense().numpy()
    rows, n = occupancy.rows, 9
    gen = torch.Generator().manual_seed(4)
    logits = torch.randn(5, n, generator=gen, requires_grad=True)
    raw = torch.randn(5, generator=gen, requires_grad=True)
    grad = torch.randn(5, rows, generator=gen)

    def reference(c: torch.Tensor, beta: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        p0, cv = [], []
        for k in range(5):
            w = torch.from_numpy(block[k * rows : (k + 1) * rows, k * n : (k + 1) * n])
            row, col = np.nonzero(w.numpy())
            row, col = torch.from_numpy(row), torch.from_numpy(col)
            p0.append(log_no_intervention(c[k : k + 1, col], w[row, col], beta[k : k + 1], row, rows))
            cv.append((w @ c[k])[None])
        return torch.cat(p0), torch.cat(cv)

    outs = []
    for fn in (
        lambda c, b: (occupancy.log_no_intervention(c, b), occupancy.cv(c)),
        reference,
    ):
        p0, cv = fn(torch.sigmoid(logits), torch.nn.functional.softplus(raw))
        grads = torch.autograd.grad((p0 * grad).sum() + (cv * grad).sum(), (logits, raw))
        outs.append((p0.detach(), cv.detach(), *grads))
    for ours, ref in zip(*outs, strict=True):
        torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-6)
    beta = torch.nn.functional.softplus(raw).detach()[horizons == 3].max()
    assert float(beta) * w3.data.max() > 17  # some q = 1 - exp(-beta W) is clamped
