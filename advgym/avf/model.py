"""The fitted AVF: predict a failure probability f(x, θ), save and load it, check it fits an env.

This module holds the model side of that concept (``AVF`` is also ``advgym.AVF``), :mod:`advgym.avf.trainer`
the trainer.

On disk an AVF is a directory::

    avf.json               architecture, network and training hyperparameters, input normalisation,
                           x and θ names, θ of the final agent, env id and config, versions,
                           fit report, SHA-256 of the weights
    weights.safetensors    the network's tensors (a DND's memory too: standardised inputs and labels)

Nothing is pickled; the JSON can be read by hand and the weights with ``safetensors`` alone.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import safetensors
import safetensors.torch
import torch

from advgym.avf.networks import DNDNetwork, MLPNetwork
from advgym.common.hashing import file_sha256
from advgym.common.paths import file_in_directory
from advgym.common.versions import versions
from advgym.data.dataset import atomic_write_bytes
from advgym.data.theta import THETA_NAMES, final_theta
from advgym.wrappers.features import FeatureMap, IdentityFeatures, feature_map_from_record

#: Predictions are clipped to [EPS, 1 - EPS] so that they are strictly inside (0, 1).
EPS = 1e-6
#: Standardised inputs are clamped to ±this, so absurdly large x still give finite predictions.
STANDARDISED_LIMIT = 1e3
#: Rows per forward pass in :meth:`AVF.predict`.
PREDICT_CHUNK = 65536
FORMAT = "advgym.avf"
FORMAT_VERSION = 1
JSON_NAME = "avf.json"
WEIGHTS_NAME = "weights.safetensors"


@dataclasses.dataclass
class FitReport:
    """How well an AVF fit its held-out data (:attr:`AVF.fit_report`); every field is JSON-able.

    ``base_rate_log_loss`` is the held-out log-loss of the constant predictor at the training
    failure rate: a fit that does not beat it has learned nothing about x and θ. ``held_out_auc``
    is None when the held-out split lacks failures or successes.
    """

    arch: str
    n_train: int
    n_held_out: int
    train_failures: int
    held_out_failures: int
    held_out_log_loss: float
    base_rate_log_loss: float
    held_out_auc: float | None
    held_out_brier: float
    steps: int
    best_step: int
    stopped_early: bool
    wall_time_s: float
    held_out: str = "random"
    """How the held-out part was chosen: ``"random"`` (also the early-stopping set) or ``"latest"``."""
    min_progress: float = 0.0
    """Training episodes below this progress were dropped."""
    n_validation: int = 0
    """Episodes of the separate validation part (0: early stopping used the held-out part itself)."""
    validation_log_loss: float | None = None
    """The early-stopping loss at the kept weights (on the validation part, or the held-out one)."""
    min_progress_validation_log_loss: dict[str, float] | None = None
    """With ``min_progress="auto"``: each candidate's validation log-loss (the lowest was kept)."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FitReport:
        fields = dataclasses.fields(cls)
        required = {f.name for f in fields if f.default is dataclasses.MISSING}
        return cls(**{f.name: data[f.name] for f in fields if f.name in required or f.name in data})


class AVF:
    """A failure-probability predictor f(x, θ) ≈ P(C = 1 | x, θ) (Uesato et al., 2019, Section 3).

    Subclasses: :class:`NeuralAVF` (fitted by :class:`~advgym.AVFTrainer`, saved and loaded) and
    :class:`CallableAVF` (a Python function, for baselines and tests). All share :meth:`predict`.

    Attributes:
        initial_condition_names: names of the components of x, in order.
        theta_names: names of the components of θ, in order.
        theta_default: θ used when ``predict`` gets ``theta=None`` (the final agent).
        env_id: Gymnasium id of the env the AVF belongs to (None if unknown).
        env_config: that env's wrapper config.
        fit_report: held-out metrics of the fit (None if not fitted).
        feature_map: what the AVF computes from x before it predicts (:mod:`advgym.wrappers.features`;
            the identity unless the domain declares another).

    """

    def __init__(
        self,
        initial_condition_names: Sequence[str],
        theta_names: Sequence[str] = THETA_NAMES,
        theta_default: Sequence[float] | np.ndarray | None = None,
        env_id: str | None = None,
        env_config: Mapping[str, Any] | None = None,
    ) -> None:
        self.initial_condition_names = tuple(str(name) for name in initial_condition_names)
        self.theta_names = tuple(str(name) for name in theta_names)
        if not self.initial_condition_names:
            raise ValueError("initial_condition_names must name at least one component of x")
        if theta_default is None:
            self.theta_default = final_theta(self.theta_names)
        else:
            self.theta_default = np.asarray(theta_default, dtype=np.float64)
            if self.theta_default.shape != (len(self.theta_names),):
                raise ValueError(
                    f"theta_default has shape {self.theta_default.shape}, expected ({len(self.theta_names)},)"
                )
        self.env_id = env_id
        self.env_config = dict(env_config or {})
        self.fit_report: FitReport | None = None
        self.feature_map: FeatureMap = IdentityFeatures(self.initial_condition_names)

    # -- prediction -----------------------------------------------------------------------------
    def predict(self, x: np.ndarray | Sequence[float], theta: np.ndarray | Sequence[float] | None = None) -> np.ndarray:
        """Failure probabilities in (0, 1), clipped to ``[EPS, 1 - EPS]``.

        Args:
            x: initial conditions, shape (N, d), or one of shape (d,).
            theta: None for the final agent (:attr:`theta_default`), one θ of shape (k,) for every x,
                or one per x, shape (N, k).

        Returns:
            Shape (N,) for (N, d) input; a 0-d array for one x of shape (d,) (``float(...)`` it).

        Raises:
            ValueError: x or θ has the wrong width or shape, or is not finite.

        """
        inputs, single = self._inputs(x, theta)
        chunks = [self._probability(inputs[i : i + PREDICT_CHUNK]) for i in range(0, len(inputs), PREDICT_CHUNK)]
        p = np.concatenate(chunks).astype(np.float64) if chunks else np.empty(0)
        p = np.clip(p, EPS, 1.0 - EPS)
        return p.reshape(()) if single else p

    def _probability(self, inputs: np.ndarray) -> np.ndarray:
        """Probabilities (n,) for validated inputs (n, d + k) = x and θ side by side."""
        raise NotImplementedError

    def _inputs(self, x: Any, theta: Any) -> tuple[np.ndarray, bool]:
        names, d, k = self.initial_condition_names, len(self.initial_condition_names), len(self.theta_names)
        try:
            xs = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError) as e:
            raise ValueError(f"x must be an array of shape (N, {d}) or ({d},), got {type(x).__name__}") from e
        single = xs.ndim == 1
        xs = np.atleast_2d(xs)
        if xs.ndim != 2 or xs.shape[1] != d:
            raise ValueError(f"x has width {xs.shape[-1]} (shape {np.shape(x)}), expected width {d}: {names}")
        if theta is None:
            thetas = np.broadcast_to(self.theta_default, (len(xs), k))
        else:
            try:
                thetas = np.atleast_2d(np.asarray(theta, dtype=np.float64))
            except (TypeError, ValueError) as e:
                raise ValueError(
                    f"theta must be an array of shape ({k},) or (N, {k}), got {type(theta).__name__}"
                ) from e
            if thetas.ndim != 2 or thetas.shape[1] != k or thetas.shape[0] not in (1, len(xs)):
                raise ValueError(
                    f"theta has shape {np.shape(theta)}, expected ({k},) or ({len(xs)}, {k}) "
                    f"for theta names {self.theta_names}"
                )
            thetas = np.broadcast_to(thetas, (len(xs), k))
        inputs = np.concatenate([xs, thetas], axis=1)
        if not np.isfinite(inputs).all():
            raise ValueError("x and theta must be finite; got NaN or inf")
        return inputs, single

    # -- compatibility and files ----------------------------------------------------------------
    def check_compatible(
        self, initial_condition_names: Sequence[str], env_id: str | None = None, feature_map: FeatureMap | None = None
    ) -> None:
        """Raise ValueError unless this AVF was fitted on an env with these x names (and env id, if both known).

        With ``feature_map`` (the one the env declares): also unless the AVF was fitted on that map.
        """
        names = tuple(initial_condition_names)
        if names != self.initial_condition_names:
            raise ValueError(
                f"this AVF predicts from {len(self.initial_condition_names)} initial-condition components "
                f"{self.initial_condition_names} but the env has {len(names)}: {names}; fit an AVF on this env's data"
            )
        if env_id is not None and self.env_id is not None and env_id != self.env_id:
            raise ValueError(
                f"this AVF was fitted on env {self.env_id!r}, not {env_id!r}; fit an AVF on this env's data"
            )
        if feature_map is not None and feature_map.record() != self.feature_map.record():
            raise ValueError(
                f"this AVF was fitted on the feature map {self.feature_map.record()} but the env declares "
                f"{feature_map.record()}; fit an AVF on this env's data with its feature map"
            )

    def save(self, path: str | Path) -> Path:
        raise TypeError(f"a {type(self).__name__} cannot be saved; only AVFs fitted by AVFTrainer can")

    @staticmethod
    def load(path: str | Path, device: str | torch.device = "cpu") -> NeuralAVF:
        """Load an AVF saved by :meth:`NeuralAVF.save` (a directory, or its ``avf.json``)."""
        return NeuralAVF.load(path, device=device)

    @staticmethod
    def constant(
        p: float, initial_condition_names: Sequence[str], theta_names: Sequence[str] = THETA_NAMES
    ) -> CallableAVF:
        """Return an AVF that predicts ``p`` everywhere (a baseline: the AVF estimator then reduces to VMC)."""
        if not 0.0 < p < 1.0:
            raise ValueError(f"a constant AVF needs p in (0, 1), got {p!r}")
        return CallableAVF(lambda x: np.full(len(x), p), initial_condition_names, theta_names=theta_names)


class CallableAVF(AVF):
    """An AVF computed by a vectorised Python function: ``fn(x)`` or, with ``uses_theta``, ``fn(x, theta)``.

    ``fn`` gets x of shape (N, d) (and θ of shape (N, k)) and returns N probabilities; they are
    clipped to ``[EPS, 1 - EPS]`` like any AVF's. With ``uses_theta=False`` θ is ignored: such an
    AVF describes the agent under test only.

    Example:
        >>> import numpy as np
        >>> f = CallableAVF(lambda x: 1 / (1 + np.exp(-x[:, 0])), ["a", "b"])
        >>> f.predict(np.zeros((3, 2))).tolist()
        [0.5, 0.5, 0.5]

    """

    def __init__(
        self,
        fn: Callable[..., Any],
        initial_condition_names: Sequence[str],
        theta_names: Sequence[str] = THETA_NAMES,
        uses_theta: bool = False,
        env_id: str | None = None,
    ) -> None:
        super().__init__(initial_condition_names, theta_names, env_id=env_id)
        self.fn = fn
        self.uses_theta = uses_theta

    def _probability(self, inputs: np.ndarray) -> np.ndarray:
        d = len(self.initial_condition_names)
        x, theta = inputs[:, :d], inputs[:, d:]
        p = np.asarray(self.fn(x, theta) if self.uses_theta else self.fn(x), dtype=np.float64).reshape(-1)
        if p.shape != (len(inputs),) or not np.isfinite(p).all():
            raise ValueError(f"the AVF function must return {len(inputs)} finite probabilities, got shape {p.shape}")
        return p


def standardise(inputs: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
    """Return ``(inputs - mean) / std``, clamped to ±:data:`STANDARDISED_LIMIT`, as float32."""
    return np.clip((inputs - mean) / std, -STANDARDISED_LIMIT, STANDARDISED_LIMIT).astype(np.float32)


def build_network(
    arch: str, input_dim: int, network_config: Mapping[str, Any], tensors: Mapping[str, torch.Tensor]
) -> MLPNetwork | DNDNetwork:
    """Build the untrained network for ``arch`` (``"mlp"`` or ``"dnd"``); a DND takes its memory from ``tensors``."""
    if arch == "mlp":
        return MLPNetwork(input_dim, hidden_sizes=tuple(network_config["hidden_sizes"]))
    if arch == "dnd":
        return DNDNetwork(
            input_dim,
            memory_inputs=tensors["memory_inputs"],
            memory_labels=tensors["memory_labels"],
            embedding_dim=int(network_config["embedding_dim"]),
            hidden_size=int(network_config["hidden_size"]),
            n_neighbors=int(network_config["n_neighbors"]),
        )
    raise ValueError(f"unknown AVF arch {arch!r}; use 'mlp' or 'dnd'")


class NeuralAVF(AVF):
    """An AVF computed by a torch network on standardised ``(x, θ)``; made by :class:`~advgym.AVFTrainer`.

    Attributes:
        arch: ``"mlp"`` or ``"dnd"``.
        network: the :class:`~advgym.avf.networks.MLPNetwork` or :class:`~advgym.avf.networks.DNDNetwork`.
        input_mean, input_std: the standardisation of ``(x, θ)`` (training-split statistics).
        network_config: what :func:`build_network` needs to rebuild the network.
        training_config: the trainer's hyperparameters, for the record.

    """

    def __init__(
        self,
        arch: str,
        network: MLPNetwork | DNDNetwork,
        input_mean: np.ndarray,
        input_std: np.ndarray,
        network_config: Mapping[str, Any],
        *,
        initial_condition_names: Sequence[str],
        theta_names: Sequence[str] = THETA_NAMES,
        theta_default: Sequence[float] | np.ndarray | None = None,
        env_id: str | None = None,
        env_config: Mapping[str, Any] | None = None,
        training_config: Mapping[str, Any] | None = None,
        fit_report: FitReport | None = None,
        feature_map: FeatureMap | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__(initial_condition_names, theta_names, theta_default, env_id, env_config)
        if feature_map is not None:
            if feature_map.initial_condition_names != self.initial_condition_names:
                raise ValueError("the feature map reads other x names than the AVF's")
            self.feature_map = feature_map
        width = len(self.feature_map.names) + len(self.theta_names)
        self.input_mean = np.asarray(input_mean, dtype=np.float64)
        self.input_std = np.asarray(input_std, dtype=np.float64)
        if (
            self.input_mean.shape != (width,)
            or self.input_std.shape != (width,)
            or not np.isfinite(self.input_mean).all()
            or not (np.isfinite(self.input_std) & (self.input_std > 0)).all()
        ):
            raise ValueError(
                f"input_mean and input_std must be {width} finite numbers (std > 0) for the features and theta, got "
                f"{self.input_mean.tolist()} and {self.input_std.tolist()}"
            )
        self.arch = arch
        self.network_config = dict(network_config)
        self.training_config = dict(training_config or {})
        self.fit_report = fit_report
        self.device = torch.device(device)
        self.network = network.to(self.device).eval()

    def to(self, device: str | torch.device) -> NeuralAVF:
        """Move the network to ``device`` (e.g. ``"cuda"``); returns self."""
        self.device = torch.device(device)
        self.network.to(self.device)
        return self

    def standardise(self, inputs: np.ndarray) -> np.ndarray:
        """Return the network's view of ``inputs`` (n, d + k): x's features beside θ, see :func:`standardise`."""
        return standardise(self.network_inputs(inputs), self.input_mean, self.input_std)

    def network_inputs(self, inputs: np.ndarray) -> np.ndarray:
        """``inputs`` (n, d + k) = x and θ side by side, with x replaced by its features (before standardising)."""
        if isinstance(self.feature_map, IdentityFeatures):
            return inputs
        d = len(self.initial_condition_names)
        return np.concatenate([self.feature_map(inputs[:, :d]), inputs[:, d:]], axis=1)

    def _probability(self, inputs: np.ndarray) -> np.ndarray:
        u = torch.from_numpy(self.standardise(inputs)).to(self.device)
        with torch.no_grad():
            p = self.network.probability(u)
        return p.cpu().numpy()

    def save(self, path: str | Path) -> Path:
        """Write ``path/avf.json`` and ``path/weights.safetensors`` (creating the directory); returns ``path``."""
        path = Path(path)
        if path.exists() and not path.is_dir():
            raise ValueError(f"{path} exists and is not a directory; an AVF is saved as a directory")
        path.mkdir(parents=True, exist_ok=True)
        weights = path / WEIGHTS_NAME
        tensors = {name: t.detach().cpu().contiguous() for name, t in self.network.state_dict().items()}
        data = safetensors.torch.save(tensors, metadata={"format": "pt"})  # save_file makes it 0o600
        atomic_write_bytes(weights, lambda f: f.write(data))
        meta = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "arch": self.arch,
            "network_config": self.network_config,
            "training_config": self.training_config,
            "normalisation": {"mean": self.input_mean.tolist(), "std": self.input_std.tolist()},
            "initial_condition_names": list(self.initial_condition_names),
            "theta_names": list(self.theta_names),
            "theta_default": self.theta_default.tolist(),
            "env_id": self.env_id,
            "env_config": self.env_config,
            "versions": versions(("advgym", "torch", "numpy", "safetensors")),
            "fit_report": None if self.fit_report is None else self.fit_report.to_dict(),
            "feature_map": self.feature_map.record(),
            "weights": WEIGHTS_NAME,
            "weights_sha256": file_sha256(weights),
        }
        atomic_write_bytes(path / JSON_NAME, lambda f: f.write((json.dumps(meta, indent=2) + "\n").encode()))
        return path

    @classmethod
    def load(cls, path: str | Path, device: str | torch.device = "cpu") -> NeuralAVF:
        """Load an AVF written by :meth:`save`; ``path`` is its directory or its ``avf.json``.

        Raises:
            FileNotFoundError: the directory, ``avf.json`` or the weights file is missing.
            ValueError: a file is corrupt or truncated, or was not written by ``AVF.save``.

        """
        path = Path(path)
        json_path = path if path.name == JSON_NAME else path / JSON_NAME
        if not json_path.is_file():
            raise FileNotFoundError(
                f"no AVF at {path}: {json_path} not found (an AVF is a directory written by AVF.save)"
            )
        try:
            meta = json.loads(json_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(
                f"{json_path} is not valid JSON ({e}); the AVF file is corrupt, save or fit it again"
            ) from e
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise ValueError(f'{json_path} is not an advgym AVF file (no "format": "{FORMAT}")')
        if meta.get("format_version", 0) > FORMAT_VERSION:
            raise ValueError(f"{json_path} has format_version {meta['format_version']}; upgrade advgym to read it")
        try:
            weights = file_in_directory(json_path.parent, meta.get("weights", WEIGHTS_NAME), field='"weights"',
                                        place="the AVF's directory", hint="an AVF reads only the weights beside its "
                                        "avf.json")  # fmt: skip
        except ValueError as e:
            raise ValueError(f"{json_path}: {e}") from None
        if not weights.is_file():
            raise FileNotFoundError(f"AVF weights {weights} not found (named in {json_path})")
        if "weights_sha256" in meta and file_sha256(weights) != meta["weights_sha256"]:
            raise ValueError(f"{weights} does not match the checksum in {json_path}: it is truncated or corrupt")
        try:
            tensors = safetensors.torch.load_file(str(weights))
        except (safetensors.SafetensorError, OSError) as e:
            raise ValueError(f"{weights} is not a readable safetensors file ({e}); save or fit the AVF again") from e
        try:
            names, theta_names = meta["initial_condition_names"], meta["theta_names"]
            feature_map = feature_map_from_record(meta.get("feature_map"), names)
            width = len(feature_map.names) + len(theta_names)
            network = build_network(meta["arch"], width, meta["network_config"], tensors)
            network.load_state_dict(tensors)
            report = meta.get("fit_report")
            return cls(
                meta["arch"],
                network,
                np.array(meta["normalisation"]["mean"]),
                np.array(meta["normalisation"]["std"]),
                meta["network_config"],
                initial_condition_names=names,
                theta_names=theta_names,
                theta_default=meta["theta_default"],
                env_id=meta.get("env_id"),
                env_config=meta.get("env_config"),
                training_config=meta.get("training_config"),
                fit_report=None if report is None else FitReport.from_dict(report),
                feature_map=feature_map,
                device=device,
            )
        except (KeyError, TypeError) as e:
            raise ValueError(f"{json_path} lacks or mangles the entry {e}; the AVF file is corrupt") from e
        except ValueError as e:  # e.g. a normalisation that is not finite numbers
            raise ValueError(f"{json_path}: {e}; the AVF file is corrupt, save or fit it again") from e
        except RuntimeError as e:  # load_state_dict: missing, unexpected or mis-shaped tensors
            raise ValueError(f"{weights} does not hold the network described in {json_path}: {e}") from e
