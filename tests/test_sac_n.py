"""The SAC-N core every algorithm shares: critic ensemble, actor, TD target, precision, and the datasets and spaces
it refuses."""

from __future__ import annotations

import gymnasium as gym
import minari
import numpy as np
import pytest
import torch as th
from minari.data_collector import EpisodeBuffer
from stable_baselines3.sac.policies import Actor

from sb3_dasp import SACN
from sb3_dasp.common import precision
from sb3_dasp.common.ensemble import EnsembleLinear
from sb3_dasp.common.precision import resolve_precision
from sb3_dasp.datasets import DatasetNotFoundError
from tests.helpers import SMALL, collect


def test_critic_ensemble_is_one_batched_module(hopper_dataset):
    model = SACN("MlpPolicy", dataset=hopper_dataset, n_critics=7, seed=0)
    layers = [m for m in model.critic.modules() if isinstance(m, EnsembleLinear)]
    shapes = [(7, 14, 256), (7, 256, 256), (7, 256, 256), (7, 256, 1)]  # 3 x 256, the RORL and DASP code's
    assert [tuple(layer.weight.shape) for layer in layers] == shapes
    obs, actions = th.zeros(5, 11), th.zeros(5, 3)
    assert model.critic(obs, actions).shape == (7, 5)
    per_member = th.zeros(7, 5, 3)
    per_member[2] = 0.5  # one action set per member: member 2 alone sees other actions
    q_shared, q_members = model.critic(obs, actions), model.critic(obs, per_member)
    th.testing.assert_close(q_members[[0, 1, 3, 4, 5, 6]], q_shared[[0, 1, 3, 4, 5, 6]])
    assert not th.allclose(q_members[2], q_shared[2])
    assert [m.out_features for m in model.actor.latent_pi if isinstance(m, th.nn.Linear)] == [256, 256, 256]


def test_policy_kwargs_shape_actor_and_critics_as_in_sb3(hopper_dataset):
    kwargs = dict(
        net_arch=dict(pi=[16], qf=[24, 8]),
        activation_fn=th.nn.Tanh,
        share_features_extractor=True,
        optimizer_class=th.optim.SGD,
    )
    model = SACN("MlpPolicy", dataset=hopper_dataset, precision="fp32", **{**SMALL, "policy_kwargs": kwargs})
    layers = [m for m in model.critic.modules() if isinstance(m, EnsembleLinear)]
    assert [tuple(layer.weight.shape) for layer in layers] == [(2, 14, 24), (2, 24, 8), (2, 8, 1)]
    assert [m.out_features for m in model.actor.latent_pi if isinstance(m, th.nn.Linear)] == [16]
    assert any(isinstance(m, th.nn.Tanh) for m in model.actor.latent_pi)
    obs, actions = th.randn(4, 11), th.rand(4, 3) * 2 - 1
    model.policy.set_observation_stats(np.zeros(11), np.ones(11))  # the extractor is then the identity
    x = th.cat([obs, actions], dim=-1).expand(2, -1, -1)
    for layer in layers[:-1]:
        x = th.tanh(x @ layer.weight + layer.bias)
    th.testing.assert_close(model.critic(obs, actions), (x @ layers[-1].weight + layers[-1].bias).squeeze(-1))
    assert model.critic.features_extractor is model.actor.features_extractor
    assert all(isinstance(opt, th.optim.SGD) for opt in (model.actor.optimizer, model.critic.optimizer))


def test_gsde_only_policy_arguments_are_warned_about(hopper_dataset):
    with pytest.warns(UserWarning, match=r"log_std_init=-1, clip_mean=3.0: they shape gSDE's exploration noise only"):
        SACN("MlpPolicy", dataset=hopper_dataset, **{**SMALL, "policy_kwargs": dict(log_std_init=-1, clip_mean=3.0)})
    with pytest.warns(UserWarning, match=r"use_expln=True: they shape gSDE's exploration noise only"):
        SACN("MlpPolicy", dataset=hopper_dataset, **{**SMALL, "policy_kwargs": dict(use_expln=True)})


def test_actor_samples_as_sb3_squashed_gaussian(hopper_dataset):
    model = SACN("MlpPolicy", dataset=hopper_dataset, **SMALL)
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
    model = SACN("MlpPolicy", dataset=hopper_dataset, **SMALL)
    batch = model._sample_batch(8)
    data = batch.data
    with th.no_grad():  # make the members disagree
        model.critic_target.out.bias[1] += 5.0
    batch.ent_coef = th.tensor(0.3)
    next_actions, log_prob = batch.next_actions, batch.next_log_prob
    with th.no_grad():
        q = model.critic_target(data.next_observations, next_actions)
    target = model._target_q(batch)
    expected = data.rewards[:, 0] + model.gamma * (1 - data.dones[:, 0]) * (q.min(0).values - 0.3 * log_prob)
    th.testing.assert_close(target, expected)
    assert not th.allclose(target, data.rewards[:, 0] + model.gamma * (1 - data.dones[:, 0]) * (q[1] - 0.3 * log_prob))


def test_q_values_approach_discounted_returns(chain_dataset):
    gamma, length = 0.8, 5
    model = SACN(
        "MlpPolicy",
        dataset=chain_dataset,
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


def test_auto_precision_looks_at_the_hardware(monkeypatch):
    monkeypatch.setattr(precision, "cpu_has_amx", lambda: False)
    assert resolve_precision("auto", th.device("cpu")) == "fp32"
    monkeypatch.setattr(precision, "cpu_has_amx", lambda: True)
    assert resolve_precision("auto", th.device("cpu")) == "bf16"
    with pytest.raises(ValueError, match="fp16"):
        resolve_precision("fp16", th.device("cpu"))
    for supported, auto in ((True, "bf16"), (False, "fp32")):  # a GPU (none is needed: only its answer is asked)
        monkeypatch.setattr(th.cuda, "is_bf16_supported", lambda supported=supported: supported)
        assert resolve_precision("auto", th.device("cuda")) == auto
    with pytest.raises(ValueError, match="precision='bf16' on cuda, a GPU without bf16 support: pass precision='fp32'"):
        resolve_precision("bf16", th.device("cuda"))  # before any work, not at the first autocast


# bad input: each raises a clear error before any training


def test_unknown_local_dataset():
    with pytest.raises(DatasetNotFoundError, match="nope/none/nothing-v0.*collect"):
        SACN("MlpPolicy", dataset="nope/none/nothing-v0", download=False)


def test_unreachable_remote_fails_with_a_clear_error(monkeypatch):
    monkeypatch.setenv("HF_ENDPOINT", "https://127.0.0.1:1")
    with pytest.raises(DatasetNotFoundError, match="cannot be reached.*minari download"):
        SACN("MlpPolicy", dataset="mujoco/hopper/medium-v0")


def test_set_dataset_downloads_only_when_asked(point_dataset, monkeypatch):
    monkeypatch.setenv("HF_ENDPOINT", "https://127.0.0.1:1")
    model = SACN("MlpPolicy", dataset=point_dataset, n_critics=2, batch_size=16)
    with pytest.raises(DatasetNotFoundError, match="cannot be reached.*minari download"):
        model.set_dataset("mujoco/hopper/medium-v0")
    with pytest.raises(DatasetNotFoundError) as refused:
        model.set_dataset("mujoco/hopper/medium-v0", download=False)
    assert "cannot be reached" not in str(refused.value)  # no attempt at the remote
    assert model.dataset_id == point_dataset.id  # the model keeps its dataset


def test_load_downloads_only_when_asked(point_dataset, tmp_path, monkeypatch):
    monkeypatch.setenv("HF_ENDPOINT", "https://127.0.0.1:1")
    SACN("MlpPolicy", dataset=point_dataset, n_critics=2, batch_size=16).save(tmp_path / "model")
    with pytest.raises(DatasetNotFoundError) as refused:
        SACN.load(tmp_path / "model", dataset="mujoco/hopper/medium-v0", download=False)
    assert "cannot be reached" not in str(refused.value)
    with pytest.raises(DatasetNotFoundError, match="cannot be reached"):
        SACN.load(tmp_path / "model", dataset="mujoco/hopper/medium-v0")


def test_discrete_actions_rejected():
    dataset = collect("CartPole-v1", "test/cartpole/random-v0", n_steps=50)
    with pytest.raises(ValueError, match="Discrete.*the package's algorithms need a continuous Box"):
        SACN("MlpPolicy", dataset=dataset)  # the message names no other algorithm than the one used
    with pytest.raises(ValueError, match="continuous Box"):
        SACN("MlpPolicy", gym.make("CartPole-v1"))


def test_dict_observation_env_rejected_with_the_fix():
    env = gym.wrappers.TransformObservation(
        gym.make("ToyChain-v0"), lambda obs: {"x": obs}, gym.spaces.Dict({"x": gym.spaces.Box(0, 1, (1,))})
    )
    with pytest.raises(ValueError, match=r"SACN's MlpPolicy needs a Box observation space, .*FlattenObservation"):
        SACN("MlpPolicy", env)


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
        SACN("MlpPolicy", gym.make("ToyChain-v0"), dataset=dataset)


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
        SACN("MlpPolicy", dataset=dataset)


def test_empty_dataset_rejected(chain_dataset):
    empty = chain_dataset.filter_episodes(lambda episode: False)
    with pytest.raises(ValueError, match="holds no transition"):
        SACN("MlpPolicy", dataset=empty)


def test_no_data_and_a_dataset_id_as_env_are_refused():
    with pytest.raises(ValueError, match="SACN got neither env nor dataset: pass dataset="):
        SACN("MlpPolicy")
    with pytest.raises(
        ValueError,
        match="env='mujoco/hopper/medium-v0' looks like a Minari dataset id.*"
        "pass it as dataset='mujoco/hopper/medium-v0'",
    ):
        SACN("MlpPolicy", "mujoco/hopper/medium-v0")


def test_spaces_must_match(hopper_dataset):
    with pytest.raises(ValueError, match=r"observation space Box.*\(3,\).*does not match.*\(11,\)"):
        SACN("MlpPolicy", gym.make("Pendulum-v1"), dataset=hopper_dataset)


def test_the_env_must_be_the_datasets_by_id(hopper_dataset, tmp_path):
    """Walker2d and HalfCheetah share their spaces: the ids tell their data apart."""
    cheetah = collect("HalfCheetah-v5", "test/halfcheetah/random-v0", n_steps=40)
    match = "The env 'Walker2d-v5' is not the environment 'HalfCheetah-v5' dataset 'test/halfcheetah/random-v0' was"
    with pytest.raises(ValueError, match=match):
        SACN("MlpPolicy", "Walker2d-v5", dataset=cheetah, **SMALL)
    with pytest.warns(UserWarning, match="'Hopper-v4' is another version of 'Hopper-v5'"):
        SACN("MlpPolicy", "Hopper-v4", dataset=hopper_dataset, **SMALL)
    model = SACN("MlpPolicy", "Walker2d-v5", **SMALL)  # no dataset yet: set_dataset checks it
    with pytest.raises(ValueError, match="The env 'Walker2d-v5' is not the environment 'HalfCheetah-v5'"):
        model.set_dataset(cheetah)
    assert model.replay_buffer is None
    on_cheetah = SACN("MlpPolicy", dataset=cheetah, **SMALL)  # and set_env, once the model has its dataset
    with pytest.raises(ValueError, match="The env 'Walker2d-v5' is not the environment 'HalfCheetah-v5'"):
        on_cheetah.set_env(gym.make("Walker2d-v5"))
    on_cheetah.set_env(gym.make("HalfCheetah-v5"))
    on_cheetah.save(tmp_path / "cheetah")  # a loaded model without its dataset checks the env by the saved ids
    with pytest.raises(ValueError, match="'Walker2d-v5' is not the environment 'HalfCheetah-v5' dataset 'test/"):
        SACN.load(tmp_path / "cheetah", env=gym.make("Walker2d-v5"))
    loaded = SACN.load(tmp_path / "cheetah")
    assert loaded.dataset_env_id == "HalfCheetah-v5"
    with pytest.raises(ValueError, match="The env 'Walker2d-v5' is not the environment 'HalfCheetah-v5'"):
        loaded.set_env(gym.make("Walker2d-v5"))
    SACN.load(tmp_path / "cheetah", env=gym.make("HalfCheetah-v5")).set_dataset(cheetah)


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


def test_a_cuda_device_without_a_gpu_is_refused(hopper_dataset, tmp_path, monkeypatch):
    SACN("MlpPolicy", dataset=hopper_dataset, **SMALL).save(tmp_path / "model")
    monkeypatch.setattr(th.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="device='cuda': no CUDA GPU is available here; pass device='auto'"):
        SACN("MlpPolicy", dataset=hopper_dataset, device="cuda", **SMALL)
    with pytest.raises(ValueError, match="device='cuda:1': no CUDA GPU"):
        SACN.load(tmp_path / "model", device="cuda:1")
    assert SACN.load(tmp_path / "model", device="auto").device.type == "cpu"
    with pytest.raises(ValueError, match="device='gpu' is not a device: pass 'auto', 'cpu'"):
        SACN("MlpPolicy", dataset=hopper_dataset, device="gpu", **SMALL)
