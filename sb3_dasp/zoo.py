"""
RL Zoo integration: run rl-zoo3's own ``train`` and ``enjoy`` (and ``train -optimize``) with ``--algo dasp``.

rl-zoo3 checks ``--algo`` against its ``ALGOS`` registry before anything else, so DASP registers itself first::

    python -m sb3_dasp.zoo train --algo dasp --env Hopper-v5 -conf hyperparams/dasp.yml
    python -m sb3_dasp.zoo enjoy --algo dasp --env Hopper-v5 -f logs/ --no-render
    python -m sb3_dasp.zoo train --algo dasp --env Hopper-v5 -conf hyperparams/dasp.yml -optimize \\
        --storage logs/study.log --study-name dasp-hopper

Training is offline: the zoo's ``n_timesteps`` and ``--eval-freq`` count gradient steps, and the environment the
zoo creates is only used for its spaces (checked against the dataset's) and for evaluation. For ``dasp`` the
zoo's experiment manager is replaced by :class:`DASPExperimentManager`, which drops the online-only keys an
off-policy configuration may carry and logs the D4RL normalised score (``eval/normalized_score``) during training.
"""

import sys
import warnings
from collections.abc import Callable
from typing import Any

import optuna
import rl_zoo3.train
from rl_zoo3.enjoy import enjoy
from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
from rl_zoo3.utils import ALGOS
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback

from sb3_dasp.dasp import DASP
from sb3_dasp.datasets import resolve_dataset
from sb3_dasp.evaluation import NormalizedEvalCallback

#: Name of DASP in rl-zoo3's registries (``--algo dasp``).
ZOO_ALGO = "dasp"

#: Hyperparameters of online off-policy algorithms (SB3's SAC and its zoo configurations) that have no meaning
#: offline: DASP trains on a fixed dataset and never steps the environment. They are dropped with a warning.
ONLINE_ONLY_KEYS = (
    "buffer_size",
    "learning_starts",
    "train_freq",
    "gradient_steps",
    "noise_type",
    "noise_std",
    "optimize_memory_usage",
    "replay_buffer_class",
    "replay_buffer_kwargs",
    "use_sde",
    "sde_sample_freq",
    "use_sde_at_warmup",
)


def sample_dasp_params(
    trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict[str, Any]
) -> dict[str, Any]:
    """
    Sample DASP hyperparameters (rl-zoo3's ``HYPERPARAMS_SAMPLER`` interface).

    The ranges hold the paper's settings (``dasp_alpha`` 0.05-0.1, ``state_noise`` 0.001-0.07, 10 critics) inside;
    ``dasp_alpha`` spans the paper's ablation (0.01-100, Table 5), since at 0.1 the term weighs little here
    (``benchmarks/RESULTS.md``).

    :param trial: the Optuna trial
    :param n_actions: number of actions (unused: DASP has no action noise)
    :param n_envs: number of environments (unused: training is offline)
    :param additional_args: the zoo's extra arguments (unused)
    :return: DASP constructor arguments
    """
    params = {
        "learning_rate": trial.suggest_float("learning_rate", 3e-5, 1e-3, log=True),
        "dasp_alpha": trial.suggest_float("dasp_alpha", 0.01, 100.0, log=True),
        "state_noise": trial.suggest_float("state_noise", 1e-4, 0.1, log=True),
        "n_critics": trial.suggest_categorical("n_critics", [2, 5, 10]),
        # "auto": the median DASP loss on the data; numbers are nats per (normalised) state dimension (on Hopper
        # the data's loss has its 10% and 50% quantiles near -2.3 and -1.9; random actions reach +5)
        "dasp_tau": trial.suggest_categorical("dasp_tau", ["auto", -2.5, -2.0, -1.0, 0.0]),
    }
    return convert_dasp_params(params)


def convert_dasp_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """
    Turn the parameters of a trial into DASP constructor arguments (rl-zoo3's ``HYPERPARAMS_CONVERTER``
    interface, used by ``--trial-id``): the sampler's parameters already are constructor arguments.

    :param sampled_params: the trial's parameters
    :return: DASP constructor arguments
    """
    return dict(sampled_params)


class DASPExperimentManager(ExperimentManager):
    """
    rl-zoo3's ``ExperimentManager`` with the changes offline DASP needs; other algorithms are left as they are.

    - a single environment: ``n_envs`` would divide the zoo's ``eval_freq`` and ``save_freq``, which count
      gradient steps here;
    - the online-only keys of :data:`ONLINE_ONLY_KEYS` are dropped with a warning;
    - ``normalize`` (``VecNormalize``) is refused: its statistics would never be updated since the environment is
      not stepped; ``normalize_observations: true`` normalises with the dataset's statistics instead;
    - the evaluation callback is :class:`~sb3_dasp.evaluation.NormalizedEvalCallback`, which also logs
      ``eval/normalized_score`` when the dataset's metadata has ``ref_min_score`` and ``ref_max_score``, and
      saves ``last_model.zip`` next to ``best_model.zip``.

    The hyperparameters must name the dataset (``dataset: mujoco/hopper/medium-v0``). During ``-optimize`` the
    objective stays the zoo's mean evaluation return.
    """

    dataset: str | None = None
    download: bool = True

    def _preprocess_hyperparams(
        self, hyperparams: dict[str, Any]
    ) -> tuple[dict[str, Any], Callable | None, list[BaseCallback], Callable | None]:
        if self.algo != ZOO_ALGO:
            return super()._preprocess_hyperparams(hyperparams)
        if hyperparams.get("n_envs", 1) != 1:
            warnings.warn(
                f"DASP trains offline on one environment: ignoring n_envs={hyperparams['n_envs']}", stacklevel=2
            )
        hyperparams.pop("n_envs", None)
        dropped = sorted(key for key in ONLINE_ONLY_KEYS if key in hyperparams)
        if dropped:
            warnings.warn(
                f"DASP trains offline: ignoring the online-only hyperparameters {', '.join(dropped)}", stacklevel=2
            )
        for key in dropped:
            del hyperparams[key]
        if hyperparams.get("normalize"):
            raise ValueError(
                "DASP never steps its environment, so VecNormalize statistics would never be updated: "
                "use 'normalize_observations: true' (the dataset's statistics) instead of 'normalize'"
            )
        if not isinstance(hyperparams.get("dataset"), str):
            raise ValueError(
                f"The DASP hyperparameters for {self.env_name.gym_id} name no dataset: add 'dataset: <Minari id>' "
                "to the configuration or pass -params dataset:\"'<Minari id>'\""
            )
        self.dataset = hyperparams["dataset"]
        self.download = hyperparams.get("download", True)
        return super()._preprocess_hyperparams(hyperparams)

    def create_callbacks(self) -> None:
        super().create_callbacks()
        if self.algo != ZOO_ALGO:
            return
        self.callbacks = [
            self._normalized_eval_callback(callback) if type(callback) is EvalCallback else callback
            for callback in self.callbacks
        ]

    def _normalized_eval_callback(self, callback: EvalCallback) -> NormalizedEvalCallback:
        """
        The zoo's evaluation callback, with the same settings, as a ``NormalizedEvalCallback``.

        :param callback: the ``EvalCallback`` the zoo created
        :return: the callback that replaces it
        """
        assert self.dataset is not None
        metadata = resolve_dataset(self.dataset, download=self.download).storage.metadata
        return NormalizedEvalCallback(
            callback.eval_env,
            ref_min_score=metadata.get("ref_min_score"),
            ref_max_score=metadata.get("ref_max_score"),
            callback_on_new_best=callback.callback_on_new_best,
            n_eval_episodes=callback.n_eval_episodes,
            eval_freq=callback.eval_freq,
            log_path=self.save_path,
            best_model_save_path=callback.best_model_save_path,
            deterministic=callback.deterministic,
            verbose=callback.verbose,
        )


def register() -> None:
    """
    Register DASP with rl-zoo3 as ``dasp``: in ``ALGOS``, ``HYPERPARAMS_SAMPLER`` and ``HYPERPARAMS_CONVERTER``, and
    make the zoo's ``train`` use :class:`DASPExperimentManager`. Idempotent.
    """
    ALGOS[ZOO_ALGO] = DASP
    HYPERPARAMS_SAMPLER[ZOO_ALGO] = sample_dasp_params
    HYPERPARAMS_CONVERTER[ZOO_ALGO] = convert_dasp_params
    rl_zoo3.train.ExperimentManager = DASPExperimentManager  # type: ignore[misc]


#: The rl-zoo3 commands the entry point runs (``train`` also runs ``-optimize``).
COMMANDS = {"train": rl_zoo3.train.train, "enjoy": enjoy}


def main(argv: list[str] | None = None) -> None:
    """
    Register DASP, then run an rl-zoo3 command with its own arguments: ``train ...`` or ``enjoy ...``.

    :param argv: the command and its arguments (None: ``sys.argv[1:]``)
    """
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in COMMANDS:
        raise SystemExit(f"usage: python -m sb3_dasp.zoo {{{','.join(COMMANDS)}}} [rl-zoo3 arguments, see --help]")
    register()
    sys.argv = [f"{sys.argv[0]} {argv[0]}", *argv[1:]]
    COMMANDS[argv[0]]()


if __name__ == "__main__":
    main()
