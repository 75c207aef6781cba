"""One-off check (stop 15): the noise floor of ``diagnose_actions.py``'s action distance. The behaviour policy's
own deterministic actions against the sampled actions it recorded, on the same 50 episodes.

    MINARI_DATASETS_PATH=/work/data/minari OMP_NUM_THREADS=1 python benchmarks/results/lineage-30k-stop14/noise_floor.py
"""

import minari
import numpy as np
import torch as th
from stable_baselines3 import SAC

model = SAC.load("../shared/behavior/hopper-v5-125000.zip", device="cpu")
episodes = list(minari.load_dataset("bench100k/hopper/medium-v0").iterate_episodes())[:50]
obs = np.concatenate([episode.observations[:-1] for episode in episodes])
data_actions = np.concatenate([episode.actions for episode in episodes])
with th.no_grad():
    mean, log_std, _ = model.actor.get_action_dist_params(th.as_tensor(obs, dtype=th.float32))
squared = (th.tanh(mean).numpy() - data_actions) ** 2
print("behaviour policy, deterministic against recorded actions: mse", squared.mean().round(4), end=" ")
print("per dim", squared.mean(0).round(3))
print("log std mean", log_std.mean(0).numpy().round(2), "states", len(obs))
