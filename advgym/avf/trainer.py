"""The AVF (failure-probability predictor) and its trainer: Uesato et al. (2019), Section 3.3 and Appendix E.1.

The *continuation* approach: failures of the agent under test are too rare to learn from, so
:class:`AVFTrainer` fits f(x, θ) ≈ P(C = 1 | x, θ) on the episodes of the whole training run,
where θ = (training progress, exploration noise) says which agent played each episode, and the
AVF is queried at the final agent (progress 1, noise 0). Downstream, the adversary and the
estimator use the *shape* of f over x at that θ, so the fit is judged by held-out ranking (AUC)
as well as by log-loss.

Example:
    >>> from advgym import AVFTrainer, FailureDataset
    >>> avf = AVFTrainer("mlp", seed=0).fit(FailureDataset.load("runs/cartpole/dataset"))  # doctest: +SKIP
    >>> avf.fit_report.held_out_auc, avf.predict(x_candidates)  # doctest: +SKIP

"""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.stats import rankdata
from torch.nn import functional as F
from tqdm.auto import tqdm

from advgym.avf.model import EPS, FitReport, NeuralAVF, build_network, standardise
from advgym.avf.networks import DNDNetwork
from advgym.data.dataset import FailureDataset
from advgym.wrappers.features import FeatureMap, IdentityFeatures

__all__ = ["AVFTrainer", "brier_score", "log_loss", "roc_auc"]

ARCHS = ("mlp", "dnd")
HELD_OUT = ("random", "latest")
MIN_PROGRESS_CANDIDATES = (0.0, 0.25, 0.5)
"""What ``min_progress="auto"`` tries (the start of training dropped: none, a quarter, a half)."""
#: Defaults when ``max_steps`` / ``batch_size`` are not given: a DND step searches the whole memory
#: for every query (≈ 0.3 ms of CPU per query per 10⁵ memory points), so it gets fewer, smaller steps.
DEFAULT_MAX_STEPS = {"mlp": 5000, "dnd": 2000}
DEFAULT_BATCH_SIZE = {"mlp": 256, "dnd": 64}


# -- metrics ------------------------------------------------------------------------------------
def log_loss(failure: np.ndarray, p: np.ndarray, weight: np.ndarray | None = None) -> float:
    """Mean binary cross-entropy of probabilities ``p`` (clipped to [EPS, 1 - EPS]) for labels ``failure``."""
    p = np.clip(np.asarray(p, dtype=np.float64), EPS, 1.0 - EPS)
    y = np.asarray(failure, dtype=np.float64)
    losses = -(y * np.log(p) + (1.0 - y) * np.log1p(-p))
    return float(np.average(losses, weights=weight))


def brier_score(failure: np.ndarray, p: np.ndarray) -> float:
    """Mean squared error of probabilities ``p`` for labels ``failure``."""
    return float(np.mean((np.asarray(p, dtype=np.float64) - np.asarray(failure, dtype=np.float64)) ** 2))


def roc_auc(failure: np.ndarray, score: np.ndarray) -> float | None:
    """Area under the ROC curve: P(score of a random failure > score of a random success), ties counting 1/2.

    Computed from ranks (the Mann-Whitney U statistic). None when ``failure`` is all one class.
    """
    y = np.asarray(failure, dtype=bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return None
    ranks = rankdata(np.asarray(score, dtype=np.float64))
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


# -- training -----------------------------------------------------------------------------------
class AVFTrainer:
    """Fit an AVF to a :class:`~advgym.FailureDataset` with Adam and binary cross-entropy.

    The dataset is split into a training and a held-out part; inputs ``(x, θ)`` are standardised
    with training statistics stored in the model; mini-batches are drawn uniformly with
    replacement; every ``eval_every`` steps a validation loss is measured and training stops after
    ``patience`` evaluations without improvement (or at ``max_steps``), keeping the best weights.
    The result carries a :class:`FitReport` on the held-out part.

    ``held_out="random"`` holds out a random share (stratified by failure) and uses it both for
    early stopping and for the report. ``held_out="latest"`` holds out the *latest* episodes
    (:meth:`~advgym.FailureDataset.recency_order`): the newest ``held_out_fraction`` are the test
    part the report is computed on, the ``held_out_fraction`` before them the validation part for
    early stopping and for ``min_progress="auto"``, and the rest is trained on. That measures the
    extrapolation toward θ_final the AVF is used for, and keeps the reported metrics free of every
    choice made on validation data; its price is that the fit does not see the latest episodes.

    Architectures (Appendix E.1): ``"mlp"`` — ``hidden_sizes`` ReLU layers (4 × 32) and a
    sigmoid; ``"dnd"`` — the simplified Differentiable Neural Dictionary
    (:class:`~advgym.avf.networks.DNDNetwork`): a 1-hidden-layer embedding into
    ``embedding_dim`` = 16 dims, ``n_neighbors`` = 32, Gaussian kernel, learned pseudo-count. Its
    memory is the training part; each training query is excluded from its own neighbours, and
    neighbours are searched among memory embeddings recomputed every ``refresh_every`` steps
    (exact search, chunked: one step costs ``batch_size`` × memory size distance evaluations).

    Args:
        arch: ``"mlp"`` or ``"dnd"``.
        hidden_sizes: MLP hidden layer widths.
        embedding_dim: DND embedding dimension.
        embedding_hidden: width of the DND embedding's hidden layer.
        n_neighbors: DND neighbours K.
        learning_rate: Adam step size.
        batch_size: episodes per step (default 256 for the MLP, 64 for the DND).
        max_steps: step budget (default 5000 for the MLP, 2000 for the DND).
        eval_every: steps between held-out evaluations.
        patience: evaluations without improvement before stopping.
        held_out_fraction: share of the data held out (with ``held_out="latest"``: for the test
            part, and as much again for validation).
        held_out: ``"random"`` (stratified by failure; the default) or ``"latest"`` (see above).
        min_progress: drop training episodes with progress below this (the paper skips the start of
            training, when the agent fails very often), or ``"auto"``: the one of
            ``MIN_PROGRESS_CANDIDATES`` whose fit has the lowest validation log-loss (one fit each).
        pos_weight: weight of failure episodes in the loss (1 = plain cross-entropy). Up-weighting
            distorts calibration and is only worth it if it improves held-out AUC.
        refresh_every: DND steps between recomputations of the memory embeddings.
        max_eval_points: held-out episodes used for early stopping (all failures are kept and the
            sampled successes re-weighted, so the loss estimate is unbiased); the final report
            uses the whole held-out part.
        theta_default: θ of the agent under test (default: progress 1, noise 0).
        seed: seeds the split, network initialisation and batches; same seed, same AVF.
        device: torch device for training and for the returned AVF.
        log_dir: if given, loss curves and final metrics go to TensorBoard there.
        progress: show a progress bar.
        num_threads: torch CPU threads while fitting (restored afterwards); None keeps torch's
            setting. One is the default because these networks are tiny: on a busy 2-core machine
            two threads made MLP steps 60× slower.
        feature_map: what the network sees of x (:mod:`advgym.wrappers.features`, the one the domain
            declares: ``env.avf_feature_map()``); None: x itself. It must read the dataset's x names, and
            the AVF records it.

    """

    def __init__(
        self,
        arch: str = "mlp",
        *,
        hidden_sizes: Sequence[int] = (32, 32, 32, 32),
        embedding_dim: int = 16,
        embedding_hidden: int = 64,
        n_neighbors: int = 32,
        learning_rate: float = 1e-3,
        batch_size: int | None = None,
        max_steps: int | None = None,
        eval_every: int = 250,
        patience: int = 8,
        held_out_fraction: float = 0.1,
        held_out: str = "random",
        min_progress: float | str = 0.0,
        pos_weight: float = 1.0,
        refresh_every: int = 50,
        max_eval_points: int = 5000,
        theta_default: Sequence[float] | None = None,
        seed: int = 0,
        device: str | torch.device = "cpu",
        log_dir: str | Path | None = None,
        progress: bool = False,
        num_threads: int | None = 1,
        feature_map: FeatureMap | None = None,
    ) -> None:
        if arch not in ARCHS:
            raise ValueError(f"unknown AVF arch {arch!r}; use one of {ARCHS}")
        batch_size = DEFAULT_BATCH_SIZE[arch] if batch_size is None else batch_size
        max_steps = DEFAULT_MAX_STEPS[arch] if max_steps is None else max_steps
        for name, value in [("batch_size", batch_size), ("max_steps", max_steps), ("eval_every", eval_every),
                            ("patience", patience), ("refresh_every", refresh_every),
                            ("max_eval_points", max_eval_points), ("n_neighbors", n_neighbors)]:  # fmt: skip
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if held_out not in HELD_OUT:
            raise ValueError(f"unknown held_out {held_out!r}; use one of {HELD_OUT}")
        if isinstance(min_progress, str):
            if min_progress != "auto":
                raise ValueError(f"min_progress must be a number in [0, 1) or 'auto', got {min_progress!r}")
        elif not 0.0 <= min_progress < 1.0:
            raise ValueError(f"min_progress must be in [0, 1) or 'auto', got {min_progress!r}")
        if not learning_rate > 0 or not pos_weight > 0:
            raise ValueError(f"learning_rate and pos_weight must be > 0, got {learning_rate!r} and {pos_weight!r}")
        self.arch = arch
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        self.embedding_dim = embedding_dim
        self.embedding_hidden = embedding_hidden
        self.n_neighbors = n_neighbors
        self.learning_rate = learning_rate
        self.batch_size = batch_size
        self.max_steps = max_steps
        self.eval_every = eval_every
        self.patience = patience
        self.held_out_fraction = held_out_fraction
        self.held_out = held_out
        self.min_progress = min_progress
        self.pos_weight = pos_weight
        self.refresh_every = refresh_every
        self.max_eval_points = max_eval_points
        self.theta_default = theta_default
        self.seed = seed
        self.device = torch.device(device)
        self.log_dir = None if log_dir is None else Path(log_dir)
        self.progress = progress
        self.num_threads = num_threads
        self.feature_map = None if isinstance(feature_map, IdentityFeatures) else feature_map

    def config(self) -> dict[str, Any]:
        """Return the trainer's hyperparameters as JSON-able values (recorded in the AVF file)."""
        keys = ["arch", "learning_rate", "batch_size", "max_steps", "eval_every", "patience", "held_out_fraction",
                "min_progress", "pos_weight", "refresh_every", "max_eval_points", "seed"]  # fmt: skip
        config = {key: getattr(self, key) for key in keys}
        if self.held_out != "random":  # recorded only when not the former behaviour, so old cache keys hold
            config["held_out"] = self.held_out
        if self.feature_map is not None:  # likewise: the identity is not recorded
            config["feature_map"] = self.feature_map.record()
        return config

    def network_config(self) -> dict[str, Any]:
        if self.arch == "mlp":
            return {"hidden_sizes": list(self.hidden_sizes)}
        return {
            "embedding_dim": self.embedding_dim,
            "hidden_size": self.embedding_hidden,
            "n_neighbors": self.n_neighbors,
        }

    def fit(self, dataset: FailureDataset) -> NeuralAVF:
        """Fit an AVF to ``dataset`` and return it with its :class:`FitReport` in ``avf.fit_report``.

        Raises:
            ValueError: the dataset is too small, its training part holds no failure or no success,
                or its x or θ is not finite.

        """
        threads = torch.get_num_threads()
        if self.num_threads is not None:
            torch.set_num_threads(self.num_threads)
        try:
            return self._fit(dataset)
        finally:
            torch.set_num_threads(threads)

    def _fit(self, dataset: FailureDataset) -> NeuralAVF:
        start = time.perf_counter()
        fixed = None if isinstance(self.min_progress, str) else float(self.min_progress)
        if self.held_out == "random":
            if fixed is None:
                raise ValueError("min_progress='auto' chooses on validation data: use held_out='latest'")
            if fixed > 0:
                dataset = dataset.since_progress(fixed)
            train, held = dataset.split(self.held_out_fraction, seed=self.seed)
            return self._fit_parts(dataset, train, held, held, fixed, start)
        # oldest ... latest: [train (older) | validation | test], the last two of held_out_fraction each
        order = dataset.recency_order()
        n_test = round(self.held_out_fraction * len(dataset))
        older = dataset.subset(order[: max(len(dataset) - 2 * n_test, 0)])
        valid = dataset.subset(order[max(len(dataset) - 2 * n_test, 0) : len(dataset) - n_test])
        test = dataset.subset(order[len(dataset) - n_test :])
        if fixed is not None:
            train = older.since_progress(fixed) if fixed > 0 else older
            return self._fit_parts(dataset, train, valid, test, fixed, start)
        fits: dict[float, NeuralAVF] = {}
        for candidate in MIN_PROGRESS_CANDIDATES:
            train = older.since_progress(candidate) if candidate > 0 else older
            n_fail = int(train.failure.sum())
            if n_fail == 0 or n_fail == len(train):
                continue  # dropping this much leaves one class only (or nothing: an early checkpoint's data)
            fits[candidate] = self._fit_parts(dataset, train, valid, test, candidate, start)
        if not fits:
            return self._fit_parts(dataset, older, valid, test, 0.0, start)  # raises the usual message
        losses = {c: float(a.fit_report.validation_log_loss or np.inf) for c, a in fits.items() if a.fit_report}
        best = min(losses, key=lambda c: (losses[c], c))
        avf = fits[best]
        assert avf.fit_report is not None
        avf.fit_report.min_progress_validation_log_loss = {str(c): v for c, v in losses.items()}
        avf.fit_report.wall_time_s = time.perf_counter() - start
        return avf

    def _fit_parts(
        self,
        dataset: FailureDataset,
        train: FailureDataset,
        valid: FailureDataset,
        held: FailureDataset,
        min_progress: float,
        start: float,
    ) -> NeuralAVF:
        """Fit on ``train``, stop early on ``valid``, report on ``held`` (the test part)."""
        theta_names = dataset.theta_names
        n_fail = int(train.failure.sum())
        if len(held) == 0 or len(valid) == 0 or n_fail == 0 or n_fail == len(train):
            raise ValueError(
                f"cannot fit an AVF: the training part has {len(train)} episodes with {n_fail} failures and the "
                f"held-out part {len(held)} episodes; record more episodes (with both failures and successes)"
            )
        names = tuple(dataset.meta.get("initial_condition_names", [f"x{i}" for i in range(train.x.shape[1])]))
        if self.feature_map is not None and self.feature_map.initial_condition_names != names:
            raise ValueError(
                f"the feature map reads x with {len(self.feature_map.initial_condition_names)} components, the "
                f"dataset's x has {len(names)}: fit with the feature map of the dataset's own env"
            )
        inputs = np.concatenate([train.x, train.theta], axis=1)
        finite = [np.isfinite(part).all() for part in (inputs, held.x, held.theta, valid.x, valid.theta)]
        if not all(finite):
            raise ValueError("the dataset's x or theta holds NaN or inf; drop those episodes before fitting")
        if self.feature_map is not None:
            inputs = np.concatenate([self.feature_map(train.x), train.theta], axis=1)
        mean, std = inputs.mean(axis=0), inputs.std(axis=0)
        std = np.where(std > 1e-12, std, 1.0)  # a constant column (e.g. noise never used) stays as it is
        u = torch.from_numpy(standardise(inputs, mean, std))
        y = torch.from_numpy(train.failure.astype(np.float32))
        with torch.random.fork_rng(devices=[]):  # seed the initialisation without touching the global RNG
            torch.manual_seed(self.seed)
            # A DND's memory is the training part, standardised like any query.
            network = build_network(
                self.arch, u.shape[1], self.network_config(), {"memory_inputs": u, "memory_labels": y}
            )
        avf = NeuralAVF(
            self.arch,
            network,
            input_mean=mean,
            input_std=std,
            network_config=self.network_config(),
            initial_condition_names=names,
            theta_names=theta_names,
            theta_default=self.theta_default,
            env_id=dataset.meta.get("env_id"),
            env_config=dataset.meta.get("env_config"),
            training_config={**self.config(), "min_progress": min_progress},
            feature_map=self.feature_map,
            device=self.device,
        )
        writer = self._writer()
        steps, best_step, stopped_early, best_loss = self._train(
            avf, u.to(self.device), y.to(self.device), valid, writer
        )
        p_held = avf.predict(held.x, held.theta)
        base_rate = float(train.failure.mean())
        avf.fit_report = FitReport(
            arch=self.arch,
            n_train=len(train),
            n_held_out=len(held),
            train_failures=n_fail,
            held_out_failures=int(held.failure.sum()),
            held_out_log_loss=log_loss(held.failure, p_held),
            base_rate_log_loss=log_loss(held.failure, np.full(len(held), base_rate)),
            held_out_auc=roc_auc(held.failure, p_held),
            held_out_brier=brier_score(held.failure, p_held),
            steps=steps,
            best_step=best_step,
            stopped_early=stopped_early,
            wall_time_s=time.perf_counter() - start,
            held_out=self.held_out,
            min_progress=min_progress,
            n_validation=len(valid) if valid is not held else 0,
            validation_log_loss=float(best_loss),
        )
        if writer is not None:
            for key in ("held_out_log_loss", "base_rate_log_loss", "held_out_auc", "held_out_brier"):
                if getattr(avf.fit_report, key) is not None:
                    writer.add_scalar(f"avf/{key}", getattr(avf.fit_report, key), steps)
            writer.close()
        return avf

    def _eval_subset(self, held: FailureDataset) -> tuple[FailureDataset, np.ndarray]:
        """Held-out episodes for early stopping: all failures, successes subsampled and re-weighted."""
        fail = np.flatnonzero(held.failure)
        ok = np.flatnonzero(~held.failure)
        n_ok = min(len(ok), max(1, self.max_eval_points - len(fail)))
        rng = np.random.default_rng(self.seed)
        chosen = np.sort(np.concatenate([fail, rng.choice(ok, size=n_ok, replace=False)]))
        subset = held.subset(chosen)
        weight = np.where(subset.failure, 1.0, len(ok) / max(n_ok, 1))
        return subset, weight

    def _train(
        self, avf: NeuralAVF, u: torch.Tensor, y: torch.Tensor, held: FailureDataset, writer: Any
    ) -> tuple[int, int, bool, float]:
        """Optimise on ``u``, ``y``; return (steps, best step, stopped early, best validation loss on ``held``)."""
        network = avf.network
        eval_set, eval_weight = self._eval_subset(held)
        optimizer = torch.optim.Adam(network.parameters(), lr=self.learning_rate)
        generator = torch.Generator().manual_seed(self.seed)
        pos_weight = torch.tensor(self.pos_weight, device=self.device)
        best_loss, best_step, best_params, evals_since_best = np.inf, 0, self._params(network), 0
        running, n_running, step, stopped_early = 0.0, 0, 0, False
        network.train()
        bar = tqdm(total=self.max_steps, desc=f"fit AVF ({self.arch})", disable=not self.progress)
        for step in range(1, self.max_steps + 1):
            index = torch.randint(len(u), (self.batch_size,), generator=generator).to(self.device)
            if isinstance(network, DNDNetwork):
                if (step - 1) % self.refresh_every == 0:
                    network.refresh_memory_embeddings()
                p = network(index).clamp(EPS, 1.0 - EPS)
                weight = 1.0 + (pos_weight - 1.0) * y[index]
                loss = F.binary_cross_entropy(p, y[index], weight=weight)
            else:
                loss = F.binary_cross_entropy_with_logits(network(u[index]), y[index], pos_weight=pos_weight)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            running, n_running = running + float(loss.detach()), n_running + 1
            bar.update()
            if step % self.eval_every == 0 or step == self.max_steps:
                train_loss, running, n_running = running / n_running, 0.0, 0
                held_loss = self._held_out_loss(avf, eval_set, eval_weight)
                network.train()
                bar.set_postfix(train=f"{train_loss:.4f}", held_out=f"{held_loss:.4f}")
                if writer is not None:
                    writer.add_scalar("avf/train_loss", train_loss, step)
                    writer.add_scalar("avf/held_out_loss", held_loss, step)
                if held_loss < best_loss:
                    best_loss, best_step, best_params, evals_since_best = held_loss, step, self._params(network), 0
                else:
                    evals_since_best += 1
                    if evals_since_best >= self.patience:
                        stopped_early = True
                        break
        if stopped_early and not bar.disable:  # a finished fit ends full, not at "50% 2500/5000"
            bar.set_description_str(
                f"fit AVF ({self.arch}), stopped early (best at step {best_step} of {self.max_steps})", refresh=False
            )
            bar.total = step
        bar.close()
        with torch.no_grad():
            for name, param in network.named_parameters():
                param.copy_(best_params[name])
        if isinstance(network, DNDNetwork):
            network.forget_memory_embeddings()
        network.eval()
        return step, best_step, stopped_early, float(best_loss)

    def _held_out_loss(self, avf: NeuralAVF, held: FailureDataset, weight: np.ndarray) -> float:
        avf.network.eval()
        if isinstance(avf.network, DNDNetwork):
            avf.network.forget_memory_embeddings()  # predict with the current weights, not the kept embeddings
        return log_loss(held.failure, avf.predict(held.x, held.theta), weight=weight)

    @staticmethod
    def _params(network: torch.nn.Module) -> dict[str, torch.Tensor]:
        return {name: param.detach().clone() for name, param in network.named_parameters()}

    def _writer(self) -> Any:
        if self.log_dir is None:
            return None
        from torch.utils.tensorboard import SummaryWriter  # imported late: it is slow to import

        return SummaryWriter(log_dir=str(self.log_dir))
