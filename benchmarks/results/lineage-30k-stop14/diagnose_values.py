"""One-off check (stop 15): do the critics of a saved RORL model overrate its own policy? Rolls the deterministic
policy for three episodes and compares, along them, the critics' min-over-members Q(s, pi(s)) with the discounted
return the episode actually got from that state on (gamma 0.99; the last step's state is a termination, or a
truncation at 1000 steps, where the return is cut short), and how far each state is from the nearest state of
the training data, in the state stds the model normalises with.

    MINARI_DATASETS_PATH=/work/data/minari OMP_NUM_THREADS=1 \
        python benchmarks/results/lineage-30k-stop14/diagnose_values.py ZIP [ZIP ...]
"""

import sys

import gymnasium as gym
import minari
import numpy as np
import torch as th

from sb3_dasp import RORL


def diagnose(path: str) -> None:
    model = RORL.load(path, device="cpu")
    extractor = model.policy.actor.features_extractor
    data = np.concatenate(
        [e.observations for e in minari.load_dataset("bench100k/hopper/medium-v0").iterate_episodes()]
    )
    data_normalised = extractor(th.as_tensor(data, dtype=th.float32))
    env = gym.make("Hopper-v5")
    print(path)
    episodes = list(minari.load_dataset("bench100k/hopper/medium-v0").iterate_episodes())[:50]
    data_obs = th.as_tensor(np.concatenate([e.observations[:-1] for e in episodes]), dtype=th.float32)
    data_actions = th.as_tensor(np.concatenate([e.actions for e in episodes]), dtype=th.float32)
    with th.no_grad():
        q_data = model.critic(data_obs, data_actions)
        q_data_pi = model.critic(data_obs, th.tanh(model.policy.actor.get_action_dist_params(data_obs)[0]))
    print(f"std over members on 50 data episodes: Q(s, a) {q_data.std(dim=0).mean():.2f} (mean Q ", end="")
    print(f"{q_data.min(dim=0).values.mean():.1f}), Q(s, pi(s)) {q_data_pi.std(dim=0).mean():.2f}")
    for seed in range(3):
        observation, _ = env.reset(seed=seed)
        states, rewards, done = [], [], False
        while not done:
            action, _ = model.predict(observation, deterministic=True)
            states.append(observation)
            observation, reward, terminated, truncated, _ = env.step(action)
            rewards.append(float(reward))
            done = terminated or truncated
        returns = np.zeros(len(rewards))
        running = 0.0
        for index in reversed(range(len(rewards))):
            running = rewards[index] + model.gamma * running
            returns[index] = running
        obs = th.as_tensor(np.array(states), dtype=th.float32)
        with th.no_grad():
            mean, _, _ = model.policy.actor.get_action_dist_params(obs)
            members = model.critic(obs, th.tanh(mean)).double()
            q, spread = members.min(dim=0).values.numpy(), members.std(dim=0).numpy()
            nearest = th.cdist(extractor(obs), data_normalised).min(dim=1).values.double().numpy()
        steps = [0, len(rewards) // 4, len(rewards) // 2, len(rewards) - 1]
        print(f"episode {seed}: {len(rewards)} steps, terminated {terminated}")
        print("  step      ", steps)
        print("  Q(s,pi(s))", q[steps].round(1).tolist())
        print("  actual G  ", returns[steps].round(1).tolist())
        print("  nearest data state (stds)", nearest[steps].round(2).tolist())
        print("  std over members", spread[steps].round(2).tolist())
        print(f"  mean over the episode: Q {q.mean():.1f}, G {returns.mean():.1f}")


def data_terminations(dataset_id: str) -> None:
    final = np.array(
        [e.observations[-1] for e in minari.load_dataset(dataset_id).iterate_episodes() if e.terminations[-1]]
    )
    fell = final[:, 0] < 0.7
    tilted_back = ~fell & (final[:, 1] < -0.2)
    tilted_forward = ~fell & (final[:, 1] > 0.2)
    print(f"{dataset_id}: {len(final)} terminations: height < 0.7: {fell.sum()}, tall and tilted back: ", end="")
    print(f"{tilted_back.sum()}, tall and tilted forward: {tilted_forward.sum()}")


if __name__ == "__main__":
    data_terminations("bench100k/hopper/medium-v0")
    for zip_path in sys.argv[1:]:
        diagnose(zip_path)
