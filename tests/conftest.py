"""Fixtures shared by the test files: one tiny trained run for the whole session."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.helpers import TINY_CLI, TINY_RUN_STEPS, tree_digest


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory) -> Iterator[Path]:
    """The run directory of a finished tiny DPFRL run on Mountain Hike, trained once per session by
    ``dpfrl train --preset mountain-hike-l0`` (:data:`~tests.helpers.TINY_RUN_STEPS` steps on two envs, logs and
    checkpoints every 20 steps, one torch thread as the suite's other tiny runs). Read-only: a test that changes a
    run works on a copy (:func:`~tests.helpers.copy_run`); at the end of the session the run must be byte for byte
    as trained."""
    from dpfrl.experiments.cli import main

    run = tmp_path_factory.mktemp("shared") / "tiny-dpfrl"
    args = ["train", "--preset", "mountain-hike-l0", "--total-steps", str(TINY_RUN_STEPS), *TINY_CLI,
            "--set", "torch_threads=1", "--run-dir", str(run)]
    assert main(args) == 0
    trained = tree_digest(run)
    yield run
    assert tree_digest(run) == trained, "a test changed the shared tiny run; work on a copy (tests.helpers.copy_run)"
