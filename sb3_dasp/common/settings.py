"""The settings of an algorithm of the lineage: its constructor's arguments, the ones it refuses (online SAC's, unknown
names, with the setting meant), and the checks ``load`` runs on what it is asked to change."""

from __future__ import annotations

import difflib
import inspect
from collections.abc import Iterable, Iterator
from typing import Any

from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    CheckpointCallback,
    EventCallback,
    StopTrainingOnMaxEpisodes,
)
from stable_baselines3.common.type_aliases import MaybeCallback

#: Settings that shape the networks or their inputs when the model is built: ``load`` refuses other values.
BUILT_SETTINGS = ("n_critics", "normalize_observations")
#: Settings of online off-policy algorithms (SB3's SAC and its zoo configurations) that have no meaning offline: the
#: package's algorithms train on a fixed dataset and never step the environment. The constructors refuse them
#: (``load`` lets them through unused, as SB3 does); the zoo drops them from a configuration with a warning.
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
    "n_steps",
    "action_noise",
    "stats_window_size",  # the window of rollout episodes' statistics: offline training has no rollouts
)
#: Constructor arguments that ``load`` does not check again: objects and places, not settings (the policy class,
#: the device and ``download`` are checked by ``load`` itself).
UNCHECKED_ON_LOAD = frozenset(
    {"policy", "env", "dataset", "download", "device", "tensorboard_log", "_init_setup_model"}
)


def constructor_arguments(cls: type, base: type) -> frozenset[str]:
    """The names of the constructor's arguments, those of every class of the lineage from ``base`` down to ``cls``
    (``RORL`` adds its own to ``SACN``'s).

    :param cls: the algorithm
    :param base: the lineage's root (``OfflineSAC``)
    :return: the names
    """
    names: set[str] = set()
    for klass in cls.__mro__:
        if isinstance(klass, type) and issubclass(klass, base):
            parameters = list(inspect.signature(klass.__init__).parameters.values())[1:]  # after self
            names.update(p.name for p in parameters if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY))
    return frozenset(names)


def _subclasses(base: type) -> list[type]:
    """Every subclass of ``base``, depth first (SACN, EDAC, RORL, DASP and any user subclass)."""
    found: list[type] = []
    pending: list[type] = list(base.__subclasses__())
    while pending:
        klass = pending.pop(0)
        if klass not in found:
            found.append(klass)
            pending[:0] = klass.__subclasses__()
    return found


def unknown_settings_message(cls: type, base: type, unknown: Iterable[str], where: str) -> str:
    """The message refusing settings the algorithm does not have: SAC's online ones, or names it does not know
    (with the algorithms of the lineage that have it, or the closest setting it has, for a typo).

    :param cls: the algorithm
    :param base: the lineage's root (``OfflineSAC``)
    :param unknown: the names
    :param where: the call that got them, for the message
    :return: the message
    """
    name = cls.__name__
    online = sorted(key for key in unknown if key in ONLINE_ONLY_KEYS)
    parts = []
    if online:
        parts.append(
            f"the online SAC setting{'s' if len(online) > 1 else ''} {', '.join(online)}, which {name} has no "
            f"use for: it trains on its dataset and never steps the env (learn(n) runs n gradient steps); drop "
            f"{'them' if len(online) > 1 else 'it'}"
        )
    known = sorted(constructor_arguments(cls, base) - {"_init_setup_model"})
    for key in sorted(key for key in unknown if key not in ONLINE_ONLY_KEYS):
        others = [other.__name__ for other in _subclasses(base) if key in constructor_arguments(other, base)]
        close = difflib.get_close_matches(key, known, n=1)
        if others:
            hint = f"a setting of {', '.join(others)}: use one of them"
        elif close:
            hint = f"did you mean {close[0]}?"
        else:
            hint = f"its settings: {', '.join(known)}"
        parts.append(f"{key}, which is no setting of {name} ({hint})")
    return f"{where} got {'; '.join(parts)}"


def check_load_settings(cls: type, base: type, settings: dict[str, Any], changes: dict[str, Any]) -> None:
    """Refuse what ``load`` was asked to change where the constructor would have refused it: a name the model does
    not have, or a value out of range (checked beside the model's other settings, for the checks that relate two).
    SAC's online settings are let through, unused, as SB3 does (rl-zoo3 passes ``buffer_size``). The saved settings
    are not judged again: when they alone fail a check (one added after the model was saved), the changes' values
    are left unchecked.

    :param cls: the algorithm
    :param base: the lineage's root (``OfflineSAC``)
    :param settings: the model's settings without the changes (those that are constructor arguments are checked)
    :param changes: the settings given to ``load``
    :raises ValueError: what the constructor raises for the changed values
    :raises TypeError: naming the unknown names
    """
    arguments = constructor_arguments(cls, base)
    checked = arguments - UNCHECKED_ON_LOAD
    policy = settings.get("policy_class", "MlpPolicy")

    def construct(values: dict[str, Any]) -> Any:  # runs the constructor's checks, builds nothing
        return cls(policy, **{name: values[name] for name in checked if name in values}, _init_setup_model=False)

    fresh = construct({})
    unknown = [key for key in changes if key not in arguments | vars(fresh).keys() and key not in ONLINE_ONLY_KEYS]
    if unknown:
        raise TypeError(unknown_settings_message(cls, base, unknown, f"{cls.__name__}.load()"))
    try:
        construct(settings)
    except ValueError:
        return
    construct({**settings, **changes})


def _nested_callbacks(callback: MaybeCallback) -> Iterator[BaseCallback]:
    """A callback and every callback inside it: a list's, a ``CallbackList``'s, an ``EventCallback``'s
    (``EvalCallback``'s ``callback_after_eval``) and ``EvalCallback``'s ``callback_on_new_best``."""
    if callback is None:
        return
    if isinstance(callback, list):
        for child in callback:
            yield from _nested_callbacks(child)
        return
    if not isinstance(callback, BaseCallback):  # a plain function, which SB3 wraps: it holds no callback
        return
    yield callback
    if isinstance(callback, CallbackList):
        for child in callback.callbacks:
            yield from _nested_callbacks(child)
    if isinstance(callback, EventCallback):
        yield from _nested_callbacks(callback.callback)
    yield from _nested_callbacks(getattr(callback, "callback_on_new_best", None))


def check_offline_callbacks(callback: MaybeCallback, name: str, start: int) -> None:
    """Refuse, before the first gradient step, the SB3 callbacks that need what offline training has none of: a
    replay buffer to save, or episodes to count; and have the callbacks that check their own start
    (``NormalizedEvalCallback.check_start``) do so, before ``learn()`` resets the model's step count.

    :param callback: ``learn()``'s callback, as passed (None, a callback, a list of them, or a function)
    :param name: the algorithm's name, for the message
    :param start: the model's step when the run starts
    :raises ValueError: naming the callback and the fix
    """
    for child in _nested_callbacks(callback):
        check_start = getattr(child, "check_start", None)
        if callable(check_start):
            check_start(start)
        if isinstance(child, CheckpointCallback) and child.save_replay_buffer:
            raise ValueError(
                f"CheckpointCallback(save_replay_buffer=True): {name} trains on its dataset, which the zip names "
                "(dataset_id), and keeps no replay buffer: pass save_replay_buffer=False"
            )
        if isinstance(child, StopTrainingOnMaxEpisodes):
            raise ValueError(
                f"StopTrainingOnMaxEpisodes: {name} trains offline and runs no episodes to count: bound learn()'s "
                "total_timesteps (gradient steps) instead"
            )
