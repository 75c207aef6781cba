"""Export the deterministic actor of a trained model to ONNX or TorchScript, for deployment without this package.

::

    python -m sb3_dasp.export MODEL.zip --format onnx --out actor.onnx
    python -m sb3_dasp.export MODEL.zip --format torchscript --out actor.pt

or from Python, ``export_policy("MODEL.zip", "actor.onnx", format="onnx")``. The exported file maps raw env
observations to env actions, ``model.predict(obs, deterministic=True)``: observation normalisation (when the model
uses it), flattening, the actor's MLP and mean head, tanh squashing and the rescaling to the action space's bounds.
It holds nothing else of the model (no critics, no DASP model, no dataset) and always computes in float32.

Its input is a batch of float32 observations ``(B, *obs_shape)``, ``obs_shape`` the model's observation space's
(images channel-first, as the datasets the models train on hold them), its output the actions
``(B, *action_shape)``. The
TorchScript module also takes a single observation ``obs_shape`` and returns one action ``action_shape``; the ONNX
graph, whose input rank ONNX fixes, takes it as a batch of one (``obs[None]``). The metadata (spaces, normalisation,
algorithm, versions) is stored inside the file (ONNX ``metadata_props``, one JSON value per key; TorchScript extra
file ``metadata.json``) and beside it as ``FILE.json``.

Model zips contain pickles, as every SB3 zip does: export only zips you trust.
"""

from __future__ import annotations

import argparse
import copy
import datetime
import hashlib
import io
import json
import os
import pathlib
import pickle
import platform
import sys
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import stable_baselines3
import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import FlattenExtractor
from torch import nn

from sb3_dasp import ALGORITHMS
from sb3_dasp.common.atomic import AtomicWriteError, atomic_write
from sb3_dasp.common.offline_sac import OfflineSAC
from sb3_dasp.common.policies import NormalizedFlattenExtractor, OfflineSACPolicy
from sb3_dasp.common.saving import read_saved_data, saved_zip_path
from sb3_dasp.common.validation import check_bool, check_choice
from sb3_dasp.version import __version__

#: The formats of :func:`export_policy` and the suffix of their files.
FORMATS = {"onnx": ".onnx", "torchscript": ".pt"}
#: Names of the exported graph's input and output.
INPUT_NAME, OUTPUT_NAME = "obs", "action"
#: The extra file of a TorchScript export that holds the metadata (``torch.jit.load(..., _extra_files=...)``).
TORCHSCRIPT_METADATA = "metadata.json"
#: The ONNX operator set of the export.
ONNX_OPSET = 17


class ExportError(ValueError):
    """A model or a file that cannot be exported (not a model of this package, an unsupported space, ...)."""


class DeterministicActor(nn.Module):
    """
    The deterministic actor of an offline SAC policy as a standalone module: raw env observations to env actions,
    exactly as ``model.predict(obs, deterministic=True)`` computes them, in float32.

    It runs eagerly, scripted (TorchScript) and traced (the ONNX export). Eager and scripted, a single observation
    (shape ``obs_shape``) gives a single action, a batch ``(B, *obs_shape)`` a batch ``(B, *action_shape)``; traced,
    the graph has a dynamic batch axis and takes batches only.

    :param obs_shape: shape of one observation
    :param action_shape: shape of one action
    :param latent_pi: the actor's hidden layers (a copy: the module holds its own weights)
    :param mu: the actor's mean head
    :param action_low: lower bounds of the action space
    :param action_high: upper bounds of the action space
    :param obs_mean: mean the flat observations are normalised with (None: no normalisation)
    :param obs_std: their standard deviation (with ``obs_mean``)
    :param scale_images: divide observations by 255 first (SB3's preprocessing of image spaces)
    """

    if TYPE_CHECKING:  # the buffers, for mypy only: TorchScript would type the module by its class annotations
        obs_mean: th.Tensor
        obs_std: th.Tensor
        action_low: th.Tensor
        action_range: th.Tensor

    def __init__(
        self,
        obs_shape: Sequence[int],
        action_shape: Sequence[int],
        latent_pi: nn.Module,
        mu: nn.Module,
        action_low: np.ndarray,
        action_high: np.ndarray,
        obs_mean: np.ndarray | None = None,
        obs_std: np.ndarray | None = None,
        scale_images: bool = False,
    ):
        super().__init__()
        if (obs_mean is None) != (obs_std is None):
            given, missing = ("obs_mean", "obs_std") if obs_std is None else ("obs_std", "obs_mean")
            raise ValueError(f"{given} without {missing}: obs_mean and obs_std are given together or not at all")
        self.obs_shape = [int(n) for n in obs_shape]
        self.action_shape = [int(n) for n in action_shape]
        self.obs_rank = len(self.obs_shape)
        self.obs_dim = int(np.prod(self.obs_shape))
        self.normalize = obs_mean is not None
        self.scale_images = scale_images
        self.latent_pi = latent_pi
        self.mu = mu
        # fixed tensors are buffers, so that they travel in the TorchScript file and become ONNX initialisers
        flat_zeros = np.zeros(self.obs_dim, dtype=np.float32)
        self.register_buffer("obs_mean", _float32(flat_zeros if obs_mean is None else obs_mean))
        self.register_buffer("obs_std", _float32(flat_zeros + 1 if obs_std is None else obs_std))
        low, high = np.asarray(action_low, dtype=np.float32), np.asarray(action_high, dtype=np.float32)
        # the rescaling is SB3's unscale_action, with high - low computed in float32 as numpy computes it there
        self.register_buffer("action_low", _float32(low.reshape(-1)))
        self.register_buffer("action_range", _float32((high - low).reshape(-1)))

    def forward(self, obs: th.Tensor) -> th.Tensor:
        """The actions of the deterministic actor.

        :param obs: raw env observations, ``(B, *obs_shape)``, or one observation ``obs_shape``
        :return: env actions, ``(B, *action_shape)``, or one action ``action_shape``
        """
        if not th.jit.is_tracing():
            # eager and TorchScript check the shape, with a clear message (the ONNX graph's input is typed)
            rank = obs.dim()
            tail = obs.shape[rank - self.obs_rank :]
            if rank not in (self.obs_rank, self.obs_rank + 1) or list(tail) != self.obs_shape:
                shape = ", ".join([str(n) for n in self.obs_shape])
                got = ", ".join([str(n) for n in obs.shape])
                raise RuntimeError(f"expected observations of shape (batch, {shape}) or ({shape}), got ({got})")
        # SB3's preprocessing (float32, /255 for images), then the flatten extractor and its normalisation
        flat = obs.to(th.float32).reshape(-1, self.obs_dim)
        if self.scale_images:
            flat = flat / 255.0
        if self.normalize:
            flat = (flat - self.obs_mean) / self.obs_std
        # the mode of the squashed Gaussian, rescaled from [-1, 1] to the action bounds
        squashed = th.tanh(self.mu(self.latent_pi(flat)))
        actions = self.action_low + 0.5 * (squashed + 1.0) * self.action_range
        if th.jit.is_tracing():
            # the ONNX graph: a dynamic batch axis (ONNX fixes the rank of a graph's input)
            return actions.reshape([-1] + self.action_shape)  # noqa: RUF005 (TorchScript cannot unpack a list)
        if obs.dim() == self.obs_rank:
            return actions.reshape(self.action_shape)
        return actions.reshape([obs.shape[0]] + self.action_shape)  # noqa: RUF005


def _float32(array: np.ndarray | th.Tensor) -> th.Tensor:
    """A float32 CPU tensor copy of ``array``."""
    return th.as_tensor(np.asarray(array, dtype=np.float32)).clone()


def _json_floats(array: np.ndarray) -> list[float | str]:
    """The values of ``array`` for JSON: floats, with non-finite values as ``"inf"``, ``"-inf"``, ``"nan"`` (which
    ``np.array(values, dtype=float)`` reads back)."""
    return [float(x) if np.isfinite(x) else str(float(x)) for x in np.asarray(array, dtype=np.float64).reshape(-1)]


def describe_space(space: spaces.Space) -> dict[str, Any]:
    """A JSON description of a Box space: type, shape, dtype and bounds (flattened).

    :param space: the space
    :return: the description
    """
    if not isinstance(space, spaces.Box):
        return {"type": type(space).__name__, "repr": repr(space)}
    return {
        "type": "Box",
        "shape": list(space.shape),
        "dtype": str(space.dtype),
        "low": _json_floats(space.low),
        "high": _json_floats(space.high),
    }


def check_exportable(model: OfflineSAC) -> None:
    """Raise :class:`ExportError` when the actor of ``model`` cannot be exported.

    :param model: the model
    """
    name = type(model).__name__
    if not isinstance(model, OfflineSAC) or not isinstance(model.policy, OfflineSACPolicy):
        raise ExportError(f"{name} is not a model of sb3_dasp ({', '.join(c.__name__ for c in ALGORITHMS.values())})")
    if isinstance(model.observation_space, spaces.Dict):
        raise ExportError(
            f"The {name} model has a Dict observation space {model.observation_space}: Dict observations are not "
            "supported yet (the package's algorithms and the export take a Box)"
        )
    if not isinstance(model.observation_space, spaces.Box):
        raise ExportError(f"The {name} model's observation space {model.observation_space} is not a Box")
    if not isinstance(model.action_space, spaces.Box):
        raise ExportError(f"The {name} model's action space {model.action_space} is not a Box")
    extractor = model.policy.actor.features_extractor
    if type(extractor) not in (NormalizedFlattenExtractor, FlattenExtractor):
        raise ExportError(
            f"The {name} model's actor has the features extractor {type(extractor).__name__}: the export supports "
            "NormalizedFlattenExtractor (the default) and FlattenExtractor"
        )


def observation_stats(model: OfflineSAC) -> tuple[np.ndarray, np.ndarray] | None:
    """The mean and std the actor normalises observations with, or None when it does not normalise.

    The actor normalises whenever its extractor holds statistics other than (0, 1), as ``predict`` does, whether
    they came from ``normalize_observations`` or from ``policy.set_observation_stats``.

    :param model: the model
    :return: mean and std (float32, flat), or None
    """
    extractor = model.policy.actor.features_extractor
    if not isinstance(extractor, NormalizedFlattenExtractor):
        return None
    mean = extractor.obs_mean.detach().float().cpu().numpy()
    std = extractor.obs_std.detach().float().cpu().numpy()
    if not mean.any() and (std == 1).all():
        return None
    return mean, std


def build_actor(model: OfflineSAC) -> DeterministicActor:
    """The deterministic actor of ``model`` as a standalone float32 CPU module (copies of its weights).

    :param model: a model of this package
    :return: the module, in eval mode
    """
    check_exportable(model)
    obs_space, action_space = model.observation_space, model.action_space
    assert isinstance(obs_space, spaces.Box) and isinstance(action_space, spaces.Box)  # as check_exportable checked
    actor = model.policy.actor
    stats = observation_stats(model)
    module = DeterministicActor(
        obs_shape=obs_space.shape,
        action_shape=action_space.shape,
        # copies, in float32 on the CPU whatever the model's device and dtype (a bf16-trained model included)
        latent_pi=copy.deepcopy(actor.latent_pi).to(device="cpu", dtype=th.float32),
        mu=copy.deepcopy(actor.mu).to(device="cpu", dtype=th.float32),
        action_low=action_space.low,
        action_high=action_space.high,
        obs_mean=None if stats is None else stats[0],
        obs_std=None if stats is None else stats[1],
        scale_images=bool(model.policy.normalize_images and is_image_space(model.observation_space)),
    )
    for parameter in module.parameters():
        parameter.requires_grad_(False)
    return module.eval()


def algorithm_of_zip(path: str | os.PathLike) -> type[OfflineSAC]:
    """The algorithm class a model zip was saved by, read from its ``data`` JSON without loading the model.

    The package's models save the name of their algorithm (the ``algorithm`` attribute), which picks the class to
    load the zip with, whatever module their policy class comes from (a user's subclass of the package's policy,
    say); a zip without it is explained by its policy class (a plain SB3 model, or an older version's).

    :param path: path of the zip
    :return: the class of :data:`sb3_dasp.ALGORITHMS` to load it with
    """
    path = pathlib.Path(path)
    try:
        data = read_saved_data(path)
    except ValueError as error:
        raise ExportError(str(error)) from None
    by_name = {cls.__name__: cls for cls in ALGORITHMS.values()}
    if "algorithm" in data:
        if data["algorithm"] not in by_name:
            raise ExportError(f"{str(path)!r} holds a {data['algorithm']!r} model, not one of {', '.join(by_name)}")
        return by_name[data["algorithm"]]
    policy_class = data.get("policy_class")
    module = policy_class.get("__module__") if isinstance(policy_class, dict) else None
    if module is None:
        raise ExportError(
            f"{str(path)!r} has no readable policy class in its 'data': give a zip that model.save() of sb3_dasp wrote"
        )
    if not str(module).startswith("sb3_dasp."):
        raise ExportError(
            f"{str(path)!r} is not a model of sb3_dasp: its policy class comes from {module!r} (sb3_dasp exports "
            f"{', '.join(c.__name__ for c in ALGORITHMS.values())}; SB3's documentation shows how to export plain SB3 "
            "models)"
        )
    raise ExportError(
        f"{str(path)!r} records no algorithm: it was not saved by a model of sb3_dasp (or by a version before "
        "models saved their algorithm's name)"
    )


def load_model(path: str | os.PathLike) -> OfflineSAC:
    """Load a model zip of this package on the CPU, whichever algorithm saved it.

    :param path: path of the zip
    :return: the model (without dataset and env)
    """
    cls = algorithm_of_zip(path)
    try:
        model = cls.load(pathlib.Path(path), device="cpu")
    # the algorithm's own checks of the zip, and what SB3 raises on damaged or mismatched contents
    except (ValueError, KeyError, RuntimeError, pickle.UnpicklingError, EOFError) as exc:
        raise ExportError(f"{str(path)!r} cannot be loaded as a {cls.__name__} model: {exc!r}") from exc
    check_exportable(model)
    return model


def check_format(format: str) -> None:
    """Refuse an export format that is not one of :data:`FORMATS`.

    :param format: the format given
    :raises ValueError: naming it and the formats there are
    """
    check_choice("format", format, FORMATS)


def export_metadata(model: OfflineSAC, format: str = "onnx", source: pathlib.Path | None = None) -> dict[str, Any]:
    """The metadata of an export: what the file computes, from which model, with which versions.

    :param model: the exported model
    :param format: ``"onnx"`` or ``"torchscript"``
    :param source: the zip the model was loaded from, if any
    :return: a JSON-serialisable dict
    """
    check_format(format)
    obs_space, action_space = model.observation_space, model.action_space
    assert isinstance(obs_space, spaces.Box) and isinstance(action_space, spaces.Box)  # an exportable model's
    stats = observation_stats(model)
    versions = {
        "sb3_dasp": __version__,
        "torch": th.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }
    if format == "onnx":
        versions.update(onnx=_import_onnx().__version__, onnx_opset=ONNX_OPSET)
    policy = model.policy
    return {
        "format": format,
        "algorithm": type(model).__name__,
        "policy_class": f"{type(policy).__module__}.{type(policy).__qualname__}",
        "computes": "model.predict(obs, deterministic=True): normalise, flatten, actor MLP, mean head, tanh, rescale",
        "dtype": "float32",
        "input": {"name": INPUT_NAME, "shape": ["batch", *obs_space.shape], "dtype": "float32"},
        "output": {"name": OUTPUT_NAME, "shape": ["batch", *action_space.shape], "dtype": "float32"},
        "single_observation": (
            "an input of shape obs_shape gives an output of shape action_shape"
            if format == "torchscript"
            else "pass it as a batch of one, obs[None]"
        ),
        "observation_space": describe_space(model.observation_space),
        "action_space": describe_space(model.action_space),
        "normalization": {
            "enabled": stats is not None,
            "normalize_observations": bool(getattr(model, "normalize_observations", False)),
            "mean": None if stats is None else _json_floats(stats[0]),
            "std": None if stats is None else _json_floats(stats[1]),
        },
        "actor": {
            "net_arch": policy.net_arch,
            "activation_fn": policy.activation_fn.__name__,
            "parameters": sum(p.numel() for m in (policy.actor.latent_pi, policy.actor.mu) for p in m.parameters()),
        },
        "training": {
            "num_timesteps": int(model.num_timesteps),  # of its last learn() call, as SB3 counts
            "gradient_steps": int(model._n_updates),  # all of them, over every learn() call
            "precision": model.precision,  # as given: "auto" resolved on the training machine, not recorded
            "seed": model.seed,
            "dataset_id": model.dataset_id,
        },
        "source": None if source is None else {"path": str(source), "sha256": _sha256(source)},
        "versions": versions,
        "exported_at": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def _sha256(path: pathlib.Path) -> str:
    """The SHA-256 digest of a file, in hex."""
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def torchscript_bytes(module: DeterministicActor, metadata: dict[str, Any]) -> bytes:
    """The module scripted and saved as TorchScript, with the metadata as the extra file ``metadata.json``.

    :param module: the actor module
    :param metadata: the export's metadata
    :return: the file's bytes
    """
    scripted = th.jit.script(module)
    buffer = io.BytesIO()
    th.jit.save(scripted, buffer, _extra_files={TORCHSCRIPT_METADATA: json.dumps(metadata, indent=2)})
    return buffer.getvalue()


def onnx_bytes(module: DeterministicActor, metadata: dict[str, Any]) -> bytes:
    """The module as an ONNX model with the metadata in its ``metadata_props`` (one JSON value per key).

    The graph's input is ``(batch, *obs_shape)`` float32 with a dynamic batch axis, its output
    ``(batch, *action_shape)``; ONNX fixes the rank of a graph's input, so one observation goes in as a batch of one.

    :param module: the actor module
    :param metadata: the export's metadata
    :return: the file's bytes
    """
    onnx = _import_onnx()
    example = th.zeros(2, *module.obs_shape)
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        # torch's TorchScript-based exporter (dynamo=False) warns that it is deprecated; it needs no onnxscript,
        # unlike the torch.export-based one, and writes the same small graph
        warnings.simplefilter("ignore", DeprecationWarning)
        th.onnx.export(
            module,
            (example,),
            buffer,  # type: ignore[arg-type]  # torch annotates a path, but dynamo=False writes to a file object too
            dynamo=False,
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
            opset_version=ONNX_OPSET,
        )
    proto = onnx.load_model_from_string(buffer.getvalue())
    proto.producer_name, proto.producer_version = "sb3_dasp", __version__
    proto.doc_string = f"{metadata['algorithm']} deterministic actor: {metadata['computes']}"
    for key, value in metadata.items():
        proto.metadata_props.add(key=key, value=json.dumps(value))
    onnx.checker.check_model(proto)
    return proto.SerializeToString()


def _import_onnx() -> Any:
    """The ``onnx`` module, or an ImportError that says which extra installs it."""
    try:
        import onnx
    except ImportError as exc:
        raise ImportError(f"The ONNX export needs onnx ({exc}): pip install 'sb3-dasp[onnx]'") from exc
    return onnx


def metadata_path(out: str | os.PathLike) -> pathlib.Path:
    """The path of the metadata written beside an export: ``FILE.json``.

    :param out: the export's path
    """
    out = pathlib.Path(out)
    return out.with_name(out.name + ".json")


def default_export_path(path: str | os.PathLike, format: str = "onnx") -> pathlib.Path:
    """The file an export of a model zip writes by default: the zip's name with the format's suffix.

    :param path: the model zip (``.zip`` added as SB3's load adds it)
    :param format: ``"onnx"`` or ``"torchscript"``
    :return: e.g. ``dasp_hopper.onnx`` for ``dasp_hopper.zip``
    """
    check_format(format)
    return saved_zip_path(path).with_suffix(FORMATS[format])


def export_policy(
    model_or_path: OfflineSAC | str | os.PathLike,
    out: str | os.PathLike | None = None,
    format: str = "onnx",
    force: bool = False,
) -> dict[str, Any]:
    """Export the deterministic actor of a model to ``out``, with its metadata inside and beside it (``out.json``).

    :param model_or_path: a model of this package (SACN, EDAC, RORL, DASP), or the path of its zip
    :param out: the file to write (None: the model zip's name with the format's suffix, ``.onnx`` or ``.pt``; a
        model object needs one)
    :param format: ``"onnx"`` (needs the ``onnx`` extra) or ``"torchscript"``
    :param force: replace ``out`` and ``out.json`` when they exist
    :return: the metadata written
    """
    check_format(format)
    check_bool("force", force)
    if format == "onnx":
        _import_onnx()  # before loading the model
    if out is None:
        if not isinstance(model_or_path, str | os.PathLike):
            raise ValueError("out=None names the file after the model zip: give out=... to export a model object")
        out = default_export_path(model_or_path, format)
    out = pathlib.Path(out)
    other = next((name for name, suffix in FORMATS.items() if name != format and out.suffix == suffix), None)
    if other is not None:
        raise ValueError(
            f"out={str(out)!r} has the suffix of {other}, not of {format}: name it {out.stem}{FORMATS[format]}"
        )
    if out.is_dir():
        raise ValueError(
            f"out={str(out)!r} is a folder: name the file to write, e.g. {str(out / ('actor' + FORMATS[format]))!r}"
        )
    outputs = (out, metadata_path(out))
    _refuse_existing(outputs, force)
    source = None
    if isinstance(model_or_path, OfflineSAC):
        model = model_or_path
    elif isinstance(model_or_path, str | os.PathLike):
        source = saved_zip_path(model_or_path)  # as SB3's load: model -> model.zip
        if out.resolve() == source.resolve():  # even with force: the export would replace the model itself
            raise ValueError(
                f"out={str(out)!r} is the model zip itself: name the file to write, e.g. "
                f"{str(source.with_suffix(FORMATS[format]))!r}"
            )
        model = load_model(source)
    else:
        raise ExportError(f"Cannot export a {type(model_or_path).__name__}: pass a model of sb3_dasp or its zip")
    module = build_actor(model)
    metadata = export_metadata(model, format, source)
    content = onnx_bytes(module, metadata) if format == "onnx" else torchscript_bytes(module, metadata)
    _refuse_existing(outputs, force)  # again: one may have appeared while the model loaded
    # each write leaves the old file when it fails and names the cause; the model first, since it holds the
    # metadata itself: a failure between the two leaves a new model beside an old or no .json, never the reverse
    with atomic_write(out) as file:
        file.write(content)
    with atomic_write(outputs[1], "w") as file:
        file.write(json.dumps(metadata, indent=2) + "\n")
    return metadata


def _refuse_existing(paths: Sequence[pathlib.Path], force: bool) -> None:
    """Raise ``FileExistsError`` for the first of ``paths`` that exists, unless ``force``."""
    for path in paths:
        if path.exists() and not force:
            raise FileExistsError(f"{str(path)!r} exists: pass force=True (--force) to replace it")


def main(argv: Sequence[str] | None = None) -> int:
    """The command line: ``python -m sb3_dasp.export MODEL.zip --format onnx|torchscript --out FILE [--force]``.

    :param argv: the arguments (None: ``sys.argv[1:]``)
    :return: the exit status
    """
    parser = argparse.ArgumentParser(
        prog="python -m sb3_dasp.export",
        description="Export the deterministic actor of an sb3_dasp model zip (SACN, EDAC, RORL, DASP) to ONNX or "
        "TorchScript, with its metadata inside the file and beside it as FILE.json.",
    )
    parser.add_argument("model", help="the model zip (model.save)")
    parser.add_argument("--format", choices=list(FORMATS), default="onnx", help="file format (default: onnx)")
    parser.add_argument("--out", help="the file to write (default: the zip's name with .onnx or .pt)")
    parser.add_argument("--force", action="store_true", help="replace the output and its .json when they exist")
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out) if args.out else default_export_path(args.model, args.format)
    try:
        metadata = export_policy(args.model, out, format=args.format, force=args.force)
    except (ExportError, FileExistsError, FileNotFoundError, ImportError, AtomicWriteError, ValueError) as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 1
    print(f"{metadata['algorithm']} actor exported to {out} ({args.format}); metadata in {metadata_path(out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
