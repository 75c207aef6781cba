"""How well one step's update at a small K (perturbations per state) stands in for the update at the authors' K = 20,
measured on a trained RORL or DASP model without training it.

    MINARI_DATASETS_PATH=/work/data/minari python -m benchmarks.k_fidelity --model ZIP \\
        --dataset bench1m/hopper/medium-v0 --ks 1 2 5 10 20 --batches 16

For each of ``--batches`` batches (the same transitions and actor samples for every K), and each K of ``--ks``, the
model's actor and critic losses are computed as a gradient step computes them, with fresh perturbations, and their
gradients taken with respect to the actor's and the critics' parameters (no parameter changes: the entropy
coefficient's step is not taken either). Printed and written to ``--out`` (JSON, and markdown beside it), per K:

- each loss term's mean over the batches (``q_smooth`` and ``policy_smooth`` take a max over the K perturbations,
  so they grow with K);
- the cosine similarity of each network's gradient with the one at the reference K (``--reference``, the largest
  of ``--ks`` by default), mean over batches, for the whole loss and for its perturbed terms alone (all but SAC-N's
  ``policy`` and ``td``, which do not depend on K); the reference K against itself, with other perturbations of the
  same batch, is the noise floor: a K whose cosines reach it moves the parameters as the reference does, up to the
  reference's own randomness;
- the ratio of the gradients' norms to the reference's (the median over batches: the max over perturbations of
  policy smoothing has a long tail), and the perturbed terms' share of each network's gradient norm (how much of
  the update K can change at all).

This is the step-level half of the CPU-preset question (the smallest K whose 30k-step result stays within noise of
K = 20's): it says which K change each update little, not how small changes add up over training, which only
learning runs show.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from benchmarks.common import machine_description, other_training_data, refuse_overwrite
from sb3_dasp import ALGORITHMS, RORL
from sb3_dasp.common.atomic import atomic_write
from sb3_dasp.common.saving import read_saved_data
from sb3_dasp.datasets import resolve_dataset
from sb3_dasp.sac_n.sac_n import LossTerms

#: The terms SAC-N computes, which do not depend on K; every other term is one of the perturbed ones.
BASE_TERMS = ("policy", "td")
#: The gradients measured: each network's, of all its terms and of its perturbed terms alone.
GRADIENTS = ("critic", "critic_perturbed", "actor", "actor_perturbed")


def flat_gradient(loss: th.Tensor, params: Sequence[th.Tensor], retain_graph: bool = False) -> th.Tensor:
    """The gradient of ``loss`` with respect to ``params``, flattened (zeros for a parameter it does not reach)."""
    grads = th.autograd.grad(loss, params, allow_unused=True, retain_graph=retain_graph)
    return th.cat([(th.zeros_like(p) if g is None else g).flatten() for p, g in zip(params, grads, strict=True)])


def _gradients(terms: LossTerms, params: Sequence[th.Tensor]) -> tuple[th.Tensor, th.Tensor]:
    """The flat gradients of all the terms and of the perturbed ones alone (zeros where there are none)."""
    perturbed = [value for name, value in terms.items() if name not in BASE_TERMS]
    if not perturbed:
        return flat_gradient(terms.total, params), th.cat([th.zeros_like(p).flatten() for p in params])
    perturbed_grad = flat_gradient(th.stack(perturbed).sum(), params, retain_graph=True)
    return flat_gradient(terms.total, params), perturbed_grad


def step_gradients(model: RORL, batch_seed: int, draw_seed: int) -> tuple[dict[str, float], dict[str, th.Tensor]]:
    """One step's loss terms and gradients at the model's current K, without taking the step.

    :param model: the model, with ``num_samples`` set to the K to measure
    :param batch_seed: seed of the transitions and the actor's samples (the same batch for every K)
    :param draw_seed: seed of the perturbations
    :return: the terms' values, and the flat gradients of :data:`GRADIENTS`
    """
    np.random.seed(batch_seed)  # SB3's replay buffer samples with NumPy's global stream
    th.manual_seed(batch_seed)
    batch = model._sample_batch(model.batch_size, update_ent_coef=False)
    th.manual_seed(draw_seed)
    actor_terms, critic_terms = model._step_losses(batch)  # as train() computes them
    grads: dict[str, th.Tensor] = {}
    grads["actor"], grads["actor_perturbed"] = _gradients(
        actor_terms, [p for p in model.actor.parameters() if p.requires_grad]
    )
    grads["critic"], grads["critic_perturbed"] = _gradients(critic_terms, list(model.critic.parameters()))
    values = {name: float(value.detach()) for name, value in (*actor_terms.items(), *critic_terms.items())}
    return values, grads


def _cosine(a: th.Tensor, b: th.Tensor) -> float:
    return float(th.nn.functional.cosine_similarity(a, b, dim=0))


def measure(model: RORL, ks: Sequence[int], reference: int, batches: int, seed: int) -> dict[int, dict[str, Any]]:
    """The terms and gradient agreement of every K with the reference K (see the module docstring).

    :param model: the model (its ``num_samples`` is restored afterwards)
    :param ks: the K to measure
    :param reference: the reference K (measured twice, with two perturbation draws)
    :param batches: batches to average over
    :param seed: first batch seed
    :return: per K: ``terms`` (means), then for each gradient of :data:`GRADIENTS` its cosine with the reference's
        (``cos_<name>``, and its std over batches) and its norm over the reference's (``norm_<name>``, the median
        over batches), and each network's perturbed share (``share_<network>``, the norm of its perturbed terms'
        gradient over its whole gradient's), the others means over batches; the reference K's row is its second
        draw against the first
    """
    saved = model.num_samples
    rows: dict[int, dict[str, list[float]]] = {k: defaultdict(list) for k in ks}
    model.policy.set_training_mode(True)
    try:
        for b in range(batches):
            batch_seed = seed + b
            model.num_samples = reference
            _, ref = step_gradients(model, batch_seed, draw_seed=10**6 + batch_seed)
            for k in ks:
                model.num_samples = k
                values, grads = step_gradients(model, batch_seed, draw_seed=2 * 10**6 + batch_seed)
                row = rows[k]
                for name, value in values.items():
                    row[f"term/{name}"].append(value)
                for name in GRADIENTS:
                    row[f"cos_{name}"].append(_cosine(grads[name], ref[name]))
                    row[f"norm_{name}"].append(float(grads[name].norm() / ref[name].norm()))
                for network in ("critic", "actor"):
                    row[f"share_{network}"].append(float(grads[f"{network}_perturbed"].norm() / grads[network].norm()))
    finally:
        model.num_samples = saved
    results: dict[int, dict[str, Any]] = {}
    for k, row in rows.items():
        terms = {name.removeprefix("term/"): float(np.mean(v)) for name, v in row.items() if name.startswith("term/")}
        stats = {name: float(np.mean(v)) for name, v in row.items() if not name.startswith(("term/", "norm_"))}
        stats.update({name: float(np.median(v)) for name, v in row.items() if name.startswith("norm_")})
        stats.update({f"cos_{name}_std": float(np.std(row[f"cos_{name}"])) for name in GRADIENTS})
        results[k] = {"terms": terms, **stats}
    return results


def markdown(results: dict[int, dict[str, Any]], reference: int) -> str:
    """Two tables, one row per K: the terms' means; the gradients' agreement with the reference.

    :param results: :func:`measure`'s
    :param reference: the reference K
    :return: markdown
    """
    names = list(next(iter(results.values()))["terms"])
    label = {k: f"{k} (noise floor)" if k == reference else str(k) for k in results}
    lines = ["| K | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for k, row in sorted(results.items()):
        lines.append(f"| {label[k]} | " + " | ".join(f"{row['terms'][name]:.4g}" for name in names) + " |")
    lines += [
        "",
        f"Cosine with the gradient at K = {reference} (mean ± std over batches), norm ratio to it (median over "
        "batches), and the perturbed terms' share of each network's gradient norm:",
        "",
        "| K | "
        + " | ".join(f"cos {name}" for name in GRADIENTS)
        + " | "
        + " | ".join(f"norm {name}" for name in GRADIENTS)
        + " | share critic | share actor |",
        "|---|" + "---|" * (2 * len(GRADIENTS) + 2),
    ]
    for k, row in sorted(results.items()):
        lines.append(
            f"| {label[k]} | "
            + " | ".join(f"{row[f'cos_{name}']:.3f} ± {row[f'cos_{name}_std']:.3f}" for name in GRADIENTS)
            + " | "
            + " | ".join(f"{row[f'norm_{name}']:.2f}" for name in GRADIENTS)
            + f" | {row['share_critic']:.3f} | {row['share_actor']:.3f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Measure the model's step at each K, print the tables and write ``--out`` (JSON) and its markdown beside it.

    :param argv: the arguments (None: ``sys.argv``)
    :return: the JSON report
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", required=True, help="a saved RORL or DASP model (zip)")
    parser.add_argument("--dataset", required=True, help="the Minari dataset id it was trained on")
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 2, 5, 10, 20], help="the K to measure")
    parser.add_argument("--reference", type=int, default=None, help="the reference K (default: the largest --ks)")
    parser.add_argument("--batches", type=int, default=16, help="batches to average over")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first batch")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--out", default=None, help="JSON output (default: k_fidelity.json beside the model)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    args = parser.parse_args(argv)
    if min(args.ks) < 1 or args.batches < 1:
        parser.error(f"--ks {args.ks} and --batches {args.batches} must be at least 1")
    reference = max(args.ks) if args.reference is None else args.reference
    if reference not in args.ks:
        parser.error(f"--reference {reference} is not one of --ks {args.ks}: add it")
    algorithm = read_saved_data(args.model).get("algorithm")
    algo = ALGORITHMS.get(str(algorithm).lower())  # zips name the class that saved them
    if algo is None or not issubclass(algo, RORL):
        parser.error(f"--model {args.model} was saved by {algorithm!r}: give a RORL or DASP model")
    other = other_training_data(args.model, args.dataset)
    if other:
        parser.error(other)
    out = Path(args.out) if args.out else Path(args.model).parent / "k_fidelity.json"
    refuse_overwrite(out, out.with_suffix(".md"), overwrite=args.overwrite)
    th.set_num_threads(args.threads)
    model = algo.load(args.model, dataset=resolve_dataset(args.dataset, download=False), device="cpu")
    results = measure(model, sorted(set(args.ks)), reference, args.batches, args.seed)
    command = "python -m benchmarks.k_fidelity " + shlex.join(sys.argv[1:] if argv is None else argv)
    report = {
        "command": command,
        "machine": machine_description(),
        "model_steps": model.num_timesteps,
        "precision": model.resolved_precision,
        "reference": reference,
        "results": {str(k): row for k, row in results.items()},
    }
    text = (
        f"Command: `{command}`\n\nMachine: {machine_description()}. Model at {model.num_timesteps} steps, "
        f"{model.resolved_precision}; {args.batches} batches.\n\n" + markdown(results, reference)
    )
    with atomic_write(out, "w") as file:
        file.write(json.dumps(report, indent=1))
    with atomic_write(out.with_suffix(".md"), "w") as file:
        file.write(text)
    print(text)
    return report


if __name__ == "__main__":
    main()
