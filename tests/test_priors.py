from __future__ import annotations

import numpy as np
import pytest

from av_clpf.core.agents import agent_prior
from av_clpf.core.priors import parse_prior
from av_clpf.errors import InputError
from av_clpf.experiments.domains import DOMAINS


def test_point_uniform_and_truncated_normal():
    assert parse_prior("H=1").pmf.tolist() == [1.0]
    assert parse_prior("H=3").pmf.tolist() == [0.0, 0.0, 1.0]
    u = parse_prior("U(2,4)")
    np.testing.assert_allclose(u.pmf, [0, 1 / 3, 1 / 3, 1 / 3])
    t = parse_prior("tN(3,0.25)")
    assert len(t.pmf) == 6 and abs(t.pmf.sum() - 1) < 1e-12
    assert t.pmf.argmax() == 2 and t.pmf[2] > 0.9  # mass concentrated on h = 3
    wide = parse_prior("tN(3.5,2.5)")
    assert np.all(wide.pmf > 0.05)  # truncated to [1, 6], every horizon covered


def test_stratified_member_horizons_cover_the_prior():
    assert sorted(set(parse_prior("U(1,6)").member_horizons(5))) == [1, 2, 3, 5, 6]
    assert set(parse_prior("tN(3,0.25)").member_horizons(5)) == {3}
    assert set(parse_prior("H=1").member_horizons(4)) == {1}


@pytest.mark.parametrize(
    "bad", ["U(4,1)", "U(0,3)", "H=0", "H=1.5", "tN(3,0)", "N(3,1)", "U(1,", "", "tN(a,b)"]
)
def test_malformed_priors_raise_input_error(bad):
    with pytest.raises(InputError, match="prior"):
        parse_prior(bad)


def test_agent_keys():
    assert agent_prior("ignorant") is None and agent_prior("oracle") is None
    assert agent_prior("reactive").pmf.tolist() == [1.0]
    for d in DOMAINS.values():
        for key in d.agents:
            agent_prior(key)
    with pytest.raises(InputError, match="unknown agent"):
        agent_prior("proactive")
