from __future__ import annotations

import os

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


@pytest.fixture(autouse=True, scope="session")
def _calibration_cache(tmp_path_factory):
    """Every test (and the commands it starts) reads and writes calibrations in a fresh cache,
    never the user's: what a test finds does not depend on earlier runs on this machine."""
    os.environ["AV_CLPF_CACHE"] = str(tmp_path_factory.mktemp("av-clpf-cache"))
    yield


@pytest.fixture(scope="session")
def box_train():
    import gridworld

    return gridworld.load_environment("train")


@pytest.fixture(scope="session")
def tiny_train_config():
    from av_clpf.core.config import LearnerConfig, TrainConfig

    return TrainConfig(
        epochs=2, episodes_per_epoch=30, learner=LearnerConfig(steps_per_epoch=15, ensemble_size=3)
    )
