"""The offline SAC-N core: buffer, training loop, critics, save/load, SB3 machinery and bad inputs."""

from __future__ import annotations

import csv
import zipfile

import gymnasium as gym
import minari
import numpy as np
import pytest
import torch as th
from minari.data_collector import EpisodeBuffer
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.sac.policies import Actor

from sb3_dasp import DASP
from sb3_dasp.buffers import OfflineReplayBuffer
from sb3_dasp.common import resolve_precision
from sb3_dasp.dasp.policies import EnsembleLinear
from sb3_dasp.datasets import DatasetNotFoundError
from tests.conftest import collect

SMALL = dict(n_critics=2, batch_size=32, policy_kwargs=dict(net_arch=[32, 32]), dasp_pretrain_steps=20, seed=0)


class StepCounter(gym.Wrapper):
    """Counts env.step calls."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.n_steps = 0

    def step(self, action):
        self.n_steps += 1
        return super().step(action)


def flat_params(module: th.nn.Module) -> th.Tensor:
    return th.cat([p.detach().flatten() for p in module.parameters()])


def test_buffer_holds_transitions_as_float32(hopper_dataset):
    buffer = OfflineReplayBuffer.from_dataset(hopper_dataset)
    assert buffer.size() == hopper_dataset.total_steps
    assert buffer.observations.dtype == np.float32 and buffer.actions.dtype == np.float32
    pos = 0
    for episode in hopper_dataset.iterate_episodes():
        n = len(episode)
        np.testing.assert_allclose(buffer.observations[pos : pos + n, 0], episode.observations[:-1], rtol=1e-6)
        np.testing.assert_allclose(buffer.next_observations[pos : pos + n, 0], episode.observations[1:], rtol=1e-6)
        np.testing.assert_array_equal(buffer.dones[pos : pos + n, 0], episode.terminations)
        pos += n
    samples = buffer.sample(16)
    assert samples.observations.shape == (16, 11) and samples.observations.dtype == th.float32


def buffer_arrays(buffer: OfflineReplayBuffer) -> list[np.ndarray]:
    return [buffer.observations, buffer.next_observations, buffer.actions, buffer.rewards, buffer.dones]


def test_buffer_reads_the_hdf5_file_as_minari_does(hopper_dataset, monkeypatch):
    every_other = hopper_dataset.filter_episodes(lambda episode: episode.id % 2 == 1)  # a subset of episode ids
    fast = [OfflineReplayBuffer.from_dataset(d) for d in (hopper_dataset, every_other)]
    monkeypatch.setattr("sb3_dasp.buffers.HDF5_FILE", "absent.hdf5")  # no such file: Minari's episode reader
    for dataset, buffer in zip((hopper_dataset, every_other), fast, strict=True):
        minaris = buffer_arrays(OfflineReplayBuffer.from_dataset(dataset))
        for ours, theirs in zip(buffer_arrays(buffer), minaris, strict=True):
            np.testing.assert_array_equal(ours, theirs)
    assert 0 < fast[1].size() < fast[0].size()


def test_buffer_reads_arrow_datasets_through_minari(hopper_dataset):
    pytest.importorskip("pyarrow")  # Minari's Arrow format (the minari[arrow] extra)
    from minari.data_collector import EpisodeBuffer

    episodes = [
        EpisodeBuffer(
            id=int(episode.id),
            observations=episode.observations,
            actions=episode.actions,
            rewards=episode.rewards,
            terminations=episode.terminations,
            truncations=episode.truncations,
        )
        for episode in hopper_dataset.iterate_episodes()
    ]
    arrow = minari.create_dataset_from_buffers(
        "test/hopper/random-arrow-v0", episodes, env=hopper_dataset.spec.env_spec, data_format="arrow"
    )
    assert arrow.storage.metadata["data_format"] == "arrow"
    for ours, theirs in zip(
        buffer_arrays(OfflineReplayBuffer.from_dataset(arrow)),
        buffer_arrays(OfflineReplayBuffer.from_dataset(hopper_dataset)),
        strict=True,
    ):
        np.testing.assert_array_equal(ours, theirs)


@pytest.mark.parametrize("reported", [499, 501])
def test_step_count_must_match_the_episodes(chain_dataset, reported):
    chain_dataset._total_steps = reported  # metadata that disagrees with the stored episodes (500 steps)
    with pytest.raises(ValueError, match=f"reports {reported} steps but its episodes hold 500"):
        OfflineReplayBuffer.from_dataset(chain_dataset)


def test_dones_come_from_terminations_only():
    episodes = [
        EpisodeBuffer(
            observations=np.arange(4, dtype=np.float32).reshape(4, 1),
            actions=np.zeros((3, 1), dtype=np.float32),
            rewards=np.ones(3),
            terminations=np.array([False, False, terminated]),
            truncations=np.array([False, False, not terminated]),
        )
        for terminated in (True, False)
    ]
    env = gym.make("ToyChain-v0")
    dataset = minari.create_dataset_from_buffers("test/chain/ends-v0", episodes, env=env.spec)
    buffer = OfflineReplayBuffer.from_dataset(dataset)
    np.testing.assert_array_equal(buffer.dones[:, 0], [0, 0, 1, 0, 0, 0])  # the truncated episode bootstraps
    np.testing.assert_array_equal(buffer.next_observations[:, 0, 0], [1, 2, 3, 1, 2, 3])


def test_learn_is_offline_and_changes_the_policy(hopper_dataset):
    env = StepCounter(gym.make("Hopper-v5"))
    model = DASP("MlpPolicy", env, dataset=hopper_dataset, dasp_alpha=0.0, **SMALL)
    before = flat_params(model.actor).clone()
    model.learn(50)
    assert env.n_steps == 0
    assert model.num_timesteps == 50 and model._n_updates == 50
    assert not th.equal(before, flat_params(model.actor))


def test_env_is_recovered_from_the_dataset(hopper_dataset):
    model = DASP("MlpPolicy", dataset="test/hopper/random-v0", **SMALL)
    assert model.get_env() is not None
    assert model.observation_space.shape == hopper_dataset.observation_space.shape


def test_critic_ensemble_is_one_batched_module(hopper_dataset):
    model = DASP("MlpPolicy", dataset=hopper_dataset, n_critics=7, seed=0)
    layers = [m for m in model.critic.modules() if isinstance(m, EnsembleLinear)]
    assert [tuple(layer.weight.shape) for layer in layers] == [(7, 14, 256), (7, 256, 256), (7, 256, 1)]
    obs, actions = th.zeros(5, 11), th.zeros(5, 3)
    assert model.critic(obs, actions).shape == (7, 5)
    assert [m.out_features for m in model.actor.latent_pi if isinstance(m, th.nn.Linear)] == [256, 256]


def test_actor_samples_as_sb3_squashed_gaussian(hopper_dataset):
    model = DASP("MlpPolicy", dataset=hopper_dataset, **SMALL)
    obs = model.replay_buffer.sample(64).observations
    results = []
    for sample in (model.actor.action_log_prob, lambda o: Actor.action_log_prob(model.actor, o)):  # ours, SB3's
        th.manual_seed(3)
        model.actor.zero_grad()
        actions, log_prob = sample(obs)
        (actions.sum() + log_prob.sum()).backward()
        results.append([actions, log_prob, *(p.grad for p in model.actor.parameters())])
    for ours, sb3s in zip(*results, strict=True):
        th.testing.assert_close(ours, sb3s, rtol=1e-4, atol=1e-4)
    assert results[0][0].abs().max() <= 1


def test_target_uses_min_over_critics(hopper_dataset):
    model = DASP("MlpPolicy", dataset=hopper_dataset, dasp_alpha=0.0, **SMALL)
    data = model.replay_buffer.sample(8)
    with th.no_grad():  # make the members disagree
        model.critic_target.out.bias[1] += 5.0
    ent_coef = th.tensor(0.3)
    with th.no_grad():
        next_actions, log_prob = model.actor.action_log_prob(data.next_observations)
        q = model.critic_target(data.next_observations, next_actions)
    target = model._target_q(data, next_actions, log_prob, ent_coef)
    expected = data.rewards[:, 0] + model.gamma * (1 - data.dones[:, 0]) * (q.min(0).values - 0.3 * log_prob)
    th.testing.assert_close(target, expected)
    assert not th.allclose(target, data.rewards[:, 0] + model.gamma * (1 - data.dones[:, 0]) * (q[1] - 0.3 * log_prob))


def test_q_values_approach_discounted_returns(chain_dataset):
    gamma, length = 0.8, 5
    model = DASP(
        "MlpPolicy",
        dataset=chain_dataset,
        dasp_alpha=0.0,
        gamma=gamma,
        ent_coef=0.0,
        n_critics=2,
        batch_size=64,
        learning_rate=1e-3,
        policy_kwargs=dict(net_arch=[64, 64]),
        seed=0,
    )
    model.learn(1500)
    t = np.arange(length)
    obs = th.as_tensor(t[:, None] / length, dtype=th.float32)
    actions = th.as_tensor(np.random.default_rng(0).uniform(-1, 1, (length, 1)), dtype=th.float32)
    with th.no_grad():
        q = model.critic(obs, actions).mean(0).numpy()
    returns = (1 - gamma ** (length - t)) / (1 - gamma)
    np.testing.assert_allclose(q, returns, atol=0.25)


def test_same_seed_same_numbers(hopper_dataset):
    params = []
    for _ in range(2):
        model = DASP("MlpPolicy", dataset=hopper_dataset, **SMALL)
        model.learn(30)
        params.append(flat_params(model.policy))
    assert th.equal(*params)


def test_learn_twice_continues(hopper_dataset):
    model = DASP("MlpPolicy", dataset=hopper_dataset, dasp_alpha=0.0, **SMALL)
    model.learn(20)
    model.learn(20, reset_num_timesteps=False)
    assert model.num_timesteps == 40 and model._n_updates == 40


def test_callbacks_logger_schedule_and_progress_bar(hopper_dataset, tmp_path):
    model = DASP(
        "MlpPolicy", dataset=hopper_dataset, dasp_alpha=0.0, learning_rate=LinearSchedule(1e-3, 1e-4, 1.0), **SMALL
    )
    model.set_logger(configure(str(tmp_path / "log"), ["csv", "tensorboard"]))
    eval_cb = EvalCallback(gym.make("Hopper-v5"), eval_freq=20, n_eval_episodes=1, log_path=str(tmp_path / "eval"))
    ckpt_cb = CheckpointCallback(save_freq=20, save_path=str(tmp_path / "ckpt"))
    model.learn(40, callback=[eval_cb, ckpt_cb], log_interval=10, progress_bar=True)
    assert np.load(tmp_path / "eval" / "evaluations.npz")["timesteps"].tolist() == [20, 40]
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["rl_model_20_steps.zip", "rl_model_40_steps.zip"]
    with open(tmp_path / "log" / "progress.csv") as progress:
        columns = next(csv.reader(progress))
    assert {"train/critic_loss", "train/actor_loss", "train/ent_coef", "time/fps"} <= set(columns)
    assert list(tmp_path.glob("log/events.out.tfevents*"))
    assert model.actor.optimizer.param_groups[0]["lr"] < 1e-3


def test_save_load_round_trip(hopper_dataset, tmp_path):
    model = DASP("MlpPolicy", dataset=hopper_dataset, normalize_observations=True, **SMALL)
    model.learn(30)
    model.save(tmp_path / "model")
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        assert "_dataset" not in archive.read("data").decode()
    obs = np.stack([hopper_dataset[0].observations[i] for i in range(5)])
    loaded = DASP.load(tmp_path / "model")
    assert loaded.replay_buffer is None
    for (name, a), (_, b) in zip(model.policy.state_dict().items(), loaded.policy.state_dict().items(), strict=True):
        assert th.equal(a, b), name
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    with pytest.raises(ValueError, match="no dataset"):
        loaded.learn(10)
    resumed = DASP.load(tmp_path / "model", dataset=hopper_dataset)
    resumed.learn(10, reset_num_timesteps=False)
    assert resumed.num_timesteps == 40


def test_normalized_observations_are_saved_and_used(hopper_dataset):
    model = DASP("MlpPolicy", dataset=hopper_dataset, normalize_observations=True, **SMALL)
    mean, std = model.replay_buffer.observation_stats()
    extractor = model.actor.features_extractor
    np.testing.assert_allclose(extractor.obs_mean.numpy(), mean)
    np.testing.assert_allclose(extractor.obs_std.numpy(), std)
    assert th.equal(model.critic.features_extractor.obs_mean, extractor.obs_mean)


@pytest.mark.parametrize("precision", ["fp32", "bf16", "auto"])
def test_precisions_train(hopper_dataset, precision):
    model = DASP("MlpPolicy", dataset=hopper_dataset, precision=precision, **SMALL)
    assert model._precision == resolve_precision(precision, model.device)
    model.learn(20)
    assert all(th.isfinite(p).all() for p in model.policy.parameters())
    assert all(p.dtype == th.float32 for p in model.policy.parameters())


def test_auto_precision_looks_at_the_hardware(monkeypatch):
    import sb3_dasp.common as common

    monkeypatch.setattr(common, "cpu_has_amx", lambda: False)
    assert resolve_precision("auto", th.device("cpu")) == "fp32"
    monkeypatch.setattr(common, "cpu_has_amx", lambda: True)
    assert resolve_precision("auto", th.device("cpu")) == "bf16"
    with pytest.raises(ValueError, match="fp16"):
        resolve_precision("fp16", th.device("cpu"))


# bad input: each raises a clear error before any training


def test_unknown_local_dataset():
    with pytest.raises(DatasetNotFoundError, match="nope/none/nothing-v0.*collect"):
        DASP("MlpPolicy", dataset="nope/none/nothing-v0", download=False)


def test_unreachable_remote_fails_fast(monkeypatch):
    monkeypatch.setenv("HF_ENDPOINT", "https://127.0.0.1:1")
    with pytest.raises(DatasetNotFoundError, match="cannot be reached.*minari download"):
        DASP("MlpPolicy", dataset="mujoco/hopper/medium-v0")


def test_discrete_actions_rejected():
    dataset = collect("CartPole-v1", "test/cartpole/random-v0", n_steps=50)
    with pytest.raises(ValueError, match="Discrete.*continuous Box"):
        DASP("MlpPolicy", dataset=dataset)
    with pytest.raises(ValueError, match="continuous Box"):
        DASP("MlpPolicy", gym.make("CartPole-v1"))


def test_dict_actions_rejected():
    space = gym.spaces.Dict({"a": gym.spaces.Box(-1, 1, (1,), np.float32)})
    episode = EpisodeBuffer(
        observations=np.zeros((3, 1), dtype=np.float32),
        actions={"a": np.zeros((2, 1), dtype=np.float32)},
        rewards=np.zeros(2),
        terminations=np.array([False, True]),
        truncations=np.array([False, False]),
    )
    dataset = minari.create_dataset_from_buffers(
        "test/dict/random-v0",
        [episode],
        action_space=space,
        observation_space=gym.spaces.Box(-1, 1, (1,), np.float32),
    )
    with pytest.raises(ValueError, match="Dict.*continuous Box"):
        DASP("MlpPolicy", gym.make("ToyChain-v0"), dataset=dataset)


@pytest.mark.parametrize("field", ["observations", "actions", "rewards"])
def test_nan_or_inf_rejected(field):
    values = dict(
        observations=np.zeros((4, 1), dtype=np.float32),
        actions=np.zeros((3, 1), dtype=np.float32),
        rewards=np.zeros(3),
    )
    values[field][1] = np.inf if field == "rewards" else np.nan
    episode = EpisodeBuffer(terminations=np.array([False, False, True]), truncations=np.zeros(3, bool), **values)
    dataset = minari.create_dataset_from_buffers("test/chain/nan-v0", [episode], env=gym.make("ToyChain-v0").spec)
    with pytest.raises(ValueError, match=f"NaN or inf in field {field!r} of episode 0"):
        DASP("MlpPolicy", dataset=dataset)


def test_empty_dataset_rejected(chain_dataset):
    empty = chain_dataset.filter_episodes(lambda episode: False)
    with pytest.raises(ValueError, match="holds no transition"):
        DASP("MlpPolicy", dataset=empty)


def test_spaces_must_match(hopper_dataset):
    with pytest.raises(ValueError, match=r"observation space Box.*\(3,\).*does not match.*\(11,\)"):
        DASP("MlpPolicy", gym.make("Pendulum-v1"), dataset=hopper_dataset)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(dasp_alpha=-1.0), "dasp_alpha=-1.0"),
        (dict(state_noise=-0.1), "state_noise"),
        (dict(dasp_tau="median"), "dasp_tau='median'"),
        (dict(n_critics=3, policy_kwargs=dict(n_critics=4)), "n_critics=3 disagrees"),
        (dict(precision="fp8"), "precision='fp8'"),
    ],
)
def test_bad_arguments(hopper_dataset, kwargs, match):
    with pytest.raises(ValueError, match=match):
        DASP("MlpPolicy", dataset=hopper_dataset, **kwargs)


@pytest.mark.parametrize("out_features", [1, 4])  # the broadcast product and the matmul input gradient
def test_float32_head_matches_autograd(out_features):
    th.manual_seed(0)
    layer = EnsembleLinear(3, 8, out_features)
    x = th.randn(3, 5, 8).bfloat16().requires_grad_(True)
    out = layer.forward_fp32(x)
    assert out.dtype == th.float32
    grads = th.autograd.grad(out.square().sum(), [x, layer.weight, layer.bias])
    x_ref = x.detach().float().requires_grad_(True)
    ref = th.baddbmm(layer.bias, x_ref, layer.weight)
    ref_grads = th.autograd.grad(ref.square().sum(), [x_ref, layer.weight, layer.bias])
    th.testing.assert_close(out, ref)
    assert grads[0].dtype == th.bfloat16
    th.testing.assert_close(grads[0].float(), ref_grads[0], atol=1e-2, rtol=1e-2)
    for grad, ref_grad in zip(grads[1:], ref_grads[1:], strict=True):
        th.testing.assert_close(grad, ref_grad)
