"""Stop 29, one-off: do the smoothing terms survive bf16? (A read-only audit found they do not at the authors' radii.)

On a trained DASP model (the default, 30k steps on the 1M Hopper medium data), one step's ``policy_smooth`` and
``q_smooth`` terms on the same weights, batch and draws, in fp32 and under the package's bf16 autocast: the bf16
term's relative error and the cosine of its gradient (the actor's for ``policy_smooth``, the critics' for
``q_smooth``) with the fp32 one. Also the share of perturbed network inputs (normalised states) that bf16 rounds
back to the clean state's value, at several radii. Run with the package's code on ``PYTHONPATH`` (a worktree of an
older commit measures that code):

    MINARI_DATASETS_PATH=/work/data/minari PYTHONPATH=. python benchmarks/results/diagnostics-stop29/bf16_smoothing.py \
      benchmarks/results/lineage-1m-dasp/cells/bench1m__hopper__medium-v0/dasp-a1-k2-res/seed0/last_model.zip \
      bench1m/hopper/medium-v0
"""

from __future__ import annotations

import sys

import numpy as np
import torch as th
import torch.nn.functional as F

import sb3_dasp
from sb3_dasp import DASP
from sb3_dasp.common.torch_utils import perturb
from sb3_dasp.datasets import resolve_dataset


def flat_grad(loss: th.Tensor, module: th.nn.Module) -> th.Tensor:
    params = [p for p in module.parameters() if p.requires_grad]
    grads = th.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    return th.cat([g.flatten() for g in grads if g is not None])


def main(zip_path: str, dataset_id: str, batch_size: int = 256) -> None:
    th.set_num_threads(2)
    dataset = resolve_dataset(dataset_id, download=False)
    print(f"code: {sb3_dasp.__file__}")
    terms = {}
    for precision in ("fp32", "bf16"):
        model = DASP.load(zip_path, dataset=dataset, device="cpu")
        model._precision = precision  # the same weights; only the autocast region changes
        np.random.seed(0)
        th.manual_seed(1)
        batch = model._sample_batch(batch_size, update_ent_coef=False)
        th.manual_seed(2)
        actor_terms, critic_terms = model._step_losses(batch)
        terms[precision] = {
            "policy_smooth": (actor_terms["policy_smooth"], flat_grad(actor_terms["policy_smooth"], model.actor)),
            "q_smooth": (critic_terms["q_smooth"], flat_grad(critic_terms["q_smooth"], model.critic)),
        }
    print(
        f"model {zip_path}, {model.num_timesteps} steps, K = {model.num_samples}, radii policy "
        f"{model.policy_smooth_eps} / Q {model.q_smooth_eps} state stds, batch {batch_size}"
    )
    for name in ("policy_smooth", "q_smooth"):
        (l32, g32), (l16, g16) = terms["fp32"][name], terms["bf16"][name]
        error = abs(l16 - l32).item() / abs(l32).item()
        cosine, ratio = F.cosine_similarity(g16, g32, dim=0).item(), (g16.norm() / g32.norm()).item()
        print(
            f"{name}: fp32 {l32.item():.6g}, bf16 {l16.item():.6g} (relative error {error:.3g}); "
            f"gradient cosine {cosine:.4f}, norm ratio {ratio:.3f}"
        )
    obs = batch.data.observations
    extractor = model.actor.features_extractor
    scale = model.policy.observation_scale()
    for eps in (0.001, 0.005, 0.01, 0.05):
        hat = perturb(obs, 2, eps, scale)
        clean = ((obs - extractor.obs_mean) / extractor.obs_std).repeat(2, 1)
        moved = (hat - extractor.obs_mean) / extractor.obs_std
        same = (moved.bfloat16() == clean.bfloat16()).float().mean().item()
        print(f"radius {eps}: {100 * same:.1f}% of the perturbed inputs round to the clean value in bf16")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
