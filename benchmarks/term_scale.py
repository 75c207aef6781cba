"""How much the DASP term weighs in the actor's update: action gradients of the critic term and of the DASP term.

For trained DASP models (agent zips) and their dataset, on a batch of dataset states s and the deterministic
policy action a = pi(s), prints the mean L2 norm over the batch of d min_i Q_i(s, a) / da and of
``dasp_alpha * dR(s, a) / da``, their ratio, the mean score R and the fraction of clipped scores. (The actor
takes the DASP term at noisy states s_hat; at sigma of 0.001-0.07 that changes these figures little.) Results
are printed and appended to ``--out`` (JSON lines).

    MINARI_DATASETS_PATH=/work/data/minari python -m benchmarks.term_scale --dataset bench100k/hopper/medium-v0 \
        --models benchmarks/results/hopper100k-10k/cells/bench100k__hopper__medium-v0/dasp*/seed0/last_model.zip
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import torch as th

from benchmarks.common import machine_description
from sb3_dasp import DASP
from sb3_dasp.common.atomic import atomic_append
from sb3_dasp.datasets import resolve_dataset


def term_scale(model: DASP, batch_size: int) -> dict[str, float]:
    """Action-gradient norms of the critic term and the weighted DASP term on one batch of dataset states."""
    assert model.replay_buffer is not None
    obs = model.replay_buffer.sample(batch_size).observations
    policy = model.policy
    actions = policy.actor(obs, deterministic=True).detach().requires_grad_(True)
    grad_q = th.autograd.grad(policy.critic(obs, actions).min(dim=0).values.sum(), actions)[0]
    actions = actions.detach().requires_grad_(True)
    score = policy.dasp_model.score(obs, actions)
    grad_r = model.dasp_alpha * th.autograd.grad(score.sum(), actions)[0]
    q_norm, r_norm = grad_q.norm(dim=1).mean().item(), grad_r.norm(dim=1).mean().item()
    return {
        "dasp_alpha": model.dasp_alpha,
        "grad_q": q_norm,
        "grad_dasp": r_norm,
        "q_over_dasp": q_norm / r_norm if r_norm > 0 else float("inf"),
        "mean_score": score.mean().item(),
        "clipped_fraction": (score >= -policy.dasp_model.tau).float().mean().item(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", required=True, help="the Minari dataset the models were trained on")
    parser.add_argument("--models", nargs="+", required=True, help="DASP agent zips")
    parser.add_argument("--batch-size", type=int, default=4096)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "term_scale.jsonl"))
    args = parser.parse_args()
    dataset = resolve_dataset(args.dataset, download=False)
    rows = []
    for path in args.models:
        th.manual_seed(args.seed)
        model = DASP.load(path, dataset=dataset)
        row = {"model": path, **term_scale(model, args.batch_size)}
        print(
            f"{path}: alpha {row['dasp_alpha']:g}  |dQ/da| {row['grad_q']:.3f}  alpha |dR/da| {row['grad_dasp']:.4f}"
            f"  ratio {row['q_over_dasp']:.1f}  mean R {row['mean_score']:.3f}  clipped {row['clipped_fraction']:.2f}"
        )
        rows.append(row)
    header = {
        "command": shlex.join(["python", *sys.argv]),
        "machine": machine_description(),
        "torch": th.__version__,
    }
    atomic_append(args.out, "".join(json.dumps(line) + "\n" for line in [header, *rows]))


if __name__ == "__main__":
    main()
