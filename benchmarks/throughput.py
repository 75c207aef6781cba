"""Gradient steps per second of DASP (DASP term off and on, fp32 and bf16, the DASP model's latent and residual
forward models) against SB3's SAC with 10 critics.

All runs share one process and one Hopper-sized dataset (obs 11, action 3; random transitions, which costs the
update the same as real ones). Each configuration is warmed up, then timed over ``--steps`` gradient steps;
``--repeats`` alternating rounds give the median rate and the median of the per-round ratios to SB3.
``--configs`` picks configurations (SB3's SAC always runs). ``--profile N`` then profiles N more steps of each
and splits their self CPU time by operator group. Results are printed and written to ``--out`` (JSON lines).

    python benchmarks/throughput.py --steps 300 --repeats 3 --threads 2
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure

from sb3_dasp import DASP
from sb3_dasp.common import cpu_has_amx, resolve_precision

OBS_DIM, ACT_DIM = 11, 3


def hopper_sized_dataset(n_transitions: int, seed: int = 0, episode_length: int = 1000) -> minari.MinariDataset:
    """A Minari dataset of random Hopper-sized transitions in episodes of ``episode_length`` steps (no env
    stepping), written with Minari's own writer into ``$MINARI_DATASETS_PATH``."""
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(n_transitions // episode_length):
        episodes.append(
            EpisodeBuffer(
                id=i,
                observations=rng.standard_normal((episode_length + 1, OBS_DIM)),
                actions=rng.uniform(-1, 1, (episode_length, ACT_DIM)).astype(np.float32),
                rewards=rng.standard_normal(episode_length),
                terminations=np.zeros(episode_length, dtype=bool),
                truncations=np.r_[np.zeros(episode_length - 1, dtype=bool), True],
            )
        )
    return minari.create_dataset_from_buffers(
        "bench/hopper/random-v0", episodes, env=gym.make("Hopper-v5").spec, algorithm_name="random"
    )


def time_steps(train, steps: int) -> float:
    """Gradient steps per second of ``train(steps)``."""
    start = time.perf_counter()
    train(steps)
    return steps / (time.perf_counter() - start)


#: Operator groups of ``--profile``: the torch operators whose self time each group sums.
PROFILE_GROUPS = {
    "matmul": ("aten::bmm", "aten::baddbmm", "aten::addmm", "aten::mm"),
    "copies and casts": ("aten::copy_",),
    "relu fwd/bwd": ("aten::relu", "aten::clamp_min", "aten::threshold_backward"),
    "optimizer": ("aten::_fused_adam_",),
}


def profile_steps(train, steps: int) -> dict[str, float]:
    """Self CPU milliseconds per gradient step of ``train(steps)``, by operator group (the rest is "other")."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        train(steps)
    totals = dict.fromkeys([*PROFILE_GROUPS, "other"], 0.0)
    for event in prof.key_averages():
        group = next((name for name, ops in PROFILE_GROUPS.items() if event.key in ops), "other")
        totals[group] += event.self_cpu_time_total / 1000 / steps
    return {name: round(ms, 2) for name, ms in totals.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300, help="timed gradient steps per round")
    parser.add_argument("--repeats", type=int, default=3, help="rounds (median reported)")
    parser.add_argument("--threads", type=int, default=th.get_num_threads(), help="torch threads")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--n-critics", type=int, default=10)
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--configs", nargs="+", default=None, help="configurations to time besides sb3_sac (default: all)"
    )
    parser.add_argument("--profile", type=int, default=0, help="also profile this many steps per configuration")
    parser.add_argument("--out", default=str(Path(__file__).with_name("throughput.jsonl")))
    args = parser.parse_args()
    th.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory() as root:
        os.environ["MINARI_DATASETS_PATH"] = root
        dataset = hopper_sized_dataset(20_000)
        env = gym.make("Hopper-v5")
        configs = {
            "sb3_sac": None,
            "dasp_off_fp32": dict(dasp_alpha=0.0, precision="fp32"),
            "dasp_on_fp32": dict(dasp_alpha=0.1, precision="fp32"),
            "dasp_off_bf16": dict(dasp_alpha=0.0, precision="bf16"),
            "dasp_on_bf16": dict(dasp_alpha=0.1, precision="bf16"),
            "dasp_on_res_fp32": dict(
                dasp_alpha=0.1, precision="fp32", policy_kwargs=dict(dasp_forward_model="residual")
            ),
            "dasp_on_res_bf16": dict(
                dasp_alpha=0.1, precision="bf16", policy_kwargs=dict(dasp_forward_model="residual")
            ),
        }
        unknown = set(args.configs or ()) - set(configs)
        if unknown:
            parser.error(f"unknown --configs {sorted(unknown)}; choose from {sorted(configs)}")
        configs = {
            name: kwargs for name, kwargs in configs.items() if kwargs is None or name in (args.configs or configs)
        }
        trainers = {}
        sac = SAC(
            "MlpPolicy",
            env,
            batch_size=args.batch_size,
            policy_kwargs=dict(n_critics=args.n_critics),
            learning_starts=0,
            device=args.device,
            seed=0,
        )
        obs = dataset[0].observations
        for t in range(len(obs) - 1):
            sac.replay_buffer.add(obs[t], obs[t + 1], dataset[0].actions[t], 0.0, False, [{}])
        sac.set_logger(configure(None, []))
        trainers["sb3_sac"] = lambda n: sac.train(gradient_steps=n, batch_size=args.batch_size)
        for name, kwargs in configs.items():
            if kwargs is None:
                continue
            model = DASP(
                "MlpPolicy",
                env,
                dataset=dataset,
                n_critics=args.n_critics,
                batch_size=args.batch_size,
                dasp_pretrain_steps=10,
                device=args.device,
                seed=0,
                **kwargs,
            )
            model.set_logger(configure(None, []))
            if model.uses_dasp:
                model.pretrain_dasp()
            model.policy.dasp_model.requires_grad_(False)
            trainers[name] = lambda n, m=model: m.train(gradient_steps=n, batch_size=args.batch_size)

        for train in trainers.values():
            train(20)  # warm-up
        rates: dict[str, list[float]] = {name: [] for name in trainers}
        for _ in range(args.repeats):
            for name, train in trainers.items():
                rates[name].append(time_steps(train, args.steps))
        profiles = {name: profile_steps(train, args.profile) for name, train in trainers.items() if args.profile}

    medians = {name: statistics.median(r) for name, r in rates.items()}
    base = medians["sb3_sac"]
    machine = f"{platform.machine()} {platform.processor() or ''} cpus={os.cpu_count()} amx_bf16={cpu_has_amx()}"
    header = {
        "command": "python benchmarks/throughput.py "
        + " ".join(
            f"--{k.replace('_', '-')} {' '.join(v) if isinstance(v, list) else v}"
            for k, v in vars(args).items()
            if k != "out" and v is not None
        ),
        "machine": machine.strip(),
        "torch": th.__version__,
        "threads": args.threads,
        "auto_precision": resolve_precision("auto", th.device(args.device)),
    }
    print(json.dumps(header))
    lines = [header]
    for name, rate in medians.items():
        # the ratio within each round, where both ran seconds apart, is less exposed to a noisy machine
        paired = statistics.median(r / b for r, b in zip(rates[name], rates["sb3_sac"], strict=True))
        row = {
            "config": name,
            "steps_per_s": round(rate, 1),
            "x_sb3": round(rate / base, 2),
            "x_sb3_paired": round(paired, 2),
            "rounds": rates[name],
        }
        print(
            f"{name:>16}: {rate:7.1f} steps/s  {rate / base:5.2f}x SB3 SAC(n_critics={args.n_critics})"
            f"  (median of per-round ratios {paired:.2f}x)"
        )
        if name in profiles:
            row["profile_ms_per_step"] = profiles[name]
            print(
                " " * 18 + "profile, self CPU ms per step: " + ", ".join(f"{k} {v}" for k, v in profiles[name].items())
            )
        lines.append(row)
    with open(args.out, "a") as out:
        for line in lines:
            out.write(json.dumps(line) + "\n")


if __name__ == "__main__":
    main()
