"""Flickering / Natural Flickering Atari presets, JSON-able env options, training smoke runs and eval video."""

import dataclasses
import json

import imageio.v3 as iio
import numpy as np
import pytest

pytest.importorskip("ale_py")

from dpfrl.envs.atari import FlickeringAtariVecEnv
from dpfrl.envs.backgrounds import VALIDATION_FRACTION, VideoSourceError
from dpfrl.errors import ConfigError
from dpfrl.experiments.cli import main
from dpfrl.experiments.presets import ATARI_GAMES, get_preset, preset_names, resolve
from dpfrl.training.config import apply_overrides
from dpfrl.training.evaluation import evaluate
from dpfrl.training.trainer import Trainer

TINY = {"model.hidden_size": 16, "model.action_encoding": 8, "model.belief.num_particles": 4,
        "model.belief.num_mgf_features": 8, "algo.num_envs": 4, "total_steps": 160, "log_interval": 80,
        "checkpoint_interval": 160, "torch_threads": 1, "env.options.num_threads": 1}


def _one_line(err, *parts):
    message = str(err.value)
    assert "\n" not in message, message
    for part in parts:
        assert part in message, (part, message)


def test_paper_presets_resolve_with_paper_settings():
    names = set(preset_names())
    for game in ATARI_GAMES:
        for prefix in ("flickering-atari-", "natural-flickering-atari-"):
            assert prefix + game in names
            config = get_preset(prefix + game)
            json.dumps(config.to_dict())  # JSON-serialisable
            a, m = config.algo, config.model
            assert (a.name, a.num_envs, a.num_steps, a.lr, a.optimizer, a.gamma) == ("a2c", 16, 5, 1e-4, "rmsprop", 0.99)
            assert (m.hidden_size, m.belief.num_particles, m.action_encoding, m.belief.alpha) == (256, 15, 128, 0.5)
            assert config.total_steps == 25_000_000 and config.env.options["flicker_prob"] == 0.5
            assert config.env.name == "flickering-atari" and config.env.options["game"] == game
            natural = prefix.startswith("natural")
            assert config.env.options.get("natural", False) == natural
            assert config.env.validation_envs == (16 if natural else 0)
            assert config.env.validation_options == ({"video_split": "validation"} if natural else {})
    assert resolve("flickering-atari-Pong", "gru").model.kind == "gru"


def test_any_ale_game_by_name_and_unknown_game_errors():
    assert get_preset("flickering-atari-Breakout").env.options["game"] == "Breakout"
    assert get_preset("natural-flickering-atari-space_invaders").env.options["natural"] is True
    assert "flickering-atari-Breakout" not in preset_names()
    for bad in ("flickering-atari-NotAGame", "natural-flickering-atari-NotAGame", "flickering-atari-"):
        with pytest.raises(ConfigError) as err:
            get_preset(bad)
        _one_line(err, repr(bad), "unknown Atari game")
    with pytest.raises(ConfigError) as err:
        get_preset("atari-pong")
    _one_line(err, "unknown preset", "flickering-atari-<Game>")


def test_natural_options_select_disjoint_splits(tmp_path):
    videos = np.stack([np.full((20, 1, 84, 84), 10 * i + 1, np.uint8) for i in range(10)])
    np.save(tmp_path / "bg.npy", videos)
    seen = {}
    for split in ("train", "validation"):
        env = FlickeringAtariVecEnv("Pong", num_envs=1, num_threads=1, natural=True, videos=str(tmp_path / "bg.npy"),
                                    video_split=split)
        seen[split] = {int(env.background.video(i)[0, 0, 0]) for i in range(len(env.background))}
    assert len(seen["validation"]) == round(VALIDATION_FRACTION * 10) and not seen["train"] & seen["validation"]
    assert seen["train"] | seen["validation"] == {10 * i + 1 for i in range(10)}
    default = {s: FlickeringAtariVecEnv("Pong", num_envs=1, num_threads=1, natural=True, video_split=s).background
               for s in ("train", "validation")}
    assert "train" in default["train"].source and "validation" in default["validation"].source
    assert FlickeringAtariVecEnv("Pong", num_envs=1, num_threads=1).background is None


def test_bad_natural_options_raise_one_line(tmp_path):
    np.save(tmp_path / "short.npy", np.zeros((3, 8, 1, 84, 84), np.uint8))
    np.save(tmp_path / "shape.npy", np.zeros((3, 20, 1, 64, 64), np.uint8))
    np.save(tmp_path / "one.npy", np.zeros((1, 20, 1, 84, 84), np.uint8))
    (tmp_path / "empty").mkdir()
    (tmp_path / "junk.mp4").write_bytes(b"not a video" * 40)
    cases = [
        ({"videos": str(tmp_path / "missing")}, VideoSourceError, ["missing", "does not exist"]),
        ({"videos": str(tmp_path / "empty")}, VideoSourceError, ["empty", "no video files"]),
        ({"videos": str(tmp_path / "junk.mp4")}, VideoSourceError, ["junk.mp4", "cannot read video"]),
        ({"videos": str(tmp_path / "shape.npy")}, VideoSourceError, ["shape.npy", "expected uint8"]),
        ({"videos": str(tmp_path / "short.npy")}, VideoSourceError, ["short.npy", "8 frames", "min_frames=16"]),
        ({"videos": str(tmp_path / "one.npy")}, VideoSourceError, ["one.npy", "at least 2 videos"]),
        ({"video_split": "test"}, ValueError, ["'test'"]),
        ({"natural": "yes"}, ValueError, ["natural"]),
    ]
    for options, kind, parts in cases:
        with pytest.raises(kind) as err:
            FlickeringAtariVecEnv("Pong", num_envs=1, num_threads=1, **{"natural": True, **options})
        _one_line(err, *parts)
    with pytest.raises(ValueError) as err:
        FlickeringAtariVecEnv("Pong", num_envs=1, videos=str(tmp_path / "one.npy"))
    _one_line(err, "needs natural=true")


def test_cli_bad_video_path_and_unknown_game_exit_2(tmp_path, capsys):
    for args in (["--preset", "natural-flickering-atari-Pong", "--set", 'env.options.videos="/nope"'],
                 ["--preset", "flickering-atari-NotAGame"],
                 ["--preset", "flickering-atari-Pong", "--set", 'env.options.game="NotAGame"']):
        assert main(["train", *args, "--total-steps", "100", "--run-dir", str(tmp_path / "run")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and ("/nope" in err or "'NotAGame'" in err), err
        assert not (tmp_path / "run").exists()


@pytest.fixture(scope="module")
def pong_run(tmp_path_factory):
    config = apply_overrides(get_preset("flickering-atari-Pong"), TINY)
    path = tmp_path_factory.mktemp("pong") / "run"
    trainer = Trainer(config, path, progress=False)
    summary = trainer.train()
    return trainer, config, summary


def test_flickering_pong_training_smoke(pong_run):
    trainer, _, summary = pong_run
    assert summary["status"] == "finished" and summary["step"] == 160
    assert type(trainer.model.obs_encoder).__name__ == "AtariEncoder"  # the conv stack reads the frames
    assert (trainer.run_dir / "checkpoints" / "last.pt").exists()


def test_natural_flickering_pong_training_smoke_with_validation_envs(tmp_path):
    config = apply_overrides(get_preset("natural-flickering-atari-Pong"), {**TINY, "env.validation_envs": 2})
    trainer = Trainer(config, tmp_path / "run", progress=False)
    assert "validation" in trainer.validation.env.background.source
    assert "train" in trainer.env.background.source
    summary = trainer.train()
    assert summary["status"] == "finished" and summary["step"] == 160
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines() if x.strip()]
    assert any("validation_return" in line for line in lines)


def test_eval_video_shows_clean_frame_beside_policy_view(pong_run, tmp_path):
    trainer, config, _ = pong_run
    options = {**config.env.options, "max_episode_steps": 30}
    config = dataclasses.replace(config, env=dataclasses.replace(config.env, options=options))
    assert "return_clean_frame" not in config.env.options
    result = evaluate(trainer.model, config, episodes=1, num_envs=1, video_path=tmp_path / "pong.gif")
    assert result["episodes"] == 1
    frames = iio.imread(tmp_path / "pong.gif", index=None)[..., :3].astype(np.int64)
    assert frames.shape[1:] == (252, 504, 3)  # two 84x84 panels upscaled 3x
    assert 15 <= len(frames) <= 31  # reset + 30 steps; the GIF writer merges identical consecutive frames
    left, right = frames[:, :, :252], frames[:, :, 252:]
    diff = np.abs(left - right).mean(axis=(1, 2, 3))
    blanked = right.max(axis=(1, 2, 3)) < 8  # the flickered policy view is all black
    assert blanked.any() and (~blanked).any()
    assert np.all(left.mean(axis=(1, 2, 3))[blanked] > 20)  # the clean frame still shows the game
    assert np.all(diff[~blanked] < 3)  # unblanked: the policy sees the clean frame
