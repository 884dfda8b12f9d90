"""Evaluating a policy trained elsewhere: continuation data, rl-zoo3 run folders and the AVF quality gate."""

from __future__ import annotations

import json
from collections import OrderedDict
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
import yaml
from advgym.wrappers.synthetic import ConstantActionPolicy, SyntheticScenario
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import advgym
from advgym import AVFTrainer, FailureDataset
from advgym.avf.model import FitReport
from advgym.avf.quality import POOR_AVF_ESTIMATION, avf_quality
from advgym.cli import main
from advgym.common.errors import SettingError
from advgym.data.continuation import CONTINUATION_DIR, SEED_START, continuation_dataset
from advgym.data.rundir import resolve_inputs
from advgym.data.zoo import find_zoo_run, read_zoo_yaml
from advgym.engine.episode import episode_seeds
from advgym.engine.policies import load_policy
from advgym.evaluation.pipeline import evaluate
from advgym.evaluation.settings import EvaluationSettings

REPO = Path(__file__).resolve().parents[1]
SYNTHETIC = "advgym/Synthetic-v0"
# ConstantActionPolicy(0) fails with probability 0.1 f*(x); a random action (ExplorationNoise's ε-random, with
# probability level) is action 1 half the time, which fails with probability f*(x): noise makes it fail more.
SCALES = {"radius": 0.2, "width": 0.005, "action_scales": [0.1, 1.0]}


def synthetic(**kwargs: object) -> gym.Env:
    return gym.make(SYNTHETIC, **{**SCALES, **kwargs})


def test_continuation_data_is_a_dataset_of_noisier_agents(tmp_path: Path) -> None:
    data = continuation_dataset(ConstantActionPolicy(0), advgym.engine.envs.EnvSpec(SYNTHETIC, kwargs=SCALES), tmp_path,
                                episodes=1000, noise_levels=(0.0, 0.5, 1.0), seed=3, workers=1, progress=False,
                                policy_key="constant-0")  # fmt: skip
    again = FailureDataset.load(tmp_path / CONTINUATION_DIR)  # a normal FailureDataset on disk
    np.testing.assert_array_equal(again.failure, data.failure)
    assert again.theta_names == ("progress", "noise") and again.meta["env_id"] == SYNTHETIC
    np.testing.assert_array_equal(data.theta[:, 0], 1.0)  # the agent under test: progress 1
    np.testing.assert_array_equal(data.theta[:, 1], np.tile([0.0, 0.5, 1.0], 334)[:1000])  # levels in turn
    # Failure rate by level: p(level) = E f* · (0.1 (1 - level/2) + 1.0 level/2), E f* exact from the scenario;
    # each level's 333 or 334 episodes give a binomial rate, within 4 of its standard deviations of p(level).
    truth = SyntheticScenario(**SCALES).true_failure_probability(action=1)
    for level in (0.0, 0.5, 1.0):
        c = data.failure[data.theta[:, 1] == level]
        p = truth * (0.1 * (1 - level / 2) + level / 2)
        assert abs(c.mean() - p) < 4 * np.sqrt(p * (1 - p) / len(c)), (level, c.mean(), p)
    # Episode seeds are far from those evaluations use, so the AVF's data shares no randomness with them.
    assert not set(episode_seeds(3, 1000, start=SEED_START).tolist()) & set(episode_seeds(3, 10_000).tolist())


def test_continuation_resumes_from_its_log_and_a_larger_budget_extends_a_smaller(tmp_path: Path) -> None:
    env = advgym.engine.envs.EnvSpec(SYNTHETIC, kwargs=SCALES)
    kwargs = {"seed": 0, "workers": 1, "progress": False, "policy_key": "constant-0"}
    small = continuation_dataset(ConstantActionPolicy(0), env, tmp_path, episodes=40, **kwargs)
    log = tmp_path / "episodes.jsonl"
    assert len(log.read_text().splitlines()) == 40
    big = continuation_dataset(ConstantActionPolicy(0), env, tmp_path, episodes=100, **kwargs)
    assert len(log.read_text().splitlines()) == 100  # the first 40 came from the log
    np.testing.assert_array_equal(big.x[:40], small.x)
    np.testing.assert_array_equal(big.failure[:40], small.failure)
    # Interrupted before the dataset was written: a rerun runs nothing and gives the same data.
    for path in (tmp_path / CONTINUATION_DIR).iterdir():
        path.unlink()
    again = continuation_dataset(ConstantActionPolicy(0), env, tmp_path, episodes=100, **kwargs)
    assert len(log.read_text().splitlines()) == 100
    np.testing.assert_array_equal(again.failure, big.failure)


def _zero_action(obs: np.ndarray) -> np.ndarray:
    return np.zeros(1, dtype=np.float32)


def test_harder_starts_run_the_policy_under_test_from_a_wider_p_x(tmp_path: Path) -> None:
    # Stock InvertedDoublePendulum-v5 declares its reset noise (scale 0.1) at 1.5x and 2x: two more members, after
    # the five noise levels, noise-free (theta (1, 0)) from those wider laws; P_X's members are unchanged.
    env = advgym.engine.envs.EnvSpec("InvertedDoublePendulum-v5")
    kwargs = {"episodes": 70, "seed": 0, "workers": 1, "progress": False, "policy_key": "zero-action"}
    data = continuation_dataset(_zero_action, env, tmp_path / "harder", harder_starts=True, **kwargs)
    plain = continuation_dataset(_zero_action, env, tmp_path / "plain", **kwargs)  # off by default
    member = np.arange(70) % 7
    np.testing.assert_array_equal(data.env_index, member)
    assert data.meta["continuation"]["harder_starts"] == [{"push_fraction": 1.0, "push_scale": 0.15000000000000002},
                                                          {"push_fraction": 1.0, "push_scale": 0.2}]  # fmt: skip
    assert "harder_starts" not in plain.meta["continuation"]  # data made before harder starts are reused as they are
    np.testing.assert_array_equal(data.theta[member >= 5], np.tile([1.0, 0.0], (20, 1)))
    np.testing.assert_array_equal(data.theta[member < 5, 1], np.tile([0.0, 0.1, 0.2, 0.3, 0.5], 10))
    qpos = np.abs(data.x[:, :3])
    assert qpos[member < 5].max() <= 0.1 and qpos[member == 5].max() <= 0.15 < qpos[member == 6].max() <= 0.2
    assert qpos[member == 5].max() > 0.1
    # Episode j on P_X starts where episode j of the plan without harder starts does (one P_X stream for both).
    np.testing.assert_array_equal(data.x[member < 5], plain.x[member < 5])
    log = [json.loads(line) for line in (tmp_path / "harder" / "episodes.jsonl").read_text().splitlines()]
    assert {e["phase"] for e in log} >= {"continuation/harder-start=0", "continuation/harder-start=1"}


def test_with_harder_starts_a_run_directorys_training_data_give_way_to_them_for_the_final_agent(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # The committed InvertedDoublePendulum run with --harder-starts: its final agent is evaluated on continuation
    # data with the domain's harder starts (the training episodes are its agents under their own exploration).
    run = REPO / "examples/agents/idp_ppo_s0"
    common = ["--mode", "estimate", "--episodes", "10", "--workers", "1", "--no-progress", "--harder-starts"]
    assert main(["--policy", str(run / "model.zip"), "--continuation-episodes", "14", *common,
                 "--out", str(tmp_path / "final")]) == 0  # fmt: skip
    report = json.loads((tmp_path / "final" / "report.json").read_text())
    assert report["dataset"]["source"] == "continuation" and report["avf"]["cost"]["continuation_episodes"] == 14
    assert report["settings"]["harder_starts"] is True
    made = FailureDataset.load(tmp_path / "final" / CONTINUATION_DIR)
    assert len(made.meta["continuation"]["harder_starts"]) == 2 and (made.env_index >= 5).sum() == 4
    # Where it would change nothing, it is refused before any episode runs, in one line naming the flag.
    given = ["--data", str(run / "dataset")]
    checkpoint = str(run / "checkpoints" / "ckpt-000100000.zip")
    cartpole = str(REPO / "examples/agents/cartpole/model.zip")
    for args, why in (([str(run / "model.zip"), *given], "a given dataset"), ([checkpoint], "a checkpoint's"),
                      ([cartpole], "declares no harder starts")):  # fmt: skip
        out = tmp_path / "refused"
        capsys.readouterr()
        assert main(["--policy", *args, *common, "--out", str(out)]) == 2
        message = capsys.readouterr().err
        assert "--harder-starts would change nothing here" in message and why in message, message
        assert not (out / "episodes.jsonl").exists()


def test_without_harder_starts_the_final_agent_keeps_its_training_data_and_continuation_its_noise_levels(
    tmp_path: Path,
) -> None:
    # The default: the committed InvertedDoublePendulum run's final agent is evaluated on its training data, and
    # the same policy without a run directory on continuation data of the five noise levels alone (as before
    # harder starts existed: the data such runs made are reused as they are).
    run = REPO / "examples/agents/idp_ppo_s0"
    common = ["--mode", "estimate", "--episodes", "10", "--workers", "1", "--no-progress"]
    assert main(["--policy", str(run / "model.zip"), *common, "--out", str(tmp_path / "final")]) == 0
    report = json.loads((tmp_path / "final" / "report.json").read_text())
    assert report["dataset"]["source"] == "training" and report["avf"]["cost"]["continuation_episodes"] == 0
    assert report["settings"]["harder_starts"] is False
    alone = tmp_path / "alone" / "model.zip"
    alone.parent.mkdir()
    alone.write_bytes((run / "model.zip").read_bytes())
    assert main(["--policy", str(alone), "--env", "InvertedDoublePendulum-v5", "--continuation-episodes", "14",
                 *common, "--out", str(tmp_path / "plain")]) == 0  # fmt: skip
    report = json.loads((tmp_path / "plain" / "report.json").read_text())
    assert report["dataset"]["source"] == "continuation" and report["avf"]["cost"]["continuation_episodes"] == 14
    made = FailureDataset.load(tmp_path / "plain" / CONTINUATION_DIR)
    assert "harder_starts" not in made.meta["continuation"] and made.env_index.max() < 5
    np.testing.assert_array_equal(made.theta[:, 1], np.tile([0.0, 0.1, 0.2, 0.3, 0.5], 3)[:14])
    with pytest.raises(SettingError, match="harder_starts"):  # the option is a switch, checked by the settings
        EvaluationSettings(harder_starts="yes")  # type: ignore[arg-type]


def test_continuation_refuses_a_family_without_noise(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="above 0"):
        continuation_dataset(ConstantActionPolicy(0), SYNTHETIC, tmp_path, episodes=10, noise_levels=(0.0,))
    with pytest.raises(ValueError, match="positive integer"):
        continuation_dataset(ConstantActionPolicy(0), SYNTHETIC, tmp_path, episodes=0)


def lone_model(path: Path, env_id: str = SYNTHETIC, **env_kwargs: object) -> Path:
    """An SB3 PPO zip saved without training (its deterministic action is fixed by its initial weights)."""
    torch.manual_seed(0)
    model = PPO("MlpPolicy", gym.make(env_id, **env_kwargs), n_steps=64, seed=0, device="cpu",
                policy_kwargs={"net_arch": [8]})  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)
    return path


def test_evaluate_without_data_makes_continuation_data_and_counts_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # fmt: skip
    model = lone_model(tmp_path / "lone" / "model.zip", **SCALES)
    out = tmp_path / "out"
    args = ["--policy", str(model), "--env", SYNTHETIC, "--env-config", json.dumps(SCALES), "--episodes", "50",
            "--continuation-episodes", "300", "--workers", "1", "--no-progress", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    stdout = capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    assert report["dataset"]["source"] == "continuation" and report["dataset"]["episodes"] == 300
    cost = report["avf"]["cost"]
    assert cost["continuation_episodes"] == 300 and cost["evaluation_episodes"] > 0
    assert cost["total_episodes"] == 300 + cost["evaluation_episodes"]
    assert "300 continuation episodes" in stdout and "300 continuation episodes" in (out / "report.md").read_text()
    assert FailureDataset.load(out / CONTINUATION_DIR).meta["continuation"]["episodes"] == 300
    # A rerun reuses the data and the AVF: nothing new is run.
    lines = len((out / "episodes.jsonl").read_text().splitlines())
    assert main(args) == 0
    again = json.loads((out / "report.json").read_text())
    assert len((out / "episodes.jsonl").read_text().splitlines()) == lines
    assert again["episodes"]["run"] == 0 and again["avf"]["source"] == "resumed"
    assert again["estimates"]["avf"]["p"] == report["estimates"]["avf"]["p"]


# -- the AVF quality gate --------------------------------------------------------------------------------------
def fit_report(auc: float | None, loss: float, constant: float = 0.5, failures: int = 40) -> FitReport:
    return FitReport("mlp", 900, 100, 360, failures, loss, constant, auc, 0.2, 100, 50, True, 1.0)


def test_quality_gate_decisions() -> None:
    assert avf_quality(fit_report(0.9, 0.3))["decision"] == "ok"
    assert avf_quality(fit_report(0.9, 0.55))["decision"] == "poor"  # worse than the constant predictor
    # 40 failures and 60 successes: a random ranking's AUC has sd sqrt(101 / (12·40·60)) = 0.059, so 0.5 + 2 sd.
    poor = avf_quality(fit_report(0.6, 0.3))
    assert poor["decision"] == "poor" and poor["protect"] and poor["auc_threshold"] == pytest.approx(0.6184, abs=1e-3)
    assert "AUC 0.600" in poor["message"] and "plain Monte Carlo" in poor["message"]
    # The message says what the estimation does about it; a search alone makes no estimate to protect.
    assert poor["message"].endswith(POOR_AVF_ESTIMATION["safeguard"])
    assert avf_quality(fit_report(0.6, 0.3), "adaptive")["message"].endswith(POOR_AVF_ESTIMATION["adaptive"])
    assert avf_quality(fit_report(0.6, 0.3), None)["message"].endswith("Its search is close to random")
    with pytest.raises(ValueError, match="unknown estimation 'vmc'"):
        avf_quality(fit_report(0.6, 0.3), "vmc")
    assert avf_quality(fit_report(None, 0.3, failures=0))["decision"] == "poor"  # nothing to check the ranking on
    assert avf_quality(None)["decision"] == "unchecked"


@pytest.fixture(scope="module")
def useless_avf(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """An AVF that fails the quality gate, saved, and a lone PPO zip for Synthetic-v0: (avf dir, model zip)."""
    # Labels drawn independently of x: the AVF can learn nothing, and the gate must say so.
    rng = np.random.default_rng(0)
    useless = FailureDataset(
        x=rng.random((600, 2)), theta=np.tile([1.0, 0.0], (600, 1)), failure=rng.random(600) < 0.3,
        meta={"env_id": SYNTHETIC, "env_config": SCALES, "initial_condition_names": ["x0", "x1"],
              "theta_names": ["progress", "noise"]},
    )  # fmt: skip
    avf = AVFTrainer("mlp", max_steps=300, seed=0).fit(useless)
    assert avf_quality(avf.fit_report)["decision"] == "poor"
    root = tmp_path_factory.mktemp("useless")
    avf.save(root / "avf")
    return root / "avf", lone_model(root / "lone" / "model.zip", **SCALES)


def useless_avf_args(useless_avf: tuple[Path, Path], out: Path, *more: str,
                     env_config: dict[str, object] = SCALES) -> list[str]:  # fmt: skip
    avf, model = useless_avf
    return ["--policy", str(model), "--env", SYNTHETIC, "--env-config", json.dumps(env_config), "--avf", str(avf),
            "--mode", "estimate", "--episodes", "60", "--workers", "1", "--no-progress", "--no-video",
            "--out", str(out), *more]  # fmt: skip


def test_a_useless_avf_is_reported_and_the_estimate_protected(
    useless_avf: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # fmt: skip
    out = tmp_path / "out"
    assert main(useless_avf_args(useless_avf, out)) == 0
    stdout = capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    gate = report["avf"]["quality"]
    assert gate["decision"] == "poor" and gate["protect"] and gate["estimate"]["safeguard"]
    assert "safeguard-vmc" in report["estimates"] and "avf" not in report["estimates"]  # plain MC is the answer
    assert report["estimates"]["safeguard-vmc"]["episodes"] == 60  # every estimation episode
    assert "POOR" in stdout and "safeguard" in stdout and "AVF quality: POOR" in (out / "report.md").read_text()
    assert POOR_AVF_ESTIMATION["safeguard"] in gate["message"]
    assert report["avf"]["cost"]["continuation_episodes"] == 0 and report["avf"]["cost"]["evaluation_episodes"] == 60


@pytest.mark.parametrize(
    ("estimation", "more", "env_config"),
    [
        ("adaptive", ["--estimator", "adaptive"], {**SCALES, "near": 0.25}),  # near/far: P_X with two components
        ("anytime", ["--precision", "3"], SCALES),
        ("anytime", ["--certify-below", "0.5"], SCALES),
    ],
)
def test_without_a_safeguard_the_gate_says_so_and_none_runs(
    useless_avf: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str],
    estimation: str, more: list[str], env_config: dict[str, object],
) -> None:  # fmt: skip
    # The adaptive estimator and the anytime targets run no safeguard; the gate's verdict must not claim one.
    out = tmp_path / "out"
    assert main(useless_avf_args(useless_avf, out, *more, env_config=env_config)) in (0, 4, 5)  # anytime: any stop
    stdout = capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    gate = report["avf"]["quality"]
    assert gate["decision"] == "poor" and "estimate" not in gate  # no safeguard outcome recorded
    assert "safeguard-vmc" not in report["estimates"]
    assert "estimate/safeguard-vmc" not in report["episodes"]["per_phase"]
    for text in (gate["message"], stdout, (out / "report.md").read_text()):
        assert POOR_AVF_ESTIMATION[estimation] in text
        assert "half of the estimation episodes go to vanilla Monte Carlo" not in text


# -- rl-zoo3 run folders ---------------------------------------------------------------------------------------
def zoo_folder(root: Path, *, normalize: bool = True, algo: str = "ppo", env: str = "CartPole-v1",
               **hyperparams: object) -> Path:  # fmt: skip
    """The layout `python -m rl_zoo3.train --algo ppo --env CartPole-v1 -f logs` writes, built by hand."""
    run = root / "logs" / algo / f"{env}_1"
    stats = run / env
    stats.mkdir(parents=True)
    model = lone_model(run / f"{env}.zip", "CartPole-v1")
    # rl-zoo3 dumps OrderedDicts with yaml.dump, which writes python tags (read back with UnsafeLoader there).
    args = OrderedDict(sorted({"algo": algo, "env": env, "env_kwargs": None, "seed": 0, "n_timesteps": 1}.items()))
    (stats / "args.yml").write_text(yaml.dump(args))
    config = OrderedDict(sorted({"normalize": normalize, "policy": "MlpPolicy", **hyperparams}.items()))
    (stats / "config.yml").write_text(yaml.dump(config))
    if normalize:
        venv = VecNormalize(DummyVecEnv([lambda: gym.make(env)]))
        venv.seed(0)
        venv.reset()
        for _ in range(200):
            venv.step(np.array([venv.action_space.sample()]))
        venv.save(str(stats / "vecnormalize.pkl"))
    return model


def test_zoo_folder_gives_env_algorithm_and_normalisation_as_enjoy_applies_it(tmp_path: Path) -> None:
    model = zoo_folder(tmp_path)
    assert "!!python/object/apply:collections.OrderedDict" in (model.parent / "CartPole-v1" / "args.yml").read_text()
    assert read_zoo_yaml(model.parent / "CartPole-v1" / "args.yml")["env"] == "CartPole-v1"
    inputs = resolve_inputs(model)
    assert inputs.env_id == "advgym/CartPole-v0" and inputs.zoo is not None and inputs.zoo.algo == "ppo"
    assert inputs.zoo.vecnormalize == model.parent / "CartPole-v1" / "vecnormalize.pkl"
    # The policy sees observations as enjoy's VecNormalize(training=False) gives them.
    stats = VecNormalize.load(str(inputs.zoo.vecnormalize), DummyVecEnv([lambda: gym.make("CartPole-v1")]))
    from advgym.data.zoo import load_zoo_normalizer

    policy = load_policy(model, obs_norm=load_zoo_normalizer(inputs.zoo.vecnormalize, gym.make(inputs.env_id)))
    sb3 = PPO.load(model, device="cpu")
    for obs in np.random.default_rng(0).normal(0, [1.0, 1.0, 0.1, 1.0], size=(50, 4)).astype(np.float32):
        expected = sb3.predict(stats.normalize_obs(obs[None]), deterministic=True)[0][0]
        assert int(policy(obs)) == int(expected)
    assert resolve_inputs(model, env="advgym/CartPole-v0", env_config={"horizon": 100}).env_config == {"horizon": 100}


def test_zoo_folder_evaluates_end_to_end(tmp_path: Path) -> None:
    model = zoo_folder(tmp_path)
    out = tmp_path / "out"
    settings = EvaluationSettings(mode="search", episodes=10, workers=1, continuation_episodes=60)
    # A 10-step horizon: the untrained policy fails at noise 0 and survives some noisy episodes.
    result = evaluate(resolve_inputs(model, env_config={"horizon": 10}), out, settings, progress=False)
    assert result.cost["continuation_episodes"] == 60
    assert result.dataset_info["source"] == "continuation"
    assert find_zoo_run(model) is not None and result.inputs.zoo is not None
    # At the default 200 steps it fails every episode: answered by plain Monte Carlo, saying why no AVF was fitted.
    hopeless = evaluate(resolve_inputs(model), tmp_path / "out200", settings, progress=False)
    assert hopeless.avf is None and "all 60 continuation episodes failed" in hopeless.avf_info["reason"]
    assert list(hopeless.search) == ["vmc"] and hopeless.search["vmc"].episodes == 1


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"env_wrapper": "rl_zoo3.wrappers.TimeFeatureWrapper"}, "TimeFeatureWrapper"),
        ({"frame_stack": 4}, "frame_stack"),
        ({"env": "MountainCar-v0"}, "--env"),
    ],
)
def test_zoo_folders_advgym_cannot_run_are_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], change: dict[str, object], message: str
) -> None:  # fmt: skip
    kwargs = {"algo": change.get("algo", "ppo"), "env": change.get("env", "CartPole-v1")}
    extra = {k: v for k, v in change.items() if k not in kwargs}
    if kwargs["env"] != "CartPole-v1":
        run = tmp_path / "logs" / "ppo" / "MountainCar-v0_1"
        (run / "MountainCar-v0").mkdir(parents=True)
        lone_model(run / "MountainCar-v0.zip", "MountainCar-v0")
        (run / "MountainCar-v0" / "args.yml").write_text(yaml.dump({"algo": "ppo", "env": "MountainCar-v0"}))
        model = run / "MountainCar-v0.zip"
    else:
        model = zoo_folder(tmp_path, normalize=False, algo=str(kwargs["algo"]), **extra)
    code = main(["--policy", str(model), "--no-progress", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and message in err[0], err


def test_sb3_contrib_algorithms_load_and_maskable_ones_are_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:  # fmt: skip
    sb3_contrib = pytest.importorskip("sb3_contrib")
    env = gym.make("advgym/CartPole-v0")
    qrdqn = sb3_contrib.QRDQN("MlpPolicy", env, policy_kwargs={"net_arch": [8]}, learning_starts=0, seed=0)
    qrdqn.save(tmp_path / "qrdqn.zip")
    assert advgym.engine.policies.detect_algorithm(tmp_path / "qrdqn.zip") == "QRDQN"
    obs, _ = env.reset(seed=0)
    assert int(load_policy(tmp_path / "qrdqn.zip")(obs)) == int(qrdqn.predict(obs, deterministic=True)[0])
    sb3_contrib.MaskablePPO("MlpPolicy", env, n_steps=16, seed=0).save(tmp_path / "maskable.zip")
    code = main(["--policy", str(tmp_path / "maskable.zip"), "--env", "advgym/CartPole-v0", "--no-progress",
                 "--out", str(tmp_path / "out")])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "MaskablePPO" in err[0] and "action_masks" in err[0]


@pytest.mark.slow
def test_a_real_rl_zoo3_run_folder(tmp_path: Path) -> None:
    """rl-zoo3 itself trains PPO on CartPole-v1 with VecNormalize (≈ 1-2 min), then advgym-evaluate reads the folder."""
    pytest.importorskip("rl_zoo3")
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "rl_zoo3.train", "--algo", "ppo", "--env", "CartPole-v1", "-n", "4000", "-f",
           str(tmp_path / "logs"), "--seed", "0", "-params", "normalize:True", "n_envs:4"]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, cwd=tmp_path)
    model = tmp_path / "logs" / "ppo" / "CartPole-v1_1" / "CartPole-v1.zip"
    out = tmp_path / "out"
    args = ["--policy", str(model), "--episodes", "20", "--continuation-episodes", "100", "--workers", "1",
            "--no-progress", "--out", str(out)]  # fmt: skip
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["inputs"]["env_id"] == "advgym/CartPole-v0" and report["avf"]["cost"]["continuation_episodes"] == 100
