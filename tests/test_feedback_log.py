"""Feedback logs: the format, bad logs, and offline training equal to online training."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from av_clpf.core.config import HumanConfig, LearnerConfig, TrainConfig
from av_clpf.core.feedback_log import (
    FeedbackLogWriter,
    LogSource,
    log_simulated,
    policy_id,
    read_log,
    save_policy,
    simulated_participant,
)
from av_clpf.core.training import SimulatedSource, collection_rng, train_agent
from av_clpf.errors import InputError
from av_clpf.experiments.domains import state_decoder

CONFIG = TrainConfig(
    epochs=2, episodes_per_epoch=20, learner=LearnerConfig(steps_per_epoch=10, ensemble_size=3)
)


def _online_with_log(env, tmp_path: Path, seed: int = 5):
    human = HumanConfig()
    path = tmp_path / "feedback.jsonl"
    with FeedbackLogWriter(path, env, "box-pushing", state_decoder(env), simulated_participant(human)) as w:
        source = SimulatedSource(
            env, human, CONFIG.episodes_per_epoch, collection_rng(seed), log=log_simulated(w, tmp_path)
        )
        result = train_agent(env, "U(1,4)", human, CONFIG, seed, progress=False, source=source)
    return result, path


def _strip(epochs):
    return [{k: v for k, v in e.items() if k != "seconds"} for e in epochs]


def test_offline_training_reproduces_online(box_train, tmp_path):
    online, path = _online_with_log(box_train, tmp_path)
    plain = train_agent(box_train, "U(1,4)", HumanConfig(), CONFIG, 5, progress=False)
    assert _strip(plain.epochs) == _strip(online.epochs)  # logging changes nothing
    log = read_log(path, box_train, "box-pushing", state_decoder(box_train))
    assert log.num_epochs == 2 and log.participant == simulated_participant(HumanConfig())
    offline = train_agent(
        box_train,
        "U(1,4)",
        HumanConfig(),
        CONFIG,
        5,
        progress=False,
        source=LogSource([log], box_train, HumanConfig()),
    )
    assert _strip(offline.epochs) == _strip(online.epochs)
    a, b = online.ensemble.state_dict(), offline.ensemble.state_dict()
    for part in ("constraint_model", "intervention_model"):
        for key in a[part]:
            assert torch.equal(a[part][key], b[part][key])
    np.testing.assert_array_equal(online.policy, offline.policy)
    # Without the true human, the scoring-only columns are NaN and nothing else changes.
    blind = train_agent(
        box_train, "U(1,4)", HumanConfig(), CONFIG, 5, progress=False, source=LogSource([log], box_train)
    )
    assert np.isnan(blind.epochs[0]["i_acc_true"])
    assert blind.epochs[-1]["c_acc"] == offline.epochs[-1]["c_acc"]


def test_the_log_holds_what_the_simulated_human_did(box_train, tmp_path):
    _, path = _online_with_log(box_train, tmp_path)
    recs = [json.loads(x) for x in path.read_text().splitlines()]
    target = box_train.meta.intervention_target
    assert {r["f"] for r in recs} == {0, 1}
    for r in recs:
        assert r["schema"] == 1 and r["env"] == "train" and r["domain"] == "box-pushing"
        if r["f"]:
            assert r["next"] == target[r["state"]]  # the domain's intervention
    ids = {r["policy"] for r in recs}
    assert all((tmp_path / "policies" / f"{i}.npz").is_file() for i in ids) and len(ids) == 2


def test_policy_ids_and_files(box_train, tmp_path):
    policy = np.arange(box_train.mdp.num_states) % 8
    pid = save_policy(tmp_path, policy)
    assert pid == policy_id(policy) and pid != policy_id(policy[::-1])
    from av_clpf.core.feedback_log import load_policy

    np.testing.assert_array_equal(load_policy(tmp_path, pid, len(policy)), policy)
    assert load_policy(tmp_path, "0" * 16, len(policy)) is None


def _lines(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()]


def _write(path: Path, recs: list[dict], tail: str = "") -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in recs) + tail)
    return path


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda r: r.update(schema=2), "schema version 2"),
        (lambda r: r.update(env="test9"), "unknown environment 'test9'"),
        (lambda r: r.update(state=10**9), "state 1000000000 out of range"),
        (lambda r: r.update(f=2), "field 'f'"),
        (lambda r: r.pop("policy"), "field 'policy' is missing"),
        (lambda r: r["tuple"].update(x=99), "decodes to x="),
    ],
)
def test_bad_logs_name_file_and_line(box_train, tmp_path, change, message):
    _, path = _online_with_log(box_train, tmp_path)
    recs = _lines(path)
    change(recs[6])
    bad = _write(tmp_path / "bad.jsonl", recs)
    with pytest.raises(InputError, match=message) as err:
        read_log(bad, box_train, "box-pushing", state_decoder(box_train))
    assert f"{bad}:7:" in str(err.value)


def test_truncated_last_line_is_skipped_with_a_warning(box_train, tmp_path, capsys):
    _, path = _online_with_log(box_train, tmp_path)
    recs = _lines(path)
    whole = read_log(path, box_train, "box-pushing", state_decoder(box_train))
    cut = _write(tmp_path / "cut.jsonl", recs[:-1], tail=json.dumps(recs[-1])[:40])
    log = read_log(cut, box_train, "box-pushing", state_decoder(box_train))
    err = capsys.readouterr().err
    assert "truncated last line skipped" in err and "has no end record" in err
    # The episode the cut line belonged to is dropped whole: nothing partial is kept.
    last = recs[-1]
    assert last["episode"] not in log.episodes(last["epoch"])
    assert log.records == whole.records - sum(
        1 for r in recs if (r["epoch"], r["episode"]) == (last["epoch"], last["episode"])
    )
    # A broken line in the middle is an error, not a warning.
    mid = _write(tmp_path / "mid.jsonl", recs[:3])
    mid.write_text(mid.read_text() + '{"schema": 1, "epo\n' + "".join(json.dumps(r) + "\n" for r in recs[3:]))
    with pytest.raises(InputError, match=f"{mid}:4: not valid JSON"):
        read_log(mid, box_train, "box-pushing", state_decoder(box_train))


def test_cli_train_from_logs_and_errors(box_train, tmp_path, cli_inline):
    run = tmp_path / "on"
    base = [sys.executable, "-m", "av_clpf", "train", "--agent", "U(1,4)", "--epochs", "2"]
    subprocess.run([*base, "--log-feedback", "--out", str(run)], check=True, capture_output=True)
    # The replay and the refusals through main() in this process (a subprocess each was seconds
    # of torch import): the replay's models match the logging subprocess's, whatever the process.
    inline = base[3:-2]  # ["train", "--agent", "U(1,4)"]
    off = tmp_path / "off"
    r = cli_inline(*inline, "--feedback", str(run / "feedback.jsonl"), "--out", str(off))
    assert r.returncode == 0, r.stderr
    a, b = (json.loads((d / "metrics.json").read_text())["epochs"] for d in (run, off))
    assert _strip(a) == _strip(b)
    assert (off / "config.json").read_text() == (run / "config.json").read_text()
    recs = _lines(run / "feedback.jsonl")
    recs[0]["env"] = "elsewhere"
    bad = _write(tmp_path / "bad.jsonl", recs)
    r = cli_inline(*inline, "--feedback", str(bad), "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and f"{bad}:1: unknown environment 'elsewhere'" in r.stderr
    assert not (tmp_path / "x" / "metrics.json").exists()  # nothing trained on a bad log
    log = str(run / "feedback.jsonl")
    r = cli_inline(*inline, "--epochs", "3", "--feedback", log, "--out", str(tmp_path / "y"))
    assert r.returncode == 2 and "hold 2 epoch(s)" in r.stderr
