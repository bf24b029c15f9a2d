"""thermodepth.tracking: runs land in a real sqlite store; an unusable store warns once."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import yaml

from thermodepth import tracking
from thermodepth.tracking import TrackingWarning


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    # DVC sets DVC_ROOT when the suite runs inside a stage; the user may have a tracking URI set.
    for var in ("MLFLOW_TRACKING_URI", "DVC_ROOT", "DVC_EXP_NAME", "THERMODEPTH_TRACKING"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")


@pytest.fixture
def project(tmp_path: Path) -> Path:
    root = tmp_path / "proj"
    (root / "sub" / "dir").mkdir(parents=True)
    (root / "dvc.yaml").write_text("stages: {}\n")
    return root


def _client(root: Path):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=f"sqlite:///{root / 'mlflow.db'}")


def _tracking_warnings(record: list[warnings.WarningMessage]) -> list[str]:
    return [str(w.message) for w in record if issubclass(w.category, TrackingWarning)]


@pytest.mark.slow
def test_run_lands_in_sqlite_store_and_reads_back(
    project: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(project / "sub" / "dir")  # root is found upward from cwd
    artifact = project / "sub" / "result.json"
    artifact.write_text('{"abs_rel": 0.1}\n')
    params = {"train": {"lr": 1e-4, "epochs": 3, "scales": [1, 2], "flip": True}, "seed": 0}
    with warnings.catch_warnings():
        warnings.simplefilter("error", TrackingWarning)
        tags = {"stage": "train@indoor", "dvc.lock": None}
        with tracking.start_run("train_indoor", "r1", tags=tags) as run:
            run.log_params(params)
            for step in range(3):
                run.log_metrics({"loss": 1.0 / (step + 1), "ate": 0.5 * step}, step=step)
            run.log_metrics({"final": 2.5})
            run.set_tags({"extra": 7, "unset": None})
            run.log_artifact(artifact)
            run_id = run.run_id
    assert run_id is not None
    assert (project / "mlflow.db").is_file()

    client = _client(project)
    got = client.get_run(run_id)
    assert got.info.status == "FINISHED"
    assert got.info.run_name == "r1"
    assert client.get_experiment(got.info.experiment_id).name == "train_indoor"
    assert got.data.params == {
        "train.lr": "0.0001",
        "train.epochs": "3",
        "train.scales": "[1, 2]",
        "train.flip": "true",
        "seed": "0",
    }
    assert got.data.tags["stage"] == "train@indoor"
    assert got.data.tags["extra"] == "7"
    assert "dvc.lock" not in got.data.tags and "unset" not in got.data.tags
    assert got.data.tags["thermodepth.project_root"] == str(project.resolve())
    history = client.get_metric_history(run_id, "loss")
    assert sorted((m.step, m.value) for m in history) == [(0, 1.0), (1, 0.5), (2, 1.0 / 3.0)]
    assert [(m.step, m.value) for m in client.get_metric_history(run_id, "final")] == [(0, 2.5)]
    assert [a.path for a in client.list_artifacts(run_id)] == ["result.json"]
    # artifacts live under the project (absolute), not under the cwd's ./mlruns
    stored = list((project / "mlartifacts").rglob("result.json"))
    assert len(stored) == 1 and stored[0].read_text() == artifact.read_text()
    assert not (project / "sub" / "dir" / "mlruns").exists()


@pytest.mark.slow
def test_many_params_are_batched_and_long_values_truncated(project: Path) -> None:
    params = {f"p{i:03d}": i for i in range(250)}  # > 100 per log_batch
    params["long"] = "x" * 7000
    with (
        pytest.warns(TrackingWarning, match="truncated") as record,
        tracking.start_run("exp", "many", project_root=project) as run,
    ):
        run.log_params(params)
        run_id = run.run_id
    assert len(_tracking_warnings(record)) == 1
    logged = _client(project).get_run(run_id).data.params
    assert len(logged) == 251
    assert logged["p249"] == "249"
    assert len(logged["long"]) == tracking.MAX_PARAM_VALUE_LENGTH


@pytest.mark.slow
def test_failed_stage_marks_run_failed_and_reraises(project: Path) -> None:
    with (
        pytest.raises(RuntimeError, match="boom"),
        tracking.start_run("exp", "bad", project_root=project) as run,
    ):
        run_id = run.run_id
        raise RuntimeError("boom")
    assert _client(project).get_run(run_id).info.status == "FAILED"


@pytest.mark.slow
def test_a_stop_on_purpose_marks_run_killed_not_failed(project: Path) -> None:
    """Ctrl-C, and a stage's own stop (``pipeline/train.py --time-limit``), end KILLED.
    (One test, one store: MLflow keeps an engine per URI, and pytest reuses a passed test's
    temporary path.)"""
    for stop in (KeyboardInterrupt, tracking.Interrupted):
        with pytest.raises(stop), tracking.start_run("exp", "stop", project_root=project) as run:
            run_id = run.run_id
            raise stop("time limit")
        assert _client(project).get_run(run_id).info.status == "KILLED", stop


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("kind", ["scheme", "path_under_file", "unreachable"])
@pytest.mark.slow
def test_bad_uri_warns_once_and_stage_completes(
    kind: str, project: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    uri = {
        "scheme": "nosuchscheme://nowhere",
        "path_under_file": f"sqlite:///{blocker}/mlflow.db",
        "unreachable": f"http://127.0.0.1:{_closed_port()}",
    }[kind]
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    artifact = tmp_path / "m.json"
    artifact.write_text("{}")
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        with tracking.start_run("exp", "r", project_root=project) as run:
            run.log_params({"a": 1})
            run.log_metrics({"m": 1.0}, step=1)
            run.set_tags({"t": "v"})
            run.log_artifact(artifact)
            completed = True
    messages = _tracking_warnings(record)
    assert completed
    assert len(messages) == 1, messages
    assert "\n" not in messages[0] and uri in messages[0]
    assert run.run_id is None and not run.enabled
    assert not (project / "mlflow.db").exists()


@pytest.mark.parametrize("how", ["readonly_uri", "chmod"])
@pytest.mark.slow
def test_read_only_store_warns_once(
    how: str, project: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # MLflow creates the "parent directory" of a sqlite URI's path; for "file:/abs/..." that is
    # a relative "file:" folder in the cwd, so keep the cwd inside tmp_path.
    monkeypatch.chdir(tmp_path)
    db = project / "mlflow.db"
    with tracking.start_run("exp", "first", project_root=project) as run:  # tables + experiment
        run.log_metrics({"m": 1.0})
    if how == "chmod":
        if os.geteuid() == 0:
            pytest.skip("root ignores file permissions; the readonly_uri case covers this")
        db.chmod(0o444)
        project.chmod(0o555)  # sqlite needs the directory for its journal
    uri = f"sqlite:///file:{db}?mode=ro&uri=true" if how == "readonly_uri" else None
    env = {"MLFLOW_TRACKING_URI": uri} if uri else {}
    before = db.read_bytes()
    try:
        with (
            pytest.MonkeyPatch.context() as mp,
            warnings.catch_warnings(record=True) as record,
        ):
            warnings.simplefilter("always")
            for k, v in env.items():
                mp.setenv(k, v)
            with tracking.start_run("exp", "second", project_root=project) as run:
                run.log_params({"a": 1})
                run.log_metrics({"m": 2.0}, step=3)
    finally:
        project.chmod(0o755)
        db.chmod(0o644)
    (message,) = _tracking_warnings(record)
    # the cause, not SQLAlchemy's autoflush advice that heads the wrapping exception's text
    assert "readonly database" in message and "autoflush" not in message, message
    assert run.run_id is None
    assert db.read_bytes() == before
    runs = _client(project).search_runs(
        [_client(project).get_experiment_by_name("exp").experiment_id]
    )
    assert [r.info.run_name for r in runs] == ["first"]


def _training_run(project: Path, sha: str, fail: bool = False) -> str:
    """A training run tagged as the writer of ``best_depth.pt`` with content hash ``sha``."""
    tags = {tracking.checkpoint_tag("best_depth"): sha}
    run_id = None
    with (
        contextlib.suppress(RuntimeError),
        tracking.start_run("train_indoor", "train", project, tags) as run,
    ):
        run_id = run.run_id
        if fail:
            raise RuntimeError("killed")
    time.sleep(0.01)  # distinct start times (milliseconds)
    assert run_id is not None
    return run_id


@pytest.mark.slow
def test_eval_run_finds_the_training_run_by_checkpoint_hash(
    project: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """log_eval_run links to the run tagged with the evaluated checkpoint's sha256: the newest
    finished one when several wrote the same bytes; unlinked, saying so in one line, when none
    did (a run id stored in an older checkpoint is the fallback)."""
    sha, other = "a" * 64, "b" * 64
    older = _training_run(project, sha)
    newer = _training_run(project, sha)
    _training_run(project, sha, fail=True)  # newest, but FAILED
    other_run = _training_run(project, other)

    def log(name: str, digest: str, stored: str | None = None) -> str | None:
        return tracking.log_eval_run("indoor", "eval_depth", {}, {"m": 1.0}, [], name, digest,
                                     stored, project)  # fmt: skip

    assert log("best_depth", sha) == newer
    assert "3 training runs wrote these bytes of best_depth.pt" in capsys.readouterr().out
    assert log("best_depth", other) == other_run
    assert capsys.readouterr().out == ""  # one match: nothing to say
    assert log("best_pose", sha) is None  # another file's tag: no match
    line = capsys.readouterr().out
    assert line.count("\n") == 1 and "no training run in sqlite:///" in line
    assert "wrote best_pose.pt (sha256 aaaaaaaaaaaa); eval run not linked" in line
    assert log("best_pose", sha, stored=older) == older  # an older checkpoint's run id
    client = _client(project)
    exp = client.get_experiment_by_name("train_indoor")
    evals = client.search_runs([exp.experiment_id], "tags.stage = 'eval_depth'",
                               order_by=["attributes.start_time ASC"])  # fmt: skip
    linked = [newer, other_run, None, older]
    assert [r.data.tags.get(tracking.TAG_TRAIN_RUN) for r in evals] == linked
    assert [r.data.tags.get(tracking.TAG_PARENT_RUN) for r in evals] == linked
    assert {r.data.tags[tracking.TAG_EVALUATED_SHA256] for r in evals} == {sha, other}
    # an eval run's own hash tag is another key: it is never taken for a training run
    assert all(tracking.checkpoint_tag("best_depth") not in r.data.tags for r in evals)


def test_switch_off_is_silent_noop(project: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("THERMODEPTH_TRACKING", "off")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with tracking.start_run("exp", "r", project_root=project) as run:
            run.log_params({"a": 1})
            run.log_metrics({"m": 1.0})
    assert run.run_id is None
    assert not (project / "mlflow.db").exists()


def test_project_root_resolution(project: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert tracking.find_project_root(project / "sub" / "dir") == project.resolve()
    # a DVC experiment executor's copy of the repo lives in <project>/.dvc/tmp/exps/<tmp>/
    executor = project / ".dvc" / "tmp" / "exps" / "tmpabc"
    (executor / "sub").mkdir(parents=True)
    (executor / "dvc.yaml").write_text("stages: {}\n")
    assert tracking.find_project_root(executor / "sub") == project.resolve()
    # without dvc.yaml anywhere above: the start directory itself
    lone = project.parent / "lone"
    lone.mkdir()
    assert tracking.find_project_root(lone) == lone.resolve()
    # DVC_ROOT (set by dvc for stage commands, the parent repo for queued experiments) wins
    monkeypatch.setenv("DVC_ROOT", str(project))
    assert tracking.find_project_root(lone) == project.resolve()


def test_default_uri_is_absolute_and_env_overrides(
    project: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(project)
    uri = tracking.default_tracking_uri(Path("."))
    assert uri == "sqlite:///" + str(project.resolve() / "mlflow.db")
    assert uri.startswith("sqlite:////")  # four slashes = absolute path
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "http://example:5000")
    assert tracking.default_tracking_uri(project) == "http://example:5000"


def _write_lock(root: Path, deps: list[dict], outs: list[dict] | None = None) -> None:
    lock = {
        "schema": "2.0",
        "stages": {
            "map@indoor": {"cmd": "python x.py", "deps": deps, "outs": outs or []},
            "other": {"cmd": "y", "deps": [{"path": "y.py", "md5": "0" * 32, "size": 1}]},
        },
    }
    (root / "dvc.lock").write_text(yaml.safe_dump(lock))


def test_dvc_lock_hash_tracks_deps_only(project: Path) -> None:
    deps = [
        {"path": "pipeline/map_groups.py", "hash": "md5", "md5": "a" * 32, "size": 10},
        {"path": "data/processed", "hash": "md5", "md5": "b" * 32 + ".dir", "nfiles": 4},
    ]
    assert tracking.dvc_lock_hash(project, "map@indoor") is None  # no dvc.lock yet
    _write_lock(project, deps)
    h = tracking.dvc_lock_hash(project, "map@indoor")
    assert h is not None and len(h) == 64
    assert tracking.dvc_lock_hash(project, "other") != h
    assert tracking.dvc_lock_hash(project, "missing") is None
    _write_lock(project, list(reversed(deps)), outs=[{"path": "o", "md5": "c" * 32}])
    assert tracking.dvc_lock_hash(project, "map@indoor") == h  # order and outs do not matter
    changed = [dict(deps[0]), deps[1]]
    changed[0]["md5"] = "d" * 32
    _write_lock(project, changed)
    assert tracking.dvc_lock_hash(project, "map@indoor") != h
    (project / "dvc.lock").write_text("stages: [unbalanced\n")
    assert tracking.dvc_lock_hash(project, "map@indoor") is None


def test_git_commit(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))
    repo = tmp_path / "repo"
    repo.mkdir()
    assert tracking.git_commit(repo) is None  # not a repository
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-c", "commit.gpgsign=false"]
    subprocess.run([*git, "init", "-q", "-b", "main"], cwd=repo, check=True)
    (repo / "f").write_text("x")
    subprocess.run([*git, "add", "f"], cwd=repo, check=True)
    subprocess.run([*git, "commit", "-q", "-m", "m"], cwd=repo, check=True)
    expected = (repo / ".git" / "refs" / "heads" / "main").read_text().strip()
    assert tracking.git_commit(repo) == expected
    # an image's project copy is no repository: its build revision stands in; git wins
    monkeypatch.setenv("THERMODEPTH_REVISION", "abc123")
    assert tracking.source_commit(tmp_path / "not_a_repo") == "abc123"
    assert tracking.source_commit(repo) == expected
    monkeypatch.delenv("THERMODEPTH_REVISION")
    assert tracking.source_commit(tmp_path / "not_a_repo") is None


def test_import_does_not_import_mlflow() -> None:
    code = "import sys, thermodepth.tracking; print(json.dumps('mlflow' in sys.modules))"
    out = subprocess.run(
        [sys.executable, "-c", "import json; " + code],
        capture_output=True,
        text=True,
        check=True,
    )
    assert json.loads(out.stdout) is False
