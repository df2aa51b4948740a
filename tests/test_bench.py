"""``av-clpf bench --section e2e``'s per-phase profile of one cell, on a tiny cell."""

from __future__ import annotations

import json

from av_clpf.experiments import bench, study


def test_cell_profile_accounts_for_the_whole_cell(tmp_path):
    key = bench.cell_key("box-pushing", "U(1,4)", epochs=1, episodes=200)
    key.update(supervised=10, tests=["test1"], env_keys=["train", "test1"])
    study._ENVS.clear()  # a fresh worker: nothing loaded yet
    prof = bench.profile_cell_inline(key, str(tmp_path))
    phases = prof["phases"]
    # Every phase of Algorithm 1 and of the evaluation ran; the parts add up to the cell.
    for name in (
        "feedback: human look-ahead",
        "model fitting",
        "MOMDP solve",
        "deployment solve",
        "evaluation episodes",
        "exact evaluation",
        "environment load",
        "writing",
    ):
        assert phases[name] > 0, name
    assert abs(sum(phases.values()) - prof["cell_seconds"]) < 1e-6
    assert all(s >= -1e-6 for s in phases.values())  # exclusive times: nested phases not counted twice
    (cell,) = (tmp_path / "cells").glob("*.json")
    assert json.loads(cell.read_text())["status"] == "ok"
    text = bench.format_cell_profile(
        "box-pushing",
        {
            **prof,
            "key": key,
            "imports": {"torch": 1.0, "numba": 0.1, "av_clpf": 0.2},
            "interpreter_seconds": 0.05,
            "wall_seconds": 9.0,
            "cold_numba": False,
        },
    )
    assert "model fitting" in text and "numba cache load" in text


WARM_THEN_CELLS = """
import json, sys
import numba
numba.set_num_threads(1)  # a pool worker: serial builds only
from av_clpf.core import _kernels
from av_clpf.core import warmup
from av_clpf.experiments import bench
import av_clpf.experiments.batch.cells as cells

def signatures():
    return {n: [str(s) for s in d.signatures] for n, d in vars(_kernels).items()
            if isinstance(d, numba.core.registry.CPUDispatcher)}

warmup.warm_worker(int(sys.argv[1]))
warmed = signatures()
for domain in ("box-pushing", "av"):
    key = bench.cell_key(domain, "U(1,4)", epochs=1, episodes=50)
    key.update(supervised=5, tests=["test1"], env_keys=["train", "test1"])
    assert cells.compute_cell(key)["cell"]["status"] == "ok"
print(json.dumps([warmed, signatures()]))
"""


def test_a_worker_warm_up_compiles_every_kernel_signature_a_learner_cell_runs():
    """:func:`av_clpf.core.warmup.warm_worker` (either share order) leaves nothing for a box-pushing or an AV
    learner's cell to compile: if a call site's argument types drift from the warm-up's, the
    cell's first run would compile again and this fails."""
    import subprocess
    import sys

    for slot in (0, 1):
        out = subprocess.run(
            [sys.executable, "-c", WARM_THEN_CELLS, str(slot)], capture_output=True, text=True, check=True
        )
        warmed, after = json.loads(out.stdout.strip().splitlines()[-1])
        assert after == warmed
        assert warmed["chain_values"] and warmed["noisy_or_grad"] and warmed["bellman_serial"]
