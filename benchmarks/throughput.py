"""Gradient steps per second of SAC-N, EDAC, RORL and DASP at hopper-medium settings, where each step's time goes
by loss term, and how close the step comes to this machine's matmul peak; SB3's SAC with 10 critics is the
reference.

Configurations (``--configs``), each in every precision of ``--precisions`` (bf16: bf16 matmuls under autocast,
the default on an AMX CPU; fp32), with ``--n-critics`` critics of ``--net-arch`` hidden layers (10, 3 x 256):

- ``sacn``: SAC-N;
- ``edac``: EDAC with eta 1;
- ``rorl``: ``preset("hopper-medium", "rorl")``, K = 20 perturbations per state;
- ``dasp``: ``preset("hopper-medium", "dasp")``, the paper's latent forward model at the authors' lambda of 10 (as
  the grids' ``dasp``);
- ``dasp-res``: the same with the residual forward model (the package's default DASP model; its weight does not
  change the step's work);
- ``dasp-authors``: the same with the authors' DASP model (``dasp_model="authors"``), trained on each step's batch,
  on normalised states (the package's default; the grid's ``-authors`` cells feed raw states, as their code: the
  same matmuls, so the same step time).

``--num-samples K [K ...]`` replaces the presets' K (one row per K for RORL and the DASPs). The DASP model is
pretrained for ``--pretrain-steps`` steps by one ``learn()`` call before any timing, so pretraining is not timed;
``--net-arch`` sets the actor's and critics' layers, the DASP model keeps its own (two of 256, the authors' two of
750).
SB3's ``SAC(n_critics=...)`` (SB3's default 2 x 256 networks, fp32) runs in the same process.

Timing: all runs share one process and one Hopper-sized dataset (obs 11, action 3; random transitions, which cost
the update the same as real ones). Every configuration is warmed up, then ``--repeats`` rounds each time every
configuration for ``--steps`` gradient steps; a row's rate is one over its median step time over the rounds, its
ratio to SB3 both the ratio of the medians and the median of the per-round ratios (less exposed to a noisy
machine).

Time per term, by ablation on the same model: a term whose weight is 0 is not computed, so each round also times
the step with the terms switched off one after another (weights set to 0 in the order of :data:`TERM_SWITCHES`:
``dasp_critic_lambda``, ``dasp_alpha``, ``q_ood_reg``, ``q_smooth_reg``, ``policy_smooth_reg``, EDAC's ``eta``). A
term's cost is the step time with it and the earlier terms off subtracted from the time with only the earlier
terms off (the median of that difference over the rounds); what is left when every term is off is ``sacn_core``
(the actor pass, entropy coefficient, SAC-N's ``policy`` and ``td`` terms, both updates, the target update). Work
two terms share is counted in the term switched off last: the actor pass at RORL's perturbed states, which the
DASP actor term reuses, counts in ``policy_smooth``, and ``dasp_actor`` and ``dasp_critic`` are what DASP adds to
RORL (with the authors' model, ``dasp-authors``, trained on each step's batch, ``dasp_actor`` includes that update:
the model trains only while a DASP term is on).

FLOPs: ``torch.utils.flop_counter.FlopCounterMode`` over one gradient step counts the matmuls of the forward and
backward passes (``mm``, ``addmm``, ``bmm``, ``baddbmm``: 2 m n k each; element-wise work and the optimiser are not
counted), and the same ablation splits them by term. Achieved FLOP/s is a row's FLOPs per step over its median
step time. The peak it is compared with is measured in the same run, with the same threads: the best of
``--peak-repeats`` timings of ``torch.bmm`` of the step's dominant shape, [critics, K * batch, width] x
[critics, width, width] at the largest K, in bf16 and in fp32 (bf16 rows are compared with the bf16 peak, fp32 rows
and SB3 with the fp32 peak), taken before and after the timing rounds. The issue's goal, at least 50% of that peak
for RORL and DASP at K = 20, is printed for each such row.

Devices and compilation: ``--device cuda`` runs every row, the peak included, on the GPU (each timing waits for
the GPU's work), and ``--compile MODE`` wraps each model's critics, target critics and actor trunk in
``torch.compile(mode=MODE)`` before the warm-up (``reduce-overhead`` replays CUDA graphs on a GPU); SB3's SAC stays
eager. Every row also prints the hours that the authors' 3M gradient steps would take at its rate.

``--profile N`` profiles N more full steps of each row and splits their self CPU time by operator group;
``--nonfinite-check`` times the models' ``check_finite()`` (``learn()``'s NaN guard). Results are printed and
appended to ``--out`` (JSON lines: a header with the machine and the peaks, then one line per row).

Each round times every row once per variant (up to seven for the DASPs, each K and precision its own row): the
defaults (10 steps, 3 rounds) are sized for the slow K = 20 rows; the fast rows want more steps on their own.

    python -m benchmarks.throughput --steps 10 --repeats 3 --threads 2
    python -m benchmarks.throughput --configs sacn edac --steps 100 --repeats 3 --threads 2
    python -m benchmarks.throughput --configs rorl dasp --precisions bf16 --num-samples 2 5 10 20
    python -m benchmarks.throughput --device cuda --compile reduce-overhead --configs rorl dasp --precisions bf16
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import tempfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure

from benchmarks.common import (
    config_algorithm,
    hopper_sized_dataset,
    machine_description,
    minari_datasets_path,
    spelled_out_command,
)
from benchmarks.timing import bmm_peak, count_flops, profile_steps, time_check_finite, time_steps
from sb3_dasp import DASP, EDAC, RORL, SACN
from sb3_dasp.common.atomic import atomic_append
from sb3_dasp.common.ensemble import DEFAULT_N_CRITICS
from sb3_dasp.common.policies import DEFAULT_NET_ARCH
from sb3_dasp.common.precision import resolve_precision
from sb3_dasp.presets import preset

#: The configurations, in the order they run and print.
CONFIGS = ("sacn", "edac", "rorl", "dasp", "dasp-res", "dasp-authors")
#: The configurations with K perturbations per state (the others have no K).
PERTURBED_CONFIGS = ("rorl", "dasp", "dasp-res", "dasp-authors")
#: The dataset whose authors' settings RORL and DASP run with.
PRESET = "hopper-medium"
#: The issue's goal: this fraction of the matmul peak, for these configurations, at this K.
GOAL_FRACTION, GOAL_CONFIGS, GOAL_K = 0.5, PERTURBED_CONFIGS, preset(PRESET, "rorl")["num_samples"]
#: The authors' number of gradient steps per run, for the projected hours of each row.
AUTHORS_STEPS = 3_000_000
#: ``--compile`` modes (``torch.compile``'s), ``none`` for eager.
COMPILE_MODES = ("none", "default", "reduce-overhead", "max-autotune")
#: The reference row's name.
SB3 = "sb3_sac"
#: The name of what is left of a step when every term is switched off.
CORE = "sacn_core"
#: The terms of the ablation, in the order they are switched off, each with the weight that switches it off.
TERM_SWITCHES = (
    ("dasp_critic", "dasp_critic_lambda"),
    ("dasp_actor", "dasp_alpha"),
    ("ood", "q_ood_reg"),
    ("q_smooth", "q_smooth_reg"),
    ("policy_smooth", "policy_smooth_reg"),
    ("diversity", "eta"),
)


@contextlib.contextmanager
def weights_off(model: object, attributes: Sequence[str]) -> Iterator[None]:
    """Set the term weights ``attributes`` of ``model`` to 0 inside the block (their terms are then not computed).

    :param model: the algorithm
    :param attributes: names of its weight attributes
    """
    saved = {name: getattr(model, name) for name in attributes}
    for name in attributes:
        setattr(model, name, 0.0)
    try:
        yield
    finally:
        for name, value in saved.items():
            setattr(model, name, value)


def active_terms(model: object) -> list[tuple[str, str]]:
    """The terms of :data:`TERM_SWITCHES` that ``model`` computes: those whose weight it has and is positive.

    :param model: the algorithm
    :return: (term, weight attribute) pairs, in switch-off order
    """
    terms = [(term, attr) for term, attr in TERM_SWITCHES if getattr(model, attr, 0.0) > 0]
    # the DASP critic term lives inside Q smoothing: without it, it is not computed
    if getattr(model, "q_smooth_reg", 0.0) == 0:
        terms = [(term, attr) for term, attr in terms if term != "dasp_critic"]
    return terms


@dataclass
class Bench:
    """One row: a model and the step variants timed on it.

    :param config: configuration name
    :param precision: ``"bf16"`` or ``"fp32"``
    :param num_samples: K, None for configurations without perturbations
    :param train: runs that many gradient steps of the model
    :param model: the algorithm (None for SB3's SAC, whose step is not split)
    :param terms: the terms switched off one after another, with their weight attributes
    :param ms: per variant (0: the full step; i: terms 1..i off), milliseconds per step of each round
    :param flops: per variant, matmul FLOPs of one step
    :param extra: measurements added to the row as they are (profile, non-finite check)
    """

    config: str
    precision: str
    num_samples: int | None
    train: Callable[[int], None]
    model: Any = None
    terms: list[tuple[str, str]] = field(default_factory=list)
    ms: list[list[float]] = field(default_factory=list)
    flops: list[int] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        """The row's name in the printed table."""
        return self.config if self.num_samples is None else f"{self.config} K={self.num_samples}"

    def variants(self) -> Iterator[contextlib.AbstractContextManager]:
        """The step variants: the full step, then with terms 1..i switched off, for i = 1..len(terms)."""
        for i in range(len(self.terms) + 1):
            yield weights_off(self.model, [attr for _, attr in self.terms[:i]])


def build_sb3(env: gym.Env, dataset: minari.MinariDataset, args: argparse.Namespace) -> Bench:
    """SB3's SAC with ``--n-critics`` critics, its buffer filled with the dataset's first episode.

    :param env: the environment of its spaces
    :param dataset: the dataset
    :param args: the command line
    :return: its row
    """
    episode = dataset[0]
    sac = SAC(
        "MlpPolicy",
        env,
        buffer_size=len(episode.actions),
        batch_size=args.batch_size,
        policy_kwargs=dict(n_critics=args.n_critics),
        learning_starts=0,
        device=args.device,
        seed=0,
    )
    obs = episode.observations
    for t in range(len(obs) - 1):
        sac.replay_buffer.add(obs[t], obs[t + 1], episode.actions[t], 0.0, False, [{}])
    sac.set_logger(configure(None, []))
    return Bench(SB3, "fp32", None, lambda n: sac.train(gradient_steps=n, batch_size=args.batch_size))


def build(
    config: str, precision: str, num_samples: int | None, dataset: minari.MinariDataset, args: argparse.Namespace
) -> Bench:
    """One configuration's model, after one ``learn()`` step (which pretrains the DASP model of the DASPs).

    :param config: one of :data:`CONFIGS`
    :param precision: ``"bf16"`` or ``"fp32"``
    :param num_samples: K for the perturbed configurations (None: the preset's)
    :param dataset: the dataset
    :param args: the command line
    :return: its row
    """
    policy_kwargs: dict[str, Any] = dict(net_arch=list(args.net_arch))
    kwargs: dict[str, Any] = {}
    if config == "edac":
        algo: type[SACN] = EDAC
        kwargs["eta"] = 1.0
    elif config == "rorl":
        algo = RORL
        kwargs.update(preset(PRESET, "rorl"))
    else:
        algo = DASP if config.startswith("dasp") else SACN
    if config in ("dasp", "dasp-res"):  # what the grids' names mean (the preset, the forward model, the weight)
        named = config_algorithm(config, f"local/{PRESET.replace('-', '/', 1)}-v0")
        assert named is not None
        kwargs.update(named[1], dasp_pretrain_steps=args.pretrain_steps)
        policy_kwargs.update(kwargs.pop("policy_kwargs"))
    elif config == "dasp-authors":  # trained jointly: its own update is part of every step
        kwargs.update(preset(PRESET, "dasp"), dasp_pretrain_steps=args.pretrain_steps)
        policy_kwargs["dasp_model"] = "authors"
    if num_samples is not None:
        kwargs["num_samples"] = num_samples
    kwargs.update(n_critics=args.n_critics)
    model = algo(
        "MlpPolicy",
        dataset=dataset,
        batch_size=args.batch_size,
        precision=precision,
        policy_kwargs=policy_kwargs,
        device=args.device,
        seed=0,
        **kwargs,
    )
    model.set_logger(configure(None, []))
    model.learn(1, log_interval=None)
    if args.compile != "none":
        for module in (model.policy.critic, model.policy.critic_target, model.policy.actor.latent_pi):
            module.compile(mode=args.compile)
    return Bench(
        config,
        precision,
        getattr(model, "num_samples", None),
        lambda n: model.train(gradient_steps=n, batch_size=args.batch_size),
        model,
        active_terms(model),
    )


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    """The command line.

    :param argv: the arguments (None: ``sys.argv``)
    :return: the parsed arguments
    """
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=10, help="timed gradient steps per round and variant")
    parser.add_argument("--repeats", type=int, default=3, help="rounds (medians reported)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed gradient steps per variant first")
    parser.add_argument("--threads", type=int, default=th.get_num_threads(), help="torch threads")
    parser.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="where every row runs")
    parser.add_argument(
        "--compile", choices=COMPILE_MODES, default="none", help="torch.compile mode of the critics and actor"
    )
    parser.add_argument("--configs", nargs="+", choices=CONFIGS, default=list(CONFIGS), help="besides sb3_sac")
    parser.add_argument("--precisions", nargs="+", choices=("bf16", "fp32"), default=["bf16", "fp32"])
    parser.add_argument("--num-samples", type=int, nargs="+", default=None, help="K (default: the presets', 20)")
    parser.add_argument(
        "--n-critics", type=int, default=DEFAULT_N_CRITICS, help="critics of every model, SB3's SAC too"
    )
    parser.add_argument("--net-arch", type=int, nargs="+", default=list(DEFAULT_NET_ARCH), help="hidden layers (ours)")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--dataset-size", type=int, default=20_000, help="random transitions (1000 per episode)")
    parser.add_argument("--pretrain-steps", type=int, default=10, help="untimed DASP model pretraining steps")
    parser.add_argument("--peak-repeats", type=int, default=5, help="timings of the matmul peak (best kept)")
    parser.add_argument("--profile", type=int, default=0, help="also profile this many steps per row")
    parser.add_argument("--nonfinite-check", action="store_true", help="also time check_finite()")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "throughput.jsonl"), help="JSON lines")
    args = parser.parse_args(argv)
    for name in ("steps", "repeats", "threads", "n_critics", "batch_size", "peak_repeats"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1")
    if args.dataset_size < max(1000, args.batch_size):
        parser.error("--dataset-size must be at least 1000 (one episode) and --batch-size")
    if any(k < 1 for k in args.num_samples or ()):
        parser.error("--num-samples must be at least 1")
    if args.device == "cuda" and not th.cuda.is_available():
        parser.error("--device cuda: torch sees no CUDA device here (torch.cuda.is_available() is False)")
    return args


def measure_peaks(args: argparse.Namespace, rows: int) -> dict[str, float]:
    """GFLOP/s of the bmm peak in each precision (bf16 only when a row runs it).

    :param args: the command line
    :param rows: rows of the left matrices
    :return: GFLOP/s by precision
    """
    width = max(args.net_arch)
    dtypes = {"bf16": th.bfloat16, "fp32": th.float32}
    wanted = [p for p in ("bf16", "fp32") if p in args.precisions or p == "fp32"]
    return {p: bmm_peak(args.n_critics, rows, width, dtypes[p], args.peak_repeats, device=args.device) for p in wanted}


def row_of(bench: Bench, base: Bench, peaks: dict[str, float]) -> dict[str, Any]:
    """A row's JSON line: rate, ratio to SB3, time and FLOPs per term, achieved FLOP/s and the peak's fraction.

    :param bench: the row, timed and counted
    :param base: SB3's row, timed in the same rounds
    :param peaks: GFLOP/s of the peak by precision
    :return: the line
    """
    full = bench.ms[0]
    ms = statistics.median(full)
    peak = peaks[bench.precision]
    names = [term for term, _ in bench.terms]
    # variant i - 1 has term i on, variant i has it off; what is left at the end is the core
    ms_terms = {CORE: statistics.median(bench.ms[-1])}
    flop_terms = {CORE: bench.flops[-1]}
    for i, name in enumerate(names, start=1):
        ms_terms[name] = statistics.median(a - b for a, b in zip(bench.ms[i - 1], bench.ms[i], strict=True))
        flop_terms[name] = bench.flops[i - 1] - bench.flops[i]
    term_fraction = {
        name: round(flop_terms[name] / (ms_terms[name] / 1000) / 1e9 / peak, 3) if ms_terms[name] > 0 else None
        for name in ms_terms
    }
    achieved = bench.flops[0] / (ms / 1000) / 1e9
    row: dict[str, Any] = {
        "config": bench.config,
        "precision": bench.precision,
        "num_samples": bench.num_samples,
        "steps_per_s": round(1000 / ms, 1),
        # from the printed ms per step, so that the row's two figures agree
        "hours_for_3m_steps": round(AUTHORS_STEPS * round(ms, 2) / 1000 / 3600, 1),
        "x_sb3": round(statistics.median(base.ms[0]) / ms, 2),
        "x_sb3_paired": round(statistics.median(b / a for a, b in zip(full, base.ms[0], strict=True)), 2),
        "ms_per_step": round(ms, 2),
        "ms_per_term": {name: round(value, 2) for name, value in ms_terms.items()},
        "flops_per_step": bench.flops[0],
        "flops_per_term": flop_terms,
        "achieved_gflop_s": round(achieved, 1),
        "peak_gflop_s": round(peak, 1),
        "peak_fraction": round(achieved / peak, 3),
        "term_peak_fraction": term_fraction,
        "rounds_ms": [round(x, 3) for x in full],
    }
    if bench.model is None:  # SB3's step is not split into terms
        for key in ("ms_per_term", "flops_per_term", "term_peak_fraction"):
            del row[key]
    if bench.config in GOAL_CONFIGS and bench.num_samples == GOAL_K:
        row["goal_met"] = achieved / peak >= GOAL_FRACTION
    row.update(bench.extra)
    return row


def print_row(row: dict[str, Any], label: str) -> None:
    """Print a row: one line of the table, then its time, FLOPs and peak fraction per term.

    :param row: the row's JSON line
    :param label: its name
    """
    print(
        f"{label:>16} {row['precision']:>5} {row['steps_per_s']:8.1f} {row['x_sb3']:6.2f} ({row['x_sb3_paired']:4.2f})"
        f" {row['ms_per_step']:8.2f} {row['flops_per_step'] / 1e9:9.3f} {row['achieved_gflop_s']:8.1f}"
        f" {100 * row['peak_fraction']:6.1f}% {row['hours_for_3m_steps']:8.1f}"
    )
    if len(row.get("ms_per_term", ())) > 1:
        parts = []
        for name, ms in row["ms_per_term"].items():
            fraction = row["term_peak_fraction"][name]
            share = "-" if fraction is None else f"{100 * fraction:.0f}%"
            parts.append(f"{name} {ms:.2f} ms {row['flops_per_term'][name] / 1e9:.3f} GFLOP {share}")
        print(" " * 18 + "per term (ms, GFLOP, % of peak): " + " | ".join(parts))
    if "profile_ms_per_step" in row:
        profile = row["profile_ms_per_step"]
        print(" " * 18 + "profile, self CPU ms per step: " + ", ".join(f"{k} {v}" for k, v in profile.items()))
    if "check_finite_us" in row:
        print(" " * 18 + f"check_finite(): {row['check_finite_us']:.1f} us per call")


def build_benches(args: argparse.Namespace, root: str) -> list[Any]:
    """SB3's reference row, then one row per configuration, precision and K, on one Hopper-sized dataset written
    into ``root`` (as ``MINARI_DATASETS_PATH`` while it is written).

    :param args: the parsed arguments
    :param root: a temporary folder that outlives the rows
    :return: the rows, SB3's first
    """
    ks: list[int | None] = list(args.num_samples or [None])
    with minari_datasets_path(root):
        dataset = hopper_sized_dataset(args.dataset_size)
        benches = [build_sb3(gym.make("Hopper-v5"), dataset, args)]
        for config in args.configs:
            for precision in args.precisions:
                for k in ks if config in PERTURBED_CONFIGS else [None]:
                    benches.append(build(config, precision, k, dataset, args))
    return benches


def measure(benches: list[Any], args: argparse.Namespace, peak_rows: int) -> dict[str, float]:
    """Count every variant's FLOPs, time the rounds, and measure the matmul peaks before and after them.

    :param benches: the rows
    :param args: the parsed arguments
    :param peak_rows: rows of the peak's batched matmul
    :return: the peak GFLOP/s per precision
    """
    peaks = measure_peaks(args, peak_rows)
    for bench in benches:
        for variant in bench.variants():
            with variant:
                bench.train(args.warmup)
                bench.flops.append(count_flops(lambda b=bench: b.train(1)))
            bench.ms.append([])
    for _ in range(args.repeats):
        for bench in benches:
            for i, variant in enumerate(bench.variants()):
                with variant:
                    bench.ms[i].append(time_steps(bench.train, args.steps, args.device))
    # the better of the peaks before and after the rounds: a busy moment only lowers one of them
    after = measure_peaks(args, peak_rows)
    for bench in benches:
        if args.profile:
            bench.extra["profile_ms_per_step"] = profile_steps(bench.train, args.profile)
        if args.nonfinite_check and bench.model is not None:
            us = time_check_finite(bench.model)
            if us is not None:
                bench.extra["check_finite_us"] = round(us, 1)
    return {p: max(gflops, after[p]) for p, gflops in peaks.items()}


def report(benches: list[Any], args: argparse.Namespace, peaks: dict[str, float], peak_rows: int) -> list[dict]:
    """Print the header, the table and the goal lines.

    :param benches: the measured rows, SB3's first
    :param args: the parsed arguments
    :param peaks: the peak GFLOP/s per precision
    :param peak_rows: rows of the peak's batched matmul
    :return: the JSON lines: the header, then one per row
    """
    width = max(args.net_arch)
    header = {
        "command": spelled_out_command("benchmarks.throughput", args, skip=("out",)),
        "machine": machine_description(args.device),
        "torch": th.__version__,
        "threads": args.threads,
        "device": args.device,
        "compile": args.compile,
        "auto_precision": resolve_precision("auto", th.device(args.device)),
        "peak_shape": [[args.n_critics, peak_rows, width], [args.n_critics, width, width]],
        "peak_gflop_s": {p: round(g, 1) for p, g in peaks.items()},
    }
    print(json.dumps(header))
    print(
        f"peak: bmm [{args.n_critics}, {peak_rows}, {width}] x [{args.n_critics}, {width}, {width}], "
        + ", ".join(f"{p} {g:.1f} GFLOP/s" for p, g in peaks.items())
    )
    print(
        f"{'config':>16} {'prec':>5} {'steps/s':>8} {'x SB3':>6} {'(pair)':>6} {'ms/step':>8} {'GFLOP':>9}"
        f" {'GFLOP/s':>8} {'% peak':>7} {'h for 3M':>8}"
    )
    lines: list[dict] = [header]
    for bench in benches:
        row = row_of(bench, benches[0], peaks)
        print_row(row, bench.label)
        lines.append(row)
    goals = [row for row in lines[1:] if "goal_met" in row]
    for row in goals:
        print(
            f"goal: {row['config']} {row['precision']} K={GOAL_K} reaches {100 * row['peak_fraction']:.1f}% of the "
            f"{row['precision']} matmul peak ({row['achieved_gflop_s']:.1f} of {row['peak_gflop_s']:.1f} GFLOP/s); "
            f"goal {100 * GOAL_FRACTION:.0f}%: {'met' if row['goal_met'] else 'not met'}"
        )
    if not goals:
        print(f"goal: no row of {', '.join(GOAL_CONFIGS)} at K={GOAL_K} in this run")
    return lines


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """Build every row, time it, count its FLOPs, measure the peaks, print the table and append it to ``--out``.

    :param argv: the arguments (None: ``sys.argv``)
    :return: the JSON lines written: the header, then one per row
    """
    args = parse_args(argv)
    th.set_num_threads(args.threads)
    peak_rows = max(args.num_samples or [GOAL_K]) * args.batch_size
    with tempfile.TemporaryDirectory() as root:
        benches = build_benches(args, root)
        peaks = measure(benches, args, peak_rows)
    lines = report(benches, args, peaks, peak_rows)
    atomic_append(args.out, "".join(json.dumps(line) + "\n" for line in lines))
    return lines


if __name__ == "__main__":
    main()
