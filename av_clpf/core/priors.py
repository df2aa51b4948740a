"""Horizon priors D_h (Section V-C) parsed from the strings used in Table I.

* ``H=k``: a point mass on horizon k (``H=1`` is the purely reactive model),
* ``U(a,b)``: uniform over the integer horizons a..b,
* ``tN(mu,sigma)``: a normal N(mu, sigma^2) truncated to [1, 6] (as in Table I),
  discretized by giving horizon h the mass of [h - 1/2, h + 1/2] within [1, 6].

Horizons count state-action pairs: h = 1 means the current pair only.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from av_clpf.errors import InputError

TRUNCATION = (1.0, 6.0)
"""Support of the truncated normal prior [steps] (Table I caption)."""

_NUM = r"\s*([+-]?\d+(?:\.\d*)?(?:[eE][+-]?\d+)?)\s*"
_POINT = re.compile(r"^\s*H\s*=" + _NUM + r"$")
_UNIFORM = re.compile(r"^\s*U\s*\(" + _NUM + "," + _NUM + r"\)\s*$")
_TNORMAL = re.compile(r"^\s*tN\s*\(" + _NUM + "," + _NUM + r"\)\s*$")


@dataclass(frozen=True)
class HorizonPrior:
    """A distribution over integer horizons 1..h_max."""

    text: str
    """The prior string it was parsed from (the agent key in results)."""
    pmf: np.ndarray
    """P(h) for h = 1..len(pmf), float64, sums to 1."""

    @property
    def horizons(self) -> np.ndarray:
        return np.arange(1, len(self.pmf) + 1)

    @property
    def h_max(self) -> int:
        return int(np.nonzero(self.pmf)[0].max()) + 1

    @property
    def mean(self) -> float:
        return float((self.horizons * self.pmf).sum())

    def member_horizons(self, k: int) -> np.ndarray:
        """Stratified horizons for k ensemble members: the prior's quantiles at (i + 1/2) / k,
        so the members cover the prior instead of k independent draws that can miss a mode."""
        cdf = np.cumsum(self.pmf)
        q = (np.arange(k) + 0.5) / k
        return np.minimum(np.searchsorted(cdf, q - 1e-12), len(self.pmf) - 1) + 1

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return rng.choice(self.horizons, size=n, p=self.pmf)


def _normal_cdf(x: float, mu: float, sigma: float) -> float:
    return 0.5 * (1.0 + math.erf((x - mu) / (sigma * math.sqrt(2.0))))


def parse_prior(text: str) -> HorizonPrior:
    """Parse ``H=k``, ``U(a,b)`` or ``tN(mu,sigma)`` (a bare integer k means ``H=k``)."""
    s = str(text).strip()
    if re.fullmatch(r"\d+", s):
        s = f"H={s}"
    if m := _POINT.match(s):
        k = float(m.group(1))
        if k != int(k) or k < 1:
            raise InputError(f"bad horizon prior {text!r}: H=k needs an integer k >= 1")
        pmf = np.zeros(int(k))
        pmf[-1] = 1.0
        return HorizonPrior(str(text).strip(), pmf)
    if m := _UNIFORM.match(s):
        a, b = float(m.group(1)), float(m.group(2))
        if a != int(a) or b != int(b) or not 1 <= a <= b:
            raise InputError(f"bad horizon prior {text!r}: U(a,b) needs integers 1 <= a <= b")
        pmf = np.zeros(int(b))
        pmf[int(a) - 1 :] = 1.0
        return HorizonPrior(str(text).strip(), pmf / pmf.sum())
    if m := _TNORMAL.match(s):
        mu, sigma = float(m.group(1)), float(m.group(2))
        lo, hi = TRUNCATION
        if not sigma > 0:
            raise InputError(f"bad horizon prior {text!r}: tN(mu,sigma) needs sigma > 0")
        edges = np.clip(np.arange(lo - 0.5, hi + 1.0, 1.0), lo, hi)
        cdf = np.array([_normal_cdf(e, mu, sigma) for e in edges])
        pmf = np.diff(cdf)
        if not pmf.sum() > 0:
            raise InputError(f"bad horizon prior {text!r}: no mass on [{lo:g}, {hi:g}]")
        return HorizonPrior(str(text).strip(), pmf / pmf.sum())
    raise InputError(f"bad horizon prior {text!r}: expected H=k, U(a,b) or tN(mu,sigma)")
