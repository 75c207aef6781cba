"""The main job: train DASP offline on a Hopper dataset with the authors' hopper-medium settings, evaluate it, save it.

It uses the Minari dataset given by ``--dataset`` when it is stored locally or can be downloaded; on a machine
with no network it builds ``local/hopper/medium-v0`` instead (1M transitions, D4RL's size), from the medium-level
Hopper-v5 behaviour policy shipped with the package, and says so. It prints the dataset used, the settings, the
normalised score (D4RL scale) and where the model and a JSON summary were written.

The settings are the authors' hopper-medium preset with K = 2 perturbations per state and the package's default
DASP model: the paper's with the residual forward model at ``dasp_alpha=1``, the variant that passes the validity
study, at the weight that learned past the data on 1M transitions (``benchmarks/RESULTS.md``).

    python scripts/main_job.py                       # about 29 minutes on 2 CPU cores without AMX
    python scripts/main_job.py --steps 3000000 --num-samples 20   # the authors' budget and K
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import minari
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_dasp import DASP
from sb3_dasp.common.precision import PRECISIONS
from sb3_dasp.dasp.density import DEFAULT_FORWARD_MODEL, FORWARD_MODELS
from sb3_dasp.datasets import DatasetNotFoundError, collect, resolve_dataset
from sb3_dasp.evaluation import evaluate_normalized
from sb3_dasp.presets import preset

LOCAL_ID = "local/hopper/medium-v0"
#: The environment the job's data, settings and evaluation are for.
ENV_ID = "Hopper-v5"
#: The authors' settings the job trains with (sb3_dasp.presets).
PRESET = "hopper-medium"


def get_dataset(dataset_id: str, collect_size: int, seed: int) -> tuple[minari.MinariDataset, str]:
    """The requested dataset, or a locally built medium-level Hopper dataset; with a line saying which."""
    try:
        return resolve_dataset(dataset_id), f"{dataset_id} (Minari)"
    except DatasetNotFoundError:
        print(f"{dataset_id} is neither stored locally nor downloadable here: using a local dataset instead.")
    if LOCAL_ID in minari.list_local_datasets():
        dataset = resolve_dataset(LOCAL_ID, download=False)
        if dataset.total_steps != collect_size:
            print(
                f"Note: {LOCAL_ID} was built earlier with {dataset.total_steps} transitions, not --collect "
                f"{collect_size}: it is used as it is (delete it with `minari delete {LOCAL_ID}` to rebuild it)."
            )
        return dataset, f"{LOCAL_ID}, built earlier on this machine ({dataset.total_steps} transitions)"
    print(f"Building {LOCAL_ID}: {collect_size} transitions of the shipped medium Hopper-v5 policy ...")
    dataset = collect(ENV_ID, LOCAL_ID, policy="medium", size=collect_size, seed=seed)
    return dataset, f"{LOCAL_ID}, built now from the shipped medium Hopper-v5 policy ({collect_size} transitions)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="mujoco/hopper/medium-v0", help="Minari dataset id")
    parser.add_argument("--steps", type=int, default=8_000, help="gradient steps of offline RL")
    parser.add_argument("--pretrain-steps", type=int, default=30_000, help="gradient steps of DASP pretraining")
    parser.add_argument(
        "--collect", type=int, default=1_000_000, help="transitions of the local fallback dataset (D4RL's size)"
    )
    parser.add_argument("--precision", default="auto", choices=PRECISIONS)
    parser.add_argument(
        "--num-samples", type=int, default=2, help="perturbations per state of the RORL and DASP terms (preset: 20)"
    )
    parser.add_argument(
        "--forward-model",
        default=DEFAULT_FORWARD_MODEL,
        choices=FORWARD_MODELS,
        help="the DASP model's forward model (residual: the one that passes the validity study; latent: the paper's)",
    )
    parser.add_argument(
        "--alpha",
        type=float,
        default=None,
        help="weight of the DASP actor term, dasp_alpha (default: the DASP model's, 1 for the residual forward model)",
    )
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="dasp_hopper", help="path of the saved model (.zip is added)")
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error(f"--episodes {args.episodes}: the job evaluates its model, on 1 episode at least")
    existing = [path for path in (args.out + ".zip", args.out + ".json") if Path(path).exists()]
    if existing:  # the model and its summary are written at the end: refused now, before the training
        raise SystemExit(f"{' and '.join(existing)} exist(s): pass another --out or remove them first")

    start = time.time()
    dataset, source = get_dataset(args.dataset, args.collect, args.seed)
    print(f"Data: {source}")
    env_id = dataset.env_spec.id if dataset.env_spec is not None else None
    if env_id != ENV_ID:  # refused before training: the preset and the evaluation are Hopper's
        raise SystemExit(
            f"--dataset {args.dataset}: its environment is {env_id}, while the job trains with the {PRESET} preset "
            f"and evaluates on {ENV_ID}: pass a {ENV_ID} dataset"
        )
    settings = {**preset(PRESET, "dasp"), "num_samples": args.num_samples}
    if args.alpha is not None:
        settings["dasp_alpha"] = args.alpha
    model = DASP(
        "MlpPolicy",
        dataset=dataset,
        **settings,
        policy_kwargs=dict(dasp_forward_model=args.forward_model),
        dasp_pretrain_steps=args.pretrain_steps,
        precision=args.precision,
        seed=args.seed,
        verbose=0,
    )
    print(
        f"Training DASP ({PRESET} preset, K={args.num_samples}, dasp_alpha={model.dasp_alpha:g}, "
        f"{args.forward_model} forward model): {args.pretrain_steps} pretraining + {args.steps} RL gradient steps "
        f"({model.resolved_precision}, {th.get_num_threads()} threads)"
    )
    model.learn(args.steps, progress_bar=True)
    model.save(args.out)  # before the evaluation, so that a failing one loses no training
    eval_env = make_vec_env(ENV_ID, seed=args.seed)  # Monitor-wrapped and seeded: the same score every run
    result = evaluate_normalized(model, eval_env, dataset=dataset, n_eval_episodes=args.episodes)
    summary = {
        "data": source,
        "settings": (
            f"preset {PRESET} with num_samples={args.num_samples}, dasp_alpha={model.dasp_alpha:g}, "
            f"dasp_forward_model={args.forward_model!r}"
        ),
        "gradient_steps": args.steps,
        "dasp_pretrain_steps": args.pretrain_steps,
        "precision": model.resolved_precision,
        "episodes": args.episodes,
        "mean_return": result["mean_return"],
        "std_return": result["std_return"],
        "normalized_score": result["mean_normalized_score"],
        "normalized_score_std": result["std_normalized_score"],
        "minutes": round((time.time() - start) / 60, 1),
        "model": args.out + ".zip",
    }
    Path(args.out + ".json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    print(f"Saved the model to {args.out}.zip and this summary to {args.out}.json")


if __name__ == "__main__":
    main()
