from __future__ import annotations

import os

import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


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
