"""The chi-square gates are derived from their probability fields (scipy's quantile, and the
share of 3-dof Gaussian errors they pass), follow the fields when those change, and are not
recomputed on every read."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from radarslam.backend.config import GraphConfig, LoopClosureConfig, RegistrationConfig

GATES = [
    (RegistrationConfig, "gate_probability", "gate_chi2"),
    (LoopClosureConfig, "gate_probability", "gate_chi2"),
    (GraphConfig, "loop_gate_probability", "loop_gate_chi2"),
]


@pytest.mark.parametrize("cls, field, prop", GATES)
@pytest.mark.parametrize("p", [0.9, 0.999])
def test_a_gate_passes_its_probability_of_gaussian_errors(cls, field, prop, p):
    cfg = cls(**{field: p})
    bound = getattr(cfg, prop)
    assert bound == pytest.approx(scipy.stats.chi2.ppf(p, df=3), rel=1e-12)
    d2 = (np.random.default_rng(0).standard_normal((200_000, 3)) ** 2).sum(axis=1)
    assert np.mean(d2 <= bound) == pytest.approx(p, abs=3 * np.sqrt(p * (1 - p) / d2.size) + 1e-4)


@pytest.mark.parametrize("cls, field, prop", GATES)
def test_a_gate_follows_its_field_and_is_not_recomputed_per_read(cls, field, prop, monkeypatch):
    calls = []
    ppf = scipy.stats.chi2.ppf
    monkeypatch.setattr(scipy.stats.chi2, "ppf", lambda *a, **k: calls.append(a) or ppf(*a, **k))
    cfg = cls(**{field: 0.987654})
    first = [getattr(cfg, prop) for _ in range(1000)]
    setattr(cfg, field, 0.876543)
    second = [getattr(cfg, prop) for _ in range(1000)]
    assert first[0] == pytest.approx(ppf(0.987654, df=3)) and len(set(first)) == 1
    assert second[0] == pytest.approx(ppf(0.876543, df=3)) and len(set(second)) == 1
    assert len(calls) <= 2
