"""The DASP model (section 4.2) and its use as an actor regulariser (section 4.3, Algorithm 1)."""

from __future__ import annotations

import csv

import pytest
import torch as th
from stable_baselines3.common.logger import configure

from sb3_dasp import DASP, DASPModel
from sb3_dasp.common.torch_utils import frozen, kl_diag_normal
from sb3_dasp.dasp.density import GaussianHead, kl_standard_normal
from tests.helpers import collect, flat_params, point_mass_policy

TINY = dict(
    n_critics=2,
    num_samples=2,
    batch_size=128,
    policy_kwargs=dict(net_arch=[32, 32], dasp_hidden_dim=64),
    seed=0,
)


def dasp_params(model: DASP) -> th.Tensor:
    return flat_params(model.policy.dasp_model)


def tiny(**policy_kwargs) -> dict:
    """TINY with more policy keyword arguments."""
    return {**TINY, "policy_kwargs": {**TINY["policy_kwargs"], **policy_kwargs}}


@pytest.fixture(scope="module", params=["latent", "residual"])
def pretrained(request, tmp_path_factory) -> DASP:
    """A DASP model pretrained on the point-mass data, one per forward model, shared by the tests that read it."""
    datasets_path = tmp_path_factory.mktemp("minari")
    dataset = collect("ToyPointMass-v0", "test/point/medium-v0", point_mass_policy, 2000, datasets_path=datasets_path)
    model = DASP("MlpPolicy", dataset=dataset, dasp_pretrain_steps=4000, **tiny(dasp_forward_model=request.param))
    model.pretrain_dasp()
    return model


def test_model_sizes():
    model = DASPModel(obs_dim=11, action_dim=3, hidden_dim=64)
    assert model.z_dim == 6
    assert [m.out_features for m in model.q_theta.hidden if isinstance(m, th.nn.Linear)] == [64, 64]
    assert model.q_psi.out.out_features == 2 * 6 and model.decoder_out.out_features == 11
    assert DASPModel(11, 3, z_dim=4).z_dim == 4
    with pytest.raises(ValueError, match="z_dim=0"):
        DASPModel(11, 3, z_dim=0)
    with pytest.raises(ValueError, match="hidden_dim=2.5 must be an integer >= 1"):
        DASPModel(11, 3, hidden_dim=2.5)
    assert not hasattr(DASPModel(11, 3, forward_model="latent"), "dynamics_out")
    assert DASPModel(11, 3, hidden_dim=64).dynamics_out.out_features == 11  # the default, residual
    with pytest.raises(ValueError, match="forward_model='physics' is not one of"):
        DASPModel(11, 3, forward_model="physics")


def test_residual_forward_model_loss():
    th.manual_seed(0)
    obs, actions, next_obs = th.randn(8, 4), th.rand(8, 2) * 2 - 1, th.randn(8, 4)
    latent, residual = DASPModel(4, 2, hidden_dim=16, forward_model="latent"), DASPModel(4, 2, hidden_dim=16)
    assert th.equal(latent.loss_terms(obs, actions, next_obs).dynamics, th.zeros(8))
    terms = residual.loss_terms(obs, actions, next_obs)
    assert (terms.dynamics > 0).all()
    th.testing.assert_close(terms.objective, terms.total + terms.dynamics)
    # the training loss trains g, the score's L_dasp does not contain its loss
    residual.loss(obs, actions, next_obs).backward()
    assert residual.dynamics_out.weight.grad.abs().sum() > 0
    predicted = residual.predict_next(obs, actions)  # deterministic
    th.manual_seed(1)
    own = residual.density_loss(obs, actions)
    th.manual_seed(1)
    th.testing.assert_close(own, residual.density_loss(obs, actions, predicted))


def test_loss_terms_are_finite_and_kls_nonnegative():
    th.manual_seed(0)
    model = DASPModel(4, 2, hidden_dim=16)
    terms = model.loss_terms(th.randn(8, 4), th.rand(8, 2) * 2 - 1, th.randn(8, 4))
    assert all(term.shape == (8,) and th.isfinite(term).all() for term in terms)
    assert (terms.kl_prior >= 0).all() and (terms.kl_match >= 0).all()
    th.testing.assert_close(model.loss(th.zeros(3, 4), th.zeros(3, 2), th.zeros(3, 4)).shape, th.Size([]))


def test_kl_against_the_prior_is_the_general_kl():
    th.manual_seed(0)
    mean, log_std = th.randn(8, 3), th.randn(8, 3)
    zeros = th.zeros_like(mean)
    th.testing.assert_close(kl_standard_normal(mean, log_std), kl_diag_normal(mean, log_std, zeros, zeros))
    th.testing.assert_close(kl_standard_normal(zeros, zeros), th.zeros(8))


def test_loss_falls_during_pretraining(point_dataset):
    model = DASP("MlpPolicy", dataset=point_dataset, dasp_pretrain_steps=800, **TINY)
    data = model.replay_buffer.sample(1000)
    dasp_model = model.policy.dasp_model
    with th.no_grad():
        before = dasp_model.loss(data.observations, data.actions, data.next_observations).item()
    model.pretrain_dasp()
    with th.no_grad():
        after = dasp_model.loss(data.observations, data.actions, data.next_observations).item()
    assert after < before - 0.5
    assert dasp_model.is_trained and dasp_model.n_updates.item() == 800


def test_score_ranks_data_actions_above_random(pretrained):
    data = pretrained.replay_buffer.sample(1000)
    dasp_model = pretrained.policy.dasp_model
    random_actions = th.rand_like(data.actions) * 2 - 1
    with th.no_grad():
        safe = dasp_model.safety_score(data.observations, data.actions).item()
        unsafe = dasp_model.safety_score(data.observations, random_actions).item()
        # the true next states rank the same way
        assert dasp_model.safety_score(data.observations, data.actions, data.next_observations) > unsafe
    assert safe > 1.5 * unsafe
    assert 0 < unsafe < safe <= th.exp(-dasp_model.tau).item() + 1e-6


def test_predict_next_tracks_the_dynamics(pretrained):
    data = pretrained.replay_buffer.sample(1000)
    with th.no_grad():
        predicted = pretrained.policy.dasp_model.predict_next(data.observations, data.actions)
    error = (predicted - data.next_observations).abs().mean()
    spread = (data.next_observations - data.next_observations.mean(0)).abs().mean()
    standing_still = (data.observations - data.next_observations).abs().mean()
    assert error < 0.8 * min(spread, standing_still)


def test_score_gradient_reaches_the_actor(pretrained):
    obs = pretrained.replay_buffer.sample(64).observations
    dasp_model = pretrained.policy.dasp_model
    dasp_model.zero_grad()
    pretrained.actor.zero_grad()
    actions, _ = pretrained.actor.action_log_prob(obs)
    with frozen(dasp_model):
        score = dasp_model.score(obs, actions)
        (-score.mean()).backward()
    assert all(p.grad is None for p in dasp_model.parameters())
    grads = [p.grad for p in pretrained.actor.parameters() if p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads)


def test_score_is_clipped_at_tau(pretrained):
    data = pretrained.replay_buffer.sample(500)
    dasp_model = pretrained.policy.dasp_model
    actions = data.actions.clone().requires_grad_(True)
    th.manual_seed(3)
    loss = dasp_model.density_loss(data.observations, actions)
    th.manual_seed(3)
    score = dasp_model.score(data.observations, actions)
    assert th.equal(score, dasp_model.score_from_loss(loss))
    clipped = loss < dasp_model.tau
    assert 0.2 < clipped.float().mean() < 0.8  # tau is the median of the data's loss
    assert th.all(score[clipped] == -dasp_model.tau)
    score.sum().backward()
    assert th.all(actions.grad[clipped] == 0) and actions.grad[~clipped].abs().sum() > 0


def test_penalties_of_the_paper_model(pretrained):
    """The quantities the DASP terms minimise: max(L, tau) for the actor, max(L - tau, 0) for the critic."""
    data = pretrained.replay_buffer.sample(500)
    dasp_model = pretrained.policy.dasp_model
    with th.no_grad():
        th.manual_seed(4)
        loss = dasp_model.density_loss(data.observations, data.actions)
        for method, expected in (
            (dasp_model.penalty, th.maximum(loss, dasp_model.tau)),
            (dasp_model.critic_penalty, (loss - dasp_model.tau).clamp(min=0)),
            (dasp_model.safety_score, th.exp(-th.maximum(loss, dasp_model.tau)).mean()),
        ):
            th.manual_seed(4)
            assert th.equal(method(data.observations, data.actions), expected), method.__name__
    assert dasp_model.clipped and dasp_model.penalty_floor is dasp_model.tau


def test_a_given_next_state_is_scored_instead_of_the_prediction(pretrained):
    """score / penalty of (s, a, s'): the density loss of the given s' (the simulator's, in the validity study)."""
    data = pretrained.replay_buffer.sample(200)
    dasp_model = pretrained.policy.dasp_model
    obs, actions, next_obs = data.observations, data.actions, data.next_observations
    with th.no_grad():
        th.manual_seed(5)
        loss = dasp_model.density_loss(obs, actions, next_obs)
        th.manual_seed(5)
        score = dasp_model.score(obs, actions, next_obs)
        th.manual_seed(5)
        penalty = dasp_model.penalty(obs, actions, next_obs)
        th.manual_seed(5)
        predicted = dasp_model.score(obs, actions)
    assert th.equal(score, dasp_model.score_from_loss(loss)) and th.equal(penalty, -score)
    assert not th.equal(score, predicted)


def test_pretrain_dasp_takes_the_given_steps_and_logs_at_its_interval(point_dataset, tmp_path):
    model = DASP("MlpPolicy", dataset=point_dataset, dasp_pretrain_steps=50, **TINY)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.pretrain_dasp(7, log_interval=3)
    assert model.policy.dasp_model.n_updates.item() == 7 and model.policy.dasp_model.is_trained
    model.pretrain_dasp(4, log_interval=3)  # goes on counting the model's steps: logged at them
    with open(tmp_path / "progress.csv") as progress:
        steps = [int(row["dasp/pretrain_steps"]) for row in csv.DictReader(progress)]
    assert steps == [3, 6, 7, 9, 11]  # every log_interval steps of the model's and the last of each call
    quiet = DASP("MlpPolicy", dataset=point_dataset, dasp_pretrain_steps=4, **TINY)
    quiet.set_logger(configure(str(tmp_path / "quiet"), ["csv"]))
    quiet.learn(2, log_interval=None)  # learn's log interval reaches the pretraining: no dumps at all
    assert quiet.policy.dasp_model.n_updates.item() == 4 and (tmp_path / "quiet" / "progress.csv").read_text() == ""
    with pytest.raises(ValueError, match="n_steps=-1 must be an integer >= 0"):
        model.pretrain_dasp(-1)
    with pytest.raises(ValueError, match="log_interval=0 must be an integer >= 1"):
        model.pretrain_dasp(5, log_interval=0)
    assert model.policy.dasp_model.n_updates.item() == 11  # the refused calls took no step


def test_score_needs_tau():
    with pytest.raises(RuntimeError, match="tau is not set"):
        DASPModel(2, 2).score(th.zeros(1, 2), th.zeros(1, 2))
    with pytest.raises(ValueError, match="tau=nan must be a number"):  # NaN is "not set": refused, not stored
        DASPModel(2, 2).set_tau(float("nan"))


def test_given_tau_is_used(point_dataset):
    model = DASP("MlpPolicy", dataset=point_dataset, dasp_pretrain_steps=5, dasp_tau=0.25, **TINY)
    model.pretrain_dasp()
    assert model.policy.dasp_model.tau.item() == 0.25


def test_learn_pretrains_once_and_logs(point_dataset, tmp_path):
    model = DASP("MlpPolicy", dataset=point_dataset, dasp_pretrain_steps=300, **TINY)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(20, log_interval=10)
    dasp_model = model.policy.dasp_model
    assert dasp_model.n_updates.item() == 300
    trained = dasp_params(model)
    model.learn(20, reset_num_timesteps=False, log_interval=10)
    assert dasp_model.n_updates.item() == 300 and th.equal(trained, dasp_params(model))  # frozen during RL
    with open(tmp_path / "progress.csv") as progress:
        columns = set(next(csv.reader(progress)))
    expected = {"dasp/loss", "dasp/reconstruction", "dasp/forward", "dasp/kl_prior", "dasp/kl_match", "dasp/tau"}
    assert expected | {"train/dasp_score", "train/safety_score", "train/clipped_fraction"} <= columns


@pytest.mark.parametrize("forward_model", ["latent", "residual"])
def test_loaded_model_keeps_dasp_model_and_does_not_pretrain(point_dataset, tmp_path, forward_model):
    model = DASP("MlpPolicy", dataset=point_dataset, dasp_pretrain_steps=200, **tiny(dasp_forward_model=forward_model))
    model.learn(10)
    model.save(tmp_path / "model")
    loaded = DASP.load(tmp_path / "model", dataset=point_dataset)
    assert loaded.policy.dasp_model.forward_model == forward_model
    for name, tensor in model.policy.dasp_model.state_dict().items():
        assert th.equal(tensor, loaded.policy.dasp_model.state_dict()[name]), name
    assert loaded.policy.dasp_model.tau.item() == model.policy.dasp_model.tau.item()
    loaded.learn(10, reset_num_timesteps=False)
    assert loaded.policy.dasp_model.n_updates.item() == 200
    assert th.equal(dasp_params(model), dasp_params(loaded))


def test_default_forward_model_is_named_in_the_zip_and_older_zips_load_as_latent(point_dataset, tmp_path):
    model = DASP("MlpPolicy", dataset=point_dataset, dasp_pretrain_steps=20, **TINY)
    assert model.policy_kwargs["dasp_forward_model"] == "residual"  # saved with the zip, whatever the default
    unnamed = DASP("MlpPolicy", dataset=point_dataset, **tiny(dasp_forward_model=None))
    assert unnamed.policy_kwargs["dasp_forward_model"] == "residual"
    model.learn(2)
    model.save(tmp_path / "residual")
    assert DASP.load(tmp_path / "residual").policy.dasp_model.forward_model == "residual"
    # a zip of the code before the residual default holds no forward model: its model was the latent one
    latent = DASP("MlpPolicy", dataset=point_dataset, dasp_pretrain_steps=20, **tiny(dasp_forward_model="latent"))
    latent.learn(2)
    del latent.policy_kwargs["dasp_forward_model"]
    latent.save(tmp_path / "old")
    loaded = DASP.load(tmp_path / "old")
    assert loaded.policy.dasp_model.forward_model == "latent"
    assert th.equal(dasp_params(loaded), dasp_params(latent))
    authors = DASP("MlpPolicy", dataset=point_dataset, policy_kwargs=dict(dasp_model="authors"), n_critics=2)
    assert "dasp_forward_model" not in authors.policy_kwargs  # the authors' model has only its own


def test_alpha_zero_skips_the_dasp_model(point_dataset, monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("the DASP model was used")

    for method in ("score", "density_loss", "loss_terms"):
        monkeypatch.setattr(DASPModel, method, fail)
    model = DASP("MlpPolicy", dataset=point_dataset, dasp_alpha=0.0, dasp_critic_lambda=0.0, **TINY)
    model.learn(20)
    assert model.policy.dasp_model.n_updates.item() == 0


def test_finetune_keeps_training_the_model(point_dataset):
    model = DASP("MlpPolicy", dataset=point_dataset, dasp_pretrain_steps=50, dasp_finetune=True, **TINY)
    model.pretrain_dasp()
    pretrained = dasp_params(model)
    model.learn(20)
    assert model.policy.dasp_model.n_updates.item() == 70
    assert not th.equal(pretrained, dasp_params(model))


def test_critic_term_alone_uses_the_model(point_dataset):
    model = DASP(
        "MlpPolicy", dataset=point_dataset, dasp_alpha=0.0, dasp_critic_lambda=1.0, dasp_pretrain_steps=50, **TINY
    )
    model.learn(20)
    assert model.policy.dasp_model.is_trained  # the critic term uses the model, so it is pretrained
    assert "dasp_critic_penalty" in model._train_stats and "dasp_actor_loss" not in model._train_stats
    assert all(th.isfinite(p).all() for p in model.critic.parameters())


def test_gaussian_head_clamps_the_log_std_to_its_bounds():
    head = GaussianHead(4, 8, 3, log_std_bounds=(-1.0, 0.5))
    with th.no_grad():
        head.out.bias[3:] = th.tensor([-9.0, 0.0, 9.0])  # the log-std half of the output
        head.out.weight.zero_()
    mean, log_std = head(th.randn(5, 4))
    assert mean.shape == log_std.shape == (5, 3)
    assert log_std[:, 0].eq(-1.0).all() and log_std[:, 1].eq(0.0).all() and log_std[:, 2].eq(0.5).all()
