"""The faults advgym survives, each injected for real: corrupt files, killed processes, busy directories.

Read this file as the list. Each test breaks something the way it breaks in the field (bytes
overwritten inside a zip, a file cut short, a worker process SIGKILLed, a second evaluation started
into the same output directory) and asserts what the user then sees: one line naming the problem
and what to do, a documented exit code (2: bad input; 3: workers lost, run the same command again
to resume; 130: interrupted), no traceback and no work lost.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from advgym import AVFDataCallback, AVFTrainer, FailureDataset, make_training_env
from advgym.cli import main

ENV_ID = "advgym/Synthetic-v0"
# One-step episodes with a known p ≈ 0.126 (see test_cli.SYNTHETIC): evaluations cost next to nothing.
SYNTHETIC = {"radius": 0.2, "width": 0.005, "action_scales": [1.0, 1.0]}


def train_synthetic_run(run: Path) -> Path:
    """Fill ``run`` as a Synthetic-v0 run directory (dataset, two checkpoints, model.zip) and a fitted AVF ``avf/``."""
    torch.set_num_threads(1)
    env = make_training_env(ENV_ID, n_envs=8, seed=0, env_kwargs=SYNTHETIC)
    model = PPO("MlpPolicy", env, n_steps=32, batch_size=256, n_epochs=1, seed=0, device="cpu",
                policy_kwargs={"net_arch": [8]})  # fmt: skip
    model.learn(2048, callback=AVFDataCallback(run, checkpoint_freq=1024))
    model.save(run / "model.zip")
    AVFTrainer("mlp", max_steps=300, seed=0).fit(FailureDataset.load(run / "dataset")).save(run / "avf")
    return run


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A Synthetic-v0 run directory (dataset, two checkpoints, model.zip) and a fitted AVF in ``avf/`` (≈ 5 s)."""
    return train_synthetic_run(tmp_path_factory.mktemp("synthetic-run"))


def copy_run(run: Path, to: Path) -> Path:
    """A copy of the run directory, for a test to break (without the AVF cache other tests filled)."""
    shutil.copytree(run, to, ignore=shutil.ignore_patterns("avf-cache"))
    return to


def evaluate_args(policy: Path, out: Path, *more: str) -> list[str]:
    return ["--policy", str(policy), "--episodes", "20", "--workers", "1", "--no-progress", "--out", str(out), *more]


def one_error_line(capsys: pytest.CaptureFixture[str], code: int, expected_code: int = 2) -> str:
    """The single stderr line of a failed ``advgym-evaluate``; asserts the exit code and that there is no traceback."""
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert code == expected_code, err
    assert len(lines) == 1 and lines[0].startswith("advgym-evaluate: error: "), err
    return lines[0]


# -- corrupt policy files --------------------------------------------------------------------------
def entry_offset(path: Path, name: str) -> tuple[int, int]:
    """(offset in the file of the bytes of entry ``name``, its size): SB3 stores its entries uncompressed."""
    with zipfile.ZipFile(path) as archive:
        info = archive.getinfo(name)
    assert info.compress_type == zipfile.ZIP_STORED
    with open(path, "rb") as f:
        f.seek(info.header_offset + 26)
        name_length, extra_length = np.frombuffer(f.read(4), dtype="<u2")
    return info.header_offset + 30 + int(name_length) + int(extra_length), info.file_size


@pytest.mark.parametrize("entry", ["data", "policy.pth"])
def test_a_zip_with_a_bad_crc_is_one_line(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], entry: str
) -> None:
    """Bytes overwritten inside an entry, the file's size intact: zipfile raises BadZipFile on reading it."""
    policy = tmp_path / "model.zip"
    shutil.copy(run / "model.zip", policy)
    start, size = entry_offset(policy, entry)
    with open(policy, "r+b") as f:
        f.seek(start + size // 2)
        f.write(b"\x00\xff" * 4)
    line = one_error_line(capsys, main(evaluate_args(policy, tmp_path / "out", "--env", ENV_ID)))
    assert "corrupt or truncated" in line and repr(entry) in line and "save or copy the model again" in line


def test_a_truncated_zip_says_truncated_not_not_a_model(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Cut just after the end of an inner zip (SB3's .pth entries are zips): zipfile then finds that one."""
    data = (run / "model.zip").read_bytes()
    ends = [i for i in range(len(data) - 3) if data[i : i + 4] == b"PK\x05\x06"]  # end-of-directory records
    assert len(ends) >= 2  # the inner ones, then the model's own
    for cut in (ends[-2] + 22 + 100, len(data) // 2, 100):
        policy = tmp_path / f"cut-{cut}.zip"
        policy.write_bytes(data[:cut])
        line = one_error_line(capsys, main(evaluate_args(policy, tmp_path / "out", "--env", ENV_ID)))
        assert "truncated" in line and "'data' entry" not in line, line


# -- corrupt data files ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("field", "value"),
    [("env_config", [1, 2]), ("env_id", 7), ("initial_condition_names", ["x0", 1]), ("theta_names", "progress"),
     ("total_timesteps", "2048"), ("total_timesteps", -1), ("versions", [])],
)  # fmt: skip
def test_dataset_meta_with_a_field_of_the_wrong_type_is_one_line(
    run: Path, tmp_path: Path, field: str, value: object, capsys: pytest.CaptureFixture[str]
) -> None:
    copy = copy_run(run, tmp_path / "run")
    meta_path = copy / "dataset" / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta[field] = value
    meta_path.write_text(json.dumps(meta))
    line = one_error_line(capsys, main(evaluate_args(copy / "model.zip", tmp_path / "out")))
    assert str(meta_path) in line and repr(field) in line and repr(value) in line


def test_avf_json_weights_outside_the_avf_directory_are_refused(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """An avf.json naming '../elsewhere/weights.safetensors' must not load (or read) a file outside its directory."""
    avf = tmp_path / "avf"
    shutil.copytree(run / "avf", avf)
    (tmp_path / "elsewhere").mkdir()
    (avf / "weights.safetensors").rename(tmp_path / "elsewhere" / "weights.safetensors")
    meta = json.loads((avf / "avf.json").read_text())
    for name in ("../elsewhere/weights.safetensors", str(tmp_path / "elsewhere" / "weights.safetensors"), ".."):
        (avf / "avf.json").write_text(json.dumps({**meta, "weights": name}))
        line = one_error_line(capsys, main(evaluate_args(run / "model.zip", tmp_path / "out", "--avf", str(avf))))
        assert '"weights" must be a file name' in line and repr(name) in line


def test_checkpoint_index_entries_outside_the_run_are_refused(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--mode select loads (so unpickles) every zip index.json lists: '../../other/model.zip' must not be one."""
    copy = copy_run(run, tmp_path / "run")
    (tmp_path / "other").mkdir()
    shutil.copy(run / "model.zip", tmp_path / "other" / "model.zip")
    index = copy / "checkpoints" / "index.json"
    entries = json.loads(index.read_text())
    entries[0]["path"] = "../../other/model.zip"
    index.write_text(json.dumps(entries))
    args = evaluate_args(copy / "model.zip", tmp_path / "out", "--mode", "select", "--avf", str(run / "avf"))
    line = one_error_line(capsys, main(args))
    assert "must be a file name in the index's directory" in line and "../../other/model.zip" in line


def test_an_avf_with_a_nan_in_its_normalisation_is_one_line(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    avf = tmp_path / "avf"
    shutil.copytree(run / "avf", avf)
    meta = json.loads((avf / "avf.json").read_text())
    meta["normalisation"]["mean"][0] = float("nan")
    (avf / "avf.json").write_text(json.dumps(meta))  # json writes NaN, and reads it back
    line = one_error_line(capsys, main(evaluate_args(run / "model.zip", tmp_path / "out", "--avf", str(avf))))
    assert "finite" in line and str(avf / "avf.json") in line  # and no numpy RuntimeWarning line before it


# -- permissions and read-only places --------------------------------------------------------------
@pytest.fixture
def umask(request: pytest.FixtureRequest) -> Iterator[int]:
    """Run the test under the umask ``request.param``, restoring the process's own afterwards."""
    previous = os.umask(request.param)
    yield request.param
    os.umask(previous)


def modes(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mode & 0o777 for p in root.rglob("*")}


@pytest.mark.parametrize("umask", [0o022, 0o002], indirect=True)
def test_files_and_directories_are_written_as_the_umask_says(run: Path, tmp_path: Path, umask: int) -> None:
    """tempfile makes files 0o600 and directories 0o700: data written through it was unreadable by the group."""
    from advgym.avf.cache import load_or_fit_avf
    from advgym.data.checkpoints import read_index, write_index

    data = FailureDataset.load(run / "dataset")
    data.save(tmp_path / "dataset")  # meta.json and a shard
    write_index(tmp_path / "checkpoints", read_index(run / "checkpoints"))
    load_or_fit_avf(tmp_path / "dataset", data, AVFTrainer("mlp", max_steps=20, eval_every=10, seed=0),
                    cache_root=tmp_path / "avf-cache")  # fmt: skip
    # An evaluation: avf/, avf-data.json, episodes.jsonl and the report.
    assert main(evaluate_args(run / "model.zip", tmp_path / "out", "--avf", str(run / "avf"), "--mode", "search")) == 0
    found = modes(tmp_path)
    assert {"dataset/meta.json", "checkpoints/index.json", "out/avf-data.json", "out/avf/weights.safetensors"} <= set(
        found
    )
    assert any(name.startswith("avf-cache/") and name.endswith("weights.safetensors") for name in found)
    wrong = {name: oct(mode) for name, mode in found.items()
             if mode != (0o777 if (tmp_path / name).is_dir() else 0o666) & ~umask}  # fmt: skip
    assert not wrong, f"not as umask {umask:o} says: {wrong}"


def block(path: Path) -> None:
    """Make ``path`` impossible to create as a directory, even for root: a file stands where it would go."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("in the way\n")


@pytest.mark.parametrize("how", ["read-only", "blocked"])
def test_an_unwritable_avf_cache_warns_and_the_evaluation_goes_on(
    run: Path, tmp_path: Path, how: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The run directory and the home cache both unwritable, --out writable: fit, warn once, evaluate."""
    copy = copy_run(run, tmp_path / "run")
    if how == "read-only":
        if os.geteuid() == 0:
            pytest.skip("root writes into read-only directories; the 'blocked' case covers it")
        home = tmp_path / "home"
        home.mkdir()
        for directory in (copy, home):
            directory.chmod(0o555)
        monkeypatch.setenv("XDG_CACHE_HOME", str(home / ".cache"))
    else:
        block(copy / "avf-cache")
        block(tmp_path / "home")
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "home" / ".cache"))
    try:
        code = main(evaluate_args(copy / "model.zip", tmp_path / "out", "--mode", "search"))
    finally:
        copy.chmod(0o755)
    err = capsys.readouterr().err
    assert code == 0, err
    assert "cannot cache the fitted AVF" in err and "going on without the cache" in err
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["avf"]["source"] == "fitted" and report["avf"]["path"] is None


# -- misleading messages ---------------------------------------------------------------------------
def test_bad_numbers_and_paths_get_messages_about_themselves(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = evaluate_args(run / "model.zip", tmp_path / "out", "--avf", str(run / "avf"))
    for alpha in ("inf", "nan", "-inf"):
        line = one_error_line(capsys, main([*args, f"--alpha={alpha}"]))
        assert "--alpha" in line and "finite positive number" in line and "floor" not in line
    line = one_error_line(capsys, main([*args, "--data", str(run / "dataset" / "meta.json")]))
    assert "is a file" in line and str(run / "dataset") in line and "does not exist" not in line
    assert not (tmp_path / "out").exists()
    block(tmp_path / "file")
    for out in (tmp_path / "file", tmp_path / "file" / "out"):
        line = one_error_line(capsys, main([*args, "--out", str(out)]))
        assert f"cannot make the output directory {out}: {tmp_path / 'file'} is a file" in line


def test_ctrl_c_before_the_first_episode_points_to_no_missing_file(
    run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from advgym.avf.trainer import AVFTrainer as Trainer

    def interrupted_fit(*_: object, **__: object) -> None:
        raise KeyboardInterrupt  # Ctrl-C while the AVF is being fitted

    monkeypatch.setattr(Trainer, "fit", interrupted_fit)
    copy = copy_run(run, tmp_path / "run")
    assert main(evaluate_args(copy / "model.zip", tmp_path / "out")) == 130
    err = capsys.readouterr().err
    assert (
        "no episode had finished yet" in err and "episodes.jsonl" not in err and "run the same command" in err.lower()
    )
    assert not (tmp_path / "out").exists()  # nothing was written there: the directory it created is gone again


# -- concurrent runs -------------------------------------------------------------------------------
def evaluate_process(args: list[str]) -> subprocess.Popen[str]:
    """``advgym-evaluate args`` in a new process (its own session, so its worker processes can be found)."""
    return subprocess.Popen([sys.executable, "-m", "advgym.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)  # fmt: skip


def wait_for(condition: object, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():  # type: ignore[operator]
        assert time.monotonic() < deadline, f"timed out after {timeout} s waiting for {what}"
        time.sleep(0.1)


def test_a_second_evaluation_into_the_same_out_is_refused(
    run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Two evaluations into one directory each ran every episode and doubled the log; now the second is refused."""
    out = tmp_path / "out"
    first = evaluate_process(evaluate_args(run / "model.zip", out, "--avf", str(run / "avf"), "--mode", "estimate",
                                           "--episodes", "1000000"))  # fmt: skip
    try:
        lock = out / ".lock"
        wait_for(lambda: lock.is_file() and lock.read_text().strip() == str(first.pid), 120, "the first to lock")
        line = one_error_line(capsys, main(evaluate_args(run / "model.zip", out, "--avf", str(run / "avf"))))
        assert f"another evaluation (process {first.pid}) is writing to {out}" in line and "--out" in line
        os.kill(first.pid, signal.SIGKILL)  # the kernel releases a dead process's lock: no stale lock
        first.wait(timeout=60)
    finally:
        first.kill()
        first.communicate()
    assert main(evaluate_args(run / "model.zip", out, "--avf", str(run / "avf"), "--mode", "search")) == 0
    assert not (out / ".lock").exists()  # a finished evaluation leaves no lock file behind


# -- killed processes ------------------------------------------------------------------------------
def test_a_killed_worker_is_one_line_exit_3_and_the_rerun_resumes(
    run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """SIGKILL of a real rollout worker mid-phase: it was a 76-line traceback, exit 1, 'episodes 0..0'."""
    from advgym.engine.episode_log import EpisodeLog
    from advgym.engine.rollout import ProcessBackend

    backends: list[ProcessBackend] = []
    submit, append = ProcessBackend.submit, EpisodeLog.append

    def recording_submit(self: ProcessBackend, tasks: list) -> object:
        backends.append(self)
        return submit(self, tasks)

    def append_then_kill(self: EpisodeLog, *args: object, **kwargs: object) -> None:
        append(self, *args, **kwargs)  # type: ignore[arg-type]
        if len(self) == 5:
            os.kill(backends[-1].worker_pids()[0], signal.SIGKILL)

    monkeypatch.setattr(ProcessBackend, "submit", recording_submit)
    monkeypatch.setattr(EpisodeLog, "append", append_then_kill)
    out = tmp_path / "out"
    args = evaluate_args(run / "model.zip", out, "--avf", str(run / "avf"), "--mode", "estimate", "--episodes", "2000")
    args[args.index("--workers") + 1] = "2"
    code = main(args)
    err = capsys.readouterr().err
    assert code == 3, err
    (line,) = err.strip().splitlines()
    assert line.startswith("advgym-evaluate: error: a rollout worker process died (killed by SIGKILL")
    first, last = (int(n) for n in line.split(" while running episodes ")[1].split(" ")[0].split(".."))
    assert 6 <= first <= last <= 2000 and " of estimate/avf" in line  # the phase's own episode numbers
    logged = [json.loads(entry) for entry in (out / "episodes.jsonl").read_text().splitlines()]
    assert f"the {len(logged)} finished episodes are saved" in line and "run the same command again" in line
    assert line.endswith("--out " + str(out) + " --mode estimate --episodes 2000") or str(out) in line
    assert max(e["episode"] for e in logged) < first  # nothing at or after the lost episodes was logged
    # Run again, as it says: the logged episodes are not run again.
    monkeypatch.setattr(EpisodeLog, "append", append)
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["episodes"]["resumed_from_log"] == len(logged) and report["estimates"]["avf"]["episodes"] == 2000
    keys = [(e["initial_condition"], e["seed"]) for e in map(json.loads, (out / "episodes.jsonl").open())]
    assert len(keys) == len({(tuple(x), s) for x, s in keys})  # no episode logged twice


def descendants(pid: int) -> set[int]:
    """Every process below ``pid`` (read from /proc): its children, theirs, and so on."""
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                parents[int(entry.name)] = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def running(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


ENGINE_FOREVER = """
import sys
import numpy as np
from advgym.engine.rollout import RolloutEngine
from advgym.wrappers.synthetic import ConstantActionPolicy

with RolloutEngine(ConstantActionPolicy(0), "advgym/Synthetic-v0", workers=2, progress=False, chunk_size=1) as engine:
    xs, seeds = np.full((200, 2), 0.5), np.arange(200)
    list(engine.run(xs, seeds))
    print(*engine.backend.worker_pids(), flush=True)
    while True:
        list(engine.run(xs, seeds))
"""


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process tree from /proc")
def test_sigkill_of_the_main_process_leaves_no_orphans() -> None:
    """Its workers, fork server and resource tracker stayed alive (≈ 1 GB each killed run, 13 minutes later)."""
    parent = subprocess.Popen([sys.executable, "-c", ENGINE_FOREVER], stdout=subprocess.PIPE, text=True)
    children: set[int] = set()
    try:
        assert parent.stdout is not None
        workers = {int(pid) for pid in parent.stdout.readline().split()}
        children = descendants(parent.pid)
        assert len(workers) == 2 and workers <= children and len(children) >= 4  # + fork server, resource tracker
        parent.kill()
        parent.wait(timeout=30)
        wait_for(lambda: not any(running(pid) for pid in children), 10, "the workers to exit")
    finally:
        parent.kill()
        for pid in children:  # leave nothing behind, even when the test fails
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


# -- Ray -------------------------------------------------------------------------------------------
class FakeRay:
    """Just enough of ``ray`` to start an instance that fails ``failures`` times, and to build a backend."""

    def __init__(self, failures: int, cpus: int = 7) -> None:
        self.failures, self.cpus, self.inits, self.shutdowns, self.initialized = failures, cpus, 0, 0, False

    def is_initialized(self) -> bool:
        return self.initialized

    def init(self, **kwargs: object) -> None:
        self.inits += 1
        if self.inits <= self.failures:  # what ray.init raised under load (ray/_private/node.py)
            raise Exception("The current node timed out during startup. This could happen because some of the "
                            "raylet failed to startup or the GCS has become overloaded.")  # fmt: skip
        self.initialized = True

    def shutdown(self) -> None:
        self.shutdowns += 1

    def cluster_resources(self) -> dict[str, float]:
        return {"CPU": float(self.cpus)}

    def put(self, value: object) -> object:
        return value

    def remote(self, **kwargs: object) -> object:
        return lambda cls: cls


def test_a_raylet_that_misses_its_start_up_deadline_is_retried_once(monkeypatch: pytest.MonkeyPatch) -> None:
    from advgym.wrappers.synthetic import ConstantActionPolicy

    from advgym.engine import ray_backend
    from advgym.engine.rollout import RolloutEngine

    ray = FakeRay(failures=1, cpus=7)
    monkeypatch.setattr(ray_backend, "_import_ray", lambda: ray)
    with pytest.warns(RuntimeWarning, match="trying once more"):
        engine = RolloutEngine(ConstantActionPolicy(0), ENV_ID, backend="ray", progress=False)
    assert (ray.inits, ray.shutdowns) == (2, 1)
    assert engine.workers == 7 != os.cpu_count()  # workers=None with Ray: the cluster's CPUs, not this machine's


def test_a_ray_that_does_not_start_is_one_line_exit_3(
    run: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from advgym.engine import ray_backend

    monkeypatch.setattr(ray_backend, "_import_ray", lambda: FakeRay(failures=2))
    args = evaluate_args(run / "model.zip", tmp_path / "out", "--avf", str(run / "avf"), "--backend", "ray")
    code = main(args)
    err = capsys.readouterr().err
    assert code == 3, err
    line = err.strip().splitlines()[-1]  # after the one-line warning of the first attempt
    assert line.startswith("advgym-evaluate: error: Ray could not start a local instance (2 attempts")
    assert "timed out during startup" in line and "ray start --head" in line and "run the same command again" in line
    assert len(err.strip().splitlines()) == 2 and "warning: Ray did not start" in err
