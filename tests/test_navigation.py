"""Visual navigation: planner, layouts, the MiniWorld envs, the image+goal encoder, training, eval, baselines."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import dpfrl.envs.navigation  # noqa: F401  (selects headless EGL rendering before miniworld loads pyglet)

pytest.importorskip("miniworld")

from dpfrl.envs.navigation import (
    FORWARD_STEP,
    SUCCESS_DISTANCE,
    TURN_ANGLE,
    Layout,
    LayoutConfig,
    NavigationEnv,
    NavigationOptions,
    NavigationVecEnv,
    check_seed_ranges,
    generate_layout,
    observation_space,
)
from dpfrl.envs.navigation.baselines import main as baselines_main
from dpfrl.envs.navigation.baselines import run_baselines
from dpfrl.envs.navigation.layout import Door, Room
from dpfrl.envs.navigation.planner import FreeSpace, Planner, spl
from dpfrl.envs.navigation.scene import NAV_PARAMS
from dpfrl.envs.spaces import observation_shape
from dpfrl.experiments.cli import main as cli_main
from dpfrl.networks.decoders import GaussianDecoder
from dpfrl.networks.encoders import ImageGoalEncoder, make_obs_encoder

STOP, FORWARD, LEFT, RIGHT = range(4)
SMALL = {"grid": [2, 2], "max_steps": 60}
TINY = ["--set", "model.hidden_size=8", "--set", "model.belief.num_particles=2", "--set", "model.belief.num_mgf_features=4",
        "--set", "model.action_encoding=4", "--set", "algo.num_envs=2", "--set", "env.validation_envs=1",
        "--set", "torch_threads=1", "--set", "env.options.grid=[2,2]", "--set", "env.options.max_steps=30",
        "--set", "log_interval=60", "--set", "checkpoint_interval=120", "--no-progress"]
torch.set_num_threads(1)


def _one_line(message: str, *parts: str) -> None:
    assert "\n" not in message.strip(), message
    for part in parts:
        assert part in message, (part, message)


# ----------------------------------------------------------------------------- planner (no rendering)
def test_geodesic_hand_computed_corridors():
    # L-shaped corridor: around the inner corner (4, 1)
    goal = Planner(FreeSpace([(0, 5, 0, 1), (4, 5, 0, 5)])).to_goal((4.5, 4.5))
    assert goal.distance((0.5, 0.5)) == pytest.approx(2 * math.hypot(3.5, 0.5), abs=1e-9)
    np.testing.assert_allclose(goal.path((0.5, 0.5)), [[0.5, 0.5], [4, 1], [4.5, 4.5]], atol=1e-9)
    assert goal.distance((4.5, 2.0)) == pytest.approx(2.5)  # in sight: straight line
    assert goal.distance((10, 10)) == math.inf  # outside the free space
    # U-shaped corridor: two corners
    u = Planner(FreeSpace([(0, 1, 0, 5), (0, 5, 4, 5), (4, 5, 0, 5)])).to_goal((4.5, 0.5))
    assert u.distance((0.5, 0.5)) == pytest.approx(2 * math.hypot(0.5, 3.5) + 3.0, abs=1e-9)
    assert len(u.path((0.5, 0.5))) == 4
    # disconnected: unreachable
    apart = Planner(FreeSpace([(0, 1, 0, 1), (2, 3, 0, 1)])).to_goal((2.5, 0.5))
    assert apart.distance((0.5, 0.5)) == math.inf and len(apart.path((0.5, 0.5))) == 0


def test_geodesic_through_an_inflated_doorway():
    """Two rooms [0,4]x[0,4] and [5,9]x[0,4], a 1 m door at z in [1.5, 2.5], agent radius 0.2: the path bends at
    the passage's corners (3.8, 2.3) and (5.2, 2.3)."""
    config = LayoutConfig(grid=(1, 2), cell_size=5.0, room_size=(4.0, 4.0), door_width=1.0, agent_radius=0.2)
    rooms = (Room(0, 4, 0, 4, "concrete", "wood", "white"), Room(5, 9, 0, 4, "concrete", "wood", "white"))
    layout = Layout(0, config, rooms, (Door(0, 1, "x", 1.5, 2.5),))
    goal = Planner(layout.free_space).to_goal((8.0, 3.5))
    assert goal.distance((1.0, 3.5)) == pytest.approx(2 * math.hypot(2.8, 1.2) + 1.4, abs=1e-9)
    free = layout.free_space
    assert free.contains([3.9, 2.0]) and not free.contains([3.9, 1.6]) and not free.contains([0.1, 2.0])


def test_spl_against_hand_computed_cases():
    assert spl(1, 5.0, 5.0) == 1.0 and spl(1, 5.0, 10.0) == 0.5 and spl(0, 5.0, 5.0) == 0.0
    assert spl(1, 5.0, 4.0) == 1.0  # a path shorter than the shortest one is capped at 1
    np.testing.assert_allclose(spl([1, 1, 0], [2.0, 3.0, 3.0], [4.0, 3.0, 1.0]), [0.5, 1.0, 0.0])


# ----------------------------------------------------------------------------- layouts and options
def test_layouts_deterministic_connected_and_varied():
    a, b = generate_layout(7), generate_layout(7)
    assert a == b and generate_layout(8) != a
    assert len(a.doors) >= len(a.rooms) - 1
    planner = Planner(a.free_space)
    centre = lambda r: ((r.x0 + r.x1) / 2, (r.z0 + r.z1) / 2)  # noqa: E731
    to_first = planner.to_goal(centre(a.rooms[0]))
    assert all(math.isfinite(to_first.distance(centre(r))) for r in a.rooms)  # every room reachable
    textures = {(r.wall_tex, r.floor_tex) for s in range(5) for r in generate_layout(s).rooms}
    assert len(textures) > 10


def test_training_and_validation_layouts_disjoint_and_overlap_rejected():
    assert check_seed_ranges((0, 10_000), (1_000_000, 1_001_000)) == ((0, 10_000), (1_000_000, 1_001_000))
    assert check_seed_ranges((0, 100), (100, 200))  # half-open ranges that touch do not overlap
    for train, val in (((0, 100), (50, 200)), ((10, 20), (0, 11)), ((0, 100), (0, 100))):
        with pytest.raises(ValueError) as err:
            NavigationOptions(train_layouts=train, validation_layouts=val)
        _one_line(str(err.value), "overlap")
    env = NavigationVecEnv(num_envs=2, seed=3, split="validation", train_layouts=[0, 50],
                           validation_layouts=[500, 520], episodes_per_layout=1, **SMALL)
    try:
        seeds = set()
        for _ in range(3):
            env.reset(seed=len(seeds))
            seeds |= {sim.layout.seed for sim in env.sims}
        assert seeds and all(500 <= s < 520 for s in seeds)
    finally:
        env.close()


@pytest.mark.parametrize("options,needle", [
    ({"grid": [1, 1]}, "grid"), ({"grid": [0, 3]}, "grid"), ({"room_size": [3.0, 6.0]}, "room_size"),
    ({"door_width": 0.3}, "door_width"), ({"goal_distance": [0.1, 1.0]}, "goal_distance"),
    ({"obs_size": 8}, "obs_size"), ({"split": "test"}, "split"), ({"train_layouts": [5, 5]}, "train_layouts"),
])
def test_bad_options_one_line_errors(options, needle):
    with pytest.raises(ValueError) as err:
        NavigationOptions(**options)
    _one_line(str(err.value), needle)


# ----------------------------------------------------------------------------- the envs
@pytest.fixture(scope="module")
def vec_env():
    env = NavigationVecEnv(num_envs=2, seed=0, **SMALL)
    yield env
    env.close()


def _place(sim, pos, heading=0.0):
    sim.pos, sim.heading = np.asarray(pos, np.float64), float(heading)
    sim.geodesic = sim.paths.distance(sim.pos)


def _room_centre(sim):
    x0, x1, z0, z1 = sim.layout.free_space.rects[0]
    return np.array([(x0 + x1) / 2, (z0 + z1) / 2])


def test_actions_are_exact(vec_env):
    for name in ("forward_step", "forward_drift", "turn_step", "cam_height", "cam_fov_y", "cam_pitch"):
        p = NAV_PARAMS.params[name]
        assert np.all(p.min == p.default) and np.all(p.max == p.default), name  # no randomisation
    vec_env.reset(seed=1)
    sim = vec_env.sims[0]
    for heading in (0.0, 1.0, -2.5):
        _place(sim, _room_centre(sim), heading)
        start = sim.pos.copy()
        sim.act(FORWARD)
        np.testing.assert_allclose(sim.pos - start, FORWARD_STEP * np.array([math.cos(heading), -math.sin(heading)]),
                                   atol=1e-12)
        assert np.linalg.norm(sim.pos - start) == pytest.approx(0.25, abs=1e-12)
        np.testing.assert_allclose(sim.scene.agent.pos[[0, 2]], sim.pos)  # the rendered pose is the state
        sim.act(LEFT)
        assert math.remainder(sim.heading - heading - math.radians(10), 2 * math.pi) == pytest.approx(0, abs=1e-12)
        sim.act(RIGHT)
        sim.act(RIGHT)
        assert math.remainder(sim.heading - heading + math.radians(10), 2 * math.pi) == pytest.approx(0, abs=1e-12)
    assert TURN_ANGLE == math.radians(10.0)
    # a move into a wall leaves the agent where it is (and costs the step)
    _, x1, z0, z1 = sim.layout.free_space.rects[0]
    _place(sim, (x1 - 0.1, (z0 + z1) / 2), 0.0)
    before, length = sim.pos.copy(), sim.path_length
    _, reward, *_ = sim.act(FORWARD)
    np.testing.assert_array_equal(sim.pos, before)
    assert sim.path_length == length and reward == pytest.approx(-0.01)


def _near_goal(sim, offset):
    for d in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        p = sim.goal + offset * np.array(d)
        if sim.layout.free_space.visible(sim.goal[None], p[None])[0]:
            return p
    pytest.skip("goal too close to walls for this offset")


def test_success_rule_and_reward(vec_env):
    vec_env.reset(seed=2)
    sim = vec_env.sims[0]
    _place(sim, _near_goal(sim, 0.15))
    _, reward, terminated, truncated, metrics = sim.act(STOP)
    assert terminated and not truncated and metrics["success"] == 1.0
    assert reward == pytest.approx(-0.01 + 10.0)
    sim.begin(np.random.default_rng(0))
    _place(sim, _near_goal(sim, 0.3))
    _, reward, terminated, _, metrics = sim.act(STOP)
    assert terminated and metrics["success"] == 0.0 and metrics["spl"] == 0.0 and reward == pytest.approx(-0.01)
    assert SUCCESS_DISTANCE == 0.2
    # moving straight at a goal in sight: reward = slack + 0.25 of geodesic progress
    sim.begin(np.random.default_rng(1))
    _place(sim, _near_goal(sim, 1.0))
    dx, dz = sim.goal - sim.pos
    sim.heading = math.atan2(-dz, dx)
    _, reward, terminated, *_ = sim.act(FORWARD)
    assert not terminated and reward == pytest.approx(-0.01 + 0.25, abs=1e-9)


def test_observation_layout_and_goal_sensor(vec_env):
    obs, _ = vec_env.reset(seed=4)
    space = vec_env.single_observation_space
    assert obs.shape == (2, 4 * 84 * 84 + 2) and obs.dtype == np.float32 and space.contains(obs[0])
    assert space.image_shape == (4, 84, 84) and space.goal_size == 2
    sim = vec_env.sims[0]
    image = obs[0, :-2].reshape(4, 84, 84)
    np.testing.assert_array_equal(image[:3], sim.rgb.transpose(2, 0, 1))
    assert 0 <= image.min() and image.max() <= 255 and image[3].std() > 0  # depth varies over the view
    dist, angle = obs[0, -2:]
    assert dist == pytest.approx(np.linalg.norm(sim.goal - sim.pos), rel=1e-6)
    obs2, *_ = vec_env.step([LEFT, LEFT])
    assert math.remainder(obs2[0, -1] - angle + math.radians(10), 2 * math.pi) == pytest.approx(0, abs=1e-5)
    assert not np.array_equal(obs2[0, :-2], obs[0, :-2])  # the view turned


def test_vector_env_info_convention_and_autoreset(vec_env):
    from gymnasium.vector import AutoresetMode

    assert vec_env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    obs, _ = vec_env.reset(seed=5)
    goal0 = vec_env.sims[0].goal.copy()
    rewards = np.zeros(2)
    for _ in range(3):
        _, reward, *_ = vec_env.step([LEFT, FORWARD])
        rewards += reward
    obs, reward, term, trunc, info = vec_env.step([STOP, LEFT])
    rewards += reward
    assert term.tolist() == [True, False] and not trunc.any()
    assert info["episode_done"].tolist() == [True, False] and info["episode_length"].tolist() == [4, 0]
    assert info["episode_return"][0] == pytest.approx(rewards[0]) and info["episode_return"][1] == 0
    for key in ("episode_success", "episode_spl", "episode_distance_to_goal"):
        assert key in info and info[key][1] == 0
    assert info["episode_distance_to_goal"][0] > SUCCESS_DISTANCE and info["episode_success"][0] == 0
    obs, reward, term, trunc, info = vec_env.step([FORWARD, LEFT])  # env 0 resets: action ignored
    assert reward[0] == 0 and not term[0] and not info["episode_done"][0]
    sim = vec_env.sims[0]
    assert not np.array_equal(sim.goal, goal0) and sim.steps == 0 and sim.path_length == 0
    assert obs[0, -2] == pytest.approx(np.linalg.norm(sim.goal - sim.pos), rel=1e-6)  # the new episode's first obs
    # truncation after max_steps (60): turning never ends an episode by itself
    for _ in range(60):
        _, reward, term, trunc, info = vec_env.step([LEFT, LEFT])
    assert trunc[0] and not term[0] and info["episode_length"][0] == 60 and info["episode_done"][0]


def test_single_env_passes_gymnasium_env_checker():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("dpfrl/Navigation-v0", render_mode="rgb_array", **SMALL)
    try:
        check_env(env.unwrapped)
        _, info = env.reset(seed=0)
        assert isinstance(env.unwrapped, NavigationEnv) and "distance_to_goal" in info
        frame = env.render()
        assert frame.dtype == np.uint8 and frame.shape[0] == 252 and frame.shape[1] > 2 * 252
    finally:
        env.close()


# ----------------------------------------------------------------------------- models
def test_image_goal_encoder_shapes_and_bad_size():
    space = observation_space(84)
    encoder = make_obs_encoder(space)
    assert isinstance(encoder, ImageGoalEncoder) and encoder.output_size == 32 * 7 * 7 + 2
    obs = torch.as_tensor(np.stack([space.sample() for _ in range(3)]))
    out = encoder(obs)
    assert out.shape == (3, 1570)
    torch.testing.assert_close(out[:, -2:], obs[:, -2:])  # the goal is appended as it is
    with pytest.raises(ValueError) as err:
        make_obs_encoder(observation_space(64))
    _one_line(str(err.value), "84", "(4, 64, 64)")


def test_decoders_reconstruct_the_image_part():
    space = observation_space(84)
    decoder = GaussianDecoder(observation_shape(space), 16)
    assert GaussianDecoder(space.shape, 16).image_goal is None  # a plain flat shape decodes as a vector
    mean, variance = decoder(torch.zeros(2, 3, 16))
    assert mean.shape == variance.shape == (2, 3, space.shape[0])
    assert hasattr(decoder, "decoder") and decoder.mean_head.out_features == 2  # conv decoder + goal head
    obs = torch.as_tensor(np.stack([space.sample() for _ in range(2)]))
    target = decoder.target(obs, torch.float32)
    assert float(target[:, :-2].max()) <= 1.0 and torch.equal(target[:, -2:], obs[:, -2:])
    assert torch.isfinite(decoder.log_likelihood(torch.zeros(2, 3, 16), obs)).all()
    from dpfrl.belief.particle_filter import BeliefConfig
    from dpfrl.models.actor_critic import ActorCritic, ModelConfig
    from dpfrl.models.dvrl import DVRLConfig

    for cfg in (ModelConfig(kind="dvrl", hidden_size=8, action_encoding=4, dvrl=DVRLConfig(num_particles=2)),
                ModelConfig(kind="dpfrl", hidden_size=8, action_encoding=4,
                            belief=BeliefConfig(num_particles=2, num_mgf_features=4, compatibility="generative"))):
        model = ActorCritic(space, gym.spaces.Discrete(4), cfg)
        out = model.step(model.initial_state(2), obs, torch.ones(2, dtype=torch.bool), model.draw_noise(2, None))
        assert torch.isfinite(out.value).all()


# ----------------------------------------------------------------------------- training, eval, CLI, baselines
def test_navigation_preset():
    from dpfrl.experiments.presets import get_preset

    c = get_preset("navigation")
    a, m, e = c.algo, c.model, c.env
    assert (a.name, a.num_envs, a.num_steps, a.lr, a.optimizer) == ("a2c", 6, 5, 1e-4, "rmsprop")
    assert (m.hidden_size, m.belief.num_particles, m.action_encoding, m.belief.alpha) == (256, 15, 128, 0.5)
    assert e.name == "navigation" and e.options["split"] == "train" and e.validation_envs > 0
    assert e.validation_options["split"] == "validation"


def test_training_smoke_run_and_eval_report_spl(tmp_path, capsys):
    from dpfrl.training.evaluation import eval_env_options, evaluate, load_policy

    run_dir = tmp_path / "run"
    assert cli_main(["train", "--preset", "navigation", "--total-steps", "120", "--run-dir", str(run_dir), *TINY]) == 0
    lines = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert lines[-1]["step"] == 120 and "validation_return" in lines[-1]
    model, config, _ = load_policy(run_dir)
    assert eval_env_options(config, False)["split"] == "validation"
    result = evaluate(model, config, episodes=2, num_envs=2)
    assert result["episodes"] == 2 and set(result["episode_metrics"]) == {"success", "spl", "distance_to_goal"}
    assert 0 <= result["spl"] <= result["success"] <= 1
    out, video = tmp_path / "eval.json", tmp_path / "episode.gif"
    capsys.readouterr()
    assert cli_main(["eval", str(run_dir), "--episodes", "2", "--json", str(out), "--video", str(video)]) == 0
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"spl", "success", "mean"} <= set(printed) and "episode_metrics" not in printed
    saved = json.loads(out.read_text())
    assert len(saved["episode_metrics"]["spl"]) == 2
    import imageio.v3 as iio

    frames = iio.imread(video)
    assert frames.ndim == 4 and frames.shape[1] == 252 and frames.shape[2] > 2 * 252


@pytest.mark.parametrize("override,needle", [
    ("env.options.validation_layouts=[5000,20000]", "overlap"),
    ("env.options.grid=[1,1]", "grid"),
    ("env.options.room_size=[3,9]", "room_size"),
    ("env.options.obs_size=64", "84"),
])
def test_cli_bad_navigation_input_exits_2(tmp_path, capsys, override, needle):
    run_dir = tmp_path / "run"
    code = cli_main(["train", "--preset", "navigation", "--total-steps", "20", "--run-dir", str(run_dir), *TINY,
                     "--set", override])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and needle in err, err
    assert not run_dir.exists()


def test_oracle_and_random_baselines(capsys):
    results = run_baselines(episodes=3, num_envs=3, options={"grid": [2, 2]})
    oracle, rand = results["oracle"], results["random"]
    assert oracle["success"] == 1.0 and oracle["spl"] > 0.9 and oracle["return"] > 10
    assert rand["success"] == 0.0 and rand["spl"] == 0.0 and rand["return"] < oracle["return"]
    assert baselines_main(["--policies", "greedy", "--episodes", "1"]) == 2
    _one_line(capsys.readouterr().err, "policies")
