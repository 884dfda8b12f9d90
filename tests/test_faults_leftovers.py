"""Three holes left by the reliability passes: a pool's policy path, bools taken as numbers, numpy's dispatch list.

- A benchmark outcome pool's ``meta.json`` names the policy zip the benchmarks unpickle: it must resolve inside the
  repository (symlinks resolved first), else it is refused in one line naming the file and the field.
- advgym's own domains check their constructor arguments against their type hints: ``true`` is not 1.0, 1 is not
  ``true``.
- ``NPY_DISABLE_CPU_FEATURES`` is set from numpy's own list of dispatch targets, which switches off every one of them
  on any CPU (a literal ``X86_V3 X86_V4`` leaves the AVX-512 kernels on where the CPU has them).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from advgym.wrappers import make_domain
from test_faults_inputs import HUMANOID, evaluate, one_error_line

from advgym.cli import main
from advgym.common.versions import numpy_dispatch_targets

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def harness(monkeypatch: pytest.MonkeyPatch) -> Any:
    """``benchmarks/`` on sys.path, as the scripts put it; the ``harness.outcome_pool`` module."""
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    from harness import outcome_pool

    return outcome_pool


def pool_meta(directory: Path, policy: Any) -> Path:
    """A pool directory whose meta.json names ``policy`` (and is otherwise a pool's)."""
    directory.mkdir(parents=True, exist_ok=True)
    meta = {"format": "advgym-outcome-pool", "format_version": 1, "env_id": "advgym/CartPole-v0", "env_kwargs": {},
            "seed": 0, "block_size": 10, "policy": policy}  # fmt: skip
    (directory / "meta.json").write_text(json.dumps(meta))
    return directory


# -- a pool's policy path stays in the repository --------------------------------------------------------------
def test_a_pool_policy_that_leaves_the_repository_is_refused_naming_the_file_and_field(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, harness: Any
) -> None:
    repo = tmp_path / "repo"
    (repo / "agents").mkdir(parents=True)
    (repo / "agents" / "model.zip").write_bytes(b"PK")
    (tmp_path / "elsewhere").mkdir()
    outside = tmp_path / "elsewhere" / "model.zip"
    outside.write_bytes(b"PK")
    (repo / "agents" / "link.zip").symlink_to(outside)
    (repo / "agents" / "same.zip").symlink_to("model.zip")
    (repo / "agents" / "loop.zip").symlink_to("loop.zip")
    monkeypatch.setattr(harness, "REPO", repo)
    meta_file = tmp_path / "pool" / "meta.json"
    for name in ("../elsewhere/model.zip", str(outside), "agents/link.zip"):
        with pytest.raises(harness.PoolFileError) as refused:
            harness.pool_policy(meta_file.parent, {"policy": name})
        line = str(refused.value)
        assert line.startswith(f"{meta_file}: policy = {name!r} resolves to {outside.resolve()}, outside the "
                               f"repository {repo}"), line  # fmt: skip
        assert "\n" not in line
    with pytest.raises(harness.PoolFileError, match=r"policy = 'agents/loop\.zip' (does not resolve|resolves to)"):
        harness.pool_policy(meta_file.parent, {"policy": "agents/loop.zip"})
    for missing in (None, 3, ""):
        with pytest.raises(harness.PoolFileError, match=f"policy = {missing!r} is not a path"):
            harness.pool_policy(meta_file.parent, {"policy": missing})
    # inside the repository: a plain path, the same path absolute, a symlink to a file inside
    assert harness.pool_policy(None, {"policy": "agents/model.zip"}) == repo / "agents" / "model.zip"
    assert harness.pool_policy(None, {"policy": str(repo / "agents" / "model.zip")}) == repo / "agents" / "model.zip"
    assert harness.pool_policy(None, {"policy": "agents/same.zip"}) == repo / "agents" / "same.zip"


def test_the_benchmarks_refuse_such_a_pool_before_loading_its_policy(
    tmp_path: Path, harness: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    """build_pool.py --reverify and replay_sensitivity.py: one line on stderr, exit 2, as every script that loads the
    agents' pools (``refused_in_one_line`` around its main); the agents' loader raises."""
    from harness.agent_pools import pool_agent_info
    from harness.outcome_pool import refused_in_one_line
    from harness.pool_builder import main as build_pool_main
    from replay_sensitivity import main as sensitivity_main

    outside = tmp_path / "model.zip"
    outside.write_bytes(b"not a zip: loading it would fail loudly")
    pool = pool_meta(tmp_path / "pool", str(outside))
    expected = f"error: {pool / 'meta.json'}: policy = {str(outside)!r} resolves to {outside}, outside the repository"
    for run in (lambda: build_pool_main(["--reverify", str(pool)]), lambda: sensitivity_main(["--pool", str(pool)])):
        code = refused_in_one_line(run)
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and err[0].startswith(expected), err
    with pytest.raises(harness.PoolFileError, match="outside the repository"):
        pool_agent_info(SimpleNamespace(directory=pool, meta=json.loads((pool / "meta.json").read_text())))
    assert "verifications" not in json.loads((pool / "meta.json").read_text())  # nothing recorded either


# -- a bool is not a number in advgym's own domains -------------------------------------------------------------
@pytest.mark.parametrize(
    ("env_id", "config", "expected"),
    [("advgym/HumanoidStand-v0", {"small_scale": True, "large_scale": True},
      "small_scale must be a number (default 0.02), got True"),
     ("advgym/HumanoidStand-v0", {"large_scale": True}, "large_scale must be a number (default 0.1), got True"),
     ("advgym/HumanoidStand-v0", {"full_observation": 1},
      "full_observation must be true or false (default False), got 1"),
     ("advgym/Synthetic-v0", {"radius": True}, "radius must be a number (default 0.0165), got True"),
     ("advgym/Synthetic-v0", {"width": True}, "width must be a number (default 0.004), got True"),
     ("advgym/Synthetic-v0", {"dim": True}, "dim must be an integer (default 2), got True"),
     ("advgym/Synthetic-v0", {"action_scales": [True, 0.5]}, "action_scales must be a list of numbers"),
     ("advgym/Synthetic-v0", {"center": [True, 0.5]}, "center must be null or a list of numbers (default None)"),
     ("advgym/Synthetic-v0", {"near": False}, "near must be null or a number (default None), got False"),
     ("advgym/CartPole-v0", {"horizon": True}, "horizon must be an integer (default 200), got True"),
     ("advgym/Highway-v0", {"collision_reward": False}, "collision_reward must be a number (default -1.0), got False"),
     ("advgym/Highway-v0", {"duration": True}, "duration must be an integer (default 20), got True"),
     ("advgym/StockLocomotion-v0", {"push_fraction": 0.5, "push_scale": True}, "push_scale must be null or a number"),
     ("advgym/StockHighway-v0", {"tailgater_fraction": True}, "tailgater_fraction must be a number (default 0.0)")],
)  # fmt: skip
def test_a_domain_refuses_a_bool_for_a_number_and_a_number_for_a_bool(
    env_id: str, config: dict[str, Any], expected: str
) -> None:
    with pytest.raises(ValueError) as refused:
        make_domain(env_id, **config)
    assert str(refused.value).startswith(f"{env_id} {expected}"), refused.value
    assert "\n" not in str(refused.value)


def test_numbers_of_either_kind_are_still_numbers() -> None:
    """An int where the hint says float, a numpy float, lists and tuples of numbers: accepted as they were."""
    env = make_domain("advgym/Synthetic-v0", radius=np.float64(0.02), width=0.004, action_scales=(1, 0.5),
                      center=[0.5, 0.5], near=1)  # fmt: skip
    assert env.unwrapped is not None
    env.close()
    env = make_domain("advgym/CartPole-v0", horizon=50, hard_fraction=0)
    env.close()


def test_the_command_line_names_the_field(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The brief's own example, through advgym-evaluate: one line, exit 2, before any episode."""
    args = evaluate(tmp_path, HUMANOID, "--env", "advgym/HumanoidStand-v0", "--env-config", '{"small_scale": true}')
    line = one_error_line(capsys, main(args))
    assert "advgym/HumanoidStand-v0 small_scale must be a number (default 0.02), got True" in line, line
    assert not (tmp_path / "out" / "episodes.jsonl").exists()


# -- numpy without SIMD dispatch means all of it, on any CPU ----------------------------------------------------
def test_numpys_own_dispatch_list_switches_every_target_off(monkeypatch: pytest.MonkeyPatch) -> None:
    """With the list the sensitivity benchmark sets, a fresh numpy dispatches to none of the targets on this CPU."""
    monkeypatch.syspath_prepend(str(BENCHMARKS))
    from replay_sensitivity import PATHS

    targets = numpy_dispatch_targets()
    assert PATHS["numpy without SIMD dispatch"] == {"NPY_DISABLE_CPU_FEATURES": " ".join(targets)}
    probe = "import json; from advgym.common.versions import build; print(json.dumps(build()['cpu']['numpy_simd']))"
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(targets)}
    child = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    assert json.loads(child.stdout) == [], child.stderr
