"""`AVFCurriculumCallback`: harden an agent during training by replaying the starts the AVF says it fails on.

The paper names adversarial training as the natural next step (Uesato et al. 2019, Section 6): once
an AVF f(x, θ) predicts where the agent fails, train on those initial conditions more often. This
callback does it inside ``model.learn``: it records every training episode (through an
:class:`~advgym.AVFDataCallback`), refits the AVF on the data recorded so far every ``refit_every``
steps, and starts a fraction β of the following episodes from q ∝ f^α · P_X, the rest from P_X::

    env = make_training_env("advgym/CartPole-v0", n_envs=8, seed=0)
    model = PPO("MlpPolicy", env)
    model.learn(100_000, callback=AVFCurriculumCallback("runs/hardened", beta=0.25, seed=0))

Episodes started from q are not draws from P_X, and the dataset says which is which (its ``source``
array: 0 = P_X, 1 = AVF proposal). This matters twice:

* The AVF is then fitted on a biased sample of x. Its target P(C = 1 | x, θ) is unchanged (the
  start was chosen from past episodes only, never from this episode's outcome), so the fit is still
  a fit of the right function, only more accurate where q puts its mass: fine for finding failures
  and, since the AVF estimator is unbiased for any f, for estimating with it. But the dataset's
  overall failure fraction, and SB3-side ``advgym/failure_rate``, mix the two distributions and
  over-state the agent's failure rate under P_X.
* Training failure rates are logged split by source: ``advgym/curriculum/failure_rate_p_x`` (over
  the last ``window`` P_X episodes) is the training agent's rate under P_X;
  ``failure_rate_proposal`` is its rate on the hard starts, and falls as the agent hardens.

β is a fraction of episodes, not of steps: proposal episodes tend to fail, hence to be shorter.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from advgym.avf.model import NeuralAVF
from advgym.avf.trainer import AVFTrainer
from advgym.data.callbacks import AVFDataCallback
from advgym.data.dataset import SOURCE_NAMES, FailureDataset, atomic_write_json, write_meta
from advgym.estimation import AVFEstimator, Proposal, rejection_sample

__all__ = ["AVFCurriculumCallback", "RefitRecord"]

P_X, PROPOSAL = 0, 1
"""The ``source`` values (indices into :data:`advgym.data.dataset.SOURCE_NAMES`)."""
THETA_CHOICES = ("current", "final")
# Independent streams of the callback's seed: np.random.default_rng([seed, stream]).
_COIN_STREAM, _DRAW_STREAM = 31, 32


@dataclass
class RefitRecord:
    """One refit of the AVF (``curriculum/refits.json`` holds them all)."""

    timestep: int
    episodes: int
    """Episodes in the dataset the fit saw (every episode recorded so far: the shards are flushed first)."""
    failures: int
    fitted: bool
    """False while there are too few failures or successes; the curriculum then keeps the last AVF (or P_X)."""
    wall_time_s: float
    """Flush, load, fit and proposal set-up, in seconds of wall time."""
    held_out_auc: float | None = None
    held_out_log_loss: float | None = None
    base_rate_log_loss: float | None = None


def default_trainer(seed: int) -> AVFTrainer:
    """The refit's AVF trainer: the paper's 4 × 32 MLP on a small budget (≤ 1000 steps, early stopping)."""
    return AVFTrainer("mlp", max_steps=1000, eval_every=100, patience=3, held_out_fraction=0.2, seed=seed)


class AVFCurriculumCallback(BaseCallback):
    """Record training episodes, refit the AVF as they come, and start a fraction β of episodes from its proposal.

    Every ``refit_every`` timesteps the recorded episodes are flushed to disk and an AVF is fitted to
    all of them (``trainer``, default :func:`default_trainer`); until the data hold ``min_failures``
    failures and as many successes, every start is from P_X. Afterwards each new episode of each
    sub-env is, with probability ``beta`` (an independent coin per episode), started from a draw of
    q(x) ∝ max(f(x, θ)^α, ε) · p_X(x): the rejection sampler and proposal of
    :class:`~advgym.estimation.importance.AVFEstimator` with its ``floor`` (ε = floor · E_{P_X}[f^α] on a pilot
    sample), which keeps q positive wherever P_X is, so the curriculum also keeps visiting starts the
    AVF rates safe and can correct it. α = 1 (the default) makes q = P_X(x | C = 1) when f is exact:
    the starts of the failures P_X would produce, in proportion; α = 1/2 is the estimator's
    variance-optimal choice, not a goal here.

    θ at which the AVF is queried (``theta``): ``"final"`` (default) — the AVF's final agent
    (progress 1, noise 0), the agent the hardening is for and the θ the adversary and the estimator
    query; before the end of training this extrapolates in progress, as the paper's continuation
    does. ``"current"`` — (progress at the refit, the sub-env's latest recorded noise): the agent that
    will play the episode, inside the data; with noisy sub-envs it aims at the failures that the
    exploration noise causes, which the noise-free final agent does not have. On CartPole (PPO 100k
    steps, β = 0.25, 5 seeds; ``benchmarks/results/hardening_cartpole.md``) ``"final"`` gave final
    agents with p ≤ 4e-5 under P_X at every seed, ``"current"`` and plain training 0 to 6e-3.

    SB3 auto-resets a finished sub-env inside ``step``, so when sub-env i reports ``done`` its next
    episode has already started. The callback therefore decides each episode's start one episode
    ahead: at training start and whenever an episode ends it queues, with
    ``set_next_initial_condition`` (which survives the auto-reset), the start of the episode after
    the one just begun, and keeps both; at a refit it re-decides every queued start with the new AVF.
    The ``source`` recorded for an episode is the one its x was really queued with (checked against
    the x the episode reports).

    Files in the data callback's ``save_dir``: ``dataset/`` (with ``source`` and, in ``meta.json``,
    ``curriculum`` and ``source_names``), ``curriculum/refits.json`` (:class:`RefitRecord` per refit)
    and ``curriculum/avf/`` (the latest AVF). Logs ``advgym/curriculum/*``: ``beta``, ``active``,
    ``proposal_fraction`` (last ``window`` episodes), ``failure_rate_p_x``, ``failure_rate_proposal``
    (last ``window`` episodes of each source), ``episodes_*``/``failures_*`` (cumulative),
    ``refit_time_s``, ``avf_held_out_auc`` (on a held-out part of the same biased sample).

    Args:
        data: the :class:`~advgym.AVFDataCallback` that records the episodes, or a run directory for
            a default one. Pass it here only, not also to ``learn``.
        beta: fraction of episodes started from the AVF proposal once an AVF exists (0 = plain P_X).
        alpha: exponent α of the proposal.
        floor: ε as a fraction of E_{P_X}[f^α] (see :class:`~advgym.estimation.importance.AVFEstimator`).
        refit_every: timesteps between refits.
        min_failures: failures (and successes) the data need before the first fit.
        theta: ``"current"`` or ``"final"`` (above).
        trainer: the AVF trainer (default :func:`default_trainer` with ``seed``).
        pilot_samples: P_X draws that fix ε and the cap of the proposal at each refit.
        proposals_per_draw: proposals drawn per rejection-sampling call (kept until used or refit).
        window: episodes in the rolling rates.
        seed: seeds the coins and the proposal draws (never the global RNG).
        verbose: SB3 verbosity; 1 prints a line per refit.
    """

    def __init__(
        self,
        data: AVFDataCallback | str | Path,
        *,
        beta: float = 0.25,
        alpha: float = 1.0,
        floor: float = 0.1,
        refit_every: int = 10_000,
        min_failures: int = 20,
        theta: str = "final",
        trainer: AVFTrainer | None = None,
        pilot_samples: int = 4096,
        proposals_per_draw: int = 64,
        window: int = 100,
        seed: int = 0,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if not isinstance(beta, (int, float)) or isinstance(beta, bool) or not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta (the fraction of episodes from the AVF proposal) must be in [0, 1], got {beta!r}")
        if not alpha > 0.0 or not floor >= 0.0:
            raise ValueError(f"alpha must be > 0 and floor >= 0, got alpha={alpha!r}, floor={floor!r}")
        for name, value in [("refit_every", refit_every), ("min_failures", min_failures),
                            ("pilot_samples", pilot_samples), ("proposals_per_draw", proposals_per_draw),
                            ("window", window)]:  # fmt: skip
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if theta not in THETA_CHOICES:
            raise ValueError(f"theta must be one of {THETA_CHOICES}, got {theta!r}")
        self.data = data if isinstance(data, AVFDataCallback) else AVFDataCallback(data)
        self.beta, self.alpha, self.floor = float(beta), float(alpha), float(floor)
        self.refit_every, self.min_failures, self.theta = refit_every, min_failures, theta
        self.trainer = default_trainer(seed) if trainer is None else trainer
        self.pilot_samples, self.proposals_per_draw, self.seed = pilot_samples, proposals_per_draw, seed
        self.curriculum_dir = self.data.save_dir / "curriculum"
        self._coin = np.random.default_rng([seed, _COIN_STREAM])
        self._draw_rng = np.random.default_rng([seed, _DRAW_STREAM])
        self.avf: NeuralAVF | None = None
        self.refits: list[RefitRecord] = []
        self.episodes = np.zeros(2, dtype=np.int64)
        self.failures = np.zeros(2, dtype=np.int64)
        self._recent_source: deque[int] = deque(maxlen=window)
        self._recent_failure: tuple[deque[bool], deque[bool]] = (deque(maxlen=window), deque(maxlen=window))
        self._last_refit = 0
        # Per sub-env: the x the running episode was queued with, and the one queued for the next (None: P_X).
        self._current: list[np.ndarray | None] = []
        self._queued: list[np.ndarray | None] = []
        self._proposals: list[tuple[np.ndarray | None, Proposal]] = []
        self._stock: list[deque[np.ndarray]] = []

    def config(self) -> dict[str, Any]:
        """The curriculum's settings as JSON-able values (recorded in the dataset's ``meta.json``)."""
        keys = ["beta", "alpha", "floor", "refit_every", "min_failures", "theta", "pilot_samples", "seed"]
        return {**{key: getattr(self, key) for key in keys}, "trainer": self.trainer.config()}

    # -- SB3 hooks: the data callback is a child, as in SB3's EventCallback ----------------------------
    def _init_callback(self) -> None:
        self.data.init_callback(self.model)
        self.data.parent = self
        self.data.source_of = self._source_of
        self.curriculum_dir.mkdir(parents=True, exist_ok=True)

    def _on_training_start(self) -> None:
        self.data.on_training_start(self.locals, self.globals)
        n = self.training_env.num_envs
        if len(self._current) != n:  # a first learn() call (a continued one keeps the queued starts)
            self._current, self._queued = [None] * n, [None] * n
            self._stock = [deque() for _ in range(n)]
        self.data.meta.update({"curriculum": self.config(), "source_names": list(SOURCE_NAMES)})
        write_meta(self.data.dataset_dir, self.data.meta)
        for i in range(n):
            self._decide(i)

    def update_child_locals(self, locals_: dict[str, Any]) -> None:
        self.data.update_locals(locals_)

    def _on_rollout_start(self) -> None:
        self.data.on_rollout_start()

    def _on_rollout_end(self) -> None:
        self.data.on_rollout_end()

    def _on_step(self) -> bool:
        keep_going = self.data.on_step()  # records the finished episodes, asking _source_of for each
        if self.data.n_calls != self.n_calls:
            raise ValueError(
                "the AVFDataCallback given to AVFCurriculumCallback is also passed to learn(): every episode "
                "would be recorded twice; pass it to AVFCurriculumCallback only"
            )
        infos = self.locals["infos"]
        for i in np.flatnonzero(self.locals["dones"]):
            self._count(int(i), bool(infos[i]["failure"]))
            # The auto-reset inside step() has started the episode queued for i; queue the one after it.
            self._current[i], self._queued[i] = self._queued[i], None
            self._decide(int(i))
        if self.num_timesteps - self._last_refit >= self.refit_every:
            self.refit()
        return keep_going

    def _on_training_end(self) -> None:
        self.data.on_training_end()

    def flush(self) -> None:
        """Write the episodes recorded since the last flush (see :meth:`AVFDataCallback.flush`)."""
        self.data.flush()

    # -- sources ------------------------------------------------------------------------------------
    def _source_of(self, i: int, x: np.ndarray) -> int:
        queued = self._current[i]
        if queued is None:
            return P_X
        if not np.array_equal(x, queued):
            raise ValueError(
                f"sub-env {i} started from x={x.tolist()} but AVFCurriculumCallback queued {queued.tolist()}: "
                "something else sets initial conditions (another callback, a reset with options); the curriculum "
                "must be the only one"
            )
        return PROPOSAL

    def _decide(self, i: int) -> None:
        """Choose the start of sub-env i's next-but-current episode: an AVF proposal w.p. β, else P_X."""
        x = None
        if self.avf is not None and self.beta > 0.0 and self._coin.random() < self.beta:
            x = self._draw(i)
        if x is not None or self._queued[i] is not None:  # β = 0 never touches the env: plain P_X training
            self.training_env.env_method("set_next_initial_condition", x, indices=[i])
        self._queued[i] = x

    def _count(self, i: int, failure: bool) -> None:
        source = P_X if self._current[i] is None else PROPOSAL
        self.episodes[source] += 1
        self.failures[source] += failure
        self._recent_source.append(source)
        self._recent_failure[source].append(failure)
        record = self.logger.record
        record("advgym/curriculum/beta", self.beta)
        record("advgym/curriculum/active", float(self.avf is not None))
        record("advgym/curriculum/proposal_fraction", float(np.mean(self._recent_source)))
        for s, name in ((P_X, "p_x"), (PROPOSAL, "proposal")):
            if self._recent_failure[s]:
                record(f"advgym/curriculum/failure_rate_{name}", float(np.mean(self._recent_failure[s])))
            record(f"advgym/curriculum/episodes_{name}", int(self.episodes[s]))
            record(f"advgym/curriculum/failures_{name}", int(self.failures[s]))

    # -- the AVF and its proposal ----------------------------------------------------------------------
    def _sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Draw n initial conditions from P_X of sub-env 0 (the sub-envs share P_X, as make_training_env's do)."""
        # A fresh generator per call: SubprocVecEnv would pickle ``rng`` and never advance ours.
        child = np.random.default_rng(int(rng.integers(2**63)))
        return np.asarray(self.training_env.env_method("sample_initial_conditions", n, child, indices=[0])[0])

    def _draw(self, i: int) -> np.ndarray:
        if not self._stock[i]:
            assert self.avf is not None
            theta, h = self._proposals[i]
            avf = self.avf
            xs, _, _ = rejection_sample(
                self._sample, lambda y: h(avf.predict(y, theta)), self.proposals_per_draw, self._draw_rng
            )
            self._stock[i].extend(xs)
        return self._stock[i].popleft()

    def _thetas(self, dataset: FailureDataset) -> list[np.ndarray | None]:
        """θ per sub-env: (progress now, latest recorded noise of the sub-env), or None for the final agent."""
        n = self.training_env.num_envs
        if self.theta == "final":
            return [None] * n
        progress = min(self.num_timesteps / max(int(self.data.meta.get("total_timesteps") or 1), 1), 1.0)
        noise_column = dataset.theta_names.index("noise")
        fallback = float(dataset.theta[-1, noise_column])
        thetas: list[np.ndarray | None] = []
        for i in range(n):
            rows = np.flatnonzero(dataset.env_index == i)
            noise = float(dataset.theta[rows[-1], noise_column]) if len(rows) else fallback
            thetas.append(np.array([progress, noise]))
        return thetas

    def refit(self) -> RefitRecord:
        """Flush the data, fit an AVF to every episode recorded so far and re-decide the queued starts."""
        start = time.perf_counter()
        self._last_refit = self.num_timesteps
        self.data.flush()
        dataset = FailureDataset.load(self.data.dataset_dir)
        n_fail = int(dataset.failure.sum())
        record = RefitRecord(self.num_timesteps, len(dataset), n_fail, fitted=False, wall_time_s=0.0)
        if min(n_fail, len(dataset) - n_fail) >= self.min_failures:
            avf = self.trainer.fit(dataset)
            estimator = AVFEstimator(avf, alpha=self.alpha, floor=self.floor)
            pilot = self._sample(self.pilot_samples, self._draw_rng)
            self._proposals = [
                (theta, estimator.proposal(avf.predict(pilot, theta))) for theta in self._thetas(dataset)
            ]
            self.avf = avf
            report = avf.fit_report
            assert report is not None
            record.fitted = True
            record.held_out_auc = report.held_out_auc
            record.held_out_log_loss = report.held_out_log_loss
            record.base_rate_log_loss = report.base_rate_log_loss
            avf.save(self.curriculum_dir / "avf")
            for i in range(self.training_env.num_envs):  # proposals of the old AVF are stale
                self._stock[i].clear()
                self._decide(i)
        record.wall_time_s = time.perf_counter() - start
        self.refits.append(record)
        atomic_write_json(self.curriculum_dir / "refits.json", [asdict(r) for r in self.refits])
        self.logger.record("advgym/curriculum/refit_time_s", record.wall_time_s)
        self.logger.record("advgym/curriculum/refits", sum(r.fitted for r in self.refits))
        if record.held_out_auc is not None:
            self.logger.record("advgym/curriculum/avf_held_out_auc", record.held_out_auc)
        if self.verbose >= 1:
            auc = "n/a" if record.held_out_auc is None else f"{record.held_out_auc:.3f}"
            print(
                f"AVF refit at {record.timestep} steps: {record.episodes} episodes, {record.failures} failures, "
                f"{'fitted' if record.fitted else 'too few failures or successes, P_X only'}, held-out AUC {auc}, "
                f"{record.wall_time_s:.2f} s"
            )
        return record
