"""Behaviour of envs.py: observation layouts, action maps, determinism, predator-prey mechanics, errors."""

import os

import mujoco
import numpy as np
import pytest

import envs


def random_actions(env, rng):
    return rng.uniform(-1, 1, (env.num_envs, env.n_agents, env.act_dim))


def view(task, agent):
    """State indices agent `agent` observes, read off observe() of a state whose entries are 1 + their index."""
    env = envs.make(task, 1)
    obs = env.observe(np.arange(1, env.state_dim + 1, dtype=np.float32))
    return [int(v) - 1 for v in obs[agent] if v != 0]


@pytest.mark.parametrize(
    "task, agent, expected",
    [
        ("hc-k1", 0, [2, 11, 3, 5]),  # bthigh: own qpos, qvel; then bshin, fthigh qpos (sorted by name)
        ("hc-k1", 2, [4, 13, 3]),  # bfoot: own, then bshin; padded with one zero
        ("hc-k1", 5, [7, 16, 6]),
        ("hc-k0", 3, [5, 14]),
        ("hc-k2", 0, [2, 11, 3, 5, 4, 6]),
        ("sw-k0", 0, [1, 14, 2, 15]),
        ("sw-k0", 4, [9, 22, 10, 23]),
        ("hop-k1", 1, [3, 9, 4, 2]),  # leg: own, then foot_joint before thigh_joint
        # Ant agent 0, K=0, joints by name ankle1, ankle2, hip1, hip2; cfrc_ext bodies once each (27 + 6 (b - 1))
        ("ant-k0", 0, [6, 20, *range(33, 51), 8, 22, *range(51, 69), 5, 19, *range(27, 33), 7, 21]),
        ("ant-k1", 1, view("ant-k0", 1) + [5, 7]),  # one hop adds hip1 and hip2 qpos through the hip hyperedge
    ],
)
def test_local_observation_layout(task, agent, expected):
    assert view(task, agent) == expected


def test_padding_is_zero_in_stepped_observations():
    env = envs.make("hc-k1", 4, seed=0)
    obs, state = env.reset()
    assert obs.shape == (4, 6, 4) and obs.dtype == np.float32
    for _ in range(5):
        obs, state, *_ = env.step(random_actions(env, np.random.default_rng(0)))
    assert (obs[:, [2, 5], 3] == 0).all()  # end agents have one neighbour
    np.testing.assert_array_equal(obs[:, 0], state[:, [2, 11, 3, 5]])


@pytest.mark.parametrize("task", ["hop", "ant", "hc", "sw"])
def test_fully_observable_agents_see_the_state(task):
    env = envs.make(task, 2)
    obs, state = env.reset()
    for i in range(env.n_agents):
        np.testing.assert_array_equal(obs[:, i], state)


@pytest.mark.parametrize(
    "task, sizes",
    [
        ("hop", (3, 11, 11, 1)),
        ("ant", (2, 105, 105, 4)),
        ("hc", (6, 17, 17, 1)),
        ("hc-k0", (6, 2, 17, 1)),
        ("hc-k1", (6, 4, 17, 1)),
        ("sw-k0", (5, 4, 24, 2)),
        ("pp-0.5", (3, 16, 48, 2)),
    ],
)
def test_paper_task_sizes(task, sizes):
    env = envs.make(task, 3)
    assert (env.n_agents, env.obs_dim, env.state_dim, env.act_dim) == sizes
    obs, state = env.reset()
    assert obs.shape == (3, sizes[0], sizes[1]) and state.shape == (3, sizes[2])


@pytest.mark.parametrize("task", ["hop", "ant", "hc", "sw"])
def test_each_agent_drives_its_own_joints(task):
    env = envs.make(task, 1)
    env.reset()
    model, data = env.envs[0].model, env.envs[0].data
    robot = envs.ROBOTS[task]
    for agent, joints in enumerate(robot.agents):
        actions = np.zeros((1, env.n_agents, env.act_dim))
        actions[0, agent] = 0.5
        env.step(actions)
        driven = {
            mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.actuator_trnid[a, 0]).replace("_", "")
            for a in np.flatnonzero(data.ctrl)
        }
        assert driven == {name.replace("_", "") for name in joints}


def test_agent_action_moves_its_own_joint():
    """HalfCheetah: pushing only agent i changes joint i's velocity more than any other joint's."""
    for agent in range(6):
        baseline, pushed = envs.make("hc", 1, seed=3), envs.make("hc", 1, seed=3)
        baseline.reset(), pushed.reset()
        actions = np.zeros((1, 6, 1))
        _, state_base, *_ = baseline.step(actions)
        actions[0, agent] = 1.0
        _, state_push, *_ = pushed.step(actions)
        assert np.argmax(np.abs(state_push - state_base)[0, 11:]) == agent


@pytest.mark.parametrize("task", ["hc-k1", "hop", "sw-k0", "pp-0.5"])
def test_same_seed_same_trajectory(task):
    runs = []
    for seed in (7, 7, 8):
        env, rng = envs.make(task, 3, seed=seed), np.random.default_rng(0)
        obs, state = env.reset()
        trajectory = [obs]
        for _ in range(60):
            obs, state, reward, *_ = env.step(random_actions(env, rng))
            trajectory += [obs, reward]
        runs.append(trajectory)
    assert all(np.array_equal(a, b) for a, b in zip(runs[0], runs[1]))
    assert not all(np.array_equal(a, b) for a, b in zip(runs[0], runs[2]))


def first_states(task, seeds, num_envs):
    states = []
    for seed in seeds:
        env = envs.make(task, num_envs, seed=seed)
        states.append(env.reset()[1])
        env.close()
    return {row.tobytes() for row in np.concatenate(states)}


@pytest.mark.parametrize("task", ["hc", "hop", "pp-0.5"])
def test_evaluation_never_starts_where_a_dataset_episode_starts(task):
    """data.rollout seeds policy p of a series with seed + 1000 p, one stream per environment: 50 robots (1000
    predator-prey worlds). No evaluation environment of seeds 0-2 starts in a state those rollouts start in."""
    import data

    series = max(
        len(data.policy_paths(task, quality))
        for quality in ("e", "m", "mr")
        if os.path.exists(os.path.join(data.POLICY_DIR, task, quality if quality == "mr" else f"{quality}.pt"))
    )
    rollouts, evaluations = (1000, 100) if task == "pp-0.5" else (50, 32)
    dataset_starts = first_states(task, [1000 * p for p in range(series)], rollouts)
    evaluation = first_states(task, [envs.evaluation_seed(seed) for seed in range(3)], evaluations)
    assert not evaluation & dataset_starts
    if task == "hc":  # integer evaluation seeds 10000 + seed would start where medium-replay policy 11 did
        assert first_states(task, [10_000], evaluations) & dataset_starts


def test_time_limit_truncates_and_resets():
    env = envs.make("hc", 2, seed=0)
    env.reset()
    zeros = np.zeros((2, 6, 1))
    for t in range(1, 1001):
        obs, state, reward, terminated, truncated, info = env.step(zeros)
        assert not terminated.any()
        assert truncated.all() == (t == 1000)
    assert (info["episode_length"] == 1000).all()
    assert not np.array_equal(info["final_state"], state)  # the returned state starts the next episode
    _, _, _, _, truncated, info = env.step(zeros)
    assert (info["episode_length"] == 1).all() and not truncated.any()


def test_hopper_termination_gives_final_state_and_return():
    env = envs.make("hop", 4, seed=0)
    env.reset()
    rng, total = np.random.default_rng(0), np.zeros(4)
    for _ in range(1000):
        obs, state, reward, terminated, truncated, info = env.step(random_actions(env, rng))
        total += reward
        if terminated.any():
            break
    e = np.flatnonzero(terminated)[0]
    assert not truncated[e] and info["episode_length"][e] < 1000
    assert info["episode_return"][e] == pytest.approx(total[e], rel=1e-5)
    np.testing.assert_array_equal(info["final_obs"][e], env.observe(info["final_state"][e]))
    assert state[e, 0] != info["final_state"][e, 0]  # fresh episode: height back near 1.25


def test_predator_prey_capture_reward():
    env = envs.make("pp-0.5", 1, seed=0)
    env.reset()
    env.pos[0] = [[-0.1, 0], [0.1, 0], [3, 3], [0, 0], [-3, -3], [3, -3]]  # two predators touch the prey
    actions = np.zeros((1, 3, 2))
    actions[0, 0, 0], actions[0, 1, 0] = 1.0, -1.0  # ... and push against the contact force
    _, _, reward, *_ = env.step(actions)
    assert reward[0] == 20.0
    _, _, reward, *_ = env.step(-actions)  # back off: no capture
    assert reward[0] == 0.0


def test_predator_prey_view_radius_masks_far_entities():
    env = envs.make("pp-0.5", 1, seed=0)
    env.reset()
    env.pos[0] = [[0, 0], [0.3, 0], [2, 0], [0, -2], [0.1, 0.4], [-2, 2]]
    env.vel[0, 3] = [0.5, 0.5]
    obs = env.observe(env._state())[0, 0]  # predator 0: vel, pos, 2 landmarks, 2 predators, prey, prey vel
    np.testing.assert_allclose(obs[4:6], [0.1, 0.4])  # near landmark visible
    np.testing.assert_array_equal(obs[6:8], 0)  # far landmark hidden
    np.testing.assert_allclose(obs[8:10], [0.3, 0])  # near predator visible
    np.testing.assert_array_equal(obs[10:12], 0)  # far predator hidden
    np.testing.assert_array_equal(obs[12:16], 0)  # hidden prey: position and velocity zero
    wide = envs.make("pp-5", 1, seed=0)
    wide.pos, wide.vel = env.pos.copy(), env.vel.copy()
    np.testing.assert_allclose(wide.observe(wide._state())[0, 0, 12:16], [0, -2, 0.5, 0.5])


def test_prey_flees_the_nearest_predator():
    env = envs.make("pp-0.5", 1, seed=0)
    env.reset()
    env.pos[0] = [[0.2, 0], [3, 3], [-3, 3], [0, 0], [-3, -3], [3, -3]]
    for _ in range(5):
        env.step(np.zeros((1, 3, 2)))
    assert env.pos[0, 3, 0] < -0.1  # moved away from the predator on its right
    assert np.linalg.norm(env.pos[0, 3] - env.pos[0, 0]) > 0.3


def test_predator_prey_episode_limit():
    env = envs.make("pp-0.5", 2, seed=0)
    env.reset()
    for t in range(1, 51):
        *_, terminated, truncated, info = env.step(np.zeros((2, 3, 2)))
        assert truncated.all() == (t == 50) and not terminated.any()
    assert (info["episode_length"] == 50).all()


def test_unknown_task_lists_known_tasks():
    with pytest.raises(ValueError, match=r"hc-k1.*pp-0\.5.*<robot>-k<K>"):
        envs.make("halfcheetah", 1)


@pytest.mark.parametrize("task", ["hc-k1", "pp-0.5"])
def test_bad_actions_raise(task):
    env = envs.make(task, 2)
    env.reset()
    with pytest.raises(ValueError, match=r"\(2, \d, \d\)"):
        env.step(np.zeros((2, env.n_agents)))
    bad = np.zeros((2, env.n_agents, env.act_dim))
    bad[1, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        env.step(bad)


def test_no_warning_flood(capfd, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for task in envs.PAPER_TASKS:
        envs.make(task, 2).reset()
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    assert list(tmp_path.iterdir()) == []  # no MUJOCO_LOG.TXT left in the working folder
