"""Stop 16, one-off: does bf16 rounding add ensemble spread that the OOD penalty would read as uncertainty?

The members' Q of a trained RORL model on dataset transitions, and at OOD-term states (perturbed by q_ood_eps, the
actor's actions there), computed in fp32 and under the package's bf16 autocast (bf16 hidden matmuls, fp32 output
layer), on the same inputs. Printed: the mean std over members in each precision, and the bf16 error.

    MINARI_DATASETS_PATH=/work/data/minari python benchmarks/results/diagnostics-stop16/bf16_spread.py ZIP DATASET
"""

from __future__ import annotations

import sys

import numpy as np
import torch as th

from sb3_dasp import RORL
from sb3_dasp.common.precision import autocast
from sb3_dasp.common.torch_utils import perturb
from sb3_dasp.datasets import resolve_dataset


def main(zip_path: str, dataset_id: str, n: int = 4096) -> None:
    th.set_num_threads(1)
    model = RORL.load(zip_path, dataset=resolve_dataset(dataset_id, download=False), device="cpu")
    model.policy.set_training_mode(False)
    np.random.seed(0)
    th.manual_seed(0)
    data = model.replay_buffer.sample(n)
    scale = model.policy.observation_scale()
    ood_states = perturb(data.observations, 1, model.q_ood_eps, scale)
    with th.no_grad():
        ood_actions = model.actor.sample(ood_states).actions
        for name, obs, actions in (
            ("dataset (s, a)", data.observations, data.actions),
            ("OOD term (s_hat, a ~ pi)", ood_states, ood_actions),
        ):
            q32 = model.critic(obs, actions)
            with autocast("bf16", model.device):
                q16 = model.critic(obs, actions)
            error = q16 - q32
            print(
                f"{name}: mean Q {q32.mean():.2f}; std over members fp32 {q32.std(0).mean():.3f}, bf16 "
                f"{q16.std(0).mean():.3f}; bf16 error |mean| {error.abs().mean():.3f}, its std over members "
                f"{error.std(0).mean():.3f}; beta x std at beta 2.0: fp32 {2 * q32.std(0).mean():.2f}, bf16 "
                f"{2 * q16.std(0).mean():.2f}"
            )


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
