"""The throughput benchmark: its command line end to end on tiny settings, its FLOP count and its term ablation."""

from __future__ import annotations

import json
import shutil

import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.logger import configure
from stable_baselines3.common.torch_layers import FlattenExtractor

from benchmarks import throughput, timing
from sb3_dasp import RORL
from sb3_dasp.common.ensemble import VectorizedCritic
from sb3_dasp.presets import AUTHORS_DASP_LAMBDA, preset

TINY = [
    "--steps", "2", "--repeats", "1", "--warmup", "1", "--threads", "1", "--num-samples", "2", "--n-critics", "2",
    "--net-arch", "32", "32", "--batch-size", "16", "--dataset-size", "2000", "--pretrain-steps", "5",
    "--peak-repeats", "1",
]  # fmt: skip
ROW_KEYS = {
    "config", "precision", "num_samples", "steps_per_s", "x_sb3", "x_sb3_paired", "ms_per_step", "flops_per_step",
    "achieved_gflop_s", "peak_gflop_s", "peak_fraction", "rounds_ms", "hours_for_3m_steps",
}  # fmt: skip
TERM_KEYS = {"ms_per_term", "flops_per_term", "term_peak_fraction"}


def test_main_runs_and_writes_json_lines(tmp_path):
    out = tmp_path / "throughput.jsonl"
    argv = [*TINY, "--configs", "sacn", "rorl", "dasp", "dasp-authors", "--precisions", "bf16", "fp32",
            "--nonfinite-check"]  # fmt: skip
    lines = throughput.main([*argv, "--out", str(out)])

    assert [json.loads(line) for line in out.read_text().splitlines()] == lines
    header, *rows = lines
    assert set(header) >= {"command", "machine", "torch", "threads", "auto_precision", "peak_shape"}
    assert header["device"] == "cpu" and header["compile"] == "none" and "no GPU used" in header["machine"]
    assert header["peak_shape"] == [[2, 2 * 16, 32], [2, 32, 32]]  # critics, K * batch, width
    assert set(header["peak_gflop_s"]) == {"bf16", "fp32"}
    assert all(gflops > 0 for gflops in header["peak_gflop_s"].values())
    assert "--configs sacn rorl dasp dasp-authors" in header["command"]

    assert [(row["config"], row["precision"], row["num_samples"]) for row in rows] == [
        ("sb3_sac", "fp32", None),
        ("sacn", "bf16", None),
        ("sacn", "fp32", None),
        ("rorl", "bf16", 2),
        ("rorl", "fp32", 2),
        ("dasp", "bf16", 2),
        ("dasp", "fp32", 2),
        ("dasp-authors", "bf16", 2),
        ("dasp-authors", "fp32", 2),
    ]
    sb3, *ours = rows
    assert set(sb3) >= ROW_KEYS and not TERM_KEYS & set(sb3)
    assert sb3["x_sb3"] == sb3["x_sb3_paired"] == 1.0
    terms = {
        "sacn": {"sacn_core"},
        "rorl": {"sacn_core", "policy_smooth", "q_smooth", "ood"},
        "dasp": {"sacn_core", "policy_smooth", "q_smooth", "ood", "dasp_actor", "dasp_critic"},
        "dasp-authors": {"sacn_core", "policy_smooth", "q_smooth", "ood", "dasp_actor", "dasp_critic"},
    }
    for row in ours:
        assert set(row) >= ROW_KEYS | TERM_KEYS
        assert row["steps_per_s"] > 0 and row["flops_per_step"] > 0 and len(row["rounds_ms"]) == 1
        assert row["hours_for_3m_steps"] == round(3e6 * row["ms_per_step"] / 1000 / 3600, 1)
        assert row["peak_gflop_s"] == round(header["peak_gflop_s"][row["precision"]], 1)
        assert set(row["ms_per_term"]) == set(row["flops_per_term"]) == terms[row["config"]]
        # the FLOPs of the terms are differences of exact counts: they add up to the step's
        assert sum(row["flops_per_term"].values()) == row["flops_per_step"]
        assert row["check_finite_us"] > 0
        assert "goal_met" not in row  # K = 2, the goal is for K = 20
    # each perturbed term runs matmuls on the K * batch perturbed states
    rorl = rows[3]
    assert all(rorl["flops_per_term"][name] > 0 for name in ("policy_smooth", "q_smooth", "ood"))


@pytest.mark.skipif(shutil.which("g++") is None, reason="torch.compile on the CPU needs a C++ compiler")
def test_compiled_models_run_the_same_matmuls(tmp_path):
    argv = [*TINY, "--configs", "rorl", "--precisions", "fp32"]
    eager = throughput.main([*argv, "--out", str(tmp_path / "eager.jsonl")])
    compiled = throughput.main([*argv, "--compile", "default", "--out", str(tmp_path / "compiled.jsonl")])
    assert compiled[0]["compile"] == "default" and "--compile default" in compiled[0]["command"]
    assert [row["flops_per_step"] for row in compiled[1:]] == [row["flops_per_step"] for row in eager[1:]]


@pytest.mark.skipif(th.cuda.is_available(), reason="this machine has a CUDA device")
def test_cuda_is_refused_where_there_is_none(capsys):
    with pytest.raises(SystemExit):
        throughput.parse_args(["--device", "cuda"])
    assert "--device cuda: torch sees no CUDA device here" in capsys.readouterr().err


def test_flop_counter_counts_batched_critic_forward_and_backward():
    n_critics, batch, hidden = 4, 8, [32, 16]
    observation_space = spaces.Box(-1, 1, (11,))
    critic = VectorizedCritic(
        observation_space,
        spaces.Box(-1, 1, (3,)),
        net_arch=hidden,
        features_extractor=FlattenExtractor(observation_space),
        features_dim=11,
        n_critics=n_critics,
    )
    obs, actions = th.randn(batch, 11), th.randn(batch, 3, requires_grad=True)
    layers = [(14, 32), (32, 16), (16, 1)]  # (in, out) of each batched matmul: obs and action in, Q out
    forward = sum(2 * n_critics * batch * n_in * n_out for n_in, n_out in layers)

    assert timing.count_flops(lambda: critic(obs, actions)) == forward
    # backward: the input gradient and the weight gradient of every matmul, each as many FLOPs as its forward
    assert timing.count_flops(lambda: critic(obs, actions).sum().backward()) == 3 * forward
    # the counter works where the step calls torch.autograd.grad (EDAC's term); a gradient of the actions alone
    # runs the input gradients and no weight gradient
    assert timing.count_flops(lambda: th.autograd.grad(critic(obs, actions).sum(), actions)) == 2 * forward


def test_term_switched_off_is_not_computed_and_weight_restored(hopper_dataset):
    kwargs = {**preset("hopper-medium", "rorl"), "num_samples": 2, "n_critics": 2}
    model = RORL(
        dataset=hopper_dataset, batch_size=16, precision="fp32", policy_kwargs=dict(net_arch=[32, 32]), seed=0, **kwargs
    )
    model.set_logger(configure(None, []))
    switches = [("ood", "q_ood_reg"), ("q_smooth", "q_smooth_reg"), ("policy_smooth", "policy_smooth_reg")]
    assert throughput.active_terms(model) == switches
    full = timing.count_flops(lambda: model.train(1, batch_size=16))
    model._train_stats.clear()
    with throughput.weights_off(model, ["q_smooth_reg"]):
        assert model.q_smooth_reg == 0
        without = timing.count_flops(lambda: model.train(1, batch_size=16))
        assert "q_smooth_loss" not in model._train_stats and "ood_loss" in model._train_stats
    assert model.q_smooth_reg == kwargs["q_smooth_reg"]

    # Q smoothing's critic passes: a forward without gradient on the K * batch perturbed states (to find each
    # state's worst perturbation), then on the batch's worst ones alone the forward, the weight gradient of every
    # layer and the input gradient of all but the first (the perturbed states and dataset actions need none)
    def matmuls(rows: int, layers: list[tuple[int, int]]) -> int:  # 2 critics, 2 FLOPs a multiply-add
        return sum(2 * 2 * rows * n_in * n_out for n_in, n_out in layers)

    layers = [(11 + 3, 32), (32, 32), (32, 1)]
    assert full - without == matmuls(2 * 16, layers) + 2 * matmuls(16, layers) + matmuls(16, layers[1:])


def test_dasp_configurations_keep_their_models(hopper_dataset):
    """``dasp`` and ``dasp-res`` are named as the grids' configurations: the latent and the residual forward model,
    both at the authors' lambda, whatever the package's defaults."""
    args = throughput.parse_args(
        ["--net-arch", "16", "--n-critics", "2", "--batch-size", "16", "--pretrain-steps", "1"]
    )
    for config, forward_model in (("dasp", "latent"), ("dasp-res", "residual")):
        model = throughput.build(config, "fp32", 2, hopper_dataset, args).model
        assert model.policy.dasp_forward_model == forward_model and model.dasp_alpha == AUTHORS_DASP_LAMBDA
