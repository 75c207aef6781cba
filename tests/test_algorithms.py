"""Conformance of every algorithm of the package (SACN, EDAC, RORL, DASP): offline learning, seeding, save/load,
policy-only load, SB3's machinery, and the arguments each refuses."""

from __future__ import annotations

import csv
import json
import re
import zipfile
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback, StopTrainingOnMaxEpisodes
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import configure
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.utils import LinearSchedule
from stable_baselines3.common.vec_env import VecNormalize
from stable_baselines3.sac.policies import SACPolicy

from sb3_dasp import DASP, EDAC, RORL, SACN
from sb3_dasp.common import precision as precision_module
from sb3_dasp.common.buffers import OfflineReplayBuffer
from sb3_dasp.common.offline_sac import NonFiniteTrainingError, OfflineSAC
from sb3_dasp.common.policies import NormalizedFlattenExtractor, OfflineActor, OfflineSACPolicy
from tests.helpers import HOPPER_REFS, SMALL, collect, flat_params

#: Tiny settings of each algorithm (two perturbations per state for the RORL terms).
ALGOS: dict[type[OfflineSAC], dict[str, Any]] = {
    SACN: SMALL,
    EDAC: SMALL,
    RORL: {**SMALL, "num_samples": 2},
    DASP: {**SMALL, "num_samples": 2, "dasp_pretrain_steps": 20},
}
algos = pytest.mark.parametrize("algo", list(ALGOS), ids=lambda algo: algo.__name__)


class StepCounter(gym.Wrapper):
    """Counts env.step calls."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.n_steps = 0

    def step(self, action):
        self.n_steps += 1
        return super().step(action)


def make(algo: type[OfflineSAC], dataset: Any, **kwargs: Any) -> OfflineSAC:
    return algo("MlpPolicy", dataset=dataset, **{**ALGOS[algo], **kwargs})


@algos
def test_log_std_is_clamped_to_its_bounds_and_they_are_saved(algo, hopper_dataset, tmp_path):
    """The actor's log std lies in ``log_std_bounds`` ((-5, 2) by default, the RORL code's), and a loaded model
    keeps the bounds it was trained with."""
    model = make(algo, hopper_dataset)
    assert model.policy.actor.log_std_bounds == (-5.0, 2.0)
    model = make(algo, hopper_dataset, policy_kwargs=dict(net_arch=[32, 32], log_std_bounds=(-1.0, 0.5)))
    obs = th.as_tensor(hopper_dataset.sample_episodes(1)[0].observations[:8], dtype=th.float32)
    for bias, expected in ((-30.0, -1.0), (30.0, 0.5)):
        with th.no_grad():
            model.policy.actor.log_std.bias.fill_(bias)
        _, log_std, _ = model.policy.actor.get_action_dist_params(obs)
        assert th.all(log_std == expected)
    model.save(tmp_path / "model")
    loaded = algo.load(tmp_path / "model")
    assert loaded.policy.actor.log_std_bounds == (-1.0, 0.5)
    _, log_std, _ = loaded.policy.actor.get_action_dist_params(obs)
    assert th.all(log_std == 0.5)
    model.policy.actor.save(tmp_path / "actor.pth")  # SB3's policy-only save: the bounds are a constructor argument
    assert OfflineActor.load(tmp_path / "actor.pth").log_std_bounds == (-1.0, 0.5)


@algos
def test_authors_initialisation_and_it_is_saved(algo, hopper_dataset, tmp_path):
    """``weight_init="authors"`` initialises as the RORL and DASP code (hidden biases 0.1, actor hidden weights
    within 1/sqrt(out), small uniform output layers); the default is PyTorch's, and a loaded model keeps the
    choice."""
    default = make(algo, hopper_dataset, policy_kwargs=dict(net_arch=[32, 32]))
    assert default.policy.weight_init == "pytorch"
    assert not th.all(default.critic.hidden[0].bias == 0.1)
    model = make(algo, hopper_dataset, policy_kwargs=dict(net_arch=[32, 32], weight_init="authors"))
    actor, critic = model.policy.actor, model.critic
    hidden = [layer for layer in actor.latent_pi if isinstance(layer, th.nn.Linear)]
    assert [layer.in_features for layer in hidden] == [11, 32]
    for layer in hidden:
        assert th.all(layer.bias == 0.1)
        assert layer.weight.abs().max() <= 1 / np.sqrt(layer.out_features)
    # the first layer draws within 1/sqrt(32), well inside nn.Linear's 1/sqrt(11)
    assert hidden[0].weight.abs().max() > 0.5 / np.sqrt(32)
    for head in (actor.mu, actor.log_std):
        assert 0 < head.weight.abs().max() <= 1e-3 and head.bias.abs().max() <= 1e-3
    for layer in critic.hidden:
        assert th.all(layer.bias == 0.1)
        assert layer.weight.abs().max() <= 1 / np.sqrt(layer.weight.shape[1])
    assert 0 < critic.out.weight.abs().max() <= 3e-3 and critic.out.bias.abs().max() <= 3e-3
    assert th.equal(flat_params(critic), flat_params(model.critic_target))
    model.learn(5)
    model.save(tmp_path / "model")
    loaded = algo.load(tmp_path / "model")
    assert loaded.policy.weight_init == "authors"
    assert th.equal(flat_params(loaded.actor), flat_params(model.actor))


@algos
def test_learn_is_offline_and_changes_the_policy(algo, hopper_dataset):
    env = StepCounter(gym.make("Hopper-v5"))
    model = algo("MlpPolicy", env, dataset=hopper_dataset, **ALGOS[algo])
    before = flat_params(model.actor).clone(), flat_params(model.critic).clone()
    model.learn(30)
    assert env.n_steps == 0
    assert model.num_timesteps == 30 and model._n_updates == 30
    assert not th.equal(before[0], flat_params(model.actor)) and not th.equal(before[1], flat_params(model.critic))
    assert all(th.isfinite(value) for value in model._train_stats.values())


@algos
def test_env_is_recovered_from_the_dataset(algo, hopper_dataset):
    model = make(algo, "test/hopper/random-v0")
    assert model.get_env().get_attr("spec")[0].id == "Hopper-v5"  # recovered from the dataset
    assert model.observation_space.shape == hopper_dataset.observation_space.shape


@algos
def test_same_seed_same_numbers(algo, hopper_dataset):
    params = []
    for _ in range(2):
        model = make(algo, hopper_dataset)
        model.learn(20)
        params.append(flat_params(model.policy))
    assert th.equal(*params)
    other = make(algo, hopper_dataset, seed=1)
    other.learn(20)
    assert not th.equal(params[0], flat_params(other.policy))


@algos
def test_learn_twice_continues(algo, hopper_dataset):
    model = make(algo, hopper_dataset)
    model.learn(10)
    model.learn(10, reset_num_timesteps=False)
    assert model.num_timesteps == 20 and model._n_updates == 20


@algos
def test_a_stopped_run_continues_as_if_never_stopped(algo, hopper_dataset, tmp_path):
    # a run checkpointed at step 10 and left alone, against the checkpoint loaded in a fresh process state
    model = make(algo, hopper_dataset, normalize_observations=True)
    model.learn(20, callback=CheckpointCallback(save_freq=10, save_path=str(tmp_path)))
    th.manual_seed(123)  # whatever the streams are when the stopped run is picked up
    np.random.seed(123)
    resumed = algo.load(tmp_path / "rl_model_10_steps.zip", dataset=hopper_dataset)
    resumed.learn(10, reset_num_timesteps=False)
    assert resumed.num_timesteps == 20
    assert th.equal(flat_params(resumed.policy), flat_params(model.policy))
    # a new run from a loaded model draws from the streams as they are, and the saved ones are used once
    fresh = algo.load(tmp_path / "rl_model_10_steps.zip", dataset=hopper_dataset)
    fresh.learn(10)
    assert not th.equal(flat_params(fresh.policy), flat_params(model.policy))
    assert resumed._random_states is None and fresh._random_states is None and model._random_states is None


def test_a_seed_set_after_load_replaces_the_saved_streams(hopper_dataset, tmp_path):
    model = make(RORL, hopper_dataset)
    model.learn(5)
    model.save(tmp_path / "model")
    runs = {}
    for name, seed in (("saved", None), ("none", None), ("seed 7", 7), ("seed 7 again", 7), ("load seed 7", 7)):
        if name == "load seed 7":  # load(seed=...) seeds as set_random_seed does
            loaded = RORL.load(tmp_path / "model", dataset=hopper_dataset, seed=seed)
        else:
            loaded = RORL.load(tmp_path / "model", dataset=hopper_dataset)
            if name != "saved":
                loaded.set_random_seed(seed)  # None: no seeding, the zip's streams stay
        loaded.learn(5, reset_num_timesteps=False)
        runs[name] = flat_params(loaded.policy)
    assert th.equal(runs["seed 7"], runs["seed 7 again"]) and not th.equal(runs["seed 7"], runs["saved"])
    assert th.equal(runs["load seed 7"], runs["seed 7"]) and th.equal(runs["none"], runs["saved"])


def test_a_loaded_model_saved_again_keeps_the_streams_it_was_saved_with(hopper_dataset, tmp_path):
    model = make(RORL, hopper_dataset)
    model.learn(5)
    model.save(tmp_path / "first")
    model.learn(5, reset_num_timesteps=False)  # the run left alone
    loaded = RORL.load(tmp_path / "first", dataset=hopper_dataset)
    loaded.save(tmp_path / "again")  # not trained since it was loaded: the first zip's streams are still its own
    again = RORL.load(tmp_path / "again", dataset=hopper_dataset)
    for continued in (loaded, again):
        continued.learn(5, reset_num_timesteps=False)
        assert th.equal(flat_params(continued.policy), flat_params(model.policy))


@pytest.mark.parametrize(
    ("callback", "match"),
    [
        (lambda path: CheckpointCallback(5, str(path), save_replay_buffer=True), r"save_replay_buffer=True\): SACN"),
        (lambda path: StopTrainingOnMaxEpisodes(3), "StopTrainingOnMaxEpisodes: SACN trains offline"),
        (  # inside an evaluation's callback, too
            lambda path: [EvalCallback(gym.make("Hopper-v5"), callback_after_eval=StopTrainingOnMaxEpisodes(3))],
            "StopTrainingOnMaxEpisodes",
        ),
    ],
)
def test_callbacks_that_need_rollouts_are_refused_before_the_first_step(hopper_dataset, tmp_path, callback, match):
    model = make(SACN, hopper_dataset).learn(3)
    with pytest.raises(ValueError, match=match):
        model.learn(10, callback=callback(tmp_path))
    assert model.num_timesteps == 3 and not any(tmp_path.iterdir())  # the trained model's count is kept


@algos
def test_callbacks_logger_and_schedule_with_a_progress_bar(algo, hopper_dataset, tmp_path):
    model = make(algo, hopper_dataset, learning_rate=LinearSchedule(1e-3, 1e-4, 1.0))
    model.set_logger(configure(str(tmp_path / "log"), ["csv", "tensorboard"]))
    eval_cb = EvalCallback(gym.make("Hopper-v5"), eval_freq=10, n_eval_episodes=1, log_path=str(tmp_path / "eval"))
    ckpt_cb = CheckpointCallback(save_freq=10, save_path=str(tmp_path / "ckpt"))
    model.learn(20, callback=[eval_cb, ckpt_cb], log_interval=10, progress_bar=True)
    assert np.load(tmp_path / "eval" / "evaluations.npz")["timesteps"].tolist() == [10, 20]
    assert sorted(p.name for p in (tmp_path / "ckpt").iterdir()) == ["rl_model_10_steps.zip", "rl_model_20_steps.zip"]
    with open(tmp_path / "log" / "progress.csv") as progress:
        columns = set(next(csv.reader(progress)))
    assert {"train/critic_loss", "train/actor_loss", "train/td_loss", "train/policy_loss", "time/fps"} <= columns
    assert list(tmp_path.glob("log/events.out.tfevents*"))
    # as in SB3's off-policy loop, the last step trains at the schedule's end value (progress remaining 0)
    assert model.actor.optimizer.param_groups[0]["lr"] == pytest.approx(1e-4)


def test_learn_names_its_tensorboard_run_and_refuses_a_log_interval_below_one(hopper_dataset, tmp_path):
    model = make(SACN, hopper_dataset, tensorboard_log=str(tmp_path))
    model.learn(2)
    model.learn(2, tb_log_name="mine")
    assert sorted(path.name for path in tmp_path.iterdir()) == ["SACN_1", "mine_1"]  # the class name by default
    for bad in (0, 2.5, True, "10"):
        with pytest.raises(ValueError, match=f"log_interval={bad!r} must be an integer >= 1"):
            model.learn(2, log_interval=bad)
    for name in ("reset_num_timesteps", "progress_bar"):  # "False" would count as true
        with pytest.raises(ValueError, match=f"{name}='False' must be True or False"):
            model.learn(2, **{name: "False"})
    with pytest.raises(ValueError, match="download='no' must be True or False"):
        model.set_dataset(hopper_dataset, download="no")
    model.save(tmp_path / "model")
    with pytest.raises(ValueError, match="download='no' must be True or False"):
        SACN.load(tmp_path / "model", dataset=hopper_dataset, download="no")


def test_a_given_target_entropy_is_learned_toward(hopper_dataset):
    """The entropy coefficient rises when the target is above the policy's entropy and falls when it is below."""
    coefficients = {}
    for target in (-100.0, 100.0):
        model = make(SACN, hopper_dataset, target_entropy=target, learning_rate=1e-2)
        assert model.target_entropy == target
        model.learn(5)
        coefficients[target] = model.log_ent_coef.exp().item()
    assert coefficients[-100.0] < 1.0 < coefficients[100.0]  # SB3's learned coefficient starts at 1


def test_adam_is_fused_unless_optimizer_kwargs_are_given(hopper_dataset):
    model = make(SACN, hopper_dataset)
    assert model.actor.optimizer.defaults["fused"] and model.critic.optimizer.defaults["fused"]
    given = make(SACN, hopper_dataset, policy_kwargs=dict(net_arch=[32, 32], optimizer_kwargs=dict(eps=1e-5)))
    assert not given.actor.optimizer.defaults["fused"] and given.actor.optimizer.defaults["eps"] == 1e-5


@algos
def test_save_load_round_trip(algo, hopper_dataset, tmp_path):
    model = make(algo, hopper_dataset, normalize_observations=True)
    model.learn(20)
    model.save(tmp_path / "model")
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        assert "_dataset" not in archive.read("data").decode()
        files = set(archive.namelist())
    # the DASP model (and its optimizer) travels in DASP's zip only
    assert ("policy.dasp_model.optimizer.pth" in files) == (algo is DASP)
    obs = np.stack([hopper_dataset[0].observations[i] for i in range(5)])
    loaded = algo.load(tmp_path / "model")
    assert type(loaded) is algo and loaded.replay_buffer is None and loaded.dataset_id == hopper_dataset.id
    for (name, a), (_, b) in zip(model.policy.state_dict().items(), loaded.policy.state_dict().items(), strict=True):
        assert th.equal(a, b), name
    assert not any("dasp_model" in name for name in loaded.policy.state_dict()) or algo is DASP
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    for name in ("n_critics", "gamma", "tau", "batch_size"):
        assert getattr(loaded, name) == getattr(model, name)
    with pytest.raises(ValueError, match="no dataset"):
        loaded.learn(10)
    resumed = algo.load(tmp_path / "model", dataset=hopper_dataset)
    resumed.learn(10, reset_num_timesteps=False)
    assert resumed.num_timesteps == 30


def test_save_passes_exclude_and_include_on_to_sb3(hopper_dataset, tmp_path):
    model = make(SACN, hopper_dataset)
    model.save(tmp_path / "model", exclude=["gamma"], include=["_train_stats"])
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        data = json.loads(archive.read("data"))
    assert "gamma" not in data and "_train_stats" in data and "tau" in data


@algos
def test_saved_arguments_are_restored(algo, hopper_dataset, tmp_path):
    own = {
        SACN: {"gamma": 0.9, "tau": 0.01},
        EDAC: {"eta": 0.5},
        RORL: {"q_ood_reg": 0.25},
        DASP: {"dasp_alpha": 3.0, "q_ood_reg": 0.25},
    }
    settings = {"gamma": 0.9, **own[algo]}  # not the defaults: a loaded default would pass unsaved
    model = make(algo, hopper_dataset, **settings)
    model.save(tmp_path / "model")
    loaded = algo.load(tmp_path / "model")
    for name, value in settings.items():
        assert getattr(loaded, name) == value
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        data = json.loads(archive.read("data"))
    assert all(name in data for name in settings)


@algos
def test_normalized_observations_are_saved_and_used(algo, hopper_dataset):
    model = make(algo, hopper_dataset, normalize_observations=True)
    mean, std = model.replay_buffer.observation_stats()
    extractor = model.actor.features_extractor
    np.testing.assert_allclose(extractor.obs_mean.numpy(), mean)
    np.testing.assert_allclose(extractor.obs_std.numpy(), std)
    assert th.equal(model.critic.features_extractor.obs_mean, extractor.obs_mean)


@pytest.mark.parametrize(("env_id", "scale"), [("ToyChainGrid-v0", 1.0), ("ToyChainImage-v0", 1 / 255)])
def test_normalized_observations_of_any_shape(env_id, scale):
    """Observations of more than one dimension are normalised per element of the flattened observation, images on
    the scale SB3's preprocessing gives the networks (divided by 255)."""
    dataset = collect(env_id, f"test/{env_id.lower()}/random-v0", n_steps=60)
    model = SACN("MlpPolicy", dataset=dataset, normalize_observations=True, **SMALL)
    observations = np.concatenate([episode.observations[:-1] for episode in dataset.iterate_episodes()])
    expected = (observations.astype(np.float64) * scale).reshape(len(observations), -1)
    extractor = model.actor.features_extractor
    np.testing.assert_allclose(extractor.obs_mean.numpy(), expected.mean(0), rtol=1e-5)
    np.testing.assert_allclose(extractor.obs_std.numpy(), np.maximum(expected.std(0), 1e-3), rtol=1e-5)
    model.learn(3)
    assert model.predict(observations[:2])[0].shape == (2, 1)


def test_perturbing_algorithms_refuse_observations_of_more_than_one_dimension():
    """RORL's terms perturb state vectors and DASP's model predicts them: other shapes are refused when the model is
    made, naming the fix; RORL with those terms off is SACN and takes them."""
    dataset = collect("ToyChainGrid-v0", "test/toychaingrid-v0/random-v0", n_steps=60)
    with pytest.raises(ValueError, match=r"RORL's terms policy_smooth_reg, q_smooth_reg, q_ood_reg perturb .*\(2, 3\)"):
        make(RORL, dataset)
    with pytest.raises(ValueError, match=r"DASP's model predicts the next state vector, .* shape \(2, 3\)"):
        make(DASP, dataset, dasp_alpha=0.0, dasp_critic_lambda=0.0)
    off = dict(policy_smooth_reg=0.0, q_smooth_reg=0.0, q_ood_reg=0.0)
    make(RORL, dataset, **off).learn(2)


def test_channel_last_images_are_refused_with_the_fix():
    dataset = collect("ToyChainImageHWC-v0", "test/toychainimagehwc-v0/random-v0", n_steps=60)
    with pytest.raises(ValueError, match=r"channel-last images .* collect the images channel-first"):
        make(SACN, dataset)


@algos
def test_networks_without_hidden_layers_train(algo, hopper_dataset):
    """net_arch=[] (linear actor and critics), which SB3's SAC takes."""
    model = make(algo, hopper_dataset, policy_kwargs=dict(net_arch=[]))
    model.learn(3)
    assert model.critic(th.zeros(4, 11), th.zeros(4, 3)).shape == (2, 4)


def test_a_trained_model_keeps_its_normalisation_statistics_on_another_dataset(hopper_dataset):
    """A model that has not trained takes a new dataset's statistics; a trained one keeps those its networks learned
    with, also after a learn() that counted from zero again (learn(0) resets num_timesteps)."""
    other = collect("Hopper-v5", "test/hopper/other-v0", n_steps=300, seed=7, **HOPPER_REFS)
    other_mean = OfflineReplayBuffer.from_dataset(other).observation_stats()[0]
    fresh = make(SACN, hopper_dataset, normalize_observations=True)
    fresh.set_dataset(other)
    np.testing.assert_allclose(fresh.actor.features_extractor.obs_mean.numpy(), other_mean)
    model = make(SACN, hopper_dataset, normalize_observations=True)
    trained_with = model.actor.features_extractor.obs_mean.clone()
    assert not th.allclose(trained_with, th.as_tensor(other_mean))
    model.learn(5)
    model.learn(0)
    assert model.num_timesteps == 0
    model.set_dataset(other)
    assert model.replay_buffer is not None and model.replay_buffer.size() == other.total_steps
    assert th.equal(model.actor.features_extractor.obs_mean, trained_with)
    assert th.equal(model.critic.features_extractor.obs_mean, trained_with)


@pytest.mark.parametrize("precision", ["fp32", "bf16", "auto"])
@pytest.mark.parametrize("algo", [EDAC, DASP], ids=lambda algo: algo.__name__)
def test_precisions_train(algo, hopper_dataset, precision, monkeypatch):
    monkeypatch.setattr(precision_module, "cpu_has_amx", lambda: False)  # "auto" on a CPU without AMX: fp32
    model = make(algo, hopper_dataset, precision=precision)
    assert model.resolved_precision == {"fp32": "fp32", "bf16": "bf16", "auto": "fp32"}[precision]
    model.learn(10)
    assert all(th.isfinite(p).all() for p in model.policy.parameters())
    assert all(p.dtype == th.float32 for p in model.policy.parameters())


#: Arguments every algorithm refuses at construction, with a part of the message.
BAD_COMMON = [
    (dict(policy_kwargs=dict(log_std_bounds=(2.0, -5.0))), "log_std_bounds=(2.0, -5.0"),
    (dict(policy_kwargs=dict(log_std_bounds=(float("-inf"), 2.0))), "log_std_bounds=(-inf, 2.0"),
    (dict(policy_kwargs=dict(log_std_bounds=(-5.0, 0.0, 2.0))), "log_std_bounds=(-5.0, 0.0, 2.0) must be two numbers"),
    (dict(policy_kwargs=dict(weight_init="rlkit")), "weight_init='rlkit' is not one of"),
    (dict(policy_kwargs=dict(net_arch=[0])), "net_arch=[0] must be a list of positive layer widths"),
    (dict(policy_kwargs=[("net_arch", [64])]), "policy_kwargs=[('net_arch', [64])] must be a dict"),
    (
        dict(policy_kwargs=dict(features_extractor_class="FlattenExtractor")),
        "policy_kwargs['features_extractor_class']='FlattenExtractor' must be a class of SB3's BaseFeaturesExtractor",
    ),
    (dict(policy_kwargs=dict(net_arch=[32.0])), "net_arch=[32.0] must be a list of positive layer widths"),
    (dict(policy_kwargs=dict(net_arch=dict(pi=[8], vf=[8]))), "net_arch={'pi': [8], 'vf': [8]} must be a list"),
    (dict(policy_kwargs=dict(activation_fn="relu")), "activation_fn='relu' must be a torch.nn.Module class"),
    (dict(policy_kwargs=dict(optimizer_class="Adam")), "optimizer_class='Adam' must be a torch.optim.Optimizer class"),
    (dict(batch_size=0), "batch_size=0"),
    (dict(gamma=2.0), "gamma=2.0"),
    (dict(gamma=-1.0), "gamma=-1.0"),
    (dict(tau=-1.0), "tau=-1.0"),
    (dict(tau=5.0), "tau=5.0"),
    (dict(tau=0.0), "tau=0.0"),
    (dict(ent_coef=-1.0), "ent_coef=-1.0"),
    (dict(ent_coef="auto_-1"), "ent_coef='auto_-1'"),
    (dict(ent_coef="fixed"), "ent_coef='fixed'"),
    (dict(learning_rate=float("nan")), "learning_rate=nan"),
    (dict(target_update_interval=0), "target_update_interval=0"),
    (dict(n_critics=0), "n_critics=0"),
    (dict(n_critics=3, policy_kwargs=dict(n_critics=4)), "pass n_critics=4 to the constructor"),
    (dict(precision="fp8"), "precision='fp8'"),
    (dict(normalize_observations="false"), "normalize_observations='false' must be True or False"),
    (dict(seed=-1), "seed=-1 must be an integer in [0, 4294967295]"),
    (dict(target_entropy=float("nan")), "target_entropy=nan must be a finite number or 'auto'"),
    (dict(target_entropy="Auto"), "target_entropy='Auto' must be a finite number or 'auto'"),
    (dict(verbose=-1), "verbose=-1 must be an integer >= 0"),
    (dict(policy_kwargs=dict(optimizer_kwargs=[("lr", 1e-3)])), "optimizer_kwargs=[('lr', 0.001)] must be a dict"),
    (dict(policy_kwargs=dict(features_extractor_kwargs="none")), "features_extractor_kwargs='none' must be a dict"),
    (dict(policy_kwargs=dict(share_features_extractor="False")), "share_features_extractor='False' must be True or"),
    (dict(policy_kwargs=dict(normalize_images=1)), "normalize_images=1 must be True or False"),
    (dict(policy_kwargs=dict(use_sde=True)), "policy_kwargs['use_sde']=True: gSDE is exploration noise"),
    (dict(batch_size=100_000), "batch_size=100000 is larger than dataset"),
]
#: Arguments of the RORL terms each algorithm from RORL on refuses.
BAD_RORL = [
    (dict(num_samples=0), "num_samples=0"),
    (dict(policy_smooth_eps=-0.1), "policy_smooth_eps=-0.1"),
    (dict(policy_smooth_reg=-0.1), "policy_smooth_reg=-0.1"),
    (dict(q_smooth_eps=-0.1), "q_smooth_eps=-0.1"),
    (dict(q_ood_reg=-0.5), "q_ood_reg=-0.5"),
    (dict(q_ood_uncertainty_reg=-1.0), "q_ood_uncertainty_reg=-1.0"),
    (dict(q_smooth_reg=-1.0), "q_smooth_reg=-1.0"),
    (dict(q_smooth_tau=1.5), "q_smooth_tau=1.5"),
    (dict(q_ood_eps=float("inf")), "q_ood_eps=inf"),
    (dict(q_ood_uncertainty_decay=-1e-6), "q_ood_uncertainty_decay=-1e-06"),
    (dict(q_ood_uncertainty_reg=1.0, q_ood_uncertainty_reg_min=2.0), "q_ood_uncertainty_reg_min=2.0 is above"),
    (dict(n_critics=1), "q_ood_reg=0.5 penalises the critics' standard deviation, which needs two members"),
]
BAD = {
    SACN: BAD_COMMON,
    EDAC: [
        *BAD_COMMON,
        (dict(eta=-1.0), "eta=-1.0"),
        (dict(n_critics=1), "n_critics=1 must be >= 2"),
        (dict(n_critics="3"), "n_critics='3' must be an integer"),
    ],
    RORL: [*BAD_COMMON, *BAD_RORL],
    DASP: [
        *BAD_COMMON,
        *BAD_RORL,
        (dict(dasp_alpha=-1.0), "dasp_alpha=-1.0"),
        (dict(dasp_alpha=float("nan")), "dasp_alpha=nan"),
        (dict(dasp_critic_lambda=-1.0), "dasp_critic_lambda=-1.0"),
        (dict(dasp_tau="median"), "dasp_tau='median'"),
        (dict(dasp_tau=float("nan")), "dasp_tau=nan"),
        (dict(dasp_pretrain_steps=-5), "dasp_pretrain_steps=-5"),
        (dict(dasp_finetune="no"), "dasp_finetune='no' must be True or False (or None)"),
        (dict(dasp_critic_lambda=1.0, q_smooth_reg=0.0), "dasp_critic_lambda=1.0 weighs the DASP critic term inside"),
        (
            dict(dasp_pretrain_steps=0),
            "dasp_pretrain_steps=0 with dasp_finetune=None: the paper DASP model would never",
        ),
        (
            dict(dasp_pretrain_steps=0, dasp_finetune=True),
            "dasp_pretrain_steps=0 with dasp_tau='auto': tau is the median density loss of the pretrained paper",
        ),
        (dict(policy_kwargs=dict(dasp_hidden_dim=0)), "dasp_hidden_dim=0 must be an integer >= 1"),
        (dict(policy_kwargs=dict(dasp_z_dim=0)), "dasp_z_dim=0 must be an integer >= 1"),
        (dict(policy_kwargs=dict(dasp_learning_rate=0.0)), "dasp_learning_rate=0.0 must be a number > 0"),
        (dict(policy_kwargs=dict(dasp_model="authors", dasp_beta=-1.0)), "dasp_beta=-1.0 must be a number >= 0"),
        (dict(dasp_tau=0.5, policy_kwargs=dict(dasp_model="authors")), "dasp_tau=0.5 is the score threshold of"),
    ],
}


@pytest.mark.parametrize(
    ("algo", "kwargs", "match"),
    [(algo, kwargs, match) for algo, cases in BAD.items() for kwargs, match in cases],
    ids=lambda value: value.__name__ if isinstance(value, type) else None,
)
def test_bad_arguments(algo, hopper_dataset, kwargs, match):
    with pytest.raises(ValueError, match=re.escape(match)):
        algo("MlpPolicy", dataset=hopper_dataset, **{**SMALL, **kwargs})


@algos
def test_load_checks_the_settings_it_changes_as_the_constructor_does(algo, hopper_dataset, tmp_path):
    make(algo, hopper_dataset).save(tmp_path / "model")
    for kwargs, match in BAD[algo]:  # those that load() can change: not the networks' nor the dataset's
        learn_time = kwargs.get("dasp_pretrain_steps") == 0  # checked when the loaded model learns: see the next test
        if (
            not learn_time
            and not {"policy_kwargs", "n_critics", "batch_size", "normalize_observations"} & kwargs.keys()
        ):
            with pytest.raises(ValueError, match=re.escape(match)):
                algo.load(tmp_path / "model", **kwargs)
    with open(tmp_path / "model.zip", "rb") as file, pytest.raises(ValueError, match="gamma=2.0"):
        algo.load(file, gamma=2.0)  # a file object is checked once loaded
    with pytest.raises(TypeError, match=r"load\(\) got gama, which is no setting of .* \(did you mean gamma\?\)"):
        algo.load(tmp_path / "model", gama=0.9)
    with open(tmp_path / "model.zip", "rb") as file, pytest.raises(TypeError, match="got gama, which is no setting"):
        algo.load(file, gama=0.9)
    # what rl-zoo3's enjoy passes: an unused online setting, and a learning rate of 0 as a custom object
    model = algo.load(tmp_path / "model", custom_objects={"learning_rate": 0.0}, seed=3, buffer_size=1)
    assert model.learning_rate == 0.0 and model.seed == 3
    assert algo.load(tmp_path / "model", gamma=0.9, verbose=0, tensorboard_log=None).gamma == 0.9


@algos
def test_the_policy_class_is_checked(algo, hopper_dataset):
    """A policy class that is not the algorithm's (SB3's SACPolicy, or the base policy for DASP) is refused at
    construction, before the dataset is read; a subclass of the algorithm's policy is taken."""
    base = algo.policy_aliases["MlpPolicy"]
    for policy in (SACPolicy, base(hopper_dataset.observation_space, hopper_dataset.action_space, lambda _: 3e-4)):
        with pytest.raises(ValueError, match=f"must be 'MlpPolicy' or a subclass of {algo.__name__}'s policy"):
            algo(policy, dataset=hopper_dataset, **ALGOS[algo])
    if algo is DASP:
        with pytest.raises(ValueError, match="subclass of DASP's policy sb3_dasp.dasp.policies.DASPPolicy"):
            algo(OfflineSACPolicy, dataset=hopper_dataset, **ALGOS[algo])
    subclass = type("MyPolicy", (base,), {})
    assert type(algo(subclass, dataset=hopper_dataset, **ALGOS[algo]).policy) is subclass


def test_load_applies_a_new_fixed_ent_coef_and_refuses_what_it_could_not_apply(hopper_dataset, tmp_path):
    """SB3's load puts the saved coefficient over a new one: a fixed one is set again after loading; a learned
    one's value is the zip's, so a change to it, or between learned and fixed, is refused before loading."""
    make(SACN, hopper_dataset, ent_coef=0.1).save(tmp_path / "fixed")
    loaded = SACN.load(tmp_path / "fixed", ent_coef=0.2)
    assert loaded.ent_coef == 0.2 and float(loaded.current_ent_coef()) == pytest.approx(0.2)
    with pytest.raises(ValueError, match=r"ent_coef='auto': the saved model has a fixed entropy coefficient \(0.1\)"):
        SACN.load(tmp_path / "fixed", ent_coef="auto")
    make(SACN, hopper_dataset).save(tmp_path / "learned")
    assert SACN.load(tmp_path / "learned", ent_coef="auto").ent_coef == "auto"  # no change
    for new in (0.2, "auto_0.5"):
        with pytest.raises(ValueError, match=f"ent_coef={new!r}: the saved model learns its entropy coefficient"):
            SACN.load(tmp_path / "learned", ent_coef=new)


def test_load_resolves_an_auto_target_entropy_without_an_env(hopper_dataset, tmp_path):
    make(SACN, hopper_dataset, target_entropy=-1.0).save(tmp_path / "model")
    assert SACN.load(tmp_path / "model", target_entropy="auto").target_entropy == -3.0  # Hopper: 3 actions


def test_a_dataset_whose_env_cannot_be_made_leaves_the_model_as_it_was(hopper_dataset, monkeypatch):
    model = make(SACN, hopper_dataset)
    model.env = None  # as a model loaded without env
    other = collect("Hopper-v5", "test/hopper/other-v0", n_steps=300, seed=7, **HOPPER_REFS)
    buffer = model.replay_buffer

    def unavailable(dataset):
        raise gym.error.DependencyNotInstalled("mujoco is not installed")

    monkeypatch.setattr("sb3_dasp.common.offline_sac.recover_env", unavailable)
    with pytest.raises(gym.error.DependencyNotInstalled):
        model.set_dataset(other)
    assert model.replay_buffer is buffer and model.dataset_id == hopper_dataset.id


def test_load_passes_sb3s_own_arguments_on(hopper_dataset, tmp_path, capsys):
    make(SACN, hopper_dataset).save(tmp_path / "model")
    SACN.load(tmp_path / "model", print_system_info=True, force_reset=False)
    assert "== CURRENT SYSTEM INFO ==" in capsys.readouterr().out
    for name in ("print_system_info", "force_reset"):
        with pytest.raises(ValueError, match=f"{name}='yes' must be True or False"):
            SACN.load(tmp_path / "model", **{name: "yes"})


def test_load_judges_the_changes_not_the_saved_model(hopper_dataset, tmp_path):
    authors = dict(policy_kwargs=dict(net_arch=[32, 32], dasp_model="authors"), dasp_pretrain_steps=0)
    make(DASP, hopper_dataset, **authors).save(tmp_path / "authors")  # finetuned from the first step
    assert DASP.load(tmp_path / "authors", seed=0).seed == 0  # what rl-zoo3's enjoy passes
    trained = make(DASP, hopper_dataset)
    trained.learn(2)  # pretrains its DASP model first
    trained.save(tmp_path / "trained")
    assert DASP.load(tmp_path / "trained", dasp_pretrain_steps=0, dataset=hopper_dataset).learn(2).num_timesteps == 2
    untrained = make(DASP, hopper_dataset)
    untrained.save(tmp_path / "untrained")
    with pytest.raises(ValueError, match="dasp_pretrain_steps=0 with dasp_finetune=None: the paper DASP model would"):
        DASP.load(tmp_path / "untrained", dasp_pretrain_steps=0, dataset=hopper_dataset).learn(2)
    older = make(DASP, hopper_dataset)
    older.q_smooth_reg = 0.0  # a combination refused since the model was saved: not judged again on load
    older.save(tmp_path / "older")
    assert DASP.load(tmp_path / "older", seed=1, buffer_size=1).q_smooth_reg == 0.0


def test_the_beta_schedule_is_checked_on_load_against_the_saved_start_value(hopper_dataset, tmp_path):
    make(RORL, hopper_dataset, q_ood_uncertainty_reg=1.0, q_ood_uncertainty_reg_min=0.5).save(tmp_path / "model")
    with pytest.raises(ValueError, match="q_ood_uncertainty_reg_min=1.5 is above the start value"):
        RORL.load(tmp_path / "model", q_ood_uncertainty_reg_min=1.5)
    assert RORL.load(tmp_path / "model", q_ood_uncertainty_reg_min=0.8).q_ood_uncertainty_reg_min == 0.8
    make(DASP, hopper_dataset, policy_kwargs=dict(net_arch=[32, 32], dasp_model="authors")).save(tmp_path / "dasp")
    with pytest.raises(ValueError, match="dasp_tau=0.5 is the score threshold of the paper's DASP model"):
        DASP.load(tmp_path / "dasp", dasp_tau=0.5)  # known only once the policy's settings are loaded


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(train_freq=1), r"SACN\(\) got the online SAC setting train_freq, which SACN has no use for: .* drop it"),
        (dict(buffer_size=10, learning_starts=0), "online SAC settings buffer_size, learning_starts, .* drop them"),
        (dict(num_samples=2), r"num_samples, which is no setting of SACN \(a setting of RORL, DASP: use one of them\)"),
        (dict(n_critic=2), r"n_critic, which is no setting of SACN \(did you mean n_critics\?\)"),
        (dict(zzz=1), r"zzz, which is no setting of SACN \(its settings: batch_size, dataset, "),
        (dict(stats_window_size=10), "online SAC setting stats_window_size"),
    ],
)
def test_online_and_unknown_settings_are_refused_with_the_setting_meant(hopper_dataset, kwargs, match):
    with pytest.raises(TypeError, match=match):
        make(SACN, hopper_dataset, **kwargs)


def test_targets_move_by_tau_every_target_update_interval(hopper_dataset):
    model = make(SACN, hopper_dataset, tau=1.0, target_update_interval=2)
    initial = flat_params(model.critic_target)
    model.learn(1)
    assert th.equal(flat_params(model.critic_target), initial)
    model.learn(1, reset_num_timesteps=False)
    assert th.equal(flat_params(model.critic_target), flat_params(model.critic))  # tau 1: a copy


def test_learn_refuses_a_negative_budget_and_set_dataset_a_dataset_smaller_than_a_batch(hopper_dataset):
    model = make(SACN, hopper_dataset)
    with pytest.raises(ValueError, match="total_timesteps=-1 must be a number >= 0"):
        model.learn(-1)
    with pytest.raises(ValueError, match="total_timesteps=2.5 must be a whole number of gradient steps"):
        model.learn(2.5)
    assert model.learn(np.int64(2)).num_timesteps == 2 and model.learn(2.0).num_timesteps == 2
    small = collect("Hopper-v5", "test/hopper/small-v0", n_steps=20)
    buffer = model.replay_buffer
    with pytest.raises(ValueError, match="batch_size=32 is larger than dataset 'test/hopper/small-v0'"):
        model.set_dataset(small)
    assert model.replay_buffer is buffer and model.dataset_id == hopper_dataset.id  # left as it was


def test_several_envs_and_vecnormalize_are_refused(hopper_dataset, tmp_path):
    several = make_vec_env("Hopper-v5", n_envs=2)
    with pytest.raises(ValueError, match="pass one env, not 2"):
        make(SACN, hopper_dataset, env=several)
    normalized = VecNormalize(make_vec_env("Hopper-v5"))
    with pytest.raises(ValueError, match="VecNormalize statistics would never be updated"):
        make(SACN, hopper_dataset, env=normalized)
    model = make(SACN, hopper_dataset)
    with pytest.raises(ValueError, match="VecNormalize statistics would never be updated"):
        model.set_env(normalized)
    model.save(tmp_path / "model")
    with pytest.raises(ValueError, match="pass one env, not 2"):
        SACN.load(tmp_path / "model", env=several)
    model.set_env(make_vec_env("Hopper-v5"))  # one plain env is taken


def test_replay_buffer_files_are_refused_for_the_dataset(hopper_dataset, tmp_path):
    model = make(SACN, hopper_dataset)
    with pytest.raises(NotImplementedError, match="the zip records its id \\('test/hopper/random-v0'\\)"):
        model.save_replay_buffer(tmp_path / "buffer.pkl")
    with pytest.raises(NotImplementedError, match="python -m sb3_dasp.datasets replay"):
        model.load_replay_buffer(tmp_path / "buffer.pkl")
    assert not (tmp_path / "buffer.pkl").exists()


def test_normalize_observations_needs_the_normalising_extractor(hopper_dataset):
    with pytest.raises(ValueError, match="features_extractor_class'\\]=FlattenExtractor: only a NormalizedFlatten"):
        make(
            SACN,
            hopper_dataset,
            normalize_observations=True,
            policy_kwargs=dict(features_extractor_class=FlattenExtractor),
        )

    class Mine(NormalizedFlattenExtractor):
        pass

    model = make(SACN, hopper_dataset, normalize_observations=True, policy_kwargs=dict(features_extractor_class=Mine))
    np.testing.assert_allclose(
        model.actor.features_extractor.obs_std.numpy(), model.replay_buffer.observation_stats()[1]
    )
    make(SACN, hopper_dataset, policy_kwargs=dict(features_extractor_class=FlattenExtractor))  # without: allowed


def test_other_policy_names_get_a_hint(hopper_dataset):
    with pytest.raises(ValueError, match="Policy 'MultiInputPolicy' unknown: SACN has MlpPolicy \\(flat Box"):
        SACN("MultiInputPolicy", dataset=hopper_dataset)


def test_the_policy_refuses_gsde_itself():
    """SB3 passes use_sde to the policy; built directly with use_sde=True it refuses, as the algorithms do."""
    space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    with pytest.raises(ValueError, match="use_sde=True: gSDE is exploration noise"):
        OfflineSACPolicy(space, space, lambda _: 1e-3, use_sde=True)


@algos
def test_nonfinite_training_stops_learn_and_save(algo, hopper_dataset, tmp_path):
    model = make(algo, hopper_dataset)
    model.save(tmp_path / "good")
    model.replay_buffer.rewards[:] = np.nan  # injected: the dataset itself refuses NaN rewards at loading
    with pytest.raises(NonFiniteTrainingError, match=r"Gradient step 7: train/\w+ = nan.*reward scale") as error:
        model.learn(7, log_interval=None)
    assert isinstance(error.value, ValueError)  # what rl-zoo3's -optimize prunes a trial on, as for SB3's SAC
    with pytest.raises(NonFiniteTrainingError, match="Not saving .*hold NaN or inf"):
        model.save(tmp_path / "good")
    assert th.equal(flat_params(algo.load(tmp_path / "good").policy), flat_params(make(algo, hopper_dataset).policy))


def test_huge_rewards_are_caught_at_the_log_interval(hopper_dataset):
    model = make(SACN, hopper_dataset)
    model.replay_buffer.rewards *= 1e38
    match = r"Gradient step 5: .*train/td_loss = (nan|inf).*rewards reach \d\.\d+e\+38"
    with pytest.raises(NonFiniteTrainingError, match=match):
        model.learn(20, log_interval=5)


@pytest.mark.parametrize("dasp_model", ["paper", "authors"])
def test_nonfinite_dasp_pretraining_stops_at_the_check(dasp_model, hopper_dataset):
    """A DASP model whose loss turns NaN stops its pretraining at the next check (the log interval, or the last
    step), naming the step and the model's learning rate, before any RL step."""
    kwargs = dict(policy_kwargs=dict(net_arch=[32, 32], dasp_model=dasp_model, dasp_learning_rate=0.01))
    model = make(DASP, hopper_dataset, **kwargs)
    model.replay_buffer.next_observations[:] = np.nan  # injected: the dataset itself refuses NaN states
    with pytest.raises(NonFiniteTrainingError, match=r"DASP pretraining step 20: .*dasp_learning_rate=0\.01"):
        model.learn(1, log_interval=None)
    assert model.num_timesteps == 0
    model = make(DASP, hopper_dataset, **kwargs)
    model.replay_buffer.next_observations[:] = np.nan
    with pytest.raises(NonFiniteTrainingError, match="DASP pretraining step 5: "):
        model.pretrain_dasp(12, log_interval=5)


def test_load_refuses_settings_the_saved_networks_fix(hopper_dataset, tmp_path):
    make(RORL, hopper_dataset).save(tmp_path / "model")
    with pytest.raises(ValueError, match="n_critics=5: the saved model was built with n_critics=2"):
        RORL.load(tmp_path / "model", n_critics=5)
    with pytest.raises(ValueError, match="normalize_observations=True: the saved model was built with"):
        RORL.load(tmp_path / "model", normalize_observations=True)
    loaded = RORL.load(
        tmp_path / "model", n_critics=2, q_ood_reg=0.25, dataset=hopper_dataset
    )  # what rl-zoo3's -i passes
    assert loaded.q_ood_reg == 0.25 and loaded.learn(2).num_timesteps == 2
    with open(tmp_path / "model.zip", "rb") as file:  # a file object is checked alike, and read from where it was
        with pytest.raises(ValueError, match="normalize_observations=True: the saved model was built with"):
            RORL.load(file, normalize_observations=True)
        with pytest.raises(ValueError, match="is a RORL model, not a SACN model"):
            SACN.load(file)
        assert file.tell() == 0
        assert RORL.load(file, q_ood_reg=0.25).q_ood_reg == 0.25


@algos
def test_other_zips_are_refused(algo, hopper_dataset, tmp_path):
    other = SACN if algo is not SACN else EDAC
    make(other, hopper_dataset).save(tmp_path / "other")
    with pytest.raises(ValueError, match=f"other.zip is a {other.__name__} model, not a {algo.__name__} model"):
        algo.load(tmp_path / "other")
    SAC("MlpPolicy", "Pendulum-v1").save(tmp_path / "sb3")
    with pytest.raises(ValueError, match=r"sb3.zip is not a model of sb3_dasp \(an SB3 zip\?\)"):
        algo.load(tmp_path / "sb3")
    (tmp_path / "junk.zip").write_text("not a zip")
    with pytest.raises(ValueError, match="junk.zip is not a saved SB3 model"):
        algo.load(tmp_path / "junk.zip")
    with pytest.raises(FileNotFoundError, match="absent.zip"):
        algo.load(tmp_path / "absent")
    make(algo, hopper_dataset).save(tmp_path / "model.v2")  # SB3 saves model.v2.zip and loads it as model.v2
    assert type(algo.load(tmp_path / "model.v2")) is algo


def test_interrupted_save_keeps_the_old_zip(hopper_dataset, tmp_path, monkeypatch):
    model = make(SACN, hopper_dataset)
    model.save(tmp_path / "model")
    before = (tmp_path / "model.zip").read_bytes()

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("stable_baselines3.common.base_class.save_to_zip_file", interrupted)
    model.learn(5)
    with pytest.raises(KeyboardInterrupt):
        model.save(tmp_path / "model")
    assert (tmp_path / "model.zip").read_bytes() == before and sorted(tmp_path.iterdir()) == [tmp_path / "model.zip"]


@pytest.mark.parametrize("dasp_model", ["paper", "authors"])
def test_interrupted_pretraining_resumes(dasp_model, hopper_dataset, tmp_path, monkeypatch):
    """Pretraining stopped at its 12th update goes on from there, in the same model and in one saved then."""
    policy_kwargs = {**SMALL["policy_kwargs"], "dasp_model": dasp_model}
    model = make(DASP, hopper_dataset, dasp_pretrain_steps=30, policy_kwargs=policy_kwargs)
    update = DASP._dasp_update

    def interrupt_at_12(self, data):
        if int(self.policy.dasp_model.n_updates.item()) == 12:
            raise KeyboardInterrupt
        return update(self, data)

    monkeypatch.setattr(DASP, "_dasp_update", interrupt_at_12)
    with pytest.raises(KeyboardInterrupt):
        model.learn(5)
    monkeypatch.setattr(DASP, "_dasp_update", update)
    model.save(tmp_path / "mid")  # saved mid-pretraining: step count and optimizer travel in the zip
    loaded = DASP.load(tmp_path / "mid", dataset=hopper_dataset)
    assert int(loaded.policy.dasp_model.n_updates.item()) == 12 and not loaded.policy.dasp_model.is_trained
    loaded.learn(5)
    model.learn(5)
    joint = 5 if dasp_model == "authors" else 0  # by default the authors' model trains on during RL, the paper's not
    for resumed in (model, loaded):  # 18 more pretraining steps, not 30
        assert int(resumed.policy.dasp_model.n_updates.item()) == 30 + joint and resumed.policy.dasp_model.is_trained
