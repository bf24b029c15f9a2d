"""The depth network as an MLflow model: logged, registered as thermodepth-<scene>@best, loaded
from the registry and served over HTTP, predicting what ``thermodepth infer`` predicts; eval runs
linked to their training run."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from conftest import fixture_thermal, tiny_train_params
from hardening_helpers import save_test_checkpoint
from thermodepth import cli, tracking

# Every test here needs the MLflow store of the module fixture (a model logged and registered).
pytestmark = pytest.mark.slow

SCENE = "indoor"
H, W = 40, 56  # "processed" frames; the model runs at 48x64 (tiny_train_params)


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A random-initialised checkpoint logged and registered in a fresh sqlite store."""
    root = tmp_path_factory.mktemp("serving")
    (root / "dvc.yaml").write_text("stages: {}\n")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    params = tiny_train_params(batch_size=1, epoch_size=1, num_val_images=0)
    ckpt = save_test_checkpoint(root / "best_depth.pt", params, seed=0)
    rng = np.random.default_rng(0)
    frames = np.stack([fixture_thermal(H, W, rng) for _ in range(3)])
    with pytest.MonkeyPatch.context() as mp:
        for var in ("DVC_ROOT", "THERMODEPTH_TRACKING"):
            mp.delenv(var, raising=False)
        mp.setenv("MLFLOW_TRACKING_URI", uri)
        mp.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
        with tracking.start_run(f"train_{SCENE}", "train", project_root=root) as run:
            model_uri = run.log_depth_model(ckpt, SCENE, frames[:1])
            run_id = run.run_id
    return {"root": root, "uri": uri, "ckpt": ckpt, "frames": frames, "model_uri": model_uri,
            "run_id": run_id}  # fmt: skip


@pytest.fixture(scope="module")
def infer_depth(store: dict, tmp_path_factory: pytest.TempPathFactory) -> np.ndarray:
    """``thermodepth infer`` on the frames, as the CLI writes them at the model's resolution
    (the pyfunc model's output contract; infer's default is the input's resolution)."""
    out = tmp_path_factory.mktemp("infer")
    stack = out / "frames.npy"
    np.save(stack, store["frames"])
    argv = ["infer", "--checkpoint", str(store["ckpt"]), "--input", str(stack)]
    argv += ["--resolution", "model"]
    assert cli.main([*argv, "--output", str(out / "depth"), "--device", "cpu"]) == 0
    return np.stack([np.load(p) for p in sorted((out / "depth").glob("*.npy"))])


def test_model_is_registered_with_alias_best(store: dict) -> None:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=store["uri"], registry_uri=store["uri"])
    name = f"thermodepth-{SCENE}"
    assert store["model_uri"] == f"models:/{name}/1"
    version = client.get_model_version_by_alias(name, "best")
    assert str(version.version) == "1" and version.run_id == store["run_id"]


def test_logging_the_model_leaves_no_pinned_tracking_uri(
    store: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # log_depth_model switches MLflow's process-wide URI; afterwards the environment variable
    # must decide again (it once stayed pinned, and a later registry lookup read another store).
    import mlflow

    other = f"sqlite:///{tmp_path / 'other.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", other)
    assert mlflow.get_tracking_uri() == other


def test_registry_model_predicts_what_infer_writes(
    store: dict, infer_depth: np.ndarray, monkeypatch: pytest.MonkeyPatch
) -> None:
    import mlflow

    monkeypatch.setenv("MLFLOW_TRACKING_URI", store["uri"])
    model = mlflow.pyfunc.load_model(f"models:/thermodepth-{SCENE}@best")
    signature = model.metadata.signature
    (inp,) = signature.inputs.inputs
    (out,) = signature.outputs.inputs
    assert (inp.type, inp.shape) == (np.dtype(np.uint16), (-1, H, W))
    assert (out.type, out.shape) == (np.dtype(np.float32), (-1, 48, 64))
    depth = model.predict(store["frames"])
    assert depth.dtype == np.float32 and depth.shape == (3, 48, 64)
    np.testing.assert_array_equal(depth, infer_depth)


def _free_port() -> int:
    try:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]
    except OSError as err:
        pytest.skip(f"cannot bind a port on 127.0.0.1 ({err})")


def _mlflow_cli() -> str:
    beside = Path(sys.executable).with_name("mlflow")
    found = str(beside) if beside.is_file() else shutil.which("mlflow")
    if found is None:
        pytest.skip("mlflow command not installed")
    return found


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM to the server's process group (server and uvicorn worker), SIGKILL after 20 s."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=20)
    except ProcessLookupError:
        pass  # already gone
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def test_served_model_answers_with_the_infer_depth(store: dict, infer_depth: np.ndarray) -> None:
    port = _free_port()
    mlflow_cli = _mlflow_cli()
    env = {**os.environ, "MLFLOW_TRACKING_URI": store["uri"], "MLFLOW_DISABLE_TELEMETRY": "true"}
    # the server execs `uvicorn` by name: the venv's bin must be on PATH (it is under make)
    env["PATH"] = f"{Path(mlflow_cli).parent}{os.pathsep}{env.get('PATH', '')}"
    cmd = [mlflow_cli, "models", "serve", "-m", f"models:/thermodepth-{SCENE}@best",
           "--env-manager", "local", "-h", "127.0.0.1", "-p", str(port), "-w", "1"]  # fmt: skip
    log = store["root"] / "serve.log"
    with log.open("wb") as fh:
        proc = subprocess.Popen(
            cmd, env=env, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True
        )
    try:
        body = json.dumps({"inputs": store["frames"].tolist()}).encode()
        request = urllib.request.Request(
            f"http://127.0.0.1:{port}/invocations",
            data=body,
            headers={"Content-Type": "application/json"},
        )
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, log.read_text()[-3000:]
            try:
                with urllib.request.urlopen(request, timeout=30) as response:
                    answer = json.loads(response.read())
                break
            except (urllib.error.URLError, ConnectionError):
                assert time.monotonic() < deadline, log.read_text()[-3000:]
                time.sleep(0.5)
    finally:
        _stop(proc)
    depth = np.asarray(answer["predictions"], dtype=np.float32)
    np.testing.assert_array_equal(depth, infer_depth)  # float32 -> JSON -> float32 is exact


def test_eval_runs_nest_under_the_training_run(
    store: dict, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An eval stage's MLflow run names the training run of its checkpoint (tag and parent);
    here through the run id a checkpoint of an older version stores (this training run carries
    no checkpoint hash tags: the link by hash is tests/test_tracking.py's and test_training's)."""
    from mlflow.tracking import MlflowClient

    from thermodepth.evaluation.common import run_params

    monkeypatch.setenv("MLFLOW_TRACKING_URI", store["uri"])
    monkeypatch.setenv("DVC_ROOT", str(store["root"]))
    params = tiny_train_params(batch_size=1, epoch_size=1, num_val_images=0)
    out = {"checkpoint": "best_depth", "epoch": 1, "method": {}}
    logged = run_params(params, out)
    sha = "0" * 64
    linked = tracking.log_eval_run(
        SCENE, "eval_depth", logged, {"m": 1.0}, [], "best_depth", sha, store["run_id"]
    )
    assert linked == store["run_id"]
    client = MlflowClient(tracking_uri=store["uri"])
    exp = client.get_experiment_by_name(f"train_{SCENE}")
    (child,) = client.search_runs([exp.experiment_id], "tags.stage = 'eval_depth'")
    assert child.data.params["checkpoint.name"] == "best_depth"
    assert child.data.tags[tracking.TAG_TRAIN_RUN] == store["run_id"]
    assert child.data.tags[tracking.TAG_PARENT_RUN] == store["run_id"]
