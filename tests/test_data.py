"""Behaviour of data.py: rollouts, layout, determinism, mixtures, cache, published formats, sampling."""

import os
import threading

import h5py
import numpy as np
import pytest
import torch

import data
import envs
from conftest import write_omiga, write_vault


def test_rollout_layout_and_next_observation(policy_dir):
    d = data.rollout("hop", [os.path.join(policy_dir, "hop", "e.pt")], episodes=6, seed=0, progress=False)
    assert d.last.sum() == 6 and len(d.episode_returns()) == 6
    assert d.terminated.sum() + d.truncated.sum() == 6  # an untrained hopper falls: terminated, not truncated
    assert d.terminated.any() and not (d.terminated & d.truncated).any()
    ends = np.flatnonzero(d.terminated | d.truncated)
    assert d.last[ends + 1].all()  # a final row follows every episode's last step
    np.testing.assert_array_equal(d.action[d.last], 0)
    assert not d.last[d.transitions].any()
    env_obs = data.envs.make("hop", 1).observe(d.state)
    np.testing.assert_array_equal(env_obs, d.obs)  # observations are the task's views of the states
    returns = [d.reward[s][~d.last[s]].sum() for s in d.episodes()]
    np.testing.assert_allclose(d.episode_returns(), returns, rtol=1e-5)


def test_same_seed_same_bytes(policy_dir):
    paths = [os.path.join(policy_dir, "pp-0.5", "e.pt")]
    a, b, c = (data.rollout("pp-0.5", paths, episodes=8, seed=s, progress=False) for s in (1, 1, 2))
    for name in data.FIELDS:
        assert getattr(a, name).tobytes() == getattr(b, name).tobytes()
    assert a.state.tobytes() != c.state.tobytes()


def test_rollout_gives_back_the_callers_thread_count(policy_dir):
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        data.rollout("pp-0.5", [os.path.join(policy_dir, "pp-0.5", "e.pt")], episodes=2, seed=0, progress=False)
        assert torch.get_num_threads() == 2  # the rollout's one-thread setting does not leak into training
    finally:
        torch.set_num_threads(before)


def test_medium_replay_rolls_out_the_series(cached):
    d = data.load("hop", "mr", episodes=6)
    assert d.info["policies"] == ["step_0.pt", "step_1.pt", "step_2.pt"] and len(d.episode_returns()) == 6


def test_mixtures_take_first_halves_or_whole(cached):
    e, m2 = data.load("hc-k1", "e", episodes=4), data.load("hc-k1", "m2", episodes=4)
    mixed = data.load("hc-k1", "e-m2", episodes=4)
    np.testing.assert_array_equal(
        mixed.episode_returns(), np.concatenate([e.episode_returns()[:2], m2.episode_returns()[:2]])
    )
    me = data.load("hop", "me", episodes=4)  # OMIGA's medium-expert: both whole
    assert len(me.episode_returns()) == 8


def test_cache_is_reused_and_a_damaged_file_rebuilt(cached, capsys):
    first = data.load("pp-0.5", "e", episodes=6)
    files = [f for f in cached.iterdir() if not f.name.endswith(".lock")]
    assert len(files) == 1 and files[0].suffix == ".npz"
    with open(files[0], "r+b") as f:  # cut the file short
        f.truncate(os.path.getsize(files[0]) // 2)
    again = data.load("pp-0.5", "e", episodes=6)
    assert "damaged" in capsys.readouterr().err
    np.testing.assert_array_equal(first.obs, again.obs)
    data.load_npz(str(files[0]))  # rebuilt whole


def test_two_runs_needing_one_dataset_build_it_once(cached, capsys):
    results = [None, None]

    def load(i):
        results[i] = data.load("pp-0.5", "e", episodes=6)

    threads = [threading.Thread(target=load, args=(i,)) for i in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert capsys.readouterr().err.count("building pp-0.5 e") == 1  # the second waited for the first
    np.testing.assert_array_equal(results[0].obs, results[1].obs)


def test_bad_names_and_missing_policies(cached):
    with pytest.raises(ValueError, match="unknown dataset 'expert'.*e-m2"):
        data.load("hc-k1", "expert")
    with pytest.raises(ValueError, match="unknown task"):
        data.load("cheetah", "e")
    with pytest.raises(FileNotFoundError, match="no behaviour policy for 'hc-k0'.*mappo.py"):
        data.load("hc-k0", "e")


def test_npz_of_another_task_is_refused(tiny_hck1):
    with pytest.raises(ValueError, match="another task"):
        data.load("hop", tiny_hck1)


def test_npz_missing_key(tmp_path):
    path = str(tmp_path / "bad.npz")
    np.savez(path, state=np.zeros((3, 17)))
    with pytest.raises(ValueError, match="lacks the keys"):
        data.load_npz(path)


def test_card(tiny_hck1):
    d = data.load_npz(tiny_hck1)
    card = data.card(d)
    returns = d.episode_returns()
    assert card["episodes"] == 4 and card["transitions"] == 4000
    assert card["return_mean"] == pytest.approx(returns.mean()) and card["return_max"] == pytest.approx(returns.max())
    assert card["cv"] == pytest.approx(returns.std() / abs(returns.mean()))


def test_replay_buffer_batches(tiny_hck1):
    d = data.load_npz(tiny_hck1)
    buffer = data.ReplayBuffer(d, "cpu", seed=0)
    batch = buffer.sample(256)
    assert batch["obs"].shape == (256, 6, 4) and batch["next_state"].shape == (256, 17)
    assert batch["action"].shape == (256, 6, 1) and batch["reward"].shape == (256,)
    row = buffer.transitions[torch.randint(len(buffer.transitions), (256,), generator=torch.Generator().manual_seed(0))]
    np.testing.assert_array_equal(batch["obs"].numpy(), d.obs[row.numpy()])
    np.testing.assert_array_equal(batch["next_obs"].numpy(), d.obs[row.numpy() + 1])
    np.testing.assert_array_equal(batch["done"].numpy(), d.terminated[row.numpy()])
    assert buffer.return_max == pytest.approx(d.episode_returns().max())


@pytest.mark.parametrize("form", ["published", "raw"])
def test_omiga_hdf5(tmp_path, form):
    path = str(tmp_path / "HalfCheetah-v2-6x1-expert.hdf5")
    fields, state = write_omiga(path, form=form)
    d = data.load("hc", path)
    np.testing.assert_allclose(d.state, state, rtol=1e-5, atol=1e-5)  # the raw state, recovered from z-scores
    assert d.obs.shape == ((30, 6, 23) if form == "published" else (30, 6, 17))
    assert d.info.get("obs_convention", "raw") == ("omiga" if form == "published" else "raw")
    # as the official loader reads them: a row with d = 1 is its episode's final row, the transition into it
    # is terminal, and the next row starts the next episode
    assert list(d.transitions) == list(range(9)) + list(range(10, 29))
    assert np.flatnonzero(d.terminated).tolist() == [8, 28] and np.flatnonzero(d.last).tolist() == [9, 29]
    # and the return of an episode counts every row's reward, its d = 1 row's too, as the official loader does
    np.testing.assert_allclose(d.episode_returns(), [fields["r"][:10].sum(), fields["r"][10:30].sum()], rtol=1e-5)


def test_raw_state_inverts_the_omiga_observation():
    state = np.random.default_rng(1).normal(size=(5, 11)).astype(np.float32) * 5
    np.testing.assert_allclose(data.raw_state(data.omiga_obs(state, 3), 3), state, rtol=1e-5, atol=1e-5)


def test_omiga_convention_on_our_datasets(cached):
    d = data.load("hop", "e", episodes=2)
    converted = data.with_omiga_obs(d, "hop")
    assert converted.info["obs_convention"] == "omiga" and converted.obs.shape[1:] == (3, 14)
    np.testing.assert_array_equal(converted.obs, data.omiga_obs(d.state, 3))
    np.testing.assert_array_equal(converted.state, d.state)
    with pytest.raises(ValueError, match="fully observable tasks"):
        data.with_omiga_obs(data.load("hc-k1", "e", episodes=2), "hc-k1")


def test_time_limits_terminal_masks_every_episode_end():
    d = data.random_dataset("hc-k1", episodes=3, episode_length=20)
    rows = torch.as_tensor(d.transitions)
    for flag, expected in ((False, d.terminated), (True, d.terminated | d.truncated)):
        buffer = data.ReplayBuffer(d, time_limits_terminal=flag)
        done = buffer.rows[rows, buffer.slices["done"]].squeeze(-1)
        np.testing.assert_array_equal(done.numpy(), expected[d.transitions])
    assert d.truncated[d.transitions].sum() == 3 and not d.terminated.any()


def test_non_finite_values_are_refused_with_key_and_row(tmp_path, tiny_hck1):
    d = data.load_npz(tiny_hck1)
    d.reward[5] = np.nan
    path = str(tmp_path / "nan.npz")
    data.save(d, path)
    with pytest.raises(ValueError, match=r"key 'reward' holds NaN or inf, first in row 5 "):
        data.load("hc-k1", path)
    fields, _ = write_omiga(str(tmp_path / "inf.hdf5"))
    fields["o"] = fields["o"].copy()  # the published form's s and o are one array
    fields["o"][7, 2, 0] = np.inf
    with h5py.File(tmp_path / "inf.hdf5", "w") as f:
        for k, v in fields.items():
            f[k] = v
    with pytest.raises(ValueError, match=r"key 'o' holds NaN or inf, first in row 7 "):
        data.load("hc", str(tmp_path / "inf.hdf5"))


def test_b3c_hdf5(tmp_path):
    """Read as the official B3C loader reads its (episodes, steps, ...) files: the d = 1 step is the episode's
    final row (no transition starts there, the one into it is terminal, its reward counts in the return);
    the steps after it are padding and are dropped."""
    path = str(tmp_path / "HalfCheetah-6x1-obsk1-expert.hdf5")
    D, T, rng = 3, 5, np.random.default_rng(0)
    d = np.zeros((D, T, 1))
    d[:, -1] = 1
    d[1, -1], d[1, 2] = 0, 1  # episode 1 ends at step 2; steps 3 and 4 are padding
    r = rng.normal(size=(D, T, 1))
    with h5py.File(path, "w") as f:
        f["s"], f["o"] = rng.normal(size=(D, T, 17)), rng.normal(size=(D, T, 6, 4))
        f["a"], f["r"], f["d"] = rng.uniform(-1, 1, (D, T, 6, 1)), r, d
    loaded = data.load("hc-k1", path)
    assert loaded.obs.shape == (13, 6, 4)
    assert np.flatnonzero(loaded.last).tolist() == [4, 7, 12]
    assert np.flatnonzero(loaded.terminated).tolist() == [3, 6, 11]
    assert loaded.transitions.tolist() == [0, 1, 2, 3, 5, 6, 8, 9, 10, 11]
    np.testing.assert_allclose(loaded.episode_returns(), [r[0].sum(), r[1, :3].sum(), r[2].sum()], rtol=1e-5)


@pytest.mark.parametrize(
    "problem, match",
    [
        (dict(drop="d"), r"missing keys \['d'\]"),
        (dict(n_agents=3), "another task"),
        (dict(obs_width=19), "19 values per agent"),
    ],
)
def test_bad_hdf5_files(tmp_path, problem, match):
    path = str(tmp_path / "bad.hdf5")
    write_omiga(path, **problem)
    with pytest.raises(ValueError, match=match):
        data.load("hc", path)


def omiga_vault(base, fields, extra_steps=5):
    """The arrays of an OMIGA file (write_omiga) as an OG-MARL Vault of one batch entry, with extra_steps rows of
    noise past vault_index (a reader must stop at the index) and a leaf the reader does not need."""
    T, N = fields["o"].shape[:2]

    def pad(x):
        return np.concatenate([x, np.full((extra_steps,) + x.shape[1:], 7.0, x.dtype)])[None]

    flags = np.repeat(fields["d"], N, -1).astype(np.float32)
    write_vault(
        base,
        {
            "observations": pad(fields["o"].astype(np.float32)),
            "actions": pad(fields["a"].astype(np.float32)),
            "rewards": pad(np.repeat(fields["r"], N, -1).astype(np.float32)),
            "terminals": pad(flags),
            "truncations": pad(np.zeros_like(flags)),
            "infos": {
                "state": pad(fields["s"].astype(np.float32)),
                "legals": pad(np.ones(fields["a"].shape, np.float32)),
            },
        },
        T,
    )


def test_an_og_marl_vault_reads_as_the_omiga_file_it_holds(tmp_path):
    fields, state = write_omiga(str(tmp_path / "omiga.hdf5"))
    vault = str(tmp_path / "hc_expert.vlt" / "20240101")
    omiga_vault(vault, fields)
    assert data.is_vault(vault) and not data.is_vault(str(tmp_path / "omiga.hdf5"))
    read, expected = data.load("hc", vault), data.load("hc", str(tmp_path / "omiga.hdf5"))
    for name in data.FIELDS:
        np.testing.assert_allclose(getattr(read, name), getattr(expected, name), rtol=1e-6, err_msg=name)
    np.testing.assert_allclose(read.state, state, rtol=1e-5, atol=1e-5)  # the raw state, recovered
    assert read.info["obs_convention"] == "omiga"


def test_a_vault_that_does_not_fit_is_refused_with_what_differs(tmp_path):
    fields, _ = write_omiga(str(tmp_path / "omiga.hdf5"))
    vault = str(tmp_path / "hc_expert.vlt" / "a")
    omiga_vault(vault, fields)
    with pytest.raises(ValueError, match="observations have 23 values per agent; task 'hop' has 11|key 'o' has shape"):
        data.load("hop", vault)
    write_vault(str(tmp_path / "other.vlt" / "b"), {"observations": np.zeros((1, 4, 6, 23), np.float32)}, 4)
    with pytest.raises(ValueError, match=r"the Vault lacks \['actions'"):
        data.load("hc", str(tmp_path / "other.vlt" / "b"))
    with pytest.raises(ValueError, match="no Vault there"):
        data.check("hc", str(tmp_path / "missing.vlt" / "c"))


def published_vault(base, task, T=40, zero_forces=False):
    """A Vault in the layout of OG-MARL's OMIGA-converted MaMuJoCo Vaults (its data cards, datacard_info.json):
    observations (1, T, N, S + N), OMIGA's z-scored concat(state, one_hot(i)); actions (1, T, N, A); rewards,
    terminals and truncations (1, T, N); infos.state (1, T, S + N), agent 0's vector. Each episode keeps its
    final row, flagged by terminals. Ant's S is Ant-v2's 111 (world body's forces included). Returns the states."""
    env = envs.make(task, 1)
    rng = np.random.default_rng(1)
    state = rng.normal(size=(T, env.state_dim)).astype(np.float32)
    if task == "ant":
        state[:, 27:] = 0 if zero_forces else np.clip(state[:, 27:], -1, 1)
        published = data.ant_v2_state(state, zero_forces)
    else:
        published = state
    obs = data.omiga_obs(published, env.n_agents).astype(np.float32)
    flags = np.zeros((T, env.n_agents), np.float32)
    flags[[14, T - 1]] = 1
    write_vault(base, {"observations": obs[None], "actions": rng.uniform(-1, 1, (1, T, env.n_agents, env.act_dim)),
                       "rewards": np.repeat(rng.normal(size=(1, T, 1)), env.n_agents, -1).astype(np.float32),
                       "terminals": flags[None], "truncations": np.zeros_like(flags)[None],
                       "infos": {"state": obs[None, :, 0]}}, T)
    return state, obs


@pytest.mark.parametrize("task, width", [("hc", 23), ("hop", 14), ("ant", 113)])
def test_og_marls_published_vault_layout_loads(tmp_path, task, width):
    vault = str(tmp_path / f"{task}.vlt" / "Expert")
    state, obs = published_vault(vault, task)
    assert obs.shape[-1] == width
    dataset = data.load(task, vault)
    np.testing.assert_allclose(dataset.state, state, atol=2e-5)  # the state back from the z-scored observations
    np.testing.assert_array_equal(dataset.obs, obs)
    assert dataset.info["obs_convention"] == ("omiga-ant-v2" if task == "ant" else "omiga")
    assert len(dataset.episode_returns()) == 2 and dataset.last.sum() == 2
    np.testing.assert_allclose(data.observation(dataset.state, obs.shape[1], dataset.info["obs_convention"]), obs,
                               atol=2e-5)  # what evaluation feeds the policy is what it was trained on


def test_ants_published_layout_with_zero_forces_evaluates_with_the_forces_zeroed(tmp_path):
    vault = str(tmp_path / "ant.vlt" / "Expert")
    state, obs = published_vault(vault, "ant", zero_forces=True)
    dataset = data.load("ant", vault)
    assert dataset.info["obs_convention"] == "omiga-ant-v2-zero-forces"
    env = envs.make("ant", 1, seed=0)
    _, live = env.reset()
    for _ in range(20):  # the legs touch the floor: non-zero contact forces in Ant-v5's state
        _, live, *_ = env.step(np.ones((1, 2, 4), np.float32))
    assert live[0, 27:].any()
    seen = data.observation(live, 2, "omiga-ant-v2-zero-forces")
    np.testing.assert_allclose(seen, data.omiga_obs(data.ant_v2_state(live * (np.arange(105) < 27), False), 2))


def test_ant_v5s_state_in_the_v2_layout_is_the_clipped_forces_of_all_fourteen_bodies():
    """Ant-v2's observation holds clip(cfrc_ext, -1, 1) of every body, the world body first; Ant-v5 leaves the world
    body out. Put back, the forces are MuJoCo's own cfrc_ext of all 14 bodies (the world body's is zero)."""
    env = envs.make("ant", 1, seed=0)
    env.reset()
    for _ in range(30):
        _, state, *_ = env.step(np.full((1, 2, 4), 0.5, np.float32))
    cfrc = env.envs[0].data.cfrc_ext
    assert cfrc.shape == (14, 6) and not cfrc[0].any() and cfrc[1:].any()
    v2 = data.ant_v2_state(state[0], zero_forces=False)
    assert v2.shape == (data.ANT_V2_STATE,)
    np.testing.assert_allclose(v2[27:], np.clip(cfrc, -1, 1).ravel(), atol=1e-6)


def test_a_vault_folder_without_its_uid_lists_the_uids(tmp_path):
    published_vault(str(tmp_path / "hc.vlt" / "Expert"), "hc")
    published_vault(str(tmp_path / "hc.vlt" / "Medium"), "hc")
    with pytest.raises(ValueError, match=r"an OG-MARL Vault; give one of its datasets, <name>.vlt/<uid>: .*Expert, "
                                         r".*Medium"):
        data.check("hc", str(tmp_path / "hc.vlt"))


def test_damaged_files_of_every_format_are_named_in_one_line(tmp_path):
    fields, _ = write_omiga(str(tmp_path / "whole.hdf5"))
    cut = tmp_path / "cut.hdf5"
    cut.write_bytes((tmp_path / "whole.hdf5").read_bytes()[:2000])
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip at all")
    vault = tmp_path / "hc.vlt" / "Expert"
    published_vault(str(vault), "hc")
    for store in vault.rglob("*"):  # the key-value store's data files
        if store.is_file() and store.name != "metadata.json":
            store.write_bytes(store.read_bytes()[:10])
    for path in (cut, junk, vault):
        with pytest.raises(ValueError) as error:
            data.load("hc", str(path))
        message = str(error.value)
        assert message.startswith(str(path)) and "damaged" in message and "\n" not in message, message
        assert "allow_pickle" not in message and "unsafe" not in message
