"""Inference speed and memory of a deployed actor: ``model.predict``, the TorchScript export and the ONNX export
(ONNX Runtime), at batch 1 and batch 256, on one thread.

    python -m benchmarks.inference                        # trains a Hopper-sized SACN model first
    python -m benchmarks.inference --model MODEL.zip      # any sb3_dasp zip

Without ``--model`` it trains a Hopper-medium-sized model (obs 11, action 3, the default actor of three hidden
layers of 256) for ``--train-steps`` gradient steps on random Hopper-sized transitions: speed and memory do not
depend on what the weights learned. It exports the actor to both formats, then measures each artefact in a fresh
process of its own: ``predict`` imports sb3_dasp and loads the zip, TorchScript imports only torch, ONNX imports only
onnxruntime. Each process runs on one thread (``torch.set_num_threads(1)``, ONNX Runtime
``intra_op_num_threads=1``, ``OMP_NUM_THREADS=1``), warms up, then times single calls for ``--seconds`` per batch
size: numpy observations in, numpy actions out (batch 1: one observation, ``(11,)``, as an env loop passes it; the
ONNX graph takes it as ``(1, 11)``). Actions per second are the batch size over the mean call time.

Memory is the resident set size (VmRSS) the loading adds in that fresh process, its runtime library already
imported (``load MiB``): it includes one-time costs of the first load (modules imported lazily, allocator pools),
so a second copy is loaded after it and what that adds is reported too (``2nd copy MiB``: what the artefact
itself holds). The RSS of the process with the runtime imported but nothing loaded (``runtime MiB``) and the
artefact's file size are reported beside them. Each process also computes the actions of one fixed batch,
which must equal ``predict``'s. The table is printed; one JSON line per run (command, machine, date, results) is
appended to ``--out``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import ACT_DIM, OBS_DIM, hopper_sized_dataset, machine_description, minari_datasets_path
from sb3_dasp import ALGORITHMS
from sb3_dasp.common.atomic import atomic_append

ROOT = Path(__file__).resolve().parents[1]
KINDS = ("predict", "torchscript", "onnx")
#: Batch of the cross-check of the artefacts' actions, and the seed of all observations.
CHECK_BATCH, SEED = 256, 0


def rss_mib() -> float:
    """The resident set size of this process in MiB (Linux ``/proc/self/status``)."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def observations(batch: int, n: int) -> list[np.ndarray]:
    """``n`` float32 batches of Hopper-like observations (standard normal; a batch of 1 is one observation)."""
    rng = np.random.default_rng(SEED)
    pool = [rng.standard_normal((batch, OBS_DIM)).astype(np.float32) for _ in range(n)]
    return [obs[0] for obs in pool] if batch == 1 else pool


def time_calls(call: Callable[[np.ndarray], Any], batch: int, seconds: float) -> dict[str, float]:
    """Warm ``call`` up, then time single calls on batches of ``batch`` for ``seconds`` (at least 200 calls).

    :param call: numpy observations to numpy actions
    :param batch: batch size
    :param seconds: time budget of the timed calls
    :return: actions per second, p50 and p99 latency in microseconds, number of timed calls
    """
    pool = observations(batch, 64)
    for i in range(100):
        call(pool[i % len(pool)])
    durations = []
    start = time.perf_counter()
    while len(durations) < 200 or time.perf_counter() - start < seconds:
        obs = pool[len(durations) % len(pool)]
        begin = time.perf_counter_ns()
        call(obs)
        durations.append(time.perf_counter_ns() - begin)
    micros = np.array(durations) / 1e3
    return {
        "actions_per_s": batch / (micros.mean() / 1e6),
        "p50_us": float(np.percentile(micros, 50)),
        "p99_us": float(np.percentile(micros, 99)),
        "calls": len(durations),
    }


def runtime(kind: str) -> Callable[[str], Callable[[np.ndarray], np.ndarray]]:
    """Import the runtime of ``kind`` only, on one thread.

    :param kind: ``"predict"`` (sb3_dasp), ``"torchscript"`` (torch) or ``"onnx"`` (onnxruntime)
    :return: a function that loads an artefact (the model zip or the exported file) into a function of numpy
        observations to numpy actions
    """
    if kind == "onnx":
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL

        def load_onnx(path: str) -> Callable[[np.ndarray], np.ndarray]:
            session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
            # ONNX fixes the rank of the graph's input: one observation goes in as a batch of one
            return lambda obs: session.run(None, {"obs": obs if obs.ndim == 2 else obs[None]})[0]

        return load_onnx
    import torch as th

    th.set_num_threads(1)
    th.set_num_interop_threads(1)
    if kind == "torchscript":

        def load_torchscript(path: str) -> Callable[[np.ndarray], np.ndarray]:
            actor = th.jit.load(path)

            def call(obs: np.ndarray) -> np.ndarray:
                with th.inference_mode():
                    return actor(th.from_numpy(obs)).numpy()

            return call

        return load_torchscript
    from sb3_dasp.export import load_model

    def load_predict(path: str) -> Callable[[np.ndarray], np.ndarray]:
        model = load_model(path)
        return lambda obs: model.predict(obs, deterministic=True)[0]

    return load_predict


def worker(kind: str, path: str, batches: list[int], seconds: float) -> dict[str, Any]:
    """Measure one artefact in this (fresh) process: the memory its loading adds, then its speed at each batch size.

    The first load also pays one-time costs (lazily imported modules, allocator pools); a second copy, loaded
    after it, shows what the artefact itself holds.
    """
    load = runtime(kind)
    before = rss_mib()
    call = load(path)
    after_first = rss_mib()
    second = load(path)
    after_second = rss_mib()
    del second
    check = observations(CHECK_BATCH, 1)[0]
    result: dict[str, Any] = {
        "kind": kind,
        "runtime_mib": round(before, 1),
        "load_mib": round(after_first - before, 2),
        "second_copy_mib": round(after_second - after_first, 2),
        "file_bytes": os.path.getsize(path),
        "check_actions": np.asarray(call(check)).reshape(CHECK_BATCH, ACT_DIM).tolist(),
        "batches": {},
    }
    for batch in batches:
        result["batches"][str(batch)] = time_calls(call, batch, seconds)
    return result


def run_worker(kind: str, path: Path, batches: list[int], seconds: float) -> dict[str, Any]:
    """Run :func:`worker` in a fresh interpreter, on one thread."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "benchmarks.inference", "--worker", kind, str(path)]
    command += ["--batches", ",".join(map(str, batches)), "--seconds", str(seconds)]
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"the {kind} worker failed:\n{done.stderr}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def train_model(path: Path, algorithm: str, steps: int) -> dict[str, Any]:
    """Train a Hopper-sized model (default actor: three hidden layers of 256) on random transitions; save it.

    :param path: where to save the zip
    :param algorithm: SACN, EDAC, RORL or DASP
    :param steps: gradient steps
    :return: what was trained
    """
    cls = {c.__name__: c for c in ALGORITHMS.values()}[algorithm]
    extra = {"dasp_pretrain_steps": steps // 2} if algorithm == "DASP" else {}
    with tempfile.TemporaryDirectory() as datasets, minari_datasets_path(datasets):
        dataset = hopper_sized_dataset(20_000)
        model = cls(dataset=dataset, normalize_observations=True, precision="fp32", seed=SEED, **extra)
        model.learn(steps)
    model.save(path)
    return {"trained": f"{algorithm}, {steps} gradient steps on 20,000 random Hopper-sized transitions"}


def table(results: list[dict[str, Any]], batches: list[int]) -> str:
    """The printed table: one row per artefact and batch size."""
    header = f"{'artefact':<12} {'batch':>5} {'actions/s':>11} {'p50 us':>9} {'p99 us':>9} {'load MiB':>9}"
    header += f" {'2nd copy MiB':>12} {'runtime MiB':>11} {'file KiB':>9}"
    rows = [header, "-" * len(header)]
    for result in results:
        for batch in batches:
            cell = result["batches"][str(batch)]
            rows.append(
                f"{result['kind']:<12} {batch:>5} {cell['actions_per_s']:>11,.0f} {cell['p50_us']:>9.1f}"
                f" {cell['p99_us']:>9.1f} {result['load_mib']:>9.2f} {result['second_copy_mib']:>12.2f}"
                f" {result['runtime_mib']:>11.1f}"
                f" {result['file_bytes'] / 1024:>9.1f}"
            )
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", help="an sb3_dasp model zip (default: train a Hopper-sized one)")
    parser.add_argument("--algorithm", default="SACN", choices=[cls.__name__ for cls in ALGORITHMS.values()])
    parser.add_argument("--train-steps", type=int, default=200, help="gradient steps of the trained model")
    parser.add_argument("--batches", default="1,256", help="comma-separated batch sizes")
    parser.add_argument("--seconds", type=float, default=2.0, help="timed seconds per artefact and batch size")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "inference.jsonl"))
    parser.add_argument("--worker", choices=KINDS, help=argparse.SUPPRESS)
    parser.add_argument("artefact", nargs="?", help=argparse.SUPPRESS)
    args = parser.parse_args()
    batches = [int(b) for b in args.batches.split(",")]
    if args.worker:
        print(json.dumps(worker(args.worker, args.artefact, batches, args.seconds)))
        return

    from sb3_dasp.export import export_policy, load_model

    with tempfile.TemporaryDirectory() as tmp:
        model_path = Path(args.model) if args.model else Path(tmp) / "model.zip"
        about = {"model": str(model_path)} if args.model else train_model(model_path, args.algorithm, args.train_steps)
        metadata = export_policy(model_path, Path(tmp) / "actor.onnx", format="onnx")
        export_policy(model_path, Path(tmp) / "actor.pt", format="torchscript")
        model = load_model(model_path)
        if model.observation_space.shape != (OBS_DIM,) or model.action_space.shape != (ACT_DIM,):
            parser.error(f"{model_path} is not Hopper-sized (obs {OBS_DIM}, action {ACT_DIM})")
        about.update(algorithm=metadata["algorithm"], net_arch=metadata["actor"]["net_arch"])
        about.update(
            actor_parameters=metadata["actor"]["parameters"], normalization=metadata["normalization"]["enabled"]
        )
        paths = {"predict": model_path, "torchscript": Path(tmp) / "actor.pt", "onnx": Path(tmp) / "actor.onnx"}
        results = [run_worker(kind, paths[kind], batches, args.seconds) for kind in KINDS]
    reference = np.array(results[0]["check_actions"])
    for result in results:
        # every artefact's actions of the fixed batch against predict's, then drop them from the record
        result["max_abs_diff_vs_predict"] = float(np.abs(np.array(result.pop("check_actions")) - reference).max())

    import onnxruntime
    import torch

    command = shlex.join(["python", "-m", "benchmarks.inference", *sys.argv[1:]])
    machine = machine_description()
    printed = table(results, batches)
    print(f"{command}\n{about}\n{machine}\n")
    print(printed)
    print("max |action - predict| on a fixed batch of 256:", {r["kind"]: r["max_abs_diff_vs_predict"] for r in results})
    record = {
        "command": command,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine,
        "versions": {"torch": torch.__version__, "onnxruntime": onnxruntime.__version__},
        "threads": 1,
        "memory": "load_mib: VmRSS added by loading the artefact in a fresh process with its runtime imported; "
        "second_copy_mib: VmRSS added by loading a second copy after it (without one-time costs); "
        "runtime_mib: VmRSS of that process before the load",
        **about,
        "results": results,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_append(args.out, json.dumps(record) + "\n")


if __name__ == "__main__":
    main()
