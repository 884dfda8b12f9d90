"""A deterministic SB3 actor-critic policy without ``model.predict``'s per-call overhead, giving the same actions.

``model.predict(obs, deterministic=True)`` spends ≈ 1–3 ms per call on a loaded 2-core machine in
numpy/tensor conversions, input checks and distribution objects; the network itself is a few small
layers. Outcome pools need hundreds of thousands of 200-step episodes, so :class:`FastActorPolicy`
acts as follows:

* ``Discrete`` actions with a plain MLP (Flatten, then Linear/Tanh/ReLU layers): the logits are
  computed in float32 numpy (≈ 50 µs). Numpy and torch sum in different orders, so their logits
  differ by rounding (≤ 6e-6 measured on the CartPole agents). Each step also carries the standard
  forward error bound of float32 dot products (Higham, *Accuracy and Stability of Numerical
  Algorithms*, §3.1: |fl(w·h) − w·h| ≤ γ_n |w|·|h|, γ_n = n u / (1 − n u), u = 2⁻²⁴), propagated
  through the layers (tanh and ReLU are 1-Lipschitz) and doubled for the bias, activation and
  softmax roundings. That bound holds for *any* summation order, torch's included, so when the two
  largest numpy logits are more than 4 bounds apart both implementations pick the same action;
  otherwise (a few steps in ten thousand) the step is recomputed with the torch modules exactly as
  ``predict`` does.
* Otherwise (``Box`` actions, other extractors): the *same* torch modules on the *same* float32
  ``(1, *obs_shape)`` tensor ``predict`` builds, reduced the same way (``Categorical(logits).probs``
  argmax; the Gaussian mean clipped to the action bounds): the same kernels and shapes, the same actions.

So a pool built with it replays under :func:`advgym.engine.policies.load_policy`; ``build_pool.py`` replays
every failure and a sample of successes with ``load_policy`` to check. Observation normalisation
beside the zip (``<stem>.obs_norm.npz``) is applied as :class:`advgym.engine.policies.Policy` applies it.
Only on-policy ``ActorCriticPolicy`` models (PPO, A2C) are sped up; :func:`pool_policy` falls back
to ``load_policy`` for anything else.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from advgym.engine.policies import ObservationNormalizer, Policy, find_obs_norm, load_policy

_U = float(np.finfo(np.float32).eps) / 2  # unit roundoff of float32, 2^-24


def _numpy_layers(policy: Any) -> list[tuple[Any, ...]] | None:
    """Per layer (W, b, activation, |W| in float64, max row sum of |W|, max |b|, γ_n) of the actor.

    None unless the actor is a Flatten extractor followed by Linear/Tanh/ReLU layers.
    """
    import torch
    from stable_baselines3.common.torch_layers import FlattenExtractor

    if not isinstance(policy.pi_features_extractor, FlattenExtractor):
        return None
    layers: list[tuple[np.ndarray, np.ndarray, Any]] = []
    for module in [*policy.mlp_extractor.policy_net, policy.action_net]:
        if isinstance(module, torch.nn.Linear):
            weight = module.weight.detach().numpy().astype(np.float32)
            layers.append((weight, module.bias.detach().numpy().astype(np.float32), None))
        elif isinstance(module, (torch.nn.Tanh, torch.nn.ReLU)) and layers and layers[-1][2] is None:
            w, b, _ = layers[-1]
            layers[-1] = (w, b, np.tanh if isinstance(module, torch.nn.Tanh) else _relu)
        else:
            return None
    out = []
    for w, b, act in layers:
        n = w.shape[1]
        abs_w = np.abs(w).astype(np.float64)
        out.append((w, b, act, abs_w, float(abs_w.sum(axis=1).max()), float(np.abs(b).max()), n * _U / (1 - n * _U)))
    return out


def _relu(h: np.ndarray) -> np.ndarray:
    return np.maximum(h, np.float32(0.0))


class FastActorPolicy:
    """``obs -> action`` of an SB3 ``ActorCriticPolicy`` zip, deterministic, loaded lazily per process.

    Picklable (only the path travels to rollout workers). ``observation_space`` and ``action_space``
    let the rollout engine check them against the env.

    Args:
        path: The SB3 ``.zip``.

    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"policy file {self.path} does not exist")
        self._model: Any = None
        self.torch_steps = 0
        """Steps decided by the torch path because the top two logits were within the margin."""
        norm = find_obs_norm(self.path)
        self._obs_norm = None if norm is None else ObservationNormalizer.load(norm)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_model"] = None
        return state

    @property
    def model(self) -> Any:
        """The SB3 model (loaded on first use in this process)."""
        if self._model is None:
            import torch

            self._model = load_policy(self.path).model
            self._torch = torch
            policy = self._model.policy
            self._discrete = hasattr(self._model.action_space, "n")
            if not self._discrete:
                self._low, self._high = self._model.action_space.low, self._model.action_space.high
            self._shape = (1, *self._model.observation_space.shape)
            self._modules = (policy.pi_features_extractor, policy.mlp_extractor.policy_net, policy.action_net)
            self._layers = _numpy_layers(policy) if self._discrete else None
        return self._model

    @property
    def observation_space(self) -> Any:
        return self.model.observation_space

    @property
    def action_space(self) -> Any:
        return self.model.action_space

    def _numpy_action(self, h: np.ndarray) -> int | None:
        """The argmax of the logits if the float32 error bound certifies it, else None.

        First a scalar bound (max row sums of |W|, max |input|: two numbers per layer), then, if that
        cannot separate the top two logits, the elementwise bound (|W| @ ... per layer).
        """
        assert self._layers is not None
        inputs = []
        scalar = 0.0
        previous = None
        for weight, bias, activation, _, row_sum, bias_max, gamma in self._layers:
            inputs.append(h)
            size = 1.0 if previous is np.tanh else float(np.abs(h).max())  # tanh outputs lie in [-1, 1]
            scalar = row_sum * scalar + 2 * gamma * (row_sum * size + bias_max)
            h = weight @ h + bias
            if activation is not None:
                h = activation(h)
            previous = activation
        if len(h) == 1:
            return 0
        if len(h) == 2:
            order = (1, 0) if h[0] > h[1] else (0, 1)
        else:
            order = tuple(np.argsort(h)[-2:])
        gap = float(h[order[1]] - h[order[0]])
        if gap > 8 * scalar + 1e-30:
            return int(order[1])
        error = np.zeros_like(inputs[0], dtype=np.float64)
        for (_, bias, _, abs_weight, _, _, gamma), x in zip(self._layers, inputs, strict=True):
            error = abs_weight @ error + 2 * gamma * (abs_weight @ np.abs(x).astype(np.float64) + np.abs(bias))
        if gap > 4 * float(error[order[1]] + error[order[0]]) + 1e-30:
            return int(order[1])
        return None

    def __call__(self, obs: Any) -> Any:
        """The action ``model.predict(obs, deterministic=True)`` would return."""
        _ = self.model
        torch = self._torch
        if self._obs_norm is not None:
            obs = self._obs_norm(obs)
        if self._layers is not None:
            action = self._numpy_action(np.asarray(obs, dtype=np.float32).reshape(-1))
            if action is not None:
                return action
            self.torch_steps += 1
        features_extractor, policy_net, action_net = self._modules
        with torch.no_grad():
            tensor = torch.as_tensor(np.asarray(obs).reshape(self._shape)).float()
            out = action_net(policy_net(features_extractor(tensor)))
            if self._discrete:
                # Categorical(logits=out).probs, as SB3's mode(): normalise, softmax, argmax.
                logits = out - out.logsumexp(dim=-1, keepdim=True)
                return int(torch.softmax(logits, dim=-1).argmax(dim=1)[0])
        return np.clip(out.numpy().reshape(self._model.action_space.shape), self._low, self._high)


def is_fast_compatible(path: str | os.PathLike[str]) -> bool:
    """Whether the zip at ``path`` holds an on-policy actor-critic model with Discrete or Box actions."""
    from stable_baselines3.common.policies import ActorCriticPolicy

    model = load_policy(path).model
    policy = model.policy
    return (
        isinstance(policy, ActorCriticPolicy)
        and not getattr(policy, "use_sde", False)
        and not getattr(policy, "squash_output", False)
        and (hasattr(model.action_space, "n") or hasattr(model.action_space, "low"))
    )


def pool_policy(path: str | os.PathLike[str], fast: bool = True) -> Policy:
    """The policy a pool is built with: :class:`FastActorPolicy` where it applies, else ``load_policy(path)``."""
    if fast and is_fast_compatible(path):
        return load_policy(FastActorPolicy(path))
    return load_policy(path)
