"""Tests of the AVF: continuation learning, the DND's behaviour, prediction contract, files, metrics."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
import torch

from advgym.avf.model import AVF, EPS, CallableAVF, FitReport
from advgym.avf.networks import DNDNetwork, nearest_neighbours
from advgym.avf.trainer import AVFTrainer, brier_score, log_loss, roc_auc
from advgym.data.dataset import FailureDataset

NAMES = ("x0", "x1", "x2", "x3")
FINAL = np.array([1.0, 0.0])


# -- a synthetic training run with a known f*(x, θ) -------------------------------------------------
def f_star(x: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Four failure modes at (±1/2, ±1/2) in (x0, x1); x2, x3 irrelevant; the threshold rises with progress.

    The modes are inside the support of x, so being far from data (a DND's prior 1/2) is no clue.
    At the final agent (progress 1, noise 0) the failure rate is ≈ 0.1 %; over a run ≈ 20 %.
    """
    r = 0.5 + 0.55 * theta[:, 0] - 0.3 * theta[:, 1]
    s = np.abs(np.sin(np.pi * x[:, 0]) * np.sin(np.pi * x[:, 1]))
    return 1.0 / (1.0 + np.exp(-50.0 * (s - r)))


def training_run(n: int, seed: int, final_only: bool = False) -> FailureDataset:
    """Episodes of a run: progress uniform, noise decaying with progress (or all at the final agent)."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, (n, len(NAMES)))
    if final_only:
        theta = np.tile(FINAL, (n, 1))
    else:
        progress = rng.uniform(0.0, 1.0, n)
        theta = np.stack([progress, 0.5 * (1.0 - progress) * rng.uniform(0.0, 1.0, n)], axis=1)
    failure = rng.uniform(size=n) < f_star(x, theta)
    return FailureDataset(
        x=x, theta=theta, failure=failure, meta={"env_id": "synthetic-v0", "initial_condition_names": list(NAMES)}
    )


FAST = {"max_steps": 1500, "eval_every": 100, "patience": 5}
N_EPISODES = 10_000


@pytest.fixture(scope="module")
def final_test_set() -> tuple[np.ndarray, np.ndarray]:
    """2·10⁵ fresh episodes of the final agent: ≈ 200 failures."""
    rng = np.random.default_rng(12345)
    x = rng.uniform(-1.0, 1.0, (200_000, len(NAMES)))
    return x, rng.uniform(size=len(x)) < f_star(x, np.tile(FINAL, (len(x), 1)))


@pytest.fixture(scope="module")
def fitted() -> dict[str, AVF]:
    """An MLP and a DND fitted on the continuation run (shared by the tests below)."""
    run = training_run(N_EPISODES, seed=1)
    return {arch: AVFTrainer(arch, seed=0, **FAST).fit(run) for arch in ("mlp", "dnd")}


@pytest.mark.parametrize("arch", ["mlp", "dnd"])
def test_continuation_ranks_final_agent_failures_better_than_final_only_data(arch, fitted, final_test_set):
    x, failure = final_test_set
    final_only_run = training_run(N_EPISODES, seed=1, final_only=True)
    assert final_only_run.failure.sum() <= 10  # ≈ 0.1 %: too few to show the four failure modes
    final_only = AVFTrainer(arch, seed=0, **FAST).fit(final_only_run)
    auc_continuation = roc_auc(failure, fitted[arch].predict(x))
    auc_final_only = roc_auc(failure, final_only.predict(x))
    # ≈ 200 test failures: the AUC's standard error is ≤ 0.02 (Hanley & McNeil 1982), so both
    # margins are several standard errors; the best possible AUC here (f* itself) is 0.987.
    assert auc_continuation >= 0.9
    assert auc_continuation - auc_final_only >= 0.1
    report = fitted[arch].fit_report
    assert report is not None and report.held_out_log_loss < report.base_rate_log_loss


@pytest.mark.parametrize("arch", ["mlp", "dnd"])
def test_fit_is_reproducible_from_the_seed(arch):
    run = training_run(1000, seed=2)
    a, b, c = (AVFTrainer(arch, seed=s, max_steps=200, eval_every=50).fit(run) for s in (0, 0, 1))
    x = np.random.default_rng(0).uniform(-1, 1, (500, 4))
    assert np.array_equal(a.predict(x), b.predict(x))
    assert not np.array_equal(a.predict(x), c.predict(x))


def test_fit_report_is_json_and_complete(fitted):
    report = fitted["mlp"].fit_report
    assert isinstance(report, FitReport)
    data = json.loads(json.dumps(report.to_dict()))
    assert FitReport.from_dict(data) == report
    assert report.n_train + report.n_held_out == N_EPISODES
    assert report.held_out_auc is not None and 0.5 < report.held_out_auc <= 1.0
    assert 0.0 <= report.held_out_brier <= 1.0


def test_tensorboard_curves_are_written(tmp_path):
    AVFTrainer("mlp", seed=0, max_steps=40, eval_every=20, log_dir=tmp_path / "tb").fit(training_run(500, seed=3))
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))


def test_trainer_rejects_bad_arguments_and_data():
    with pytest.raises(ValueError, match="arch"):
        AVFTrainer("svm")
    with pytest.raises(ValueError, match="batch_size"):
        AVFTrainer("mlp", batch_size=0)
    run = training_run(500, seed=4)
    no_failures = FailureDataset(x=run.x, theta=run.theta, failure=np.zeros(500, bool), meta=run.meta)
    with pytest.raises(ValueError, match="0 failures"):
        AVFTrainer("mlp").fit(no_failures)


# -- the DND ----------------------------------------------------------------------------------------
def test_dnd_predicts_one_half_far_from_all_data(fitted):
    far = np.array([[300.0, -200.0, 500.0, 100.0], [-1e6, 1e6, 0.0, 0.0]])
    # Every kernel weight underflows there, so the prediction is b / 2b = 1/2 up to rounding.
    np.testing.assert_allclose(fitted["dnd"].predict(far), 0.5, atol=1e-3)


def test_dnd_training_prediction_ignores_the_points_own_label(fitted):
    network = fitted["dnd"].network
    assert isinstance(network, DNDNetwork)
    labels = network.memory_labels.clone()
    index = torch.arange(0, 50)
    inputs = network.memory_inputs[index]
    excluded, included = network.probability(inputs, exclude=index), network.probability(inputs)
    try:
        for i in range(len(index)):  # flip one label at a time: only the point's own prediction could see it
            network.memory_labels.copy_(labels)
            network.memory_labels[index[i]] = 1.0 - labels[index[i]]
            assert network.probability(inputs, exclude=index)[i] == excluded[i]
            assert network.probability(inputs)[i] != included[i]  # the point is its own nearest neighbour
        network.memory_labels.copy_(labels)
        # The differentiable training forward pass excludes the point too and agrees with probability().
        network.refresh_memory_embeddings()
        with torch.no_grad():
            torch.testing.assert_close(network(index), excluded)
    finally:
        network.memory_labels.copy_(labels)
        network.forget_memory_embeddings()


def test_dnd_does_not_memorise_a_single_flipped_label():
    rng = np.random.default_rng(5)
    x = rng.uniform(-1.0, 1.0, (3000, 2))
    theta = np.tile(FINAL, (len(x), 1))
    failure = x[:, 0] > 0.0
    x[0], failure[0] = (-0.6, 0.0), True  # one failure deep inside the region of successes
    run = FailureDataset(x=x, theta=theta, failure=failure, meta={"initial_condition_names": ["a", "b"]})
    avf = AVFTrainer("dnd", seed=0, held_out_fraction=0.1, **FAST).fit(run)
    memory = avf.network.memory_inputs
    assert (memory == torch.from_numpy(avf.standardise(np.array([[-0.6, 0.0, 1.0, 0.0]])))).all(1).any()
    p_flipped, p_failures, p_successes = avf.predict(np.array([[-0.6, 0.0], [0.6, 0.0], [-0.3, 0.5]]))
    assert p_flipped < 0.3 < 0.7 < p_failures
    assert p_successes < 0.3


def test_nearest_neighbours_is_exact_and_chunk_independent():
    gen = torch.Generator().manual_seed(0)
    keys, queries = torch.randn(500, 16, generator=gen), torch.randn(37, 16, generator=gen)
    brute = torch.cdist(queries, keys).argsort(dim=1)[:, :5]
    for chunk in (1, 1000, 2**21):
        assert torch.equal(nearest_neighbours(queries, keys, 5, chunk_elements=chunk), brute)
    own = torch.arange(37)
    assert not (nearest_neighbours(keys[:37], keys, 5, exclude=own) == own[:, None]).any()


# -- the prediction contract -----------------------------------------------------------------------
@pytest.mark.parametrize("arch", ["mlp", "dnd"])
def test_predict_shapes_and_theta_broadcasting(arch, fitted):
    avf = fitted[arch]
    x = np.random.default_rng(0).uniform(-1, 1, (7, 4))
    p = avf.predict(x)
    assert p.shape == (7,) and p.dtype == np.float64
    # Different batch sizes may round differently in float32 matrix products: compare to 1e-6.
    one = avf.predict(x[0])
    assert one.shape == () and float(one) == pytest.approx(p[0], rel=1e-6)
    np.testing.assert_allclose(avf.predict(x, theta=FINAL), p, rtol=1e-6)
    np.testing.assert_allclose(avf.predict(x, theta=np.tile(FINAL, (7, 1))), p, rtol=1e-6)
    early = avf.predict(x, theta=[0.1, 0.4])
    assert (np.abs(early - p) > 1e-3).any()
    mixed = avf.predict(x, theta=np.array([[0.1, 0.4]] * 3 + [[1.0, 0.0]] * 4))
    np.testing.assert_allclose(mixed, np.concatenate([early[:3], p[3:]]), rtol=1e-6)
    assert avf.predict(np.empty((0, 4))).shape == (0,)


def test_predict_rejects_wrong_widths_with_the_names(fitted):
    avf = fitted["mlp"]
    with pytest.raises(ValueError, match=r"width 5.*expected width 4.*x0"):
        avf.predict(np.zeros((3, 5)))
    with pytest.raises(ValueError, match=r"theta.*progress"):
        avf.predict(np.zeros((3, 4)), theta=[1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"theta"):
        avf.predict(np.zeros((3, 4)), theta=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="finite"):
        avf.predict(np.array([[np.nan, 0, 0, 0]]))


@pytest.mark.parametrize("arch", ["mlp", "dnd"])
def test_predictions_are_finite_and_strictly_inside_0_1_at_extreme_inputs(arch, fitted):
    values = [-1e300, -1e30, -1e6, 0.0, 1e6, 1e30, 1e300]
    x = np.array(list(itertools.product(values, repeat=2)))
    x = np.concatenate([x, x[:, ::-1]], axis=1)
    for theta in (None, [0.0, 1.0], [1e30, -1e30]):
        p = fitted[arch].predict(x, theta=theta)
        assert np.isfinite(p).all() and (p >= EPS).all() and (p <= 1 - EPS).all() and (p > 0).all() and (p < 1).all()


def test_check_compatible_refuses_another_env(fitted):
    avf = fitted["mlp"]
    avf.check_compatible(NAMES, env_id="synthetic-v0")
    with pytest.raises(ValueError, match="4 initial-condition components"):
        avf.check_compatible(("cart_position", "cart_velocity", "pole_angle", "pole_angular_velocity"))
    with pytest.raises(ValueError, match="45"):
        avf.check_compatible([f"q{i}" for i in range(45)])
    with pytest.raises(ValueError, match="advgym/CartPole-v0"):
        avf.check_compatible(NAMES, env_id="advgym/CartPole-v0")


# -- files ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("arch", ["mlp", "dnd"])
def test_save_load_predicts_identically(arch, fitted, tmp_path):
    avf = fitted[arch]
    path = avf.save(tmp_path / "avf")
    assert sorted(p.name for p in path.iterdir()) == ["avf.json", "weights.safetensors"]
    meta = json.loads((path / "avf.json").read_text())
    assert meta["arch"] == arch and meta["initial_condition_names"] == list(NAMES) and meta["env_id"] == "synthetic-v0"
    loaded = AVF.load(path)
    x = np.random.default_rng(1).uniform(-1.5, 1.5, (3000, 4))
    theta = np.random.default_rng(2).uniform(0, 1, (3000, 2))
    assert np.array_equal(loaded.predict(x), avf.predict(x))
    assert np.array_equal(loaded.predict(x, theta), avf.predict(x, theta))
    assert loaded.fit_report == avf.fit_report
    assert loaded.initial_condition_names == NAMES and loaded.theta_names == ("progress", "noise")
    assert np.array_equal(AVF.load(path / "avf.json").predict(x), avf.predict(x))


def test_load_names_the_broken_file(fitted, tmp_path):
    path = fitted["dnd"].save(tmp_path / "avf")
    with pytest.raises(FileNotFoundError, match="nowhere"):
        AVF.load(tmp_path / "nowhere")
    weights = (path / "weights.safetensors").read_bytes()
    (path / "weights.safetensors").write_bytes(weights[: len(weights) // 2])
    with pytest.raises(ValueError, match=r"weights\.safetensors.*truncated or corrupt"):
        AVF.load(path)
    (path / "weights.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match=r"weights\.safetensors"):
        AVF.load(path)
    (path / "avf.json").write_text('{"format": "advgym.avf", "arch": ')
    with pytest.raises(ValueError, match=r"avf\.json is not valid JSON"):
        AVF.load(path)
    (path / "avf.json").write_text('{"nets": []}')
    with pytest.raises(ValueError, match=r"avf\.json is not an advgym AVF"):
        AVF.load(path)


def test_load_rejects_weights_that_do_not_match_the_description(fitted, tmp_path):
    mlp_path, dnd_path = fitted["mlp"].save(tmp_path / "mlp"), fitted["dnd"].save(tmp_path / "dnd")
    meta = json.loads((mlp_path / "avf.json").read_text())
    meta["weights_sha256"] = json.loads((dnd_path / "avf.json").read_text())["weights_sha256"]
    (mlp_path / "weights.safetensors").write_bytes((dnd_path / "weights.safetensors").read_bytes())
    (mlp_path / "avf.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="does not hold the network"):
        AVF.load(mlp_path)


# -- baselines and metrics -------------------------------------------------------------------------
def test_callable_and_constant_avfs():
    f = CallableAVF(lambda x: f_star(x, np.tile(FINAL, (len(x), 1))), NAMES)
    x = np.random.default_rng(0).uniform(-1, 1, (100, 4))
    np.testing.assert_allclose(f.predict(x), np.clip(f_star(x, np.tile(FINAL, (100, 1))), EPS, 1 - EPS))
    g = CallableAVF(lambda x, theta: theta[:, 0] * 0.5, NAMES, uses_theta=True)
    assert g.predict(x[0], theta=[0.5, 0.0]) == 0.25 and g.predict(x[0]) == 0.5
    c = AVF.constant(0.01, NAMES)
    assert np.array_equal(c.predict(x), np.full(100, 0.01))
    with pytest.raises(ValueError, match="width 3"):
        c.predict(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="p in"):
        AVF.constant(0.0, NAMES)
    with pytest.raises(ValueError, match="must return 100"):
        CallableAVF(lambda x: 0.5, NAMES).predict(x)
    with pytest.raises(TypeError, match="cannot be saved"):
        c.save("anywhere")


def test_metrics_match_their_definitions():
    rng = np.random.default_rng(0)
    y = rng.uniform(size=200) < 0.3
    score = np.round(rng.uniform(size=200), 1)  # many ties
    pairs = [(s_pos > s_neg) + 0.5 * (s_pos == s_neg) for s_pos in score[y] for s_neg in score[~y]]
    assert roc_auc(y, score) == pytest.approx(np.mean(pairs), abs=1e-12)
    assert roc_auc(np.zeros(5, bool), np.arange(5)) is None
    assert log_loss(np.array([1, 0]), np.array([0.5, 0.5])) == pytest.approx(np.log(2))
    assert log_loss(np.array([1]), np.array([0.0])) == pytest.approx(-np.log(EPS))
    assert brier_score(np.array([1, 0]), np.array([0.75, 0.25])) == pytest.approx(0.0625)


def test_latest_held_out_reports_on_the_newest_episodes_and_auto_min_progress_chooses_on_validation():
    run = training_run(4000, seed=3)
    run.timestep = np.argsort(np.argsort(run.theta[:, 0])).astype(np.int64)  # recorded in order of progress
    avf = AVFTrainer("mlp", seed=0, held_out="latest", min_progress="auto", max_steps=300, eval_every=100).fit(run)
    report = avf.fit_report
    assert report is not None and report.held_out == "latest"
    # [train | validation | test], test = the newest 10 %, validation the 10 % before it.
    assert report.n_held_out == 400 and report.n_validation == 400
    losses = report.min_progress_validation_log_loss
    assert losses is not None and set(losses) == {"0.0", "0.25", "0.5"}
    assert report.min_progress == min(map(float, losses), key=lambda c: (losses[str(c)], c))
    assert report.n_train == int((np.sort(run.theta[:, 0])[:3200] >= report.min_progress).sum())
    assert avf.training_config["min_progress"] == report.min_progress
    assert FitReport.from_dict(json.loads(json.dumps(report.to_dict()))) == report
    with pytest.raises(ValueError, match="use held_out='latest'"):
        AVFTrainer("mlp", min_progress="auto").fit(run)
    with pytest.raises(ValueError, match="unknown held_out"):
        AVFTrainer("mlp", held_out="newest")


def test_a_fit_report_written_before_the_held_out_fields_still_loads(fitted):
    data = fitted["mlp"].fit_report.to_dict()
    for key in ("held_out", "min_progress", "n_validation", "validation_log_loss", "min_progress_validation_log_loss"):
        data.pop(key)
    assert FitReport.from_dict(data).held_out == "random"


def test_a_fit_that_stops_early_ends_its_bar_full_and_says_so(capsys: pytest.CaptureFixture[str]) -> None:
    # The bar of a fit stopped by early stopping ended at "50% 2500/5000", as if it had been cut off.
    avf = AVFTrainer("mlp", seed=0, max_steps=20_000, eval_every=50, patience=2, progress=True).fit(
        training_run(400, 0)
    )
    report = avf.fit_report
    assert report is not None and report.stopped_early
    last = capsys.readouterr().err.split("\r")[-1]
    assert f"{report.steps}/{report.steps}" in last and "100%" in last and "stopped early" in last
