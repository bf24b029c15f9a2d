"""MLflow tracking: the only module that imports mlflow (with :mod:`thermodepth.serving`, the
pyfunc model it logs).

Stages log through :func:`start_run`; tracking is best-effort: if the store cannot be used (bad
URI, read-only database, unreachable server) the run warns once with a :class:`TrackingWarning`
and becomes a no-op, so the stage still completes and still writes its metrics files.

Example:
    >>> from thermodepth.config import to_dict
    >>> with start_run("train_indoor", "train") as run:  # doctest: +SKIP
    ...     run.log_params(to_dict(params))          # nested dicts become dotted keys
    ...     run.log_metrics({"loss": 0.12}, step=10)
    ...     run.log_artifact("metrics/train_indoor.json")

``import mlflow`` costs ~1.4 s, so it happens inside :func:`start_run`, never at import time.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import re
import sqlite3
import subprocess
import time
import warnings
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, cast

import numpy as np
import yaml

from thermodepth.config import flatten

# Env switches. MLFLOW_TRACKING_URI is MLflow's own; THERMODEPTH_TRACKING=off turns tracking off
# silently (e.g. for tests of other modules, which need not pay for creating a store).
ENV_TRACKING_URI = "MLFLOW_TRACKING_URI"
ENV_TRACKING_SWITCH = "THERMODEPTH_TRACKING"
# DVC sets DVC_ROOT for every stage command; for `dvc exp run --queue/--temp` it points at the
# parent repository, not at the executor's temporary copy (dvc/repo/experiments/queue/base.py).
ENV_DVC_ROOT = "DVC_ROOT"
ENV_DVC_EXP_NAME = "DVC_EXP_NAME"
# The side run a stage belongs to (tools/run_profile.py, tools/ablation.py set it): tag
# ``thermodepth.experiment``, e.g. ``table3/tctr/seed1``.
ENV_EXPERIMENT = "THERMODEPTH_EXPERIMENT"
TAG_EXPERIMENT = "thermodepth.experiment"
# The source revision an image was built from (Dockerfile build arg REVISION): the image's
# project copy is no git repository, so this is its commit.
ENV_REVISION = "THERMODEPTH_REVISION"

DB_NAME = "mlflow.db"


ARTIFACTS_DIR = "mlartifacts"

# MLflow 3.18 limits (mlflow/utils/validation.py): values longer than this are rejected.
# (MlflowClient.log_batch splits long lists into the store's per-call limits itself.)
MAX_PARAM_VALUE_LENGTH = 6000
MAX_TAG_VALUE_LENGTH = 8000

# Registered model of a scene's best depth network, and the alias of its newest version.
MODEL_NAME = "thermodepth-{scene}"
MODEL_ALIAS = "best"
MODEL_ARTIFACT = "depth_model"
# Tags linking an eval run to the training run of its checkpoint (eval runs sit in the training
# run's experiment, so mlflow.parentRunId nests them under it in the UI).
TAG_TRAIN_RUN = "thermodepth.train_run_id"
TAG_PARENT_RUN = "mlflow.parentRunId"
# Lineage by content: a training run carries one tag per checkpoint it wrote (or continued),
# ``thermodepth.checkpoint_sha256.<name>`` = sha256 of the file's bytes; an eval run records the
# hash it evaluated (another key, so that a search for training runs never finds eval runs).
TAG_CHECKPOINT_PREFIX = "thermodepth.checkpoint_sha256."
TAG_EVALUATED_SHA256 = "thermodepth.evaluated_sha256"
TAG_EVALUATED_NAME = "thermodepth.evaluated_checkpoint"
_SHA256_HEX = re.compile(r"^[0-9a-f]{64}$")
# thermodepth.checkpoint.CHECKPOINT_NAMES (not imported: checkpoint.py imports torch)
_CHECKPOINT_NAMES = ("last", "best_depth", "best_pose")

# MLflow's HTTP client retries an unreachable server with exponential backoff for about two
# minutes by default; a stage should not hang that long for best-effort logging. setdefault:
# a user's own values win.
_MLFLOW_ENV_DEFAULTS = {
    "MLFLOW_DISABLE_TELEMETRY": "true",
    "MLFLOW_HTTP_REQUEST_MAX_RETRIES": "2",
    "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
    "MLFLOW_HTTP_REQUEST_TIMEOUT": "15",
}

# Tracking URI schemes whose artifacts MLflow stores wherever the experiment says (a local path
# is right for them); a tracking server (http, databricks) manages its own artifact store.
_LOCAL_STORE_SCHEMES = ("sqlite", "postgresql", "mysql", "mssql", "file")

_UNSAFE_NAME_CHARS = re.compile(r"[^A-Za-z0-9_.@-]+")


class Interrupted(Exception):
    """A stage stopping on purpose before its end (e.g. ``pipeline/train.py --time-limit``):
    :func:`start_run` ends its run KILLED, as for Ctrl-C, not FAILED."""


class TrackingWarning(UserWarning):
    """The tracking store is unusable; the run continues without logging."""


def find_project_root(start: str | Path | None = None) -> Path:
    """The project directory: ``$DVC_ROOT`` if DVC set it, else the nearest directory at or above
    ``start`` (default: cwd) containing ``dvc.yaml``, else ``start`` itself. Absolute.

    A directory inside ``<project>/.dvc/tmp/exps/`` (a DVC experiment executor's copy) resolves
    to ``<project>``, so queued experiments log to the project's store even without DVC_ROOT.
    """
    dvc_root = os.environ.get(ENV_DVC_ROOT)
    if dvc_root and Path(dvc_root).is_dir():
        return Path(dvc_root).resolve()
    here = Path(start).resolve() if start is not None else Path.cwd().resolve()
    for candidate in (here, *here.parents):
        if (candidate / "dvc.yaml").is_file():
            parts = candidate.parts
            for i in range(len(parts) - 2):
                if parts[i : i + 3] == (".dvc", "tmp", "exps"):
                    return Path(*parts[:i])
            return candidate
    return here


def default_tracking_uri(project_root: str | Path) -> str:
    """``$MLFLOW_TRACKING_URI`` if set, else ``sqlite:///<absolute project root>/mlflow.db``.

    Absolute, because ``dvc exp run --queue`` runs stages in a temporary directory.
    """
    env = os.environ.get(ENV_TRACKING_URI)
    if env:
        return env
    return f"sqlite:///{Path(project_root).resolve() / DB_NAME}"


def git_commit(project_root: str | Path) -> str | None:
    """HEAD commit of the git repository at ``project_root``; None without git or a repository."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=project_root,
            capture_output=True,
            text=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    commit = out.stdout.strip()
    return commit if out.returncode == 0 and commit else None


def source_commit(project_root: str | Path) -> str | None:
    """The commit of the code that runs: the git HEAD of ``project_root`` when it is a git
    repository (e.g. a clone mounted into the image), else ``$THERMODEPTH_REVISION`` (the
    revision the image was built from), else None."""
    return git_commit(project_root) or os.environ.get(ENV_REVISION) or None


def dvc_lock_hash(project_root: str | Path, stage_name: str) -> str | None:
    """SHA-256 of stage ``stage_name``'s ``deps`` entries in ``<project_root>/dvc.lock``.

    ``stage_name`` as dvc.lock spells it (``map@indoor`` for foreach stages). The digest covers
    each dep's path and content hash (sorted by path), so two runs with the same value saw the
    same inputs. None when dvc.lock, the stage or its deps are missing or unreadable.

    Note: DVC writes dvc.lock after a stage's command finishes, so called from inside a stage
    this is the lock entry of the stage's previous successful run.
    """
    lock = Path(project_root) / "dvc.lock"
    try:
        data = yaml.safe_load(lock.read_text())
        deps = data["stages"][stage_name]["deps"]
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        return None
    if not isinstance(deps, list) or not deps:
        return None
    entries = sorted(
        (
            {k: v for k, v in dep.items() if k in ("path", "md5", "hash", "size", "nfiles")}
            for dep in deps
            if isinstance(dep, dict)
        ),
        key=lambda d: str(d.get("path")),
    )
    blob = json.dumps(entries, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


def _dist_version(name: str) -> str | None:
    import importlib.metadata as md

    try:
        return md.version(name)
    except md.PackageNotFoundError:
        return None


def _param_value(value: Any) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, list | tuple | dict | bool) or value is None:
        return json.dumps(value)  # true/false/null/[...]: unambiguous, matches params.yaml
    return str(value)


# Loggers that print whole SQL statements, migrations and tracebacks when a store fails.
_NOISY_LOGGERS = ("mlflow", "alembic", "sqlalchemy")


@contextlib.contextmanager
def _quiet_mlflow() -> Iterator[None]:
    """Silence MLflow's (and its SQLAlchemy/alembic) logging during a store call: on failure they
    log whole SQL statements and tracebacks; the one-line TrackingWarning says what matters."""
    loggers = [logging.getLogger(name) for name in _NOISY_LOGGERS]
    old = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for lg, level in zip(loggers, old, strict=True):
            lg.setLevel(level)


def sqlite_problem(uri: str) -> BaseException | None:
    """Why an existing local sqlite store must not be used, or None (also None for other URIs).

    Checked before MLflow touches the file: a read-only database (MLflow would print pages of
    SQL and tracebacks) and a corrupt one (``PRAGMA quick_check``; MLflow would keep writing
    into a database that SQLite reports malformed).
    """
    prefix = "sqlite:///"
    if not uri.startswith(prefix) or uri.startswith(prefix + "file:"):
        return None
    db = Path(uri[len(prefix) :].split("?", 1)[0])
    if not db.is_file():
        return None
    if not os.access(db, os.R_OK | os.W_OK) or not os.access(db.parent, os.W_OK | os.X_OK):
        return PermissionError(f"{db}: read-only (sqlite needs to write it and its folder)")

    try:
        with contextlib.closing(sqlite3.connect(f"{db.as_uri()}?mode=ro", uri=True)) as con:
            rows = con.execute("PRAGMA quick_check(1)").fetchall()
    except sqlite3.DatabaseError as err:
        return sqlite3.DatabaseError(f"{db}: corrupt database ({err})")
    if rows != [("ok",)]:
        first = str(rows[0][0]) if rows else "no answer"
        return sqlite3.DatabaseError(f"{db}: corrupt database (PRAGMA quick_check: {first[:120]})")
    return None


def _one_line(err: BaseException) -> str:
    """``Type: first line`` of the innermost cause: a store wraps the real reason (e.g.
    ``sqlite3.OperationalError: attempt to write a readonly database``) in SQLAlchemy's and
    MLflow's exceptions, whose first line is often only SQLAlchemy's autoflush advice."""
    root = err
    seen = {id(root)}
    # explicit causes only (raise ... from ...): an implicit __context__ is often an unrelated
    # exception handled inside the library (e.g. StopIteration in importlib.metadata)
    while (nxt := root.__cause__) is not None and id(nxt) not in seen:
        seen.add(id(nxt))
        root = nxt
    text = str(root).strip().splitlines()
    first = text[0] if text else ""
    name = f"{type(root).__module__}.{type(root).__name__}".removeprefix("builtins.")
    outer = "" if root is err else f"{type(err).__name__}: "
    return f"{outer}{name}: {first[:300]}"


class Run:
    """An MLflow run, or a no-op stand-in when tracking is off or the store failed.

    All methods swallow store errors: the first one emits one :class:`TrackingWarning` and turns
    the run into a no-op (``run_id`` stays the id of the run that was started, if any).
    """

    def __init__(
        self, client: Any | None, run_id: str | None, uri: str, experiment_id: str | None = None
    ) -> None:
        self._client = client
        self._run_id = run_id
        self._uri = uri
        self._experiment_id = experiment_id
        self._warned = False

    @property
    def run_id(self) -> str | None:
        """The MLflow run id; None when tracking is disabled."""
        return self._run_id

    @property
    def enabled(self) -> bool:
        """True while calls still reach the store."""
        return self._client is not None

    @property
    def tracking_uri(self) -> str:
        return self._uri

    def disable(self, action: str, err: BaseException) -> None:
        """Stop logging; warn the first time only."""
        self._client = None
        if not self._warned:
            self._warned = True
            warnings.warn(
                f"MLflow tracking disabled ({action} at {self._uri}): {_one_line(err)}",
                TrackingWarning,
                stacklevel=3,
            )

    def _call(self, action: str, fn_name: str, *args: Any, **kwargs: Any) -> bool:
        if self._client is None:
            return False
        try:
            with _quiet_mlflow():
                getattr(self._client, fn_name)(*args, **kwargs)
        except Exception as err:  # any store failure: best-effort tracking must not kill a stage
            self.disable(action, err)
            return False
        return True

    def log_params(self, params: Mapping[str, Any]) -> None:
        """Log params; nested mappings become dotted keys (``train.lr``). Values become strings
        (lists/bools as JSON); values over 6000 characters are truncated, with a warning."""
        if self._client is None:
            return
        from mlflow.entities import Param

        flat = flatten(params)
        items: list[Any] = []
        for key, value in flat.items():
            text = _param_value(value)
            if len(text) > MAX_PARAM_VALUE_LENGTH:
                warnings.warn(
                    f"MLflow param {key!r} truncated to {MAX_PARAM_VALUE_LENGTH} characters "
                    f"(was {len(text)})",
                    TrackingWarning,
                    stacklevel=2,
                )
                text = text[: MAX_PARAM_VALUE_LENGTH - 3] + "..."
            items.append(Param(key, text))
        self._call("log_params", "log_batch", self._run_id, params=items)

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        """Log scalar metrics at ``step`` (MLflow's default step 0 when None)."""
        if self._client is None:
            return
        from mlflow.entities import Metric

        stamp = int(time.time() * 1000)
        step_ = 0 if step is None else int(step)
        items = [Metric(k, float(v), stamp, step_) for k, v in metrics.items()]
        self._call("log_metrics", "log_batch", self._run_id, metrics=items)

    def set_tags(self, tags: Mapping[str, Any]) -> None:
        """Set run tags (values as strings, cut to MLflow's 8000-character limit; None skipped)."""
        if self._client is None:
            return
        from mlflow.entities import RunTag

        items = [RunTag(k, str(v)[:MAX_TAG_VALUE_LENGTH]) for k, v in tags.items() if v is not None]
        self._call("set_tags", "log_batch", self._run_id, tags=items)

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        """Copy a file (or a directory's contents, under its name) into the run's artifacts."""
        if self._client is None:
            return
        path = Path(path)
        if path.is_dir():
            dest = f"{artifact_path}/{path.name}" if artifact_path else path.name
            self._call("log_artifact", "log_artifacts", self._run_id, str(path), dest)
        elif path.is_file():
            self._call("log_artifact", "log_artifact", self._run_id, str(path), artifact_path)
        else:
            self.disable("log_artifact", FileNotFoundError(f"{path}: no such file"))

    def find_training_run(self, checkpoint_name: str, sha256: str) -> tuple[str | None, int]:
        """The run of this run's experiment tagged as the writer of checkpoint ``checkpoint_name``
        with content hash ``sha256`` (:func:`checkpoint_tag`), and how many runs are.

        Runs with the same params and data write the same bytes, so several may match: the
        newest FINISHED one wins (else the newest: a killed training still wrote the file).
        ``(None, 0)`` when none matches or tracking is off; a store failure warns once.
        """
        if self._client is None or self._experiment_id is None:
            return None, 0
        if checkpoint_name not in _CHECKPOINT_NAMES or not _SHA256_HEX.match(sha256):
            raise ValueError(f"find_training_run: bad checkpoint {checkpoint_name!r} / {sha256!r}")
        query = f"tags.`{checkpoint_tag(checkpoint_name)}` = '{sha256}'"
        try:
            with _quiet_mlflow():
                found = self._client.search_runs(
                    [self._experiment_id], query, order_by=["attributes.start_time DESC"]
                )
        except Exception as err:  # best-effort, like every tracking call
            self.disable("search_runs", err)
            return None, 0
        runs = [r for r in found if r.info.run_id != self._run_id]
        if not runs:
            return None, 0
        best = min(runs, key=lambda r: (r.info.status != "FINISHED", -(r.info.start_time or 0)))
        return str(best.info.run_id), len(runs)

    def log_depth_model(
        self, checkpoint: str | Path, scene: str, input_example: np.ndarray
    ) -> str | None:
        """Log ``checkpoint`` as a pyfunc model (:class:`thermodepth.serving.DepthModel`) in this
        run, register it as ``thermodepth-<scene>`` and point the alias ``best`` at the new
        version; returns ``models:/thermodepth-<scene>/<version>`` (None if tracking is off).

        Signature: uint16 ``[-1, H, W]`` (``H, W`` of ``input_example``, the processed frames)
        → float32 ``[-1, train.height, train.width]``. The thermodepth sources travel with the
        model (``code_paths``), so it loads where thermodepth is not installed, given torch,
        numpy and OpenCV; pip requirements are pinned from this environment, not inferred.
        """
        if self._client is None:
            return None
        example = np.asarray(input_example)
        if example.ndim != 3 or example.dtype != np.uint16:
            raise ValueError(
                f"log_depth_model: example must be uint16 [N, H, W], got {example.shape}"
            )
        try:
            with _quiet_mlflow():
                return self._log_depth_model(Path(checkpoint), scene, example)
        except Exception as err:  # best-effort, like every tracking call
            self.disable("log_depth_model", err)
            return None

    def _log_depth_model(self, checkpoint: Path, scene: str, example: np.ndarray) -> str:
        import mlflow
        from mlflow.models import ModelSignature
        from mlflow.types.schema import Schema, TensorSpec

        import thermodepth
        from thermodepth import serving
        from thermodepth.checkpoint import checkpoint_params, load_checkpoint

        params = checkpoint_params(load_checkpoint(checkpoint), checkpoint)
        h, w = example.shape[1:]
        signature = ModelSignature(
            inputs=Schema([TensorSpec(np.dtype(np.uint16), (-1, h, w))]),
            outputs=Schema(
                [TensorSpec(np.dtype(np.float32), (-1, params.train.height, params.train.width))]
            ),
        )
        dists = ["torch", "numpy", "opencv-python-headless", "pyyaml", "tqdm", "pandas"]
        # full mlflow, or mlflow-skinny (the runtime image): the same mlflow package
        dists.append("mlflow" if _dist_version("mlflow") else "mlflow-skinny")
        requirements = [f"{d}=={_dist_version(d)}" for d in dists if _dist_version(d)]
        name = MODEL_NAME.format(scene=scene)
        # mlflow.set_tracking_uri pins a process-wide URI (and sets MLFLOW_TRACKING_URI); restoring
        # with get_tracking_uri()'s value would keep it pinned, so that a later change of the
        # environment variable is ignored. Restore the unpinned state and the variable exactly
        # (MLflow has no public way to undo set_tracking_uri).
        from mlflow.tracking._tracking_service import utils as mlflow_uri

        pinned, env = mlflow_uri._tracking_uri, os.environ.get("MLFLOW_TRACKING_URI")
        mlflow.set_tracking_uri(self._uri)
        try:
            # the fluent API needs an active run: resume ours (its status is set again by end())
            with mlflow.start_run(run_id=self._run_id):
                info = mlflow.pyfunc.log_model(
                    name=MODEL_ARTIFACT,
                    python_model=serving.DepthModel(),
                    artifacts={serving.CHECKPOINT_ARTIFACT: str(checkpoint)},
                    code_paths=[str(Path(thermodepth.__file__).parent)],
                    signature=signature,
                    input_example=example,
                    pip_requirements=requirements,
                    registered_model_name=name,
                )
        finally:
            # None unpins (what the private variable holds when nothing was pinned); MLflow's
            # annotation allows only a URI.
            mlflow.set_tracking_uri(cast(str, pinned))
            if env is None:
                os.environ.pop("MLFLOW_TRACKING_URI", None)
            else:
                os.environ["MLFLOW_TRACKING_URI"] = env
        version = str(info.registered_model_version)
        assert self._client is not None  # log_depth_model returns early without one
        self._client.set_registered_model_alias(name, MODEL_ALIAS, version)
        return f"models:/{name}/{version}"

    def end(self, status: str = "FINISHED") -> None:
        """Mark the run FINISHED / FAILED / KILLED (start_run does this)."""
        self._call("end_run", "set_terminated", self._run_id, status=status)


def _open(experiment: str, run_name: str, root: Path, tags: Mapping[str, Any]) -> Run:
    uri = default_tracking_uri(root)
    run = Run(None, None, uri)
    problem = sqlite_problem(uri)
    if problem is not None:
        run.disable("start_run", problem)
        return run
    for key, value in _MLFLOW_ENV_DEFAULTS.items():
        os.environ.setdefault(key, value)  # must precede `import mlflow`
    try:
        with _quiet_mlflow():
            from mlflow.exceptions import MlflowException
            from mlflow.tracking import MlflowClient

            client = MlflowClient(tracking_uri=uri)
            exp = client.get_experiment_by_name(experiment)
            if exp is None:
                location = None
                if uri.split(":", 1)[0].split("+", 1)[0] in _LOCAL_STORE_SCHEMES:
                    safe = _UNSAFE_NAME_CHARS.sub("_", experiment)
                    location = (root / ARTIFACTS_DIR / safe).resolve().as_uri()
                try:
                    exp_id = client.create_experiment(experiment, artifact_location=location)
                except MlflowException:
                    # another stage may have created it meanwhile (parallel foreach stages)
                    exp = client.get_experiment_by_name(experiment)
                    if exp is None:
                        raise
                    exp_id = exp.experiment_id
            else:
                exp_id = exp.experiment_id
            created = client.create_run(
                exp_id, run_name=run_name, tags={k: str(v) for k, v in tags.items()}
            )
    except Exception as err:  # ImportError, MlflowException, sqlalchemy, OSError, ...
        run.disable("start_run", err)
        return run
    return Run(client, created.info.run_id, uri, str(exp_id))


@contextlib.contextmanager
def start_run(
    experiment: str,
    run_name: str,
    project_root: str | Path | None = None,
    tags: Mapping[str, Any] | None = None,
) -> Iterator[Run]:
    """Start an MLflow run in ``experiment``; end it FINISHED, or FAILED/KILLED on an exception.

    The store is ``$MLFLOW_TRACKING_URI`` or ``sqlite:///<project_root>/mlflow.db``; new
    experiments keep artifacts in ``<project_root>/mlartifacts/<experiment>`` (local stores).
    ``project_root`` defaults to :func:`find_project_root`. Tags always include the git commit
    (``mlflow.source.git.commit``) when there is one, ``dvc.exp_name`` inside a DVC
    experiment and ``thermodepth.experiment`` = ``$THERMODEPTH_EXPERIMENT`` in a side run.
    ``THERMODEPTH_TRACKING=off`` yields a silent no-op run.
    """
    root = Path(project_root).resolve() if project_root is not None else find_project_root()
    if os.environ.get(ENV_TRACKING_SWITCH, "").strip().lower() in ("off", "0", "false", "no"):
        run = Run(None, None, "disabled")
    else:
        all_tags: dict[str, Any] = {"thermodepth.project_root": str(root)}
        commit = source_commit(root)
        if commit:
            all_tags["mlflow.source.git.commit"] = commit
        if os.environ.get(ENV_DVC_EXP_NAME):
            all_tags["dvc.exp_name"] = os.environ[ENV_DVC_EXP_NAME]
        if os.environ.get(ENV_EXPERIMENT):
            all_tags[TAG_EXPERIMENT] = os.environ[ENV_EXPERIMENT]
        # None values (e.g. dvc_lock_hash before the first repro) are left out, not "None"
        all_tags.update({k: v for k, v in (tags or {}).items() if v is not None})
        run = _open(experiment, run_name, root, all_tags)
    status = "FINISHED"
    try:
        yield run
    except (KeyboardInterrupt, Interrupted):
        status = "KILLED"
        raise
    except BaseException:
        status = "FAILED"
        raise
    finally:
        run.end(status)


def scene_experiment(scene: str) -> str:
    """The MLflow experiment of a scene type's runs: ``train_<scene>``.

    The training run and the eval runs of its checkpoints share it, so that a checkpoint's
    training curve and its test metrics are compared side by side.
    """
    return f"train_{scene}"


def checkpoint_tag(name: str) -> str:
    """The training-run tag holding the sha256 of its checkpoint ``name`` (``last``,
    ``best_depth``, ``best_pose``): ``thermodepth.checkpoint_sha256.<name>``."""
    if name not in _CHECKPOINT_NAMES:
        raise ValueError(f"checkpoint name must be one of {list(_CHECKPOINT_NAMES)}, got {name!r}")
    return TAG_CHECKPOINT_PREFIX + name


def log_eval_run(
    scene: str,
    stage: str,
    params: Mapping[str, Any],
    metrics: Mapping[str, float],
    files: list[Path],
    checkpoint_name: str,
    checkpoint_sha256: str,
    stored_run_id: str | None = None,
    project_root: str | Path | None = None,
) -> str | None:
    """One eval stage's MLflow run (best-effort, as :func:`start_run`); returns the id of the
    training run it is linked to (None: none found, or tracking off).

    Run ``<stage>_<scene>`` in :func:`scene_experiment`, tagged with the stage and the hash of its
    dvc.lock deps, logging ``params`` (nested dicts become dotted keys), ``metrics`` and
    ``files`` as artifacts. Lineage: the training run is the one tagged with the evaluated
    checkpoint's content hash (``checkpoint_sha256``, the sha256 of ``<checkpoint_name>.pt``;
    :meth:`Run.find_training_run`); the eval run is tagged with its id and nested under it, so
    the UI shows which training produced which test numbers. ``stored_run_id``: the run id that
    checkpoints of older versions carry (``mlflow_run_id``), used when no run has the hash.
    With neither, one line says so and the eval run stands alone.
    """
    root = Path(project_root).resolve() if project_root is not None else find_project_root()
    tags = {
        "stage": stage,
        "dvc.lock": dvc_lock_hash(root, f"{stage}@{scene}"),
        TAG_EVALUATED_NAME: checkpoint_name,
        TAG_EVALUATED_SHA256: checkpoint_sha256,
    }
    with start_run(scene_experiment(scene), f"{stage}_{scene}", root, tags=tags) as run:
        train_run, matches = run.find_training_run(checkpoint_name, checkpoint_sha256)
        train_run = train_run or stored_run_id
        linked = None
        if train_run and run.enabled:
            run.set_tags({TAG_TRAIN_RUN: train_run, TAG_PARENT_RUN: train_run})
            linked = train_run
        elif run.enabled:
            print(
                f"{stage} {scene}: no training run in {run.tracking_uri} wrote "
                f"{checkpoint_name}.pt (sha256 {checkpoint_sha256[:12]}); eval run not linked"
            )
        if matches > 1:
            print(
                f"{stage} {scene}: {matches} training runs wrote these bytes of "
                f"{checkpoint_name}.pt (same params and data); linked to the newest, {train_run}"
            )
        run.log_params(params)
        run.log_metrics(metrics)
        for path in files:
            run.log_artifact(path)
    return linked if run.enabled else None
