"""Turn whatever the user calls a policy into one picklable callable ``obs -> action``.

The evaluation API takes ``policy`` as an SB3 model, a path to an SB3 ``.zip`` (the algorithm is read
from the file, so no ``--algo`` is needed) or any callable ``obs -> action``. :func:`load_policy`
wraps all three in a :class:`Policy`, which worker processes receive cheaply: a policy loaded from
a file travels as its path and is loaded once per worker, on first use.

Security: an SB3 ``.zip`` holds cloudpickled Python objects (schedules, spaces, the policy class),
so loading one runs code from the file. Only load files you trust. Telling the algorithm from a
file reads its JSON ``data`` entry only; nothing is unpickled until the model itself is loaded.
"""

from __future__ import annotations

import copy
import errno
import importlib
import io
import json
import os
import sys
import zipfile
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, Union, runtime_checkable

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from advgym.engine.forward import DirectForward

# Policy classes' modules (``data["policy_class"]["__module__"]`` in an SB3 zip) -> algorithm.
# On-policy algorithms share ActorCriticPolicy and are told apart in :func:`_algorithm_from_data`.
_ALGORITHM_BY_POLICY_MODULE = {
    "stable_baselines3.dqn.policies": ("stable_baselines3", "DQN"),
    "stable_baselines3.sac.policies": ("stable_baselines3", "SAC"),
    "stable_baselines3.td3.policies": ("stable_baselines3", "TD3"),
    "sb3_contrib.tqc.policies": ("sb3_contrib", "TQC"),
    "sb3_contrib.qrdqn.policies": ("sb3_contrib", "QRDQN"),
    "sb3_contrib.crossq.policies": ("sb3_contrib", "CrossQ"),
    "sb3_contrib.ars.policies": ("sb3_contrib", "ARS"),
    "sb3_contrib.common.recurrent.policies": ("sb3_contrib", "RecurrentPPO"),
}
_UNSUPPORTED_POLICY_MODULES = {
    "sb3_contrib.common.maskable.policies": (
        "MaskablePPO, which acts on the action masks its env gives at every step (env.action_masks()); advgym's "
        "domains give none, so it would act on other rules than it was trained with"
    ),
}


@runtime_checkable
class PolicyPredictor(Protocol):
    """What SB3 models have (SB3's own ``PolicyPredictor``): ``predict(obs, state, episode_start, deterministic)``."""

    def predict(
        self,
        observation: np.ndarray,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]: ...


PolicyLike = Union[PolicyPredictor, "Policy", Callable[[np.ndarray], Any], str, "os.PathLike[str]"]
"""What the evaluation API takes as a policy: an SB3 model, a :class:`Policy`, a callable ``obs -> action``, or the
path of an SB3 ``.zip``."""


def _read_sb3_data(path: Path) -> dict[str, Any]:
    """Read the JSON ``data`` entry of an SB3 zip without unpickling anything."""
    if not zipfile.is_zipfile(path):
        raise ValueError(
            f"Error: the file {path} isn't a zip file (or is truncated); expected a Stable-Baselines3 model saved "
            "with .save()"
        )
    corrupt = f"Error: the file {path} is corrupt or truncated"
    with zipfile.ZipFile(path) as archive:
        entries = archive.infolist()
        if entries and min(e.header_offset for e in entries) > 0:
            # Its end is the directory of a zip stored inside it (SB3's .pth entries are zips): the
            # file was cut short. zipfile reads such a file as that inner zip.
            raise ValueError(f"{corrupt} (its end is a zip stored inside it); save or copy the model again")
        if "data" not in archive.namelist():
            raise ValueError(f"Error: the zip file {path} is not a Stable-Baselines3 model (it has no 'data' entry)")
        names = archive.namelist()
        try:
            bad = archive.testzip()  # every entry's CRC: SB3 would call a bad one "not a zip-file"
            raw = archive.read("data")
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as e:  # a cut or mangled entry
            raise ValueError(f"{corrupt}: {e}; save or copy the model again") from e
        if bad is not None:
            raise ValueError(f"{corrupt}: its {bad!r} entry fails its CRC check; save or copy the model again")
        try:
            data = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(
                f"Error: the 'data' entry of {path} is not JSON; the file is not a Stable-Baselines3 model"
            ) from e
    if not isinstance(data, dict) or not isinstance(data.get("policy_class"), dict):
        raise ValueError(f"Error: {path} has no 'policy_class' in its data; the file is not a Stable-Baselines3 model")
    if "policy.pth" not in names:
        raise ValueError(
            f"Error: the zip file {path} has no 'policy.pth' entry (the policy's weights), so it is not a whole "
            "Stable-Baselines3 model; save or copy the model again"
        )
    return data


def _algorithm_from_data(data: dict[str, Any], path: Path) -> tuple[str, str]:
    """(package, class name) of the algorithm that saved ``data``, e.g. ``("stable_baselines3", "PPO")``."""
    module = data["policy_class"].get("__module__")
    if module == "stable_baselines3.common.policies":  # ActorCriticPolicy and its Cnn/MultiInput variants
        if "cg_max_steps" in data:
            return ("sb3_contrib", "TRPO")
        return ("stable_baselines3", "PPO") if "clip_range" in data else ("stable_baselines3", "A2C")
    if (
        module == "stable_baselines3.td3.policies"
        and data.get("policy_delay") == 1
        and data.get("target_noise_clip") == 0
    ):
        return ("stable_baselines3", "DDPG")
    if module in _ALGORITHM_BY_POLICY_MODULE:
        return _ALGORITHM_BY_POLICY_MODULE[module]
    if module in _UNSUPPORTED_POLICY_MODULES:
        raise ValueError(f"{path} was saved by sb3-contrib's {_UNSUPPORTED_POLICY_MODULES[module]}")
    raise ValueError(
        f"cannot tell which algorithm saved {path} (policy class module {module!r}); "
        "load the model yourself (Algo.load) and pass the model instead of the path"
    )


def _algorithm_class(package: str, name: str, path: Path) -> Any:
    try:
        return getattr(importlib.import_module(package), name)
    except ImportError as e:
        raise ValueError(f"{path} was saved by {package}'s {name}; install it: pip install sb3-contrib") from e


def detect_algorithm(path: str | os.PathLike[str]) -> str:
    """Return the SB3 algorithm that saved the ``.zip`` at ``path`` (e.g. ``"PPO"``), read from its JSON.

    Raises:
        FileNotFoundError: if there is no file at ``path``.
        ValueError: if it is not a zip, not an SB3 model, or saved by an unsupported algorithm.

    """
    resolved = _resolve_zip(path)
    return _algorithm_from_data(_read_sb3_data(resolved), resolved)[1]


def check_policy_file(path: Path) -> None:
    """Refuse, in one line, a policy path that is not a file: it does not exist, is a directory, or a broken link.

    Raises:
        FileNotFoundError: nothing at ``path``, or a symlink to nothing.
        IsADirectoryError: ``path`` is a directory.
        OSError: ``path`` is a symlink loop.

    """
    if path.is_file():
        return
    what = "pass the .zip written by model.save()"
    if path.is_dir():
        inside = sorted(path.glob("*.zip"))
        hint = f"pass the .zip in it, e.g. {inside[0]}" if inside else what
        raise IsADirectoryError(f"policy {path} is a directory, not a file; {hint}")
    if path.is_symlink():
        try:
            path.stat()
        except OSError as e:
            if e.errno == errno.ELOOP:
                raise OSError(f"policy {path} is a symlink loop (its links lead back to themselves); {what}") from None
        raise FileNotFoundError(f"policy {path} is a symlink to {os.readlink(path)}, which does not exist; {what}")
    if path.exists():
        raise OSError(f"policy {path} is not a regular file; {what}")
    raise FileNotFoundError(f"policy file {path} does not exist; {what}")


def _resolve_zip(path: str | os.PathLike[str]) -> Path:
    resolved = Path(path)
    if not resolved.is_file() and resolved.suffix != ".zip" and resolved.with_name(resolved.name + ".zip").is_file():
        resolved = resolved.with_name(resolved.name + ".zip")  # as SB3's own load does
    check_policy_file(resolved)
    return resolved


@dataclass(frozen=True)
class ObservationNormalizer:
    """``VecNormalize``'s observation normalisation, frozen: ``clip((obs - mean) / sqrt(var + epsilon), ±clip_obs)``.

    Stored pickle-free as ``.npz`` with keys ``mean``, ``var``, ``clip_obs``, ``epsilon`` (written by
    our training scripts from ``VecNormalize.obs_rms``).
    """

    mean: np.ndarray
    var: np.ndarray
    clip_obs: float
    epsilon: float

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ObservationNormalizer:
        """Read the ``.npz`` at ``path`` (``allow_pickle=False``)."""
        try:
            with np.load(path, allow_pickle=False) as f:
                missing = {"mean", "var", "clip_obs", "epsilon"} - set(f.files)
                if missing:
                    raise ValueError(f"observation normalisation file {path} lacks key(s) {sorted(missing)}")
                return cls(
                    mean=np.asarray(f["mean"], dtype=np.float64),
                    var=np.asarray(f["var"], dtype=np.float64),
                    clip_obs=float(f["clip_obs"]),
                    epsilon=float(f["epsilon"]),
                )
        except (OSError, zipfile.BadZipFile) as e:
            raise ValueError(f"cannot read observation normalisation file {path}: {e}") from e

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        normalized = (np.asarray(obs, dtype=np.float64) - self.mean) / np.sqrt(self.var + self.epsilon)
        return np.clip(normalized, -self.clip_obs, self.clip_obs).astype(np.float32)


def find_obs_norm(path: str | os.PathLike[str]) -> Path | None:
    """Find the normalisation file of the model at ``path``: ``<stem>.obs_norm.npz``, else ``obs_norm.npz``."""
    model_path = Path(path)
    for candidate in (model_path.with_name(model_path.stem + ".obs_norm.npz"), model_path.with_name("obs_norm.npz")):
        if candidate.is_file():
            return candidate
    return None


def _spaces_match(policy_space: spaces.Space, env_space: spaces.Space) -> bool:
    """Whether a policy trained on ``policy_space`` can act on observations/actions of ``env_space``."""
    if type(policy_space) is not type(env_space):
        return False
    if isinstance(policy_space, spaces.Box) and isinstance(env_space, spaces.Box):
        h_w_c = env_space.shape
        # SB3 stores image spaces channel-first and transposes observations itself.
        transposed = len(h_w_c) == 3 and policy_space.shape == (h_w_c[2], h_w_c[0], h_w_c[1])
        return policy_space.shape == env_space.shape or transposed
    if isinstance(policy_space, spaces.Dict) and isinstance(env_space, spaces.Dict):
        return set(policy_space.spaces) == set(env_space.spaces) and all(
            _spaces_match(policy_space[k], env_space[k]) for k in policy_space.spaces
        )
    return bool(policy_space == env_space)


def _describe(space: spaces.Space) -> str:
    """Name ``space`` briefly: a Box by its shape and dtype, not its (possibly hundreds of) bounds."""
    if isinstance(space, spaces.Box):
        return f"Box(shape={space.shape}, {space.dtype})"
    return str(space)


class Policy:
    """A picklable ``obs -> action`` callable around an SB3 model, an SB3 ``.zip`` or a plain callable.

    Build one with :func:`load_policy`. Actions are deterministic unless ``deterministic=False``;
    then they are sampled, and :meth:`reset` (called by the rollout engine at the start of every
    episode with the episode's seed) seeds that sampling, so stochastic episodes replay exactly too.
    The sampling RNG state is the policy's own: the caller's torch and numpy global RNGs are left as
    they were. A plain callable is called as is; if it has a method ``on_episode_start(seed)``, that
    is called at every reset.
    """

    def __init__(
        self,
        *,
        model: Any = None,
        path: Path | None = None,
        fn: Callable[[Any], Any] | None = None,
        deterministic: bool = True,
        device: str = "cpu",
        obs_norm: ObservationNormalizer | None = None,
        direct: bool = True,
    ) -> None:
        self._model = model
        self._path = path
        self._fn = fn
        self._model_bytes: bytes | None = None
        self._algorithm: Any = type(model) if model is not None else None
        self.deterministic = deterministic
        self.device = device
        self.obs_norm = obs_norm
        self._sampling_state: tuple[Any, Any] | None = None
        self._recurrent_state: Any = None
        """A recurrent policy's hidden state (RecurrentPPO's LSTM states), carried through the episode."""
        self._episode_start = True
        self.direct = direct
        """Deterministic actions from the forward pass run directly (:mod:`advgym.engine.forward`), not ``predict``."""
        self._forward: DirectForward | None = None

    # -- what the policy is ---------------------------------------------------------------------
    @property
    def model(self) -> Any:
        """The SB3 model (loaded on first use in this process), or None for a plain callable."""
        if self._model is None and self._fn is None:
            self._model = self._load()
        return self._model

    def _load(self) -> Any:
        if self._model_bytes is not None:
            return self._algorithm.load(io.BytesIO(self._model_bytes), device=self.device)
        assert self._path is not None
        if self._algorithm is None:
            package, name = _algorithm_from_data(_read_sb3_data(self._path), self._path)
            self._algorithm = _algorithm_class(package, name, self._path)
        return self._algorithm.load(self._path, device=self.device)

    @property
    def observation_space(self) -> spaces.Space | None:
        """The observation space the policy was trained on (None for a callable that does not say)."""
        source = self._fn if self._fn is not None else self.model
        return getattr(source, "observation_space", None)

    @property
    def action_space(self) -> spaces.Space | None:
        """The action space of the policy (None for a callable that does not say)."""
        source = self._fn if self._fn is not None else self.model
        return getattr(source, "action_space", None)

    def __repr__(self) -> str:
        source = self._path or (type(self._model).__name__ if self._model is not None else self._fn)
        return f"Policy({source}, deterministic={self.deterministic})"

    def check_spaces(self, env: gym.Env) -> None:
        """Raise a one-line ``ValueError`` if the policy's observation or action space does not fit ``env``."""
        name = env.spec.id if env.spec is not None else type(env).__name__
        for kind, mine, theirs in (
            ("observation", self.observation_space, env.observation_space),
            ("action", self.action_space, env.action_space),
        ):
            if mine is not None and not _spaces_match(mine, theirs):
                raise ValueError(
                    f"policy {self!r} has {kind} space {_describe(mine)} but env {name} has {_describe(theirs)}; "
                    "evaluate the policy on the env it was trained on"
                )
        if self.obs_norm is not None and isinstance(env.observation_space, spaces.Box):
            if self.obs_norm.mean.shape != env.observation_space.shape:
                raise ValueError(
                    f"observation normalisation of {self!r} has shape {self.obs_norm.mean.shape} but env {name} "
                    f"observations have shape {env.observation_space.shape}"
                )

    # -- acting ---------------------------------------------------------------------------------
    @property
    def recurrent(self) -> bool:
        """Whether the policy carries a hidden state through an episode (sb3-contrib's RecurrentPPO)."""
        return self._fn is None and hasattr(getattr(self.model, "policy", None), "lstm_actor")

    @property
    def forward(self) -> DirectForward | None:
        """The direct forward pass of a deterministic SB3 policy (None: a callable, sampling, ``direct=False``)."""
        if self._forward is None and self._fn is None and self.deterministic and self.direct:
            self._forward = DirectForward(self.model)
        return self._forward

    @property
    def batched(self) -> bool:
        """Whether :meth:`act_batch` runs one forward pass for a batch of observations (else one per row)."""
        forward = self.forward
        return forward is not None and forward.batched and not forward.recurrent

    def act_batch(self, observations: list[Any]) -> list[Any]:
        """The actions for several episodes' observations at once; each is the action ``self(obs)`` gives.

        Only for a policy that carries no state through an episode (not recurrent, not sampling).
        """
        forward = self.forward
        if forward is None or forward.recurrent:
            raise RuntimeError(f"{self!r} acts one episode at a time (it samples, is recurrent or a callable)")
        batch = np.stack([np.asarray(o) for o in observations])
        if self.obs_norm is not None:
            batch = self.obs_norm(batch)  # elementwise: each row exactly as self(obs) normalises it
        return forward.act_batch(batch)

    def reset(self, seed: int) -> None:
        """Start an episode: seed stochastic action sampling from the episode's ``seed``; clear a recurrent state."""
        self._recurrent_state, self._episode_start = None, True
        if self._fn is not None:
            hook = getattr(self._fn, "on_episode_start", None)
            if callable(hook):
                hook(seed)
            return
        if self.deterministic:
            return
        import torch

        model = self.model
        generator = torch.Generator().manual_seed(int(seed))
        # DQN's exploration draws from np.random and action_space.sample(); give both a fixed state.
        self._sampling_state = (generator.get_state(), np.random.RandomState(int(seed) % 2**32).get_state())
        if getattr(model, "action_space", None) is not None:
            model.action_space.seed(int(seed))

    def __call__(self, obs: Any) -> Any:
        """Return the action for one (unbatched) observation."""
        if self.obs_norm is not None:
            obs = self.obs_norm(obs)
        if self._fn is not None:
            return self._fn(obs)
        model = self.model
        if self.deterministic:
            return self._predict(model, obs, deterministic=True)
        import torch

        if self._sampling_state is None:
            raise RuntimeError("call policy.reset(seed) before a stochastic policy's first action")
        torch_state, np_state = self._sampling_state
        caller_np_state = np.random.get_state()  # noqa: NPY002  (DQN explores with the legacy global RNG)
        with torch.random.fork_rng(devices=[]):
            torch.set_rng_state(torch_state)
            np.random.set_state(np_state)  # noqa: NPY002
            try:
                action = self._predict(model, obs, deterministic=False)
            finally:
                self._sampling_state = (torch.get_rng_state(), np.random.get_state())  # noqa: NPY002
                np.random.set_state(caller_np_state)  # noqa: NPY002
        return action

    def _predict(self, model: Any, obs: Any, deterministic: bool) -> Any:
        forward = self.forward if deterministic else None
        if forward is not None and forward.recurrent:
            action, self._recurrent_state = forward.act_recurrent(obs, self._recurrent_state, self._episode_start)
            self._episode_start = False
            return action
        if forward is not None:
            return forward.act(obs)
        if not self.recurrent:
            return model.predict(obs, deterministic=deterministic)[0]
        # RecurrentPPO: the LSTM state of the step before, and episode_start at an episode's first step (as
        # sb3-contrib's own evaluate_policy carries them).
        action, self._recurrent_state = model.predict(obs, state=self._recurrent_state,
                                                      episode_start=np.array([self._episode_start]),
                                                      deterministic=deterministic)  # fmt: skip
        self._episode_start = False
        return action

    # -- pickling for worker processes ----------------------------------------------------------
    def with_options(self, *, deterministic: bool) -> Policy:
        """Return a copy acting deterministically or not (sharing the loaded model)."""
        if deterministic == self.deterministic:
            return self
        other = copy.copy(self)
        other.deterministic = deterministic
        other._sampling_state, other._forward = None, None
        other._recurrent_state, other._episode_start = None, True
        return other

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_sampling_state"], state["_recurrent_state"], state["_episode_start"] = None, None, True
        state["_forward"] = None  # rebuilt from the model in the worker
        if self._path is not None or self._fn is not None:
            state["_model"] = None  # reloaded from the path in the worker, once
        elif self._model_bytes is None and hasattr(self._model, "save"):
            buffer = io.BytesIO()
            self._model.save(buffer)  # SB3's own format; the worker loads it once
            state["_model_bytes"] = buffer.getvalue()
            state["_model"] = None
        return state


def _is_sb3_model(obj: object) -> bool:
    if "stable_baselines3" not in sys.modules:  # an SB3 object implies SB3 was imported; avoid importing torch
        return False
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.policies import BasePolicy

    return isinstance(obj, (BaseAlgorithm, BasePolicy))


def load_policy(
    policy: PolicyLike,
    *,
    deterministic: bool = True,
    device: str = "cpu",
    obs_norm: str | os.PathLike[str] | ObservationNormalizer | None = None,
    direct: bool | None = None,
) -> Policy:
    """Wrap an SB3 model, a path to an SB3 ``.zip`` or a callable ``obs -> action`` in a :class:`Policy`.

    For a path, the algorithm (PPO, A2C, DQN, SAC, TD3, DDPG; TQC, QRDQN, CrossQ, ARS, TRPO, RecurrentPPO
    when sb3-contrib is installed; a recurrent policy's LSTM state is carried through each episode) is read
    from the zip's JSON ``data``; the model is loaded with
    ``Algo.load(path, device=device)`` on first use. SB3 zips contain cloudpickled objects: load only
    files you trust.

    Observation normalisation: if ``obs_norm`` is given, or for a path a file
    ``<name>.obs_norm.npz`` or ``obs_norm.npz`` lies beside the zip, observations are normalised with
    it (see :class:`ObservationNormalizer`) before they reach the model.

    Args:
        policy: An SB3 model (``BaseAlgorithm`` or ``BasePolicy``), a path, a callable, or a
            :class:`Policy` (returned with ``deterministic`` applied).
        deterministic: Act deterministically (default), or sample actions, seeded per episode.
        device: Torch device to load the model on.
        obs_norm: An :class:`ObservationNormalizer`, or the path to its ``.npz``; overrides the one
            found beside the zip.
        direct: Deterministic actions from the policy's forward pass run directly (default; the same
            actions as ``model.predict``, see :mod:`advgym.engine.forward`), or ``False``: through
            ``model.predict`` itself. None keeps a :class:`Policy`'s own choice.

    Returns:
        The policy; ``policy(obs)`` gives an action for one observation.

    Raises:
        FileNotFoundError: if the path (or ``obs_norm``) does not exist.
        ValueError: if the file is not an SB3 zip or ``policy`` is of no supported kind.

    Example:
        >>> import numpy as np
        >>> policy = load_policy(lambda obs: int(obs[2] > 0))
        >>> int(policy(np.array([0.0, 0.0, 0.1, 0.0])))
        1

    """
    normalizer = None
    if isinstance(obs_norm, ObservationNormalizer):
        normalizer = obs_norm
    elif obs_norm is not None:
        if not Path(obs_norm).is_file():
            raise FileNotFoundError(f"observation normalisation file {obs_norm} does not exist")
        normalizer = ObservationNormalizer.load(obs_norm)
    if isinstance(policy, Policy):
        if normalizer is not None:
            policy = copy.copy(policy)
            policy.obs_norm = normalizer
        if direct is not None and direct != policy.direct:
            policy = copy.copy(policy)
            policy.direct, policy._forward = direct, None
        return policy.with_options(deterministic=deterministic)
    if isinstance(policy, (str, os.PathLike)):
        path = _resolve_zip(policy)
        package, name = _algorithm_from_data(_read_sb3_data(path), path)
        if normalizer is None and (found := find_obs_norm(path)) is not None:
            normalizer = ObservationNormalizer.load(found)
        result = Policy(
            path=path, deterministic=deterministic, device=device, obs_norm=normalizer, direct=direct is not False
        )
        result._algorithm = _algorithm_class(package, name, path)
        return result
    if _is_sb3_model(policy):
        return Policy(
            model=policy, deterministic=deterministic, device=device, obs_norm=normalizer, direct=direct is not False
        )
    if callable(policy):
        return Policy(
            fn=policy, deterministic=deterministic, device=device, obs_norm=normalizer, direct=direct is not False
        )
    raise ValueError(
        f"policy must be an SB3 model, a path to an SB3 .zip or a callable obs -> action, got {type(policy).__name__}"
    )
