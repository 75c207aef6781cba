"""Stop 26's check of f9496a9's Q smoothing at full size: the preset's K = 20, 10 critics of 3 x 256, on three
batches of the 1M Hopper medium data after 200 steps (fp32, 1 thread), its loss and critic gradients against
b3ece92's computation (the critics with gradient on all K x batch perturbed states, then the max).

    MINARI_DATASETS_PATH=/work/data/minari python benchmarks/results/qsmooth_check_stop26.py
"""

import torch as th

from sb3_dasp import RORL
from sb3_dasp.presets import preset
from sb3_dasp.rorl.rorl import expectile_loss

th.set_num_threads(1)
model = RORL(dataset="bench1m/hopper/medium-v0", precision="fp32", seed=0, **preset("hopper-medium", "rorl"))
model.learn(200)
named = [(name, p) for name, p in model.critic.named_parameters() if p.requires_grad]
for trial in range(3):
    batch = model._sample_batch(256)
    batch.cache["q_data"] = model.critic(batch.data.observations, batch.data.actions)
    state = th.get_rng_state()
    new = model._q_smooth_loss(batch)
    g_new = th.autograd.grad(new, [p for _, p in named], retain_graph=True)
    th.set_rng_state(state)  # the same perturbations
    data = batch.data
    perturbed = model._perturb(data.observations, model.q_smooth_eps)
    q = model.critic(perturbed, data.actions.repeat(model.num_samples, 1)).view(model.n_critics, model.num_samples, -1)
    deviation = q - batch.cache["q_data"].unsqueeze(1)
    old = expectile_loss(deviation, model.q_smooth_tau).mean(0).max(0).values.mean()
    g_old = th.autograd.grad(old, [p for _, p in named])
    print(
        f"batch {trial}: loss {new.item():.9g} against {old.item():.9g} (relative difference "
        f"{abs(new - old).item() / old.item():.1e}); gradient norms, new / old / of the difference:"
    )
    for (name, _), a, b in zip(named, g_new, g_old, strict=True):
        print(f"  {name}: {a.norm().item():.4g} / {b.norm().item():.4g} / {(a - b).norm().item():.2g}")
