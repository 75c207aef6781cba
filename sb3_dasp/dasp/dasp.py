"""DASP: RORL with Density-Aware Safety Perception (Algorithm 1 of the paper, on the RORL base of its code)."""

from __future__ import annotations

from typing import Any, ClassVar, NamedTuple

import torch as th
from gymnasium import spaces
from minari import MinariDataset
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples
from stable_baselines3.common.utils import configure_logger
from tqdm.rich import tqdm

from sb3_dasp.common.offline_sac import FINITE_CHECK_INTERVAL, NonFiniteTrainingError
from sb3_dasp.common.precision import autocast
from sb3_dasp.common.torch_utils import frozen
from sb3_dasp.common.validation import check_bool, check_kwargs, check_number
from sb3_dasp.dasp.authors_model import AuthorsLossTerms
from sb3_dasp.dasp.density import DEFAULT_FORWARD_MODEL, DASPLossTerms, DASPModel
from sb3_dasp.dasp.policies import DASPPolicy, MlpPolicy
from sb3_dasp.presets import AUTHORS_DASP_LAMBDA
from sb3_dasp.rorl.rorl import DEFAULTS as RORL_DEFAULTS
from sb3_dasp.rorl.rorl import RORL
from sb3_dasp.sac_n.sac_n import LossTerms, TrainBatch

#: Transitions scored to pick ``dasp_tau="auto"``.
TAU_SAMPLE_SIZE = 50_000


class DASPSchedule(NamedTuple):
    """How DASP trains a DASP model by default: pretraining steps at the first ``learn()``, then finetuning or not.

    :param pretrain_steps: the default of ``dasp_pretrain_steps``
    :param finetune: the default of ``dasp_finetune``
    """

    pretrain_steps: int
    finetune: bool


#: The defaults of ``dasp_pretrain_steps`` and ``dasp_finetune`` per DASP model (the policy's ``dasp_model``): the
#: paper's is pretrained (Algorithm 1) then frozen; the authors' code trains its model jointly with the RL from the
#: first step, with no pretraining.
DASP_SCHEDULES = {"paper": DASPSchedule(100_000, False), "authors": DASPSchedule(0, True)}

#: The default of ``dasp_alpha`` per DASP model (the policy's ``dasp_variant``): the authors' lambda for their model
#: and for the paper's latent one; 1 for the paper's model with the residual forward model, the default, whose
#: score has another scale: at 10 its actor term holds the policy at the data's level (``benchmarks/RESULTS.md``).
DASP_ALPHAS = {"residual": 1.0, "latent": AUTHORS_DASP_LAMBDA, "authors": AUTHORS_DASP_LAMBDA}


class DASP(RORL):
    """
    Density-Aware Safety Perception (Jiang et al., IJCAI 2025) on the RORL base, as the authors' code trains it.

    The DASP model predicts the consequence s' of an action and scores its data density; its per-sample
    ``penalty(s, a)`` is lower where the data is. The policy's ``dasp_model`` picks it:

    - ``"paper"`` (default, :class:`~sb3_dasp.dasp.density.DASPModel`, a variational dynamics-and-density model,
      with the residual forward model by default, the policy's ``dasp_forward_model``): the score is
      R(s, a) = ``-max(L(s, a, s'_hat), tau)`` in nats per state dimension, the penalty ``max(L, tau)``;
    - ``"authors"`` (:class:`~sb3_dasp.dasp.authors_model.AuthorsDASPModel`, the VAE of the authors' code): the penalty
      is the authors' loss at (s, a) itself, unclipped, and the score R minus that loss.

    On top of RORL's terms DASP adds:

    - ``dasp_actor`` (actor): ``dasp_alpha * mean penalty(s_hat2, a_hat)`` (for the paper's model
      ``-dasp_alpha * mean R``), where a_hat are the actor's reparametrised actions at the policy-smoothing term's
      perturbed states and s_hat2 a fresh set of K perturbations of radius ``policy_smooth_eps``: actions taken
      off the data are pushed toward consequences where the data is;
    - inside ``q_smooth`` (critics): each member's Q at a perturbed state is pulled toward its Q at the dataset
      state minus ``dasp_critic_lambda`` times the model's critic penalty at the perturbed state and the dataset
      action (detached): ``max(L(s_hat, a) - tau, 0)`` for the paper's model, the authors' loss at (s_hat, a) for
      theirs; so that values fall where the consequences leave the data.

    The DASP model is pretrained for ``dasp_pretrain_steps`` at the first ``learn()`` (Algorithm 1), then frozen,
    or trained on each step's batch after the actor's and critics' updates with ``dasp_finetune=True``. Both
    default to the model's schedule (:data:`DASP_SCHEDULES`): the paper's model is pretrained for 100,000 steps
    and frozen; the authors' model, as in their code, is not pretrained and is trained jointly with the RL from
    the first step. With ``dasp_alpha=0`` and ``dasp_critic_lambda=0`` DASP is RORL, bit for bit, and the DASP
    model is never trained.

    :param policy: the policy model (``"MlpPolicy"`` or a :class:`DASPPolicy` subclass)
    :param env: the environment, for evaluation and spaces; None recovers it from the dataset
    :param dataset: a Minari dataset id, a ``MinariDataset``, or None (when loading)
    :param dasp_alpha: weight of the DASP actor term; None: the DASP model's own (:data:`DASP_ALPHAS`): 1 for the
        default, the paper's model with the residual forward model, the authors' lambda of 10 for their model and
        the paper's latent one (the paper prints alpha 0.1 / 0.05 for a score of another scale, see
        ``sb3_dasp.presets``)
    :param dasp_critic_lambda: weight of the DASP critic term inside Q smoothing (the authors' lambda, 10; it
        needs ``q_smooth_reg > 0``)
    :param dasp_tau: threshold of the paper's model's score clip f_tau, in nats per state dimension; ``"auto"``
        uses the median DASP loss of the pretrained model on the dataset's transitions (with predicted next
        states). The authors' model has no threshold and refuses a number (leave it at ``"auto"``)
    :param dasp_pretrain_steps: gradient steps of DASP model pretraining, run once at the start of the first
        ``learn()`` (skipped when the model is already trained); None: the model's default (100,000 for the
        paper's, 0 for the authors')
    :param dasp_finetune: keep training the DASP model on each step's batch during RL; None: the model's default
        (frozen after pretraining for the paper's, trained jointly for the authors', as in their code)
    :param kwargs: the other arguments of :class:`~sb3_dasp.rorl.RORL` (its terms, ``n_critics``, ...)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}
    policy: DASPPolicy
    dasp_alpha: float

    def __init__(
        self,
        policy: str | type[DASPPolicy] = "MlpPolicy",
        env: GymEnv | str | None = None,
        dataset: str | MinariDataset | None = None,
        *,
        dasp_alpha: float | None = None,
        dasp_critic_lambda: float = AUTHORS_DASP_LAMBDA,
        dasp_tau: float | str = "auto",
        dasp_pretrain_steps: int | None = None,
        dasp_finetune: bool | None = None,
        **kwargs: Any,
    ):
        check_kwargs("policy_kwargs", kwargs.get("policy_kwargs"))  # read here before OfflineSAC sees it
        if dasp_alpha is not None:
            check_number("dasp_alpha", dasp_alpha, 0.0)
        check_number("dasp_critic_lambda", dasp_critic_lambda, 0.0)
        check_bool("dasp_finetune", dasp_finetune, allow_none=True)
        if dasp_pretrain_steps is not None:
            check_number("dasp_pretrain_steps", dasp_pretrain_steps, 0, integer=True)
        if dasp_tau != "auto":
            try:
                check_number("dasp_tau", dasp_tau)
            except ValueError:
                raise ValueError(
                    f"dasp_tau={dasp_tau!r} must be a finite number (nats per state dimension) or 'auto'"
                ) from None
            if (kwargs.get("policy_kwargs") or {}).get("dasp_model") == "authors":
                raise ValueError(
                    f"dasp_tau={dasp_tau!r} is the score threshold of the paper's DASP model: the authors' model "
                    "has none (leave dasp_tau at 'auto')"
                )
        q_smooth_reg = kwargs.get("q_smooth_reg", RORL_DEFAULTS["q_smooth_reg"])
        if dasp_critic_lambda > 0 and q_smooth_reg == 0:
            raise ValueError(
                f"dasp_critic_lambda={dasp_critic_lambda} weighs the DASP critic term inside Q smoothing, which "
                "q_smooth_reg=0 turns off: pass dasp_critic_lambda=0 too, or a q_smooth_reg > 0"
            )
        # None until _setup_model, which knows the policy's DASP model, sets that model's weight
        self.dasp_alpha = dasp_alpha  # type: ignore[assignment]
        self.dasp_critic_lambda = dasp_critic_lambda
        self.dasp_tau, self.dasp_pretrain_steps, self.dasp_finetune = dasp_tau, dasp_pretrain_steps, dasp_finetune
        policy_kwargs = dict(kwargs.get("policy_kwargs") or {})
        if policy_kwargs.get("dasp_model", "paper") == "paper" and policy_kwargs.get("dasp_forward_model") is None:
            policy_kwargs["dasp_forward_model"] = DEFAULT_FORWARD_MODEL  # named in the zip: see _setup_model
        kwargs["policy_kwargs"] = policy_kwargs
        super().__init__(policy, env, dataset, **kwargs)
        if kwargs.get("_init_setup_model", True):  # a loaded model is checked when it learns, its DASP model known
            self._check_dasp_model_trains()

    def _check_observation_space(self, space: spaces.Space) -> None:
        """Refuse observations of more than one dimension: the DASP model predicts and scores state vectors.

        :param space: the model's observation space
        """
        if len(space.shape or ()) != 1:
            raise ValueError(
                f"DASP's model predicts the next state vector, and the observations have shape {space.shape}: collect "
                "the dataset with flat observations (gymnasium's FlattenObservation), or train RORL or SACN on it"
            )
        super()._check_observation_space(space)

    def _setup_model(self) -> None:
        if self.policy_kwargs.get("dasp_model", "paper") == "paper":
            # a zip saved before the residual forward model became the default names none: its model is latent
            self.policy_kwargs = {"dasp_forward_model": "latent", **self.policy_kwargs}
        super()._setup_model()
        if self.dasp_alpha is None:  # the saved parameters hold the weight used
            self.dasp_alpha = DASP_ALPHAS[self.policy.dasp_variant]

    def _check_dasp_model_trains(self) -> None:
        """Refuse DASP terms that would score with a model that is not trained and never will be: neither pretrained
        nor finetuned (a loaded model whose DASP model was trained before may do without both)."""
        model = self.policy.dasp_model
        untrained = self.uses_dasp and not model.is_trained and self.pretrain_steps == 0
        if untrained and not self.finetune:
            raise ValueError(
                f"dasp_pretrain_steps=0 with dasp_finetune={self.dasp_finetune!r}: the {self.policy.dasp_model_kind} "
                "DASP model would never be trained, and its terms would score with random weights; pretrain it "
                "(dasp_pretrain_steps > 0), finetune it (dasp_finetune=True), or turn the terms off (dasp_alpha=0, "
                "dasp_critic_lambda=0)"
            )
        if untrained and model.clipped and self.dasp_tau == "auto":
            raise ValueError(
                f"dasp_pretrain_steps=0 with dasp_tau='auto': tau is the median density loss of the pretrained "
                f"{self.policy.dasp_model_kind} DASP model, and would be set from the untrained one; pretrain it "
                "(dasp_pretrain_steps > 0) or give dasp_tau a number"
            )

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "policy.dasp_model.optimizer"], variables

    @property
    def pretrain_steps(self) -> int:
        """The DASP model's pretraining steps: ``dasp_pretrain_steps``, or the model's default when it is None."""
        if self.dasp_pretrain_steps is None:
            return DASP_SCHEDULES[self.policy.dasp_model_kind].pretrain_steps
        return self.dasp_pretrain_steps

    @property
    def finetune(self) -> bool:
        """Whether the DASP model trains during RL: ``dasp_finetune``, or the model's default when it is None."""
        if self.dasp_finetune is None:
            return DASP_SCHEDULES[self.policy.dasp_model_kind].finetune
        return self.dasp_finetune

    @property
    def uses_dasp(self) -> bool:
        """Whether training uses the DASP model (its actor term, or its critic term inside Q smoothing)."""
        return self.dasp_alpha > 0 or (self.dasp_critic_lambda > 0 and self.q_smooth_reg > 0)

    def _fill_buffer(self, dataset: MinariDataset) -> None:
        super()._fill_buffer(dataset)
        assert self.replay_buffer is not None
        if not self.policy.dasp_model.is_trained:
            mean, std = self.replay_buffer.observation_stats()
            self.policy.dasp_model.set_state_stats(th.as_tensor(mean), th.as_tensor(std))

    def _before_training(self, progress_bar: bool, log_interval: int | None) -> None:
        """Pretrain the DASP model when the method uses it and it is not trained yet, resuming an interrupted
        pretraining where it stopped (its step count and optimizer travel with the model), with ``learn()``'s
        progress bar and log interval; freeze it unless finetuned."""
        self._check_dasp_model_trains()
        model = self.policy.dasp_model
        if self.uses_dasp and not model.is_trained:
            steps_left = max(self.pretrain_steps - int(model.n_updates.item()), 0)
            self.pretrain_dasp(steps_left, progress_bar, log_interval)
        model.requires_grad_(self.finetune)

    def pretrain_dasp(
        self, n_steps: int | None = None, progress_bar: bool = False, log_interval: int | None = 1000
    ) -> None:
        """Pretrain the DASP model on the dataset (Algorithm 1, line 2), then set its score threshold tau (the
        paper's model) and mark its pretraining done.

        :param n_steps: gradient steps (None: :attr:`pretrain_steps`); ``learn()`` runs the steps an interrupted
            pretraining has left
        :param progress_bar: display a progress bar
        :param log_interval: pretraining steps between logger dumps of the loss terms (``dasp/...``, at the model's
            pretraining step, counted over every call; None: no dumps)
        """
        if self.replay_buffer is None:
            raise ValueError("This model has no dataset: pass dataset=... to DASP(...) or set_dataset()")
        n_steps = self.pretrain_steps if n_steps is None else n_steps
        check_number("n_steps", n_steps, 0, integer=True)
        check_bool("progress_bar", progress_bar)
        if log_interval is not None:
            check_number("log_interval", log_interval, 1, integer=True)
        if not hasattr(self, "_logger"):  # called on its own, before any learn()
            self.set_logger(configure_logger(self.verbose, self.tensorboard_log, "DASP_pretrain"))
        model = self.policy.dasp_model
        model.requires_grad_(True)
        model.train()
        check_interval = log_interval or FINITE_CHECK_INTERVAL
        first = int(model.n_updates.item())  # the model's own count: a resumed pretraining logs at its steps
        for step in tqdm(range(n_steps), desc="DASP pretraining", disable=not progress_bar):
            terms = self._dasp_update(self.replay_buffer.sample(self.batch_size))
            done = first + step + 1
            if done % check_interval != 0 and step + 1 != n_steps:
                continue
            if not bool(th.isfinite(terms.total).all()):
                raise NonFiniteTrainingError(
                    f"DASP pretraining step {done}: the DASP model's loss is not finite. "
                    f"Likely causes: the state scale, or its learning rate (dasp_learning_rate="
                    f"{self.policy.dasp_learning_rate:g} in policy_kwargs) too large for it"
                )
            if log_interval is not None:
                for name in model.term_names:
                    self.logger.record(f"dasp/{name}", getattr(terms, name).mean().item())
                self.logger.record("dasp/loss", terms.total.mean().item())
                self.logger.record("dasp/pretrain_steps", done)
                self.logger.dump(step=done)
        if model.clipped:
            self._set_dasp_tau()
        model.finish_pretraining()

    def _dasp_update(self, data: ReplayBufferSamples) -> DASPLossTerms | AuthorsLossTerms:
        """One gradient step of the DASP model on a batch of transitions; returns the (detached) loss terms.

        :param data: the transitions
        """
        model = self.policy.dasp_model
        with autocast(self._precision, self.device):
            terms = model.loss_terms(data.observations, data.actions, data.next_observations)
        model.optimizer.zero_grad()
        terms.objective.mean().backward()
        model.optimizer.step()
        model.n_updates += 1
        return type(terms)(*(term.detach() for term in terms))

    @th.no_grad()
    def _set_dasp_tau(self) -> None:
        """Set tau of the paper's model: the given number, or the median density loss of the model on dataset
        transitions."""
        model = self.policy.dasp_model
        assert isinstance(model, DASPModel), "only the paper's DASP model has a threshold tau"
        if self.dasp_tau != "auto":
            model.set_tau(float(self.dasp_tau))
            return
        assert self.replay_buffer is not None
        n = min(TAU_SAMPLE_SIZE, self.replay_buffer.size())
        data = self.replay_buffer.sample(n)
        chunks = zip(data.observations.split(4096), data.actions.split(4096), strict=True)
        losses = th.cat([model.density_loss(obs, actions) for obs, actions in chunks])
        model.set_tau(losses.median().item())
        self.logger.record("dasp/tau", model.tau.item())

    def compute_actor_loss(self, batch: TrainBatch) -> LossTerms:
        """RORL's ``policy`` and ``policy_smooth`` terms and the ``dasp_actor`` term.

        :param batch: the step's batch
        :return: the named terms
        """
        terms = super().compute_actor_loss(batch)
        if self.dasp_alpha > 0:
            _, mean_hat, log_std_hat = self._smoothing_pass(batch)
            actions_hat, _ = self.actor.squash(mean_hat, log_std_hat)
            perturbed = self._perturb(batch.data.observations, self.policy_smooth_eps)
            dasp_model = self.policy.dasp_model
            with frozen(dasp_model):
                penalty = dasp_model.penalty(perturbed, actions_hat)
            # the penalty is lower where the data is dense: added, it pushes actions toward denser consequences
            terms["dasp_actor"] = self.dasp_alpha * penalty.mean()
            score = -penalty.detach()
            self._train_stats.update(dasp_score=score.mean(), safety_score=th.exp(score).mean())
            if dasp_model.clipped:  # the fraction of scores at the clip, where the term has no gradient
                self._train_stats["clipped_fraction"] = (score >= -dasp_model.tau).float().mean()
        return terms

    def _q_smooth_reference(self, batch: TrainBatch, perturbed: th.Tensor, q_data: th.Tensor) -> th.Tensor:
        """RORL's reference, lowered by ``dasp_critic_lambda`` times the DASP model's critic penalty at the perturbed
        state and the dataset action, detached (the paper's model: the loss above tau; the authors': R).

        :param batch: the step's batch
        :param perturbed: the perturbed states, (K * batch, obs_dim)
        :param q_data: every member's Q of the data, (n_critics, 1, batch)
        :return: the reference, (n_critics, K, batch)
        """
        if self.dasp_critic_lambda == 0:
            return q_data
        dasp_model = self.policy.dasp_model
        with th.no_grad():
            actions = batch.data.actions.repeat(self.num_samples, 1)
            excess = dasp_model.critic_penalty(perturbed, actions)
        self._train_stats["dasp_critic_penalty"] = excess.mean()
        return q_data - self.dasp_critic_lambda * excess.view(1, self.num_samples, -1)

    def _after_update(self, batch: TrainBatch) -> None:
        """When finetuning (:attr:`finetune`), one step of the DASP model on the step's batch."""
        if self.finetune and self.uses_dasp:
            self._train_stats["dasp_model_loss"] = self._dasp_update(batch.data).total.mean()
