"""``benchmarks/term_scale.py``: the DASP actor term's and critic term's figures against a direct computation."""

from __future__ import annotations

import json

import pytest
import torch as th
from stable_baselines3.common.utils import set_random_seed

from benchmarks import term_scale
from sb3_dasp import DASP
from tests.helpers import collect, point_mass_policy

TINY = dict(
    n_critics=2,
    num_samples=3,
    batch_size=32,
    q_smooth_eps=0.05,
    dasp_pretrain_steps=20,
    normalize_observations=True,
    policy_kwargs=dict(net_arch=[16, 16], dasp_hidden_dim=16, dasp_forward_model="residual"),
    precision="fp32",
    device="cpu",
    seed=0,
)


@pytest.fixture
def model(point_dataset) -> DASP:
    """A tiny DASP model whose DASP model is pretrained (so the paper's model has its tau) and whose critics have
    taken a few steps."""
    model = DASP("MlpPolicy", dataset=point_dataset, **TINY)
    model.learn(5)
    return model


def test_the_critic_term_figures_match_a_direct_computation(model):
    data = model.replay_buffer.sample(64)
    obs, actions = data.observations, data.actions
    set_random_seed(3)
    got = term_scale.critic_term_scale(model, obs, actions)
    set_random_seed(3)  # the same K offsets, drawn as RORL's perturbation draws them, in state stds
    scale = model.policy.observation_scale()
    offsets = 2 * model.q_smooth_eps * scale * (th.rand(model.num_samples, obs.shape[1]) - 0.5)
    perturbed = [obs + offset for offset in offsets]
    with th.no_grad():
        q = model.policy.critic(obs, actions)
        gap = th.stack([(model.policy.critic(states, actions) - q).abs() for states in perturbed]).mean().item()
        # one call on all K perturbations, since the paper's model draws its latent samples for the whole batch
        penalty = model.policy.dasp_model.critic_penalty(th.cat(perturbed), actions.repeat(model.num_samples, 1))
    shift = model.dasp_critic_lambda * penalty.mean().item()
    assert got["critic_shift"] == pytest.approx(shift, rel=1e-5)
    assert got["q_smooth_gap"] == pytest.approx(gap, rel=1e-5) and gap > 0
    assert got["shift_over_gap"] == pytest.approx(shift / gap, rel=1e-5)
    assert got["mean_q"] == pytest.approx(q.mean().item(), rel=1e-5)
    assert got["dasp_critic_lambda"] == model.dasp_critic_lambda


def test_the_figures_follow_the_weights(model):
    """The shift is linear in lambda and zero without the critic term; the actor term's gradient linear in alpha;
    the critics' figures depend on neither."""
    set_random_seed(0)
    base = term_scale.term_scale(model, 64)
    model.dasp_alpha, model.dasp_critic_lambda = 2 * model.dasp_alpha, 0.5 * model.dasp_critic_lambda
    set_random_seed(0)
    scaled = term_scale.term_scale(model, 64)
    assert scaled["grad_dasp"] == pytest.approx(2 * base["grad_dasp"], rel=1e-5)
    assert scaled["critic_shift"] == pytest.approx(0.5 * base["critic_shift"], rel=1e-5)
    for key in ("grad_q", "q_smooth_gap", "mean_q", "mean_score", "clipped_fraction"):
        assert scaled[key] == pytest.approx(base[key], rel=1e-6)
    model.dasp_critic_lambda = 0.0
    set_random_seed(0)
    assert term_scale.term_scale(model, 64)["critic_shift"] == 0.0


def test_the_critics_gradients_are_the_steps_and_leave_the_model_as_it_was(model):
    """q_smooth's gradient without the DASP critic term is RORL's (lambda 0) on the same draws; the weight and the
    parameters are left as they were."""
    before = [p.detach().clone() for p in model.critic.parameters()]
    set_random_seed(1)
    got = term_scale.critic_gradients(model)
    assert model.dasp_critic_lambda == 10.0
    assert all(th.equal(a, b) for a, b in zip(before, model.critic.parameters(), strict=True))
    assert got["grad_td"] > 0 and got["grad_q_smooth"] > 0
    assert got["grad_q_smooth"] != pytest.approx(got["grad_q_smooth_without_dasp"], rel=1e-3)
    model.dasp_critic_lambda = 0.0
    set_random_seed(1)
    plain = term_scale.critic_gradients(model)
    assert plain["grad_q_smooth"] == plain["grad_q_smooth_without_dasp"] == got["grad_q_smooth_without_dasp"]
    assert plain["grad_td"] == got["grad_td"]
    model.q_smooth_reg = 0.0  # no q_smooth term at all: its gradient is 0
    assert term_scale.critic_gradients(model)["grad_q_smooth"] == 0.0


def test_main_prints_and_appends_a_row_per_model(model, point_dataset, tmp_path, capsys):
    path = tmp_path / "dasp.zip"
    model.save(path)
    out = tmp_path / "term_scale.jsonl"
    argv = ["--dataset", point_dataset.spec.dataset_id, "--models", str(path), str(path), "--batch-size", "64"]
    returned = term_scale.main([*argv, "--out", str(out)])
    printed = capsys.readouterr().out.splitlines()
    header, *rows = (json.loads(line) for line in out.read_text().splitlines())
    assert rows == returned and len(printed) == len(rows) == 2 and "shift" in printed[0]
    assert header["command"].startswith("python -m benchmarks.term_scale --dataset")
    assert rows[0] == rows[1]  # each model is measured on the same seeded batch
    assert rows[0]["model"] == str(path) and rows[0]["critic_shift"] > 0
    term_scale.main([*argv[:4], "--batch-size", "64", "--out", str(out)])
    assert len(out.read_text().splitlines()) == 5  # appended, the earlier rows kept
    assert rows[0]["device"] == "cpu" and "no GPU used" in header["machine"]
    collect("ToyPointMass-v0", "test/point/other-v0", point_mass_policy, n_steps=200)
    with pytest.raises(SystemExit):  # measured on the data it was trained on only, before any model is measured
        term_scale.main(["--dataset", "test/point/other-v0", "--models", str(path), "--out", str(out)])
    assert f"was trained on {point_dataset.spec.dataset_id}, not --dataset test/point/other-v0" in (
        capsys.readouterr().err
    )
    assert len(out.read_text().splitlines()) == 5
