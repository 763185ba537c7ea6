"""Bad input and faults: every case checks the exit code, one stderr line without a traceback, and that the
files beside it are byte for byte unchanged.

Exit codes: 0 finished, 2 bad input (nothing written), 3 interrupted with a checkpoint, 4 stopped on a
non-finite value, 5 a storage error.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from dpfrl.experiments.cli import main
from dpfrl.training.config import parse_override_flags
from dpfrl.training.trainer import Trainer
from tests.helpers import TINY_RUN_STEPS, copy_run
from tests.helpers import tree_digest as tree

SIZES = ["--set", "model.hidden_size=8", "--set", "model.action_encoding=4", "--set", "model.obs_hidden=[8]",
         "--set", "algo.num_envs=2", "--set", "log_interval=20", "--set", "checkpoint_interval=20", "--no-progress"]
BELIEF = ["--set", "model.belief.num_particles=2", "--set", "model.belief.num_mgf_features=4"]
TINY = SIZES + BELIEF
TRAIN = ["train", "--preset", "mountain-hike-l0"]
RESUME_TO = TINY_RUN_STEPS + 20
"""Where the resumes of copies of the shared tiny run (tests/conftest.py) train to: two more updates."""


def run_cli(*args) -> int:
    return main([str(a) for a in args])


def one_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def workspace(tmp_path, monkeypatch):
    """A working directory holding someone's files, which no case may touch."""
    work = tmp_path / "work"
    work.mkdir()
    (work / "notes.txt").write_text("keep me\n")
    (work / "data").mkdir()
    (work / "data" / "table.csv").write_text("a,b\n1,2\n")
    monkeypatch.chdir(work)
    return work


@pytest.fixture(scope="module")
def gru_run(tmp_path_factory):
    """A finished gru run (40 steps), beside the session's finished dpfrl run (``tiny_run``, tests/conftest.py); the
    cases that change a run work on a copy (``copy_run``)."""
    run = tmp_path_factory.mktemp("runs") / "gru"
    assert run_cli(*TRAIN, "--model", "gru", "--total-steps", 40, *SIZES, "--run-dir", run) == 0
    return run


# ----------------------------------------------------------------------------- bad values: exit 2, nothing written
BAD_TRAIN = [
    (["--set", "algo.rms_alpha=1.5"], "algo.rms_alpha"),
    (["--set", "algo.rms_alpha=1"], "in [0, 1)"),
    (["--set", "algo.value_coef=-1"], "algo.value_coef"),
    (["--set", "algo.entropy_coef=NaN"], "algo.entropy_coef"),
    (["--set", "algo.encoding_loss_coef=-0.1"], "algo.encoding_loss_coef"),
    (["--set", "algo.lr=Infinity"], "algo.lr"),
    (["--set", "algo.lr=NaN"], "algo.lr"),
    (["--set", "algo.lr=0"], "algo.lr"),
    (["--set", "algo.eps=0"], "algo.eps"),
    (["--set", "algo.max_grad_norm=Infinity"], "algo.max_grad_norm"),
    (["--set", "algo.reward_scale=-1"], "algo.reward_scale"),
    (["--set", "algo.gamma=1.5"], "algo.gamma"),
    (["--set", "algo.gae_lambda=NaN"], "algo.gae_lambda"),
    (["--set", "algo.clip_range=0"], "algo.clip_range"),
    (["--set", "algo.num_steps=0"], "algo.num_steps"),
    (["--set", "model.obs_hidden=[]"], "model.obs_hidden"),
    (["--set", "model.obs_hidden=[-1]"], "model.obs_hidden"),
    (["--set", "model.obs_hidden=[8,0]"], "model.obs_hidden"),
    (["--set", "model.hidden_size=0"], "model.hidden_size"),
    (["--set", "model.head_hidden=-1"], "model.head_hidden"),
    (["--set", "model.log_std_init=NaN"], "model.log_std_init"),
    (["--set", "model.belief.min_std=-1"], "model.belief.min_std"),
    (["--set", "model.belief.num_mgf_features=0"], "model.belief.num_mgf_features"),
    (["--set", "model.belief.num_particles=0"], "model.belief.num_particles"),
    (["--set", "model.belief.alpha=NaN"], "alpha"),
    (["--model", "dvrl", "--set", "model.dvrl.min_variance=Infinity"], "model.dvrl.min_variance"),
    (["--set", "torch_threads=-1"], "torch_threads"),
    (["--set", "seed=-1"], "seed"),
    (["--set", "log_interval=0"], "log_interval"),
    (["--set", "checkpoint_interval=-5"], "checkpoint_interval"),
    (["--set", "eval_episodes=-1"], "eval_episodes"),
    (["--set", "env.validation_envs=-1"], "env.validation_envs"),
    (["--total-steps", "-5"], "total-steps"),
    (["--set", "env.options.noise_length=-1"], "env.options.noise_length: expected an integer in [0, "),
    (["--set", "env.options.noise_length=1e12"], "env.options.noise_length: expected an integer in [0, "),
    (["--set", "env.options.noise_length=2.5"], "env.options.noise_length"),
    (["--set", "env.options.obs_noise_std=-1"], "obs_noise_std"),
    (["--set", "model.hidden_size=1e7"], "model.hidden_size=10000000: the run would need about"),
    (["--set", "algo.num_envs=1e8"], "algo.num_envs=100000000: the run would need about"),
    (["--set", "model.belief.num_particles=100000000"], "model.belief.num_particles=100000000"),
    (["--seed", "99999999999999999999999"], "--seed: expected an integer in [0, 4294967295]"),
    (["--set", "seed=4294967296"], "seed: expected an integer in [0, 4294967295]"),
    (["--set", "device=\"tpu\""], "device"),
]


@pytest.mark.parametrize("args,needle", BAD_TRAIN, ids=[" ".join(a) for a, _ in BAD_TRAIN])
def test_bad_value_exits_2_before_anything_is_written(workspace, capsys, args, needle):
    before = tree(workspace)
    assert run_cli(*TRAIN, *args, "--run-dir", "run", "--no-progress") == 2
    line = one_line(capsys)
    assert needle in line, line
    assert tree(workspace) == before  # no run directory, nothing else touched


BAD_CLI = [
    (["bench", "--preset", "cue-memory", "--seconds", "nan"], "--seconds"),
    (["bench", "--preset", "cue-memory", "--seconds", "inf"], "--seconds"),
    (["bench", "--preset", "cue-memory", "--seconds", "0"], "--seconds"),
    (["bench", "--preset", "cue-memory", "--rounds", "0"], "--rounds"),
    (["demo", "--total-steps", "0", "--run-dir", "d"], "total-steps"),
]


@pytest.mark.parametrize("args,needle", BAD_CLI, ids=[" ".join(a) for a, _ in BAD_CLI])
def test_bad_cli_number_exits_2(workspace, capsys, args, needle):
    before = tree(workspace)
    assert run_cli(*args) == 2
    assert needle in one_line(capsys)
    assert tree(workspace) == before


def test_bad_eval_episodes_exits_2(tiny_run, capsys):
    before = tree(tiny_run)
    assert run_cli("eval", tiny_run, "--episodes", 0) == 2
    assert "--episodes" in one_line(capsys)
    assert tree(tiny_run) == before


def test_eval_json_through_a_dangling_link_is_refused(tiny_run, tmp_path, capsys):
    out = tmp_path / "eval.json"
    out.symlink_to(tmp_path / "elsewhere.json")
    before = tree(tmp_path)
    assert run_cli("eval", tiny_run, "--episodes", 1, "--json", out) == 2
    assert "exists" in one_line(capsys)
    assert tree(tmp_path) == before and not (tmp_path / "elsewhere.json").exists()


def test_bench_api_refuses_nan_seconds():
    from dpfrl.errors import ConfigError
    from dpfrl.experiments.bench import run_bench

    with pytest.raises(ConfigError, match="seconds"):
        run_bench("cue-memory", ["gru"], float("nan"), {})


# ----------------------------------------------------------------------------- what is not a run directory
SPECIAL = [
    (["train", "--preset", "mountain-hike-l0", "--run-dir", "", "--overwrite"], "current directory"),
    (["train", "--preset", "mountain-hike-l0", "--run-dir", "."], "current directory"),
    (["train", "--preset", "mountain-hike-l0", "--run-dir", "/", "--overwrite"], "never run directories"),
    (["train", "--preset", "mountain-hike-l0", "--run-dir", "..", "--overwrite"], "never run directories"),
    (["demo", "--run-dir", ""], "current directory"),
    (["demo", "--run-dir", "", "--overwrite"], "current directory"),
    (["train", "--preset", "mountain-hike-l0", "--run-dir", "data", "--overwrite"], "no dpfrl run"),
    (["demo", "--run-dir", "data", "--overwrite"], "no dpfrl run"),
    (["demo", "--run-dir", "data"], "no dpfrl run"),
    (["train", "--resume", ""], "current directory"),
]


@pytest.mark.parametrize("args,needle", SPECIAL, ids=[" ".join(a) for a, _ in SPECIAL])
def test_what_is_not_a_run_is_never_written_or_wiped(workspace, capsys, args, needle):
    before, parent = tree(workspace), tree(workspace.parent)
    assert run_cli(*args, *(["--no-progress"] if args[0] == "train" and "--resume" not in args else [])) == 2
    assert needle in one_line(capsys)
    assert tree(workspace) == before and tree(workspace.parent) == parent


def test_home_directory_is_never_a_run(workspace, capsys, monkeypatch, tmp_path):
    home = tmp_path / "home"
    home.mkdir()
    (home / ".bashrc").write_text("export X=1\n")
    monkeypatch.setenv("HOME", str(home))
    before = tree(home)
    assert run_cli(*TRAIN, "--run-dir", home, "--overwrite", "--no-progress") == 2
    assert "home directory" in one_line(capsys)
    assert tree(home) == before


def test_overwrite_replaces_a_run_and_demo_refuses_an_existing_run(tiny_run, tmp_path, capsys):
    run = copy_run(tiny_run, tmp_path / "run")
    before = tree(run)
    assert run_cli("demo", "--run-dir", run) == 2  # an existing run, no --overwrite
    assert "exists" in one_line(capsys)
    assert tree(run) == before
    (run / "stale.txt").write_text("from the old run\n")
    assert run_cli(*TRAIN, "--total-steps", 20, *TINY, "--run-dir", run, "--overwrite") == 0
    assert not (run / "stale.txt").exists()
    assert json.loads((run / "config.json").read_text())["format"] == "dpfrl-run-v1"


# ----------------------------------------------------------------------------- links
def test_symlinked_run_directory_is_refused(tiny_run, tmp_path, capsys):
    real = copy_run(tiny_run, tmp_path / "real")
    link = tmp_path / "link"
    link.symlink_to(real, target_is_directory=True)
    before = tree(tmp_path)
    assert run_cli("train", "--resume", link, "--total-steps", RESUME_TO, "--no-progress") == 2
    assert "symbolic link" in one_line(capsys)
    assert run_cli(*TRAIN, *TINY, "--run-dir", link, "--overwrite") == 2
    assert "symbolic link" in one_line(capsys)
    assert tree(tmp_path) == before


@pytest.mark.parametrize("name", ["config.json", "metrics.jsonl", "summary.json", "checkpoints/last.pt"])
def test_resume_through_a_symlinked_file_is_refused(tiny_run, tmp_path, capsys, name):
    run = copy_run(tiny_run, tmp_path / "run")
    target = tmp_path / "precious"
    shutil.move(run / name, target)
    (run / name).symlink_to(target)
    before = tree(tmp_path)
    assert run_cli("train", "--resume", run, "--total-steps", RESUME_TO, "--no-progress") == 2
    assert "symbolic link" in one_line(capsys)
    assert tree(tmp_path) == before


def test_metrics_append_refuses_a_symlink(tmp_path):
    from dpfrl.errors import RunDirError
    from dpfrl.training.files import append_text

    target = tmp_path / "target"
    target.write_text("x\n")
    (tmp_path / "metrics.jsonl").symlink_to(target)
    with pytest.raises(RunDirError, match="symbolic link"):
        append_text(tmp_path / "metrics.jsonl", "y\n")
    assert target.read_text() == "x\n"


# ----------------------------------------------------------------------------- resume
def test_resume_refuses_a_broken_config_json(tiny_run, tmp_path, capsys):
    run = copy_run(tiny_run, tmp_path / "run")
    (run / "config.json").write_text((run / "config.json").read_text()[:-20])
    before = tree(run)
    assert run_cli("train", "--resume", run, "--total-steps", RESUME_TO, "--no-progress") == 2
    assert "config.json: cannot parse" in one_line(capsys)
    assert tree(run) == before


def test_resume_refuses_a_missing_config_json(tiny_run, tmp_path, capsys):
    run = copy_run(tiny_run, tmp_path / "run")
    (run / "config.json").unlink()
    before = tree(run)
    assert run_cli("train", "--resume", run, "--total-steps", RESUME_TO, "--no-progress") == 2
    assert "no config.json" in one_line(capsys)
    assert tree(run) == before


def test_resume_refuses_a_checkpoint_of_another_model(tiny_run, gru_run, tmp_path, capsys):
    run = copy_run(tiny_run, tmp_path / "run")
    shutil.copy(gru_run / "checkpoints" / "last.pt", run / "checkpoints" / "last.pt")
    before = tree(run)
    assert run_cli("train", "--resume", run, "--total-steps", RESUME_TO, "--no-progress") == 2
    line = one_line(capsys)
    assert "gru checkpoint" in line and "config.json" in line
    assert tree(run) == before


def test_resume_keeps_config_json_bytes_and_rewrites_only_total_steps(tiny_run, tmp_path):
    run = copy_run(tiny_run, tmp_path / "run")
    original = (run / "config.json").read_text()
    assert run_cli("train", "--resume", run, "--total-steps", RESUME_TO, "--no-progress") == 0
    changed = [(a, b) for a, b in zip(original.splitlines(), (run / "config.json").read_text().splitlines(), strict=True)
               if a != b]
    assert changed == [(f'  "total_steps": {TINY_RUN_STEPS},', f'  "total_steps": {RESUME_TO},')]
    # an interrupted run resumed without flags keeps config.json byte for byte
    run2 = copy_run(tiny_run, tmp_path / "run2")
    text = (run2 / "config.json").read_text().replace(f'"total_steps": {TINY_RUN_STEPS}', f'"total_steps": {TINY_RUN_STEPS + 60}')
    (run2 / "config.json").write_text(text)  # as a resume with a raised budget leaves it when stopped
    assert run_cli("train", "--resume", run2, "--no-progress") == 0
    assert (run2 / "config.json").read_text() == text


# ----------------------------------------------------------------------------- checkpoints
def _edit_checkpoint(path: Path, edit) -> None:
    data = torch.load(path, weights_only=True)
    edit(data)
    torch.save(data, path)


def _shrink_hidden(data):
    config = json.loads(data["config"])
    config["model"]["hidden_size"] = 12
    config["model"]["belief"]["hidden_size"] = 12
    data["config"] = json.dumps(config)


CHECKPOINTS = [  # name, edit, what eval says, what resume says
    ("weights that do not fit", _shrink_hidden, "its model does not fit the config", "differs from"),
    ("no model", lambda d: d.pop("model"), "missing model", "missing model"),
    ("no step", lambda d: d.pop("step"), "missing step", "missing step"),
    ("no config", lambda d: d.pop("config"), "missing config", "missing config"),
    ("other format", lambda d: d.update(format="dpfrl-checkpoint-v0"), "format", "format"),
    ("config not JSON", lambda d: d.update(config="{"), "config is not a JSON object", "config is not a JSON object"),
]


@pytest.mark.parametrize("edit,eval_says,resume_says", [c[1:] for c in CHECKPOINTS], ids=[c[0] for c in CHECKPOINTS])
@pytest.mark.parametrize("command", ["eval", "resume"])
def test_inconsistent_checkpoint_is_one_line_naming_the_file(tiny_run, tmp_path, capsys, command, edit, eval_says,
                                                             resume_says):
    run = copy_run(tiny_run, tmp_path / "run")
    _edit_checkpoint(run / "checkpoints" / "last.pt", edit)
    before = tree(run)
    resume = ["train", "--resume", run, "--total-steps", RESUME_TO, "--no-progress"]
    args = ["eval", run, "--episodes", 1] if command == "eval" else resume
    assert run_cli(*args) == 2
    line = one_line(capsys)
    assert (eval_says if command == "eval" else resume_says) in line and "last.pt" in line, line
    assert tree(run) == before


def test_resume_refuses_a_checkpoint_without_optimizer_state(tiny_run, tmp_path, capsys):
    run = copy_run(tiny_run, tmp_path / "run")
    _edit_checkpoint(run / "checkpoints" / "last.pt", lambda d: d.pop("optimizer"))
    before = tree(run)
    assert run_cli("train", "--resume", run, "--total-steps", RESUME_TO, "--no-progress") == 2
    line = one_line(capsys)
    assert "last.pt" in line and "optimizer" in line
    assert tree(run) == before


# ----------------------------------------------------------------------------- non-finite values: exit 4
def _check_finite_checkpoint(run: Path) -> int:
    data = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    assert all(torch.isfinite(v).all() for v in data["model"].values() if v.is_floating_point())
    return data["step"]


def test_poisoned_run_stops_with_4_and_its_kept_checkpoint_evaluates(tmp_path, capsys):
    run = tmp_path / "run"
    code = run_cli(*TRAIN, "--total-steps", 1000, *TINY, "--set", "checkpoint_interval=10", "--set", "algo.lr=3",
                   "--run-dir", run)
    assert code == 4
    line = one_line(capsys)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "non_finite" and summary["exit_code"] == 4
    step = _check_finite_checkpoint(run)
    assert summary["checkpoint_step"] == step and f"at step {step}" in line and "last.pt" in line
    capsys.readouterr()
    assert run_cli("eval", run, "--episodes", 2) == 0


@pytest.mark.parametrize("lr", ["1e6", "1e3", "10"])
def test_huge_learning_rate_stops_with_4_and_writes_no_checkpoint(tmp_path, capsys, lr):
    run = tmp_path / "run"
    assert run_cli(*TRAIN, "--total-steps", 200, *TINY, "--set", "checkpoint_interval=10", "--set", f"algo.lr={lr}",
                   "--run-dir", run) == 4
    line = one_line(capsys)
    assert "non-finite" in line and "no checkpoint was written" in line
    assert not (run / "checkpoints" / "last.pt").exists()
    assert json.loads((run / "summary.json").read_text())["checkpoint_step"] is None


def test_huge_learning_rate_on_ppo_cue_memory_says_no_checkpoint(tmp_path, capsys):
    run = tmp_path / "run"
    assert run_cli("train", "--preset", "cue-memory", "--total-steps", 256, "--set", "algo.num_envs=2",
                   "--set", "algo.num_minibatches=1", "--set", "algo.lr=1e6", "--run-dir", run, "--no-progress") == 4
    line = one_line(capsys)
    assert "no checkpoint was written" in line and "last.pt" not in line
    assert not list(run.rglob("*.tmp"))


def test_a_checkpoint_with_non_finite_parameters_is_never_written(tmp_path):
    from dpfrl.errors import NonFiniteError
    from dpfrl.training.losses import apply_gradients
    from tests.helpers import tiny_config

    trainer = Trainer(tiny_config(total_steps=40), tmp_path, progress=False)
    trainer.update(trainer.collect())
    with torch.no_grad():
        next(trainer.model.parameters()).view(-1)[0] = float("inf")
    with pytest.raises(NonFiniteError, match="parameters"):
        trainer.save()
    assert not (tmp_path / "checkpoints").exists()
    model = torch.nn.Linear(2, 1)
    opt = torch.optim.SGD(model.parameters(), lr=1e38)
    with pytest.raises(NonFiniteError, match="parameters"):  # finite loss and gradient, infinite parameters
        apply_gradients(model, opt, model(torch.tensor([[1e3, 1e3]])).sum() * 1e3, 1e9)


# ----------------------------------------------------------------------------- storage faults: exit 5
def _fail_with(code):
    def fail(*args, **kwargs):
        handle = args[1] if len(args) > 1 else None
        if hasattr(handle, "write"):
            handle.write(b"\0" * 1_000_000)  # a partial file, as a disk filling up leaves it
        raise OSError(code, os.strerror(code))
    return fail


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EACCES, errno.EROFS])
def test_checkpoint_write_failure_exits_5_and_leaves_no_tmp(tmp_path, capsys, monkeypatch, code):
    monkeypatch.setattr(torch, "save", _fail_with(code))
    run = tmp_path / "run"
    assert run_cli(*TRAIN, "--total-steps", 40, *TINY, "--run-dir", run) == 5
    line = one_line(capsys)
    assert "storage error" in line and os.strerror(code) in line
    assert not [p for p in tmp_path.rglob("*") if p.name.endswith(".tmp")]
    assert not (run / "checkpoints" / "last.pt").exists()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "storage_error" and summary["exit_code"] == 5


def test_full_disk_on_metrics_exits_5(tmp_path, capsys, monkeypatch):
    import dpfrl.training.logger as logger

    monkeypatch.setattr(logger, "append_text", _fail_with(errno.ENOSPC))
    assert run_cli(*TRAIN, "--total-steps", 40, *TINY, "--run-dir", tmp_path / "run") == 5
    assert "No space left on device" in one_line(capsys)
    assert not list(tmp_path.rglob("*.tmp"))


def test_unwritable_run_directory_exits_5(tmp_path, capsys, monkeypatch):
    """A directory that cannot be written: the first file written there fails with EACCES (patched, as root
    can write anywhere)."""
    import dpfrl.training.files as files

    real = files.tempfile.mkstemp

    def mkstemp(*args, **kwargs):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), kwargs.get("dir"))

    monkeypatch.setattr(files.tempfile, "mkstemp", mkstemp)
    before = tree(tmp_path)
    assert run_cli(*TRAIN, "--total-steps", 40, *TINY, "--run-dir", tmp_path / "run") == 5
    assert "Permission denied" in one_line(capsys)
    monkeypatch.setattr(files.tempfile, "mkstemp", real)
    assert {k: v for k, v in tree(tmp_path).items() if not k.startswith("run")} == before


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0,
                    reason="runs as root, where chmod does not stop writes (the patched EACCES test covers it)")
def test_read_only_parent_exits_5(tmp_path, capsys):
    parent = tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o500)
    try:
        assert run_cli(*TRAIN, "--total-steps", 40, *TINY, "--run-dir", parent / "run") == 5
        assert "Permission denied" in one_line(capsys)
    finally:
        parent.chmod(0o700)


# ----------------------------------------------------------------------------- interrupts: exit 3, exact resume
def _without_timing(path: Path) -> list[dict]:
    return [{k: v for k, v in json.loads(line).items() if k not in ("fps", "time")}
            for line in path.read_text().splitlines()]


def test_interrupt_exits_3_and_resume_equals_the_uninterrupted_metrics(tmp_path, monkeypatch):
    full, split = tmp_path / "full", tmp_path / "split"
    args = [*TRAIN, "--total-steps", 100, *TINY, "--set", "checkpoint_interval=1000"]
    assert run_cli(*args, "--run-dir", full) == 0
    monkeypatch.setattr(Trainer, "stop_after_updates", 3)  # 30 steps: between the log lines at 20 and 40
    assert run_cli(*args, "--run-dir", split) == 3
    summary = json.loads((split / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["exit_code"] == 3 and summary["step"] == 30
    assert [line["step"] for line in _without_timing(split / "metrics.jsonl")] == [20]
    monkeypatch.undo()
    assert run_cli("train", "--resume", split, "--no-progress") == 0
    assert _without_timing(split / "metrics.jsonl") == _without_timing(full / "metrics.jsonl")
    a = torch.load(full / "checkpoints/last.pt", weights_only=True)["model"]
    b = torch.load(split / "checkpoints/last.pt", weights_only=True)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_sweep_resumes_an_interrupted_trial(tmp_path, monkeypatch):
    from dpfrl.experiments.runspec import RunSpec, resolve_config
    from dpfrl.experiments.sweep import run_trial, trial_state

    overrides = tuple(parse_override_flags(kv for kv in TINY if kv not in ("--set", "--no-progress")).items())
    config = resolve_config(RunSpec("mountain-hike-l0", total_steps=60, overrides=overrides))
    params = {"config": config.to_dict(), "run_dir": str(tmp_path / "trial"), "preset": "mountain-hike-l0", "name": "t"}
    monkeypatch.setattr(Trainer, "stop_after_updates", 2)
    assert run_trial(params)["status"] == "interrupted"
    assert trial_state(tmp_path / "trial", config) == "resume"
    monkeypatch.undo()
    result = run_trial(params)
    assert result["action"] == "resumed" and result["status"] == "finished" and result["step"] == 60
    assert trial_state(tmp_path / "trial", config) == "finished"


# ----------------------------------------------------------------------------- a failure inside training
def test_a_failure_inside_training_is_not_reported_as_bad_input(tmp_path, monkeypatch):
    def broken(self, rollout):
        raise ValueError("some internal inconsistency")

    monkeypatch.setattr(Trainer, "update", broken)
    run = tmp_path / "run"
    with pytest.raises(RuntimeError, match="training failed at step 0"):
        run_cli(*TRAIN, "--total-steps", 40, *TINY, "--run-dir", run)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "failed" and summary["exit_code"] == 1
    monkeypatch.undo()
    assert run_cli(*TRAIN, "--total-steps", 40, *TINY, "--run-dir", run, "--overwrite") == 0  # it is a run: replaceable


# ----------------------------------------------------------------------------- one writer per run directory
def _env_with_path() -> dict[str, str]:
    root = str(Path(__file__).resolve().parents[1])
    return {**os.environ, "PYTHONPATH": os.pathsep.join([root, *filter(None, [os.environ.get("PYTHONPATH")])])}


def _wait_for(predicate, proc, seconds: float = 60.0) -> None:
    deadline = time.monotonic() + seconds
    while not predicate():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def test_two_writers_race_the_second_is_refused_and_a_dead_holders_lock_is_taken(tmp_path, capsys):
    """A real `dpfrl train` writes the run; a resume, an --overwrite and a demo --overwrite of the same
    directory in another process are refused naming its PID, and once it is SIGKILLed the run resumes."""
    run = tmp_path / "run"
    writer = subprocess.Popen(
        [str(a) for a in (sys.executable, "-m", "dpfrl.experiments.cli", *TRAIN, "--total-steps", 10_000_000, *TINY,
                          "--set", "torch_threads=1", "--run-dir", run)],
        env=_env_with_path(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        _wait_for(lambda: (run / "checkpoints" / "last.pt").exists(), writer)
        for args in (["train", "--resume", run, "--total-steps", 20_000_000, "--no-progress"],
                     [*TRAIN, "--total-steps", 40, *TINY, "--run-dir", run, "--overwrite"],
                     ["demo", "--run-dir", run, "--overwrite", "--total-steps", 8000]):
            assert run_cli(*args) == 2
            line = one_line(capsys)
            assert f"in use by process {writer.pid}" in line, line
        assert run.is_dir() and (run / "config.json").exists()  # --overwrite deleted nothing
    finally:
        writer.kill()
        writer.wait()
    capsys.readouterr()
    lines = (run / "metrics.jsonl").read_text().splitlines()
    steps = [json.loads(line)["step"] for line in lines if line.endswith("}")]
    assert steps == sorted(set(steps))  # one writer: in order, no line twice
    data = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    target = data["step"] + 40
    assert run_cli("train", "--resume", run, "--total-steps", target, "--no-progress") == 0  # the lock was taken over
    assert json.loads((run / "summary.json").read_text())["step"] == target


def test_a_lock_held_in_this_process_is_refused_and_released(tmp_path):
    from dpfrl.errors import RunDirError
    from dpfrl.training.files import RunLock

    with RunLock(tmp_path) as lock:
        with pytest.raises(RunDirError, match=f"in use by process {os.getpid()}"):
            RunLock(tmp_path)
        assert lock.held
    assert not lock.held
    RunLock(tmp_path).release()
    assert list(tmp_path.iterdir()) == []  # no lock file is written



# ----------------------------------------------------------------------------- resume checks what it continues
def _drop_partial_tail(path: Path) -> None:
    with open(path, "r+b") as handle:  # truncate -s -10
        handle.truncate(path.stat().st_size - 10)


METRICS_DAMAGE = [  # name, damage, what the refusal says
    ("partial last line", _drop_partial_tail, f"line {TINY_RUN_STEPS // 20} is incomplete"),
    ("first line removed", lambda p: p.write_text("".join(p.read_text().splitlines(keepends=True)[1:])), "lines missing"),
    ("line repeated", lambda p: p.write_text(p.read_text().splitlines(keepends=True)[0] * 2), "does not follow"),
    ("emptied", lambda p: p.write_text(""), "holds 0 lines"),
    ("deleted", lambda p: p.unlink(), "missing"),
    ("not JSON", lambda p: p.write_text("{oops\n" + p.read_text().splitlines(keepends=True)[1]), "not a metrics line"),
]


@pytest.mark.parametrize("damage,says", [c[1:] for c in METRICS_DAMAGE], ids=[c[0] for c in METRICS_DAMAGE])
def test_damaged_metrics_refuse_resume_and_repair_metrics_cuts_them_back(tiny_run, tmp_path, capsys, damage, says):
    run = copy_run(tiny_run, tmp_path / "run")
    metrics = run / "metrics.jsonl"
    damage(metrics)
    before = tree(run)
    assert run_cli("train", "--resume", run, "--total-steps", RESUME_TO, "--no-progress") == 2
    line = one_line(capsys)
    assert says in line and "metrics.jsonl" in line and f"--resume {run} --repair-metrics" in line, line
    assert tree(run) == before  # nothing written
    damaged = metrics.read_text() if metrics.exists() else None
    assert run_cli("train", "--resume", run, "--total-steps", RESUME_TO, "--no-progress", "--repair-metrics") == 0
    capsys.readouterr()
    if damaged is not None:
        assert (run / "metrics.jsonl.bak").read_text() == damaged  # the damaged file is kept
    steps = [json.loads(line)["step"] for line in metrics.read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == RESUME_TO


def test_repair_metrics_without_resume_is_refused(workspace, capsys):
    before = tree(workspace)
    assert run_cli(*TRAIN, "--repair-metrics", "--run-dir", "run", "--no-progress") == 2
    assert "--resume" in one_line(capsys)
    assert tree(workspace) == before


def _nan_first_weight(data):
    name = next(k for k, v in data["model"].items() if v.is_floating_point())
    data["model"][name].view(-1)[0] = float("nan")


def _inf_optimizer_state(data):
    entry = next(iter(data["optimizer"]["state"].values()))
    next(v for v in entry.values() if v.is_floating_point() and v.numel() > 1).view(-1)[0] = float("inf")


RESUME_STATE = [  # name, edit, what the refusal says
    ("NaN weight", _nan_first_weight, "model parameter"),
    ("inf optimiser state", _inf_optimizer_state, "optimiser state"),
    ("garbage env_state", lambda d: d.update(env_state={"garbage": 1}), "env_state"),
    ("env_state of another size", lambda d: d["env_state"]["_length"].update(__array__=torch.zeros(7, dtype=torch.int64)),
     "env_state._length"),
]


@pytest.mark.parametrize("edit,says", [c[1:] for c in RESUME_STATE], ids=[c[0] for c in RESUME_STATE])
def test_a_checkpoint_is_validated_whole_before_resuming(tiny_run, tmp_path, capsys, edit, says):
    run = copy_run(tiny_run, tmp_path / "run")
    _edit_checkpoint(run / "checkpoints" / "last.pt", edit)
    before = tree(run)
    assert run_cli("train", "--resume", run, "--total-steps", RESUME_TO, "--no-progress") == 2
    line = one_line(capsys)
    assert says in line and "last.pt" in line and "finite parameters" not in line, line
    assert tree(run) == before


def test_resume_removes_the_temporary_files_of_killed_writes(tiny_run, tmp_path):
    run = copy_run(tiny_run, tmp_path / "run")
    stale = [run / "checkpoints" / ".last.pt.k1ll3d.tmp", run / ".summary.json.x7.tmp"]
    for path in stale:
        path.write_bytes(b"\0" * 1000)
    assert run_cli("train", "--resume", run, "--total-steps", RESUME_TO, "--no-progress") == 0
    assert not any(path.exists() for path in stale)
    assert not list(run.rglob("*.tmp"))


# ----------------------------------------------------------------------------- interrupts: exit 3 at every phase
def _interrupt(*args, **kwargs):
    raise KeyboardInterrupt  # what Ctrl-C raises outside the training loop


def test_interrupt_before_the_first_metrics_line_leaves_a_drawable_run(tmp_path, monkeypatch, capsys):
    run = tmp_path / "run"
    monkeypatch.setattr(Trainer, "stop_after_updates", 1)  # step 10, before the line at step 20
    assert run_cli(*TRAIN, "--total-steps", 40, *TINY, "--run-dir", run) == 3
    assert json.loads((run / "summary.json").read_text())["status"] == "interrupted"
    assert (run / "metrics.jsonl").read_text() == "" and (run / "learning_curve.png").exists()
    monkeypatch.undo()
    capsys.readouterr()
    assert run_cli("report", run, "--out", tmp_path / "report") == 2  # nothing to report yet, and it says so
    assert "no metrics lines yet" in capsys.readouterr().err
    assert run_cli("train", "--resume", run, "--no-progress") == 0


def test_interrupt_in_the_first_seconds_exits_3_without_a_traceback(workspace, monkeypatch, capsys):
    monkeypatch.setattr(Trainer, "__init__", _interrupt)
    before = tree(workspace)
    assert run_cli(*TRAIN, "--total-steps", 40, *TINY, "--run-dir", "run") == 3
    assert "dpfrl train: interrupted" in one_line(capsys)
    assert tree(workspace) == before


def test_interrupt_during_eval_exits_3_without_a_traceback(tiny_run, tmp_path, monkeypatch, capsys):
    import dpfrl.training.evaluation as evaluation

    monkeypatch.setattr(evaluation, "evaluate", _interrupt)
    assert run_cli("eval", tiny_run, "--episodes", 2, "--json", tmp_path / "eval.json") == 3
    assert "dpfrl eval: interrupted; nothing was written" in one_line(capsys)
    assert not (tmp_path / "eval.json").exists()


def test_interrupt_in_the_final_evaluation_is_recorded_and_resume_evaluates(tmp_path, monkeypatch, capsys):
    import dpfrl.training.evaluation as evaluation

    run = tmp_path / "run"
    monkeypatch.setattr(evaluation, "evaluate", _interrupt)
    assert run_cli(*TRAIN, "--total-steps", 40, *TINY, "--set", "eval_episodes=2", "--run-dir", run) == 3
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["exit_code"] == 3 and summary["step"] == 40
    assert summary["interrupted_in"] == "final_evaluation" and "eval" not in summary
    assert "interrupted in the final evaluation" in capsys.readouterr().out
    monkeypatch.undo()
    assert run_cli("train", "--resume", run, "--no-progress") == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["eval"]["episodes"] == 2


def test_interrupted_sweep_coordinator_exits_3(tmp_path, monkeypatch, capsys):
    import dpfrl.experiments.sweep.executors as executors

    monkeypatch.setattr(executors, "run_trial", _interrupt)
    assert run_cli("sweep", "--preset", "mountain-hike-l0", "--total-steps", 40, "--out", tmp_path / "out",
                   "--local-sequential") == 3
    assert "dpfrl sweep: interrupted; run the same command again to resume" in one_line(capsys)


def test_a_ray_trial_that_reported_nothing_is_interrupted_not_finished():
    from types import SimpleNamespace

    from dpfrl.experiments.sweep import ray_trial_result

    config = {"trial": {"name": "mountain-hike-l0/dpfrl/s0"}}
    stopped = ray_trial_result(SimpleNamespace(config=config, error=None, metrics={}), 0)
    assert stopped == {"trial": "mountain-hike-l0/dpfrl/s0", "status": "interrupted", "step": None}
    done = ray_trial_result(SimpleNamespace(config=config, error=None, metrics={"status": "finished", "step": 40}), 0)
    assert done["status"] == "finished" and done["step"] == 40
    failed = ray_trial_result(SimpleNamespace(config=config, error=RuntimeError("a\nb: c"), metrics=None), 0)
    assert failed == {"trial": "mountain-hike-l0/dpfrl/s0", "status": "failed", "error": "b: c"}


@pytest.mark.parametrize("local", [True, False], ids=["local-sequential", "ray"])
def test_sweep_into_a_trial_directory_holding_a_users_file_is_one_line(tmp_path, monkeypatch, capsys, local):
    import dpfrl.experiments.sweep.command as command

    monkeypatch.setattr(command, "import_ray", lambda: None)  # the refusal comes before Ray starts
    trial = tmp_path / "out" / "mountain-hike-l0" / "dpfrl" / "s0"
    trial.mkdir(parents=True)
    (trial / "thesis.tex").write_text("years of work\n")
    before = tree(tmp_path)
    args = ["sweep", "--preset", "mountain-hike-l0", "--total-steps", 40, "--out", tmp_path / "out"]
    assert run_cli(*args, *(["--local-sequential"] if local else [])) == 2
    assert "no dpfrl run" in one_line(capsys)
    assert tree(tmp_path) == before


# ----------------------------------------------------------------------------- storage errors: exit 5 everywhere
def test_a_full_disk_inside_torchs_checkpoint_writer_exits_5(tmp_path, capsys, monkeypatch):
    """The checkpoint's temporary file is /dev/full (every write: ENOSPC), which torch's zip writer reports as
    a RuntimeError; it is reported as the storage error it is."""
    import dpfrl.training.files as files

    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    real = files.tempfile.mkstemp

    def mkstemp(*args, **kwargs):
        fd, path = real(*args, **kwargs)
        if kwargs.get("prefix", "").startswith(".last.pt."):
            os.close(fd)
            fd = os.open("/dev/full", os.O_WRONLY)
        return fd, path

    full = open("/dev/full", "wb")
    with pytest.raises(RuntimeError, match="unexpected pos"):
        torch.save({"x": torch.zeros(100_000)}, full)  # what torch itself raises
    with pytest.raises(OSError):
        full.close()
    monkeypatch.setattr(files.tempfile, "mkstemp", mkstemp)
    run = tmp_path / "run"
    assert run_cli(*TRAIN, "--total-steps", 40, *TINY, "--run-dir", run) == 5
    line = one_line(capsys)
    assert "storage error" in line and "No space left on device" in line
    assert not list(tmp_path.rglob("*.tmp")) and not (run / "checkpoints" / "last.pt").exists()
    assert json.loads((run / "summary.json").read_text())["status"] == "storage_error"


def test_a_full_disk_under_tensorboard_exits_5_and_its_thread_stays_quiet(tmp_path, capsys, monkeypatch):
    from tensorboard.summary.writer import record_writer

    def full(self, data):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(record_writer.RecordWriter, "write", full)
    assert run_cli(*TRAIN, "--total-steps", 40, *TINY, "--run-dir", tmp_path / "run") == 5
    assert "No space left on device" in one_line(capsys)  # one line: no thread traceback beside it


# ----------------------------------------------------------------------------- demo --total-steps
def test_demo_honours_total_steps(workspace, monkeypatch):
    import dpfrl.experiments.cli as cli

    seen = {}

    def record(config, run_dir, *args, **kwargs):
        seen["total_steps"] = config.total_steps
        return 2

    monkeypatch.setattr(cli, "run_training", record)
    assert run_cli("demo", "--run-dir", "d", "--total-steps", 8000) == 2
    assert seen == {"total_steps": 8000}


def test_eval_seed_out_of_range_is_one_line(tiny_run, capsys):
    assert run_cli("eval", tiny_run, "--episodes", 1, "--seed", 2**40) == 2
    assert "--seed: expected an integer in [0, 4294967295]" in one_line(capsys)


# ----------------------------------------------------------------------------- a strict Python API
@pytest.fixture(scope="module")
def policies(tiny_run, gru_run):
    import dpfrl

    return dpfrl.load(tiny_run).policy, dpfrl.load(gru_run).policy


BAD_OBSERVATIONS = [
    ("wrong shape", lambda: np.zeros(5, np.float32), "shape"),
    ("wrong batch shape", lambda: np.zeros((3, 5), np.float32), "shape"),
    ("scalar", lambda: np.float32(1.0), "shape"),
    ("string", lambda: "left", "numbers"),
    ("object", lambda: object(), "numbers"),
    ("ragged", lambda: [[0.0, 1.0], [0.0]], "obs"),
    ("empty batch", lambda: np.zeros((0, 2), np.float32), "shape"),
]


@pytest.mark.parametrize("make,says", [c[1:] for c in BAD_OBSERVATIONS], ids=[c[0] for c in BAD_OBSERVATIONS])
def test_predict_refuses_an_observation_that_does_not_fit_the_space(policies, make, says):
    with pytest.raises(ValueError, match=says) as info:
        policies[0].predict(make())
    assert "\n" not in str(info.value) and "obs" in str(info.value)


def test_predict_refuses_a_state_of_another_model_batch_or_form(policies):
    dpfrl_policy, gru_policy = policies
    obs = np.zeros((3, 2), np.float32)
    _, gru_state = gru_policy.predict(obs[:1])
    cases = [(gru_policy, gru_state, "shape"),  # a GRU state for 1 env with a batch of 3
             (dpfrl_policy, gru_state, "state"),  # a state from another model
             (dpfrl_policy, {"garbage": 1}, "state"),
             (dpfrl_policy, "state", "state")]
    for policy, state, says in cases:
        with pytest.raises(ValueError, match=says) as info:
            policy.predict(obs, state=state)
        assert "\n" not in str(info.value) and "state=None" in str(info.value)
    _, state = gru_policy.predict(obs)
    gru_policy.predict(obs, state=state)  # its own state for the same batch is accepted


def test_load_refuses_an_unknown_device_in_one_line(tiny_run):
    import dpfrl
    from dpfrl.errors import ConfigError

    for device in ("tpu", "cuda:x", 3):
        with pytest.raises(ConfigError, match="device") as info:
            dpfrl.load(tiny_run, device=device)
        assert "\n" not in str(info.value)
