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
    block = occupancy._block.toarray().astype(np.float32)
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
        occupancy.noisy_or,
        reference,
    ):
        p0, cv = fn(torch.sigmoid(logits), torch.nn.functional.softplus(raw))
        grads = torch.autograd.grad((p0 * grad).sum() + (cv * grad).sum(), (logits, raw))
        outs.append((p0.detach(), cv.detach(), *grads))
    for ours, ref in zip(*outs, strict=True):
        torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-6)
    beta = torch.nn.functional.softplus(raw).detach()[horizons == 3].max()
    assert float(beta) * w3.data.max() > 17  # some q = 1 - exp(-beta W) is clamped


def test_merge_rows_groups_exactly_the_rows_equal_in_every_matrix(monkeypatch):
    """Rows equal in every matrix share a group (whatever their storage order), rows that differ
    in any one do not, groups are numbered by their first row. When every hash collides, the
    entry-by-entry check still keeps unequal rows apart (it may then leave equal rows apart)."""
    import scipy.sparse as sp

    rng = np.random.default_rng(5)
    picks = rng.integers(0, 6, 40)
    a = sp.random(6, 7, density=0.4, random_state=6, format="csr")[picks].tocsr()
    b = sp.random(6, 3, density=0.5, random_state=7, format="csr")[picks].tolil()
    b[3, 0] = 9.0 + b[3, 0]  # row 3 differs from its copies in the second matrix only
    b = b.tocsr()
    shuffled = a.copy()  # the same rows stored in reverse column order
    for r in range(shuffled.shape[0]):
        lo, hi = shuffled.indptr[r], shuffled.indptr[r + 1]
        shuffled.indices[lo:hi] = shuffled.indices[lo:hi][::-1].copy()
        shuffled.data[lo:hi] = shuffled.data[lo:hi][::-1].copy()
    dense = np.hstack([a.toarray(), b.toarray()])
    seen: dict[bytes, int] = {}
    want = np.array([seen.setdefault(row.tobytes(), len(seen)) for row in dense])
    assert len(seen) < len(dense) and want[3] not in want[(picks == picks[3]) & (np.arange(40) != 3)]
    for mats in ([a, b], [shuffled, b]):
        first, group = ens._merge_rows(mats)
        np.testing.assert_array_equal(group, want)  # numbered by first row = first-seen order
        np.testing.assert_array_equal(first, [np.flatnonzero(want == g)[0] for g in range(len(first))])
        monkeypatch.setattr(ens, "_mix", lambda z: np.zeros_like(z))
        first, group = ens._merge_rows(mats)
        monkeypatch.undo()
        np.testing.assert_array_equal(dense[first[group]], dense)  # every row equals its representative
        assert np.all(np.diff(first) > 0) and np.all(first[group] <= np.arange(len(group)))
