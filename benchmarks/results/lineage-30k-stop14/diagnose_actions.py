"""One-off check of a saved RORL model (stop 14): its deterministic actions against the data's, and three episodes.

    MINARI_DATASETS_PATH=/work/data/minari OMP_NUM_THREADS=2 \
        python benchmarks/results/lineage-30k-stop14/diagnose_actions.py ZIP [ZIP ...]
"""

import sys

import gymnasium as gym
import minari
import numpy as np
import torch as th

from sb3_dasp import RORL


def diagnose(path: str) -> None:
    model = RORL.load(path, device="cpu")
    episodes = list(minari.load_dataset("bench100k/hopper/medium-v0").iterate_episodes())[:50]
    obs = np.concatenate([episode.observations[:-1] for episode in episodes])
    data_actions = np.concatenate([episode.actions for episode in episodes])
    with th.no_grad():
        mean, log_std, _ = model.policy.actor.get_action_dist_params(th.as_tensor(obs, dtype=th.float32))
    actions = th.tanh(mean).numpy()
    print(path)
    squared = (actions - data_actions) ** 2
    print("mse to data actions", squared.mean().round(4), "per dim", squared.mean(0).round(3))
    print("mean |a|", np.abs(actions).mean(0).round(2), "data |a|", np.abs(data_actions).mean(0).round(2))
    print("fraction |a| > 0.99", (np.abs(actions) > 0.99).mean().round(3))
    print("log std mean", log_std.mean(0).numpy().round(2), "ent_coef", round(th.exp(model.log_ent_coef).item(), 4))
    env = gym.make("Hopper-v5")
    for seed in range(3):
        observation, _ = env.reset(seed=seed)
        done, length = False, 0
        while not done:
            action, _ = model.predict(observation, deterministic=True)
            observation, _, terminated, truncated, _ = env.step(action)
            done, length = terminated or truncated, length + 1
        print("episode", seed, "length", length, "final torso height and angle", observation[:2].round(2))


if __name__ == "__main__":
    for zip_path in sys.argv[1:]:
        diagnose(zip_path)
