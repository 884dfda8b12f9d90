"""What holds on any machine, and what only on the build that recorded it.

Exact replay — same x, same seed, same episode bit for bit — is a property of one build: the
humanoid amplifies the last bit of any floating-point difference, and the CPU decides which numpy,
OpenBLAS and torch kernels run. So exact replay is tested on episodes these tests record
themselves, and on a committed pool only where the pool was verified on this very build. What a
committed pool promises everywhere is statistical: its failure indicators, re-run here on its own
x, agree with the recorded ones up to flips that go both ways (a paired test).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from fake_build import FIELDS, other_build
from scipy import stats

import advgym  # noqa: F401  (registers the env ids)
from advgym.common.versions import LIBRARIES, build, build_differences
from advgym.engine.envs import EnvSpec
from advgym.engine.replay import replay_episode
from advgym.engine.rollout import RolloutEngine

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
from harness.outcome_pool import OutcomePool

REPO = Path(__file__).resolve().parent.parent
POOLS = REPO / "benchmarks" / "pools"


def _pool(domain: str, agent: str) -> tuple[OutcomePool, dict]:
    directory = POOLS / domain / agent
    return OutcomePool.load(directory), json.loads((directory / "meta.json").read_text())


def test_build_names_the_libraries_and_the_cpu_kernels() -> None:
    here = build()
    assert set(LIBRARIES) | {"python"} <= set(here["versions"])
    assert {"model", "torch_capability", "numpy_simd"} <= set(here["cpu"])
    assert json.loads(json.dumps(here)) == here  # plain JSON, as pools and reports store it
    assert build_differences(here, here) == []
    assert build_differences(None, here) == ["the recording does not say which build made it"]
    # Every field build() records is one that other_build can flip, so none is left untested below.
    recorded = {f"{k}.{name}" for k, v in here.items() if isinstance(v, dict) for name in v} | {
        k for k, v in here.items() if not isinstance(v, dict)
    }
    assert recorded - {"versions.advgym"} <= set(FIELDS)


# The phrase build_differences starts with, for each field; the other build is made from this host's own.
PHRASES = {"cpu.model": "CPU ", "cpu.machine": "machine ", "cpu.torch_capability": "torch kernels ",
           "cpu.numpy_simd": "numpy SIMD ", "platform": "platform ",
           **{f: f.split(".", 1)[1] + " " for f in FIELDS if f.startswith(("environment.", "versions."))}}  # fmt: skip


@pytest.mark.parametrize("field", FIELDS)
def test_a_build_that_differs_in_one_field_is_named_by_that_field(field: str) -> None:
    here = build()
    elsewhere = other_build(here, field)
    assert elsewhere != here and build() == here  # a copy: the host's own build is untouched
    differences = build_differences(elsewhere, here)
    assert len(differences) == 1 and differences[0].startswith(PHRASES[field]), differences
    assert build_differences(here, elsewhere) != []  # and the other way round


@pytest.mark.parametrize("domain", ["humanoid", "highway"])
def test_an_episode_recorded_here_replays_exactly_here(domain: str) -> None:
    # Record with the rollout engine, replay with advgym-replay's function: the same build, so bit for bit.
    pool, meta = _pool(domain, "s0-final")
    rows = np.concatenate([np.flatnonzero(pool.failure)[:2], np.flatnonzero(~pool.failure)[:1]])
    policy = REPO / meta["policy"]
    with RolloutEngine(policy, meta["env_id"], workers=1, progress=False) as engine:
        recorded = list(engine.run(pool.x[rows], pool.seed[rows]))
    for outcome in recorded:
        replayed = replay_episode(policy, meta["env_id"], outcome.initial_condition, outcome.seed)
        assert (replayed.failure, replayed.length) == (outcome.failure, outcome.length)
        assert replayed.episode_return == outcome.episode_return


@pytest.mark.parametrize(
    ("domain", "agent"), [("humanoid", "s0-final@hard"), ("highway", "highway_plain_s0-final@hard")]
)
def test_a_pools_failures_hold_on_this_build_as_a_rate(domain: str, agent: str) -> None:
    # 100 rows of the pool, drawn at random (fixed seed), re-run here. On the recording build every
    # row agrees; on another build a few chaotic episodes flip. If the pool's failure rate holds
    # here, flips failure->success (b) and success->failure (c) are equally likely: McNemar's exact
    # test, b ~ Binomial(b + c, 1/2). A broken env or policy (nothing fails, or everything does)
    # flips one way and is rejected; the level 1e-3 keeps a false alarm to one build in a thousand.
    # (Measured: MKL's reproducible mode, another path of the policy's matrix products, changed the
    # outcome of 2 of 20 humanoid pool episodes; benchmarks/replay_sensitivity.py.)
    pool, meta = _pool(domain, agent)
    rows = np.sort(np.random.default_rng(0).choice(len(pool), size=100, replace=False))
    env = EnvSpec(env_id=meta["env_id"], kwargs=meta.get("env_kwargs") or {}).make
    with RolloutEngine(REPO / meta["policy"], env, workers=1, progress=False) as engine:
        fresh = np.array([o.failure for o in engine.run(pool.x[rows], pool.seed[rows])])
    recorded = pool.failure[rows]
    b, c = int(np.sum(recorded & ~fresh)), int(np.sum(~recorded & fresh))
    assert recorded.sum() >= 20  # the hard pools fail often enough for the test to see a shift
    if b + c:
        p_value = stats.binomtest(b, b + c, 0.5).pvalue
        assert p_value > 1e-3, f"{b} failures no longer fail and {c} successes now fail on this build"
    # And the outcomes follow x: they agree more often than two independent draws at these rates would
    # (an env that ignored x, at the right rate, passes McNemar's test but not this one-sided binomial test).
    chance = recorded.mean() * fresh.mean() + (1 - recorded.mean()) * (1 - fresh.mean())
    agreements = len(rows) - b - c
    assert stats.binomtest(agreements, len(rows), chance, alternative="greater").pvalue < 1e-3


def _verified_here(meta: dict) -> list[str] | None:
    """None if the pool was replayed without mismatch on this build, else why exact replay is not promised here."""
    here = build()
    reasons = []
    for check in meta.get("verifications", []):
        differences = build_differences(check.get("build"), here)
        if not differences:
            if check.get("mismatches"):
                return [f"its check on this build found {len(check['mismatches'])} episodes that do not replay"]
            return None
        reasons.append("; ".join(differences))
    return reasons or ["it records no check on any build"]


@pytest.mark.parametrize(
    ("domain", "agent"), [("highway", "s0-final"), ("humanoid", "s0-final"), ("cartpole", "s0-final")]
)
def test_committed_pool_episodes_replay_exactly_on_a_verified_build(domain: str, agent: str) -> None:
    # Where the pool was checked on this very build (benchmarks/build_pool.py --reverify), its episodes
    # must still come out of today's env and policy code bit for bit, failures and successes alike.
    pool, meta = _pool(domain, agent)
    why_not = _verified_here(meta)
    if why_not is not None:
        pytest.skip(f"{domain}/{agent}: exact replay is promised only on a build the pool was verified on, and "
                    f"{' / '.join(why_not)}; the rate test above covers this build")  # fmt: skip
    rows = np.concatenate([np.flatnonzero(pool.failure)[:3], np.flatnonzero(~pool.failure)[:3]])
    with RolloutEngine(REPO / meta["policy"], meta["env_id"], workers=1, progress=False) as engine:
        outcomes = list(engine.run(pool.x[rows], pool.seed[rows]))
    assert [o.failure for o in outcomes] == list(pool.failure[rows])
    assert [o.length for o in outcomes] == list(pool.length[rows])
    returns = np.array([o.episode_return for o in outcomes], dtype=np.float32)  # as pools store them
    assert np.array_equal(returns, pool.episode_return[rows])


def test_every_committed_pool_names_the_build_it_was_recorded_or_verified_on() -> None:
    # A pool's episodes replay exactly only on a build it names; one that names none cannot say where they do.
    unnamed = []
    for meta_file in sorted(POOLS.glob("*/*/meta.json")):
        meta = json.loads(meta_file.read_text())
        builds = [meta.get("build"), *(check.get("build") for check in meta.get("verifications", []))]
        named = [b for b in builds if isinstance(b, dict) and {"model", "torch_capability"} <= set(b.get("cpu", {}))]
        if not named or not all({"mujoco", "highway_env"} <= set(b.get("versions", {})) for b in named):
            unnamed.append(str(meta_file.parent.relative_to(POOLS)))
        for check in meta.get("verifications", []):  # each check says what it found, or why it could not run
            assert "unverifiable" in check or {"replayed", "mismatches"} <= set(check), meta_file
    assert len(list(POOLS.glob("*/*/meta.json"))) >= 26 and unnamed == []


def _failure_row(tmp_path: Path, recorded_build: dict | None) -> Path:
    # One failures.csv row, as advgym-evaluate writes it, for an episode that does not fail here (the
    # committed CartPole agent from the upright start: p ≈ 1.6e-4 under P_X, and this x is the easiest).
    import csv

    row = {"row": 1, "phase": "search/avf", "episode": 1, "seed": 0, "initial_condition": "0.0,0.0,0.0,0.0",
           "episode_return": 200.0, "length": 3, "policy": str(REPO / "examples/agents/cartpole/model.zip"),
           "env": "advgym/CartPole-v0", "env_config": "{}", "deterministic": "True", "command": "",
           "build": "" if recorded_build is None else json.dumps(recorded_build)}  # fmt: skip
    path = tmp_path / "failures.csv"
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        writer.writeheader()
        writer.writerow(row)
    return path


def test_replay_on_another_build_says_why_a_failure_may_not_replay(
    tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    from advgym.cli import replay_main

    here = build()
    elsewhere = other_build(here, "cpu.torch_capability")  # whatever this host has, the recording had another
    assert replay_main(["--failures", str(_failure_row(tmp_path, elsewhere)), "--row", "1"]) == 1
    out = capsys.readouterr().out
    kernels = f"torch kernels {elsewhere['cpu']['torch_capability']} -> {here['cpu']['torch_capability']}"
    assert "did NOT fail" in out and "recorded on another build" in out and kernels in out
    assert replay_main(["--failures", str(_failure_row(tmp_path, here)), "--row", "1"]) == 1
    assert "another build" not in capsys.readouterr().out  # the same build: a real non-replay, said plainly
