"""envs.py against the peer it reproduces, Gymnasium-Robotics' MaMuJoCo (mamujoco_v1, the maintained successor of the
multiagent_mujoco that B3C's official code uses): the same MuJoCo state gives every agent the same observation and
the same global state, and 1000 steps in lockstep with the same actions give the same qpos, qvel, rewards and ends."""

import numpy as np
import pytest

from gymnasium_robotics import mamujoco_v1

import envs

# our task: the peer's scenario, agent configuration and agent_obsk (None: every agent observes the whole state)
PEERS = {"hop": ("Hopper", "3x1", None), "ant": ("Ant", "2x4", None), "hc": ("HalfCheetah", "6x1", None),
         "hc-k0": ("HalfCheetah", "6x1", 0), "hc-k1": ("HalfCheetah", "6x1", 1),
         "sw-k0": ("ManySegmentSwimmer", "5x2", 0), "hop-k1": ("Hopper", "3x1", 1), "ant-k1": ("Ant", "2x4", 1)}


def peer_env(task):
    scenario, agents, k = PEERS[task]
    # the observation categories of the paper's partial views (MaMuJoCo's defaults add global ones)
    return mamujoco_v1.parallel_env(scenario, agents, agent_obsk=0 if k is None else k,
                                    local_categories=[["qpos", "qvel", "cfrc_ext"], ["qpos"]], global_categories=())


def assert_same_observations(ours, peer, obs, state, full):
    torch_like = dict(rtol=1e-6, atol=1e-6)  # ours are float32, the peer's float64
    np.testing.assert_allclose(state, peer.state(), **torch_like)
    local = peer.map_global_state_to_local_observations(peer.state())
    for i, agent in enumerate(peer.agents):
        expected = peer.state() if full else local[agent]
        np.testing.assert_allclose(obs[i, :len(expected)], expected, **torch_like)
        assert not obs[i, len(expected):].any()  # our zero padding to the widest agent's view


@pytest.mark.parametrize("task", list(PEERS))
def test_the_same_state_and_actions_give_the_peers_observations_physics_rewards_and_ends(task):
    ours, peer = envs.make(task, 1, seed=0), peer_env(task)
    peer.reset(seed=0)
    ours_model, peer_model = ours.envs[0], peer.single_agent_env.unwrapped
    obs, state = ours.reset()
    peer_model.set_state(ours_model.data.qpos.copy(), ours_model.data.qvel.copy())
    full = PEERS[task][2] is None
    assert_same_observations(ours, peer, obs[0], state[0], full)
    rng, names = np.random.default_rng(0), list(peer.agents)  # PettingZoo empties peer.agents at an episode's end
    for step in range(1000):
        actions = rng.uniform(-1, 1, (1, ours.n_agents, ours.act_dim)).astype(np.float32)  # as our policies act
        obs, state, reward, terminated, truncated, info = ours.step(actions)
        _, rewards, terminations, truncations, _ = peer.step({a: actions[0, i] for i, a in enumerate(names)})
        assert reward[0] == pytest.approx(rewards[names[0]], rel=1e-6, abs=1e-6)
        assert terminated[0] == terminations[names[0]] and truncated[0] == truncations[names[0]]
        if terminated[0] or truncated[0]:  # ours restarts the episode at once: its last state is in info
            np.testing.assert_allclose(info["final_state"][0], peer.state(), rtol=1e-6, atol=1e-6)
            break
        np.testing.assert_array_equal(ours_model.data.qpos, peer_model.data.qpos, err_msg=f"qpos at step {step + 1}")
        np.testing.assert_array_equal(ours_model.data.qvel, peer_model.data.qvel, err_msg=f"qvel at step {step + 1}")
        assert_same_observations(ours, peer, obs[0], state[0], full)
    assert step == 999 or terminated[0]  # to the time limit, or to the end the peer sees too
