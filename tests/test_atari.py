"""Flickering / Natural Flickering Atari on ale-py's C++ vector env (dpfrl.envs.atari)."""

import numpy as np
import pytest

pytest.importorskip("ale_py")

from gymnasium.vector import AutoresetMode

from dpfrl.envs.atari import (
    BACKGROUND_GRAY,
    FlickeringAtariVecEnv,
    _make_ale,
    background_table,
    composite_frames,
    detect_background_value,
    resolve_game,
)
from dpfrl.envs.backgrounds import BackgroundVideos

STEPS = 300


def _coded_videos(n_videos=40, length=50):
    """Video i, frame j is the constant (3*i + 7*j) % 250 + 1; never equals a background gray."""
    return BackgroundVideos([np.stack([np.full((84, 84), (3 * i + 7 * j) % 250 + 1, np.uint8)
                                       for j in range(length)]) for i in range(n_videos)])


def _rollout(env, steps, seed=0):
    rng = np.random.default_rng(seed)
    obs, info = env.reset()
    out = [(obs, None, None, None, info, dict(v=env.video_index.copy(), p=env.frame_pointer.copy()))]
    for _ in range(steps):
        step = env.step(rng.integers(0, env.single_action_space.n, env.num_envs))
        out.append((*step, dict(v=env.video_index.copy(), p=env.frame_pointer.copy())))
    return out


@pytest.fixture(scope="module")
def pong():
    env = FlickeringAtariVecEnv("Pong", num_envs=2, seed=0, return_clean_frame=True)
    return env, _rollout(env, STEPS)


def test_resolve_game_names():
    for name in ("pong", "Pong", "ALE/Pong-v5", "PongNoFrameskip-v4"):
        assert resolve_game(name) == "pong"
    assert resolve_game("MsPacman") == resolve_game("ms_pacman") == "ms_pacman"
    assert resolve_game("ChopperCommand") == "chopper_command"


def test_unknown_game_raises_one_line():
    for bad in ("NotAGame", ""):
        with pytest.raises(ValueError) as err:
            FlickeringAtariVecEnv(bad, num_envs=1)
        message = str(err.value)
        assert "\n" not in message and repr(bad) in message and "list_games" in message


def test_background_table_is_exact_formula():
    for value, pixel in ((0.3412, 87), (0.5137, 131), (0.7529, 192), (0.1255, 32), (0.0, 0)):
        assert np.flatnonzero(background_table(value)).tolist() == [pixel]
    expected = np.abs(np.arange(256) / 255 - 0.3412) < 1e-3
    np.testing.assert_array_equal(background_table(0.3412), expected)


def test_composite_frames_exact():
    rng = np.random.default_rng(0)
    frames = rng.choice(np.array([87, 88, 86, 0, 200], np.uint8), size=(4, 84, 84))
    video = rng.integers(0, 256, (4, 84, 84)).astype(np.uint8)
    blank = np.array([False, True, False, True])
    table = background_table(0.3412)
    out = composite_frames(frames, blank, table, video)
    for b in range(4):
        for y, x in [(0, 0), (5, 7), (83, 83), *zip(*np.nonzero(frames[b] == 87), strict=True)][:500]:
            want = video[b, y, x] if blank[b] or frames[b, y, x] == 87 else frames[b, y, x]
            assert out[b, y, x] == want
    np.testing.assert_array_equal(out[blank], video[blank])  # flickered: the video frame alone
    plain = composite_frames(frames, blank)
    assert not plain[blank].any() and np.array_equal(plain[~blank], frames[~blank])
    assert out.dtype == plain.dtype == np.uint8 and frames[0, 0, 0] in (87, 88, 86, 0, 200)  # input kept


def test_env_spaces_shapes_dtypes(pong):
    env, steps = pong
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert env.single_observation_space.shape == (1, 84, 84) and env.single_action_space.n == 6
    assert env.observation_space.shape == (2, 1, 84, 84)
    for obs, reward, term, trunc, info, _ in steps:
        assert obs.dtype == np.uint8 and env.observation_space.contains(obs)
        assert info["raw_frame"].shape == (2, 84, 84) and info["episode_return"].dtype == np.float64
        if reward is not None:
            assert reward.dtype == np.float32 and set(np.unique(reward)) <= {-1.0, 0.0, 1.0}
            assert term.shape == trunc.shape == (2,) and term.dtype == trunc.dtype == np.bool_
            assert info["episode_done"].dtype == np.bool_ and info["episode_length"].shape == (2,)


def test_flicker_rate_and_blank_frames(pong):
    _, steps = pong
    blanked = np.stack([s[4]["blanked"] for s in steps])
    n = blanked.size  # binomial(n, 0.5): allow 4.5 standard deviations
    assert abs(blanked.sum() - n / 2) < 4.5 * np.sqrt(n / 4)
    obs = np.stack([s[0][:, 0] for s in steps])
    raw = np.stack([s[4]["raw_frame"] for s in steps])
    assert not obs[blanked].any()
    np.testing.assert_array_equal(obs[~blanked], raw[~blanked])
    assert raw.reshape(-1, 84 * 84).any(axis=1).all()  # Pong frames themselves are never black


def test_truncation_at_max_episode_steps():
    env = FlickeringAtariVecEnv("Pong", num_envs=2, seed=1, max_episode_steps=30)
    steps = _rollout(env, 62)
    trunc = np.stack([s[3] for s in steps[1:]])
    assert trunc[29].all() and trunc[60].all() and trunc.sum() == 4
    assert np.all(steps[30][4]["episode_length"] == 30) and steps[30][4]["episode_done"].all()
    assert np.all(steps[31][1] == 0) and not steps[31][4]["episode_done"].any()  # autoreset step


@pytest.mark.parametrize("game", ["frostbite", "ms_pacman"])
def test_score_is_unclipped_full_game_return(game):
    """Replays the actions on a bare C++ env: score, clipping, life-loss dones and forced steps."""
    env = FlickeringAtariVecEnv(game, num_envs=2, seed=3, max_episode_steps=200, return_clean_frame=True)
    raw_env = _make_ale(game, 2, 2, 200 * 4)
    fire = 1 if game == "frostbite" else 0  # minimal action sets: frostbite has FIRE, ms_pacman not
    _, info = env.reset()
    raw_obs, raw_info = raw_env.reset(seed=3)
    np.testing.assert_array_equal(info["raw_frame"], raw_obs[:, 0])
    rng = np.random.default_rng(0)
    forced, restart, lives = np.zeros(2, bool), np.zeros(2, bool), raw_info["lives"]
    total, length = np.zeros(2), np.zeros(2, np.int64)
    n_lost = n_games = 0
    for _ in range(230):
        actions = rng.integers(0, env.single_action_space.n, 2)
        _, reward, term, trunc, info = env.step(actions)
        raw_obs, raw_r, raw_term, raw_trunc, raw_info = raw_env.step(np.where(forced, fire, actions))
        np.testing.assert_array_equal(info["raw_frame"], raw_obs[:, 0])
        total = np.where(restart, raw_r, total + raw_r)
        length = np.where(restart, 0, length + 1)
        done = raw_term | raw_trunc
        lost = (raw_info["lives"] < lives) & ~restart
        np.testing.assert_array_equal(reward, np.where(restart | forced, 0, np.sign(raw_r)))
        np.testing.assert_array_equal(term, raw_term | lost)
        np.testing.assert_array_equal(trunc, raw_trunc)
        np.testing.assert_array_equal(info["episode_done"], done)
        np.testing.assert_array_equal(info["episode_return"], np.where(done, total, 0))
        np.testing.assert_array_equal(info["episode_length"], np.where(done, length, 0))
        forced, restart, lives = lost & ~done, done, raw_info["lives"]
        n_lost, n_games = n_lost + lost.sum(), n_games + done.sum()
    assert n_lost >= 1 and n_games >= 2


def _starts(steps):
    """Per step, which envs begin a training episode (the step after any done)."""
    dones = [np.zeros(2, bool)] + [s[2] | s[3] for s in steps[1:]]
    return [np.ones(2, bool), *dones[:-1]]


def _check_players(env, steps):
    bg = env.background
    table = background_table(env.background_value)
    for (obs, *_, info, state), start, prev in zip(steps, _starts(steps), [None, *steps[:-1]], strict=True):
        video = bg.frames_at(state["v"], state["p"])
        np.testing.assert_array_equal(obs[:, 0], composite_frames(info["raw_frame"], info["blanked"], table, video))
        if prev is None:
            continue
        cont = bg.advance(prev[5]["v"], prev[5]["p"])
        same = (state["v"] == prev[5]["v"]) & (state["p"] == cont)
        assert np.all(same[~start]) and not np.any(same[start])  # redrawn exactly at episode starts
    return np.array(_starts(steps))


def test_natural_flicker_pong_video_players():
    env = FlickeringAtariVecEnv("Pong", num_envs=2, seed=0, background=_coded_videos(),
                                return_clean_frame=True, max_episode_steps=25)
    assert env.background_value == BACKGROUND_GRAY["pong"]
    steps = _rollout(env, 120)
    starts = _check_players(env, steps)
    assert starts[1:].sum() >= 8
    looped = [s[5]["p"] == 0 for s in steps[1:]]
    assert np.any(looped)  # 120 steps through 50-frame videos: some player wrapped to frame 0
    raw = np.stack([s[4]["raw_frame"] for s in steps])
    assert (raw == 87).mean() > 0.5  # the background pixels exist and were replaced


def test_natural_flicker_life_loss_draws_new_video():
    env = FlickeringAtariVecEnv("Breakout", num_envs=2, seed=0, background=_coded_videos(),
                                return_clean_frame=True)
    assert env.background_value == 0.0  # detected: Breakout is not one of the ten paper games
    steps = _rollout(env, 150)
    _check_players(env, steps)
    lost = np.stack([s[4]["life_lost"] for s in steps[1:]])
    assert lost.sum() >= 3
    after = np.stack([s[1] for s in steps[2:]])[lost[:-1]]
    assert np.all(after == 0)


@pytest.mark.parametrize("game", sorted(BACKGROUND_GRAY))
def test_detect_background_recovers_listed_values(game):
    assert abs(detect_background_value(game) - BACKGROUND_GRAY[game]) <= 1 / 255


def test_env_groups_play_the_same_games_and_send_recv_equals_step():
    """Split into groups, envs are seeded seed + i as before: the clean frames, rewards, dones and scores
    of every env match one C++ env of all games; stepping group by group with send/recv equals step."""
    kw = dict(num_envs=4, seed=3, return_clean_frame=True, natural=True)
    one, two, piecewise = (FlickeringAtariVecEnv("Pong", **kw, env_groups=g) for g in (1, 2, 2))
    assert two.groups == [slice(0, 2), slice(2, 4)]
    a, b = one.reset(), two.reset()
    piecewise.reset()
    np.testing.assert_array_equal(a[1]["raw_frame"], b[1]["raw_frame"])
    rng = np.random.default_rng(0)
    for _ in range(150):
        acts = rng.integers(0, one.single_action_space.n, 4)
        a, b = one.step(acts), two.step(acts)
        piecewise.send(acts[2:], 1)
        piecewise.send(acts[:2], 0)
        upper, lower = piecewise.recv(1), piecewise.recv(0)
        for x, y in zip(a[1:4], b[1:4], strict=True):
            np.testing.assert_array_equal(x, y)
        for key in ("raw_frame", "episode_return", "episode_done", "lives", "life_lost"):
            np.testing.assert_array_equal(a[4][key], b[4][key])
        for i, part in enumerate((lower, upper)):
            np.testing.assert_array_equal(part[0], b[0][2 * i: 2 * i + 2])
            np.testing.assert_array_equal(part[1], b[1][2 * i: 2 * i + 2])
            np.testing.assert_array_equal(part[4]["blanked"], b[4]["blanked"][2 * i: 2 * i + 2])
    assert two.video_index.tolist() == piecewise.video_index.tolist()


def test_env_groups_must_divide_num_envs():
    for bad in (0, 3, 1.5, True):
        with pytest.raises(ValueError, match="env_groups"):
            FlickeringAtariVecEnv("Pong", num_envs=4, env_groups=bad)
