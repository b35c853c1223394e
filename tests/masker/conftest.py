"""Fixtures for the masker tests: tiny datasets in each source format, built once per session.

The masker tests run with one torch thread: these CPUs are shared, and oneDNN's thread barriers make
two-thread steps many times slower than one thread when the other core is busy.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from torch_threads import _one_thread  # noqa: F401 (autouse fixture: every masker test)

from afp.masker.synthetic import write_lerobot, write_paper_layout


@pytest.fixture(scope="session")
def paper_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_paper_layout(tmp_path_factory.mktemp("paper") / "data", scenarios=2, episodes=2, n_frames=6,
                              size=(40, 56), seed=3, foreground=True)


@pytest.fixture(scope="session")
def lerobot_feature_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_lerobot(tmp_path_factory.mktemp("lr_feat") / "ds", episodes=2, n_frames=6, size=(40, 56),
                         cameras=("top", "wrist"), masks="feature", seed=4)


@pytest.fixture(scope="session")
def lerobot_store_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_lerobot(tmp_path_factory.mktemp("lr_store") / "ds", episodes=3, n_frames=7, size=(40, 56),
                         cameras=("front",), masks="store", seed=5)


@pytest.fixture(scope="session")
def lerobot_video_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_lerobot(tmp_path_factory.mktemp("lr_video") / "ds", episodes=2, n_frames=5, size=(32, 48),
                         cameras=("top",), masks="feature", seed=6, video=True)
