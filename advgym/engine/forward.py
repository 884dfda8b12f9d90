"""The policy's forward pass, run directly: ``model.predict(obs, deterministic=True)``'s actions without its overhead.

``predict`` spends most of a small policy's time around the network: mode switches, input checks,
numpy/tensor conversions and distribution objects (a torch ``Categorical`` or ``Normal`` checks its
arguments). :class:`DirectForward` runs the same modules under ``torch.inference_mode`` and reduces
their output as the distribution's ``mode()`` does, for every SB3 policy advgym loads:

* actor-critic policies (PPO, A2C, TRPO; MLP, CNN or any other extractor): the logits' softmax
  argmax (``Categorical(logits).probs``) for ``Discrete``, the Gaussian mean for ``Box``; other
  distributions (MultiDiscrete, MultiBinary, gSDE) go through the policy's own ``_predict``;
* SAC, TQC and CrossQ actors: ``tanh`` of the mean (``SquashedDiagGaussian.mode()``);
* DQN, QR-DQN, TD3, DDPG, ARS: the policy's own ``_predict``, which builds no distribution;
* RecurrentPPO: ``_predict`` with the LSTM state carried by the caller.

Box actions are then unscaled (squashing policies) or clipped to the bounds, as ``predict`` does.

**Exactness.** One observation at a time (:meth:`DirectForward.act`) runs the same torch modules on
the same ``(1, *obs_shape)`` float32 tensor as ``predict``: the same kernels, so the same actions,
bit for bit, on any machine. A batched matrix product does *not* give the same bits as a one-row
product (measured here: nearly every row of a batched ``Linear`` differs from the one-row result in
its last bits), so the batched path (:meth:`DirectForward.act_batch`) is offered only where an
error bound makes it exact anyway: ``Discrete`` actions of a plain MLP (a ``Flatten`` extractor,
then ``Linear``/``Tanh``/``ReLU`` layers; PPO, A2C, DQN). For each row the float32 rounding of
every dot product is bounded for *any* summation order (Higham, *Accuracy and Stability of
Numerical Algorithms*, §3.1: ``|fl(w·h) − w·h| ≤ γ_n |w|·|h|``, ``γ_n = n u / (1 − n u)``,
``u = 2⁻²⁴``), propagated through the layers (tanh and ReLU are 1-Lipschitz) and doubled for the
bias and activation roundings. Both the batched product and ``predict``'s one-row product lie
within that bound of the exact logits, so where the batched argmax beats every other action by
more than four bounds (plus a margin for the softmax's rounding), ``predict`` picks the same
action; any other row (a few in ten thousand) is computed again on its own, as ``predict`` does.

Continuous actions have no such margin: their last bits steer the simulation, so a batched product
cannot stand in for ``predict``'s one-row one (on 1,000 observations of the committed InvertedDoublePendulum
PPO's own episodes, 758 rows of a batched forward differ from ``predict``'s in their last bits, by at most
3.6e-7: ``python benchmarks/bench_throughput.py --domains idp --bits``). For a ``Box``-action MLP (a
``Flatten`` extractor, ``Linear``/``Tanh``/``ReLU`` layers, then the Gaussian's mean; PPO, A2C) both paths run
``predict``'s own kernels on ``predict``'s own ``(1, n)`` float32 rows, one row at a time, without
its overhead: ``F.linear`` and the activation per layer (what the ``Sequential`` of ``nn.Linear`` and
``nn.Tanh`` calls), the mean clipped to the action bounds. That is the same computation, so the same
bits, without the generic one-row path's module dispatch and input checks.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from gymnasium import spaces

_U = float(np.finfo(np.float32).eps) / 2  # unit roundoff of float32, 2^-24

__all__ = ["DirectForward"]


def _sb3_policy(model: Any) -> Any:
    """The ``BasePolicy`` of an SB3 algorithm (or the policy itself)."""
    return getattr(model, "policy", model)


class _Layer:
    """One ``Linear`` (and the activation after it) of a certified MLP, with what its error bound needs."""

    def __init__(self, linear: Any, activation: Any) -> None:
        import torch

        self.weight, self.bias = linear.weight.detach(), linear.bias.detach()
        self.activation = {torch.nn.Tanh: torch.tanh, torch.nn.ReLU: torch.relu}.get(type(activation))
        weight = self.weight.cpu().numpy().astype(np.float64)
        self.abs_weight_t = np.abs(weight).T.copy()
        self.abs_bias = np.abs(self.bias.cpu().numpy().astype(np.float64))
        self.row_sum = float(self.abs_weight_t.sum(axis=0).max())  # max over outputs of Σ_j |W_ij|
        self.bias_max = float(self.abs_bias.max())
        n = weight.shape[1]
        self.gamma = n * _U / (1 - n * _U)


def _mlp_layers(extractor: Any, modules: list[Any]) -> list[_Layer] | None:
    """The layers of ``extractor`` + ``modules`` if they are Flatten, then Linear/Tanh/ReLU; else None."""
    import torch
    from stable_baselines3.common.torch_layers import FlattenExtractor

    if not isinstance(extractor, FlattenExtractor):
        return None
    layers: list[_Layer] = []
    pending = None
    for module in modules:
        if isinstance(module, torch.nn.Linear) and module.bias is not None:
            if pending is not None:
                layers.append(_Layer(pending, None))
            pending = module
        elif isinstance(module, (torch.nn.Tanh, torch.nn.ReLU)) and pending is not None:
            layers.append(_Layer(pending, module))
            pending = None
        else:
            return None
    if pending is None:
        return None  # the last module must be the output Linear
    layers.append(_Layer(pending, None))
    return layers


class DirectForward:
    """Deterministic actions of an SB3 model's policy, the same as ``model.predict(obs, deterministic=True)``.

    Args:
        model: An SB3 algorithm (``BaseAlgorithm``) or policy (``BasePolicy``).

    Example:
        >>> from stable_baselines3 import PPO
        >>> model = PPO("MlpPolicy", "CartPole-v1", policy_kwargs=dict(net_arch=[8]), seed=0)
        >>> forward = DirectForward(model)
        >>> obs = np.array([0.0, 0.1, 0.02, -0.1])
        >>> int(forward.act(obs)) == int(model.predict(obs, deterministic=True)[0])
        True

    """

    def __init__(self, model: Any) -> None:
        from stable_baselines3.common.distributions import CategoricalDistribution, DiagGaussianDistribution
        from stable_baselines3.common.policies import ActorCriticPolicy
        from stable_baselines3.common.preprocessing import is_image_space
        from stable_baselines3.dqn.policies import DQNPolicy

        policy = _sb3_policy(model)
        self.policy = policy
        self.recurrent = hasattr(policy, "lstm_actor")  # sb3-contrib's RecurrentActorCriticPolicy
        self._box = isinstance(policy.action_space, spaces.Box)
        self._discrete = isinstance(policy.action_space, spaces.Discrete)
        actor = getattr(policy, "actor", None)
        self._kind = "predict"  # the policy's own _predict
        if self.recurrent:
            self._kind = "recurrent"
        elif isinstance(policy, ActorCriticPolicy) and isinstance(policy.action_dist, CategoricalDistribution):
            self._kind = "categorical"
        elif isinstance(policy, ActorCriticPolicy) and isinstance(policy.action_dist, DiagGaussianDistribution):
            self._kind = "gaussian"
        elif actor is not None and hasattr(actor, "latent_pi") and hasattr(actor, "mu"):
            self._kind = "squashed"  # SAC, TQC, CrossQ: tanh of the mean
        self._layers: list[_Layer] | None = None
        self._argmax_of_softmax = self._kind == "categorical"
        box_obs = isinstance(policy.observation_space, spaces.Box) and not is_image_space(policy.observation_space)
        self._rows: list[_Layer] | None = None
        """A Box-action MLP's layers, run one row at a time by the lean path (see the module's docstring)."""
        if self._kind == "gaussian" and self._box and box_obs and not policy.squash_output:
            modules = [*policy.mlp_extractor.policy_net, policy.action_net]
            self._rows = _mlp_layers(policy.pi_features_extractor, modules)
        if self._discrete and box_obs:
            if self._kind == "categorical":
                modules = [*policy.mlp_extractor.policy_net, policy.action_net]
                self._layers = _mlp_layers(policy.pi_features_extractor, modules)
            elif isinstance(policy, DQNPolicy):
                self._layers = _mlp_layers(policy.q_net.features_extractor, list(policy.q_net.q_net))
        self.rows_recomputed = 0
        """Rows of :meth:`act_batch` the error bound did not certify, computed again on their own."""

    @property
    def batched(self) -> bool:
        """Whether :meth:`act_batch` pays off over one :meth:`act` per row.

        A ``Discrete`` MLP's batch runs in one forward pass; a ``Box``-action MLP's runs row by row on the
        lean path, one tensor conversion and no module dispatch per row.
        """
        return self._layers is not None or self._rows is not None

    # -- the exact one-row path -------------------------------------------------------------------
    def _mode(self, obs: Any) -> Any:
        """The deterministic action tensor for the preprocessed-by-``obs_to_tensor`` observation ``obs``."""
        import torch

        policy = self.policy
        if self._kind == "categorical":
            latent = policy.mlp_extractor.forward_actor(policy.extract_features(obs, policy.pi_features_extractor))
            logits = policy.action_net(latent)
            # Categorical(logits=...).probs, argmax: as CategoricalDistribution.mode().
            logits = logits - logits.logsumexp(dim=-1, keepdim=True)
            return torch.argmax(torch.softmax(logits, dim=-1), dim=1)
        if self._kind == "gaussian":
            latent = policy.mlp_extractor.forward_actor(policy.extract_features(obs, policy.pi_features_extractor))
            return policy.action_net(latent)
        if self._kind == "squashed":
            actor = policy.actor
            return torch.tanh(actor.mu(actor.latent_pi(actor.extract_features(obs, actor.features_extractor))))
        return policy._predict(obs, deterministic=True)

    def _postprocess(self, actions: Any) -> np.ndarray:
        """As ``predict``: numpy, the action shape, Box actions unscaled (squashing) or clipped."""
        policy = self.policy
        out = actions.cpu().numpy().reshape((-1, *policy.action_space.shape))
        if self._box:
            if policy.squash_output:
                return np.asarray(policy.unscale_action(out))
            return np.clip(out, policy.action_space.low, policy.action_space.high)
        return out

    def _eval_mode(self) -> None:
        if self.policy.training:  # predict switches to eval mode on every call (batch norm, dropout)
            self.policy.set_training_mode(False)

    def _lean_row(self, obs: Any) -> Any:
        """A Box-action MLP's mean for one observation: ``predict``'s ``(1, n)`` float32 row through its layers."""
        import torch
        import torch.nn.functional as F

        assert self._rows is not None
        # obs_to_tensor (reshape to one row, as_tensor) + preprocess_obs (.float()) + Flatten.
        h = torch.as_tensor(np.asarray(obs).reshape(1, -1)).float()
        for layer in self._rows:
            h = F.linear(h, layer.weight, layer.bias)
            if layer.activation is not None:
                h = layer.activation(h)
        return h

    def act(self, obs: Any) -> Any:
        """The action for one (unbatched) observation, bit for bit ``predict``'s."""
        import torch

        self._eval_mode()
        if self._rows is not None:
            with torch.inference_mode():
                return self._postprocess(self._lean_row(obs))[0]
        obs_tensor, _ = self.policy.obs_to_tensor(obs)
        with torch.inference_mode():
            actions = self._mode(obs_tensor)
        out = self._postprocess(actions)[0]
        return int(out) if self._discrete else out

    def act_recurrent(self, obs: Any, state: Any, episode_start: bool) -> tuple[Any, Any]:
        """A recurrent policy's action and next LSTM state; ``state`` None at the first step (zeros, as predict)."""
        import torch

        self._eval_mode()
        policy = self.policy
        obs_tensor, _ = policy.obs_to_tensor(obs)
        with torch.inference_mode():
            if state is None:
                zeros = torch.zeros(policy.lstm_hidden_state_shape, dtype=torch.float32, device=policy.device)
                state = (zeros, zeros)
            starts = torch.tensor([float(episode_start)], dtype=torch.float32, device=policy.device)
            actions, state = policy._predict(obs_tensor, lstm_states=state, episode_starts=starts, deterministic=True)
        out = self._postprocess(actions)[0]
        return (int(out) if self._discrete else out), state

    # -- the batched path ------------------------------------------------------------------------
    def act_batch(self, obs: np.ndarray) -> list[Any]:
        """The action for each row of ``obs`` (shape ``(K, *obs_shape)``), each the one :meth:`act` gives it."""
        import torch
        import torch.nn.functional as F

        if self._rows is not None:  # Box actions: predict's one-row kernels, row by row (see the module docstring)
            self._eval_mode()
            with torch.inference_mode():
                means = torch.cat([self._lean_row(row) for row in obs])
            return list(self._postprocess(means))
        if self._layers is None or len(obs) == 1:
            return [self.act(row) for row in obs]
        self._eval_mode()
        with torch.inference_mode():
            h = torch.as_tensor(np.asarray(obs)).float().flatten(1)  # obs_to_tensor + preprocess_obs + Flatten
            inputs = []
            for layer in self._layers:
                inputs.append(h.numpy())
                h = F.linear(h, layer.weight, layer.bias)
                if layer.activation is not None:
                    h = layer.activation(h)
            logits = h.numpy().astype(np.float64)
        # First a scalar bound per row (the same for every action: max row sums of |W|, max |input|).
        scalar = np.zeros(len(logits))
        for layer, x in zip(self._layers, inputs, strict=True):
            size = np.abs(x).max(axis=1).astype(np.float64) + scalar  # bounds predict's own |x| as well
            scalar = layer.row_sum * scalar + 2 * layer.gamma * (layer.row_sum * size + layer.bias_max)
        top2 = np.sort(logits, axis=1)[:, -2:] if logits.shape[1] > 1 else np.repeat(logits, 2, axis=1)
        floor = self._softmax_margin(logits)
        best = np.argmax(logits, axis=1)
        certified = (top2[:, 1] - top2[:, 0] > 8 * scalar + floor) | (logits.shape[1] == 1)
        actions: list[Any] = [int(a) for a in best]
        for i in np.flatnonzero(~certified):
            if not self._certified_elementwise(logits[i], [x[i] for x in inputs], int(best[i])):
                self.rows_recomputed += 1
                actions[i] = self.act(obs[i])
        return actions

    @staticmethod
    def _softmax_margin(logits: np.ndarray) -> np.ndarray:
        """The softmax (logsumexp, subtraction, exp) rounds each probability by a few ulps of its log-argument."""
        return 32 * _U * (np.abs(logits).max(axis=-1) + math.log(logits.shape[-1]) + 1)

    def _certified_elementwise(self, logits: np.ndarray, inputs: list[np.ndarray], best: int) -> bool:
        """Whether the elementwise bound (``|W| @ ...`` per layer) certifies ``best`` as predict's action (one row)."""
        assert self._layers is not None
        error = np.zeros_like(inputs[0], dtype=np.float64)
        for layer, x in zip(self._layers, inputs, strict=True):
            magnitude = np.abs(x).astype(np.float64) + error  # bounds |x| for predict's own x as well
            error = error @ layer.abs_weight_t + 2 * layer.gamma * (magnitude @ layer.abs_weight_t + layer.abs_bias)
        gap = logits[best] - logits - 4 * (error[best] + error) - self._softmax_margin(logits)
        gap[best] = np.inf
        return bool((gap > 0).all())
