"""Checkpoint format: round trips under weights_only=True, one-line errors, atomic writes."""

from __future__ import annotations

import dataclasses
import random
from pathlib import Path

import numpy as np
import pytest
import torch

from thermodepth import checkpoint as ckpt
from thermodepth import config
from thermodepth.models import DepthPoseNet
from thermodepth.params import Params, load_params

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def params() -> Params:
    return load_params(ROOT / "params.yaml")


@pytest.fixture(scope="module")
def model(params: Params) -> DepthPoseNet:
    torch.manual_seed(0)
    return DepthPoseNet(params.model, load_pretrained=False)


def _save(path: Path, model: torch.nn.Module, params: Params, **kw: object) -> Path:
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4)
    args = {
        "model": model,
        "optimizer": optimizer,
        "epoch": 3,
        "global_step": 30,
        "params": params,
        "metrics": {"abs_rel": 0.25},
        "best": {"abs_rel": 0.2, "ate": 0.01},
    }
    args.update(kw)
    return ckpt.save_checkpoint(path, **args)  # type: ignore[arg-type]


@pytest.mark.slow
def test_round_trip_weights_only(tmp_path: Path, model: DepthPoseNet, params: Params) -> None:
    path = _save(tmp_path / "last.pt", model, params)
    # The file must load with the safe unpickler, i.e. hold no pickled classes at all.
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == ckpt.FORMAT
    assert raw["epoch"] == 3 and raw["global_step"] == 30
    assert raw["best"] == {"abs_rel": 0.2, "ate": 0.01}
    loaded, stored = ckpt.load_model(path, torch.device("cpu"))
    assert stored == params
    assert not loaded.training
    for key, value in model.state_dict().items():
        assert torch.equal(value, loaded.state_dict()[key]), key
    x = torch.randn(1, 1, 64, 80)
    model.eval()
    with torch.no_grad():
        assert torch.equal(model(x)[0], loaded(x)[0])


def test_same_state_same_bytes(tmp_path: Path, model: DepthPoseNet, params: Params) -> None:
    # DVC hashes the checkpoint directory: a rerun that reproduces the weights must reproduce
    # the files too. (torch.save to a path names the archive after the temporary file.)
    blobs = []
    for name in ("a/last.pt", "b/best_depth.pt"):
        (tmp_path / name).parent.mkdir()
        torch.manual_seed(0)
        np.random.seed(0)  # noqa: NPY002 (checkpoints keep the legacy global state)
        random.seed(0)
        blobs.append(_save(tmp_path / name, model, params).read_bytes())
    assert blobs[0] == blobs[1]


def _draw() -> tuple[torch.Tensor, np.ndarray, list[float]]:
    """A few numbers from each global stream (numpy's legacy one is what checkpoints keep)."""
    legacy = np.random.rand
    return torch.rand(3), legacy(3), [random.random() for _ in range(3)]


def test_rng_round_trip() -> None:
    state = ckpt.capture_rng()
    first = _draw()
    ckpt.restore_rng(state)
    second = _draw()
    assert torch.equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])
    assert first[2] == second[2]


def test_rng_state_survives_the_file(tmp_path: Path, model: DepthPoseNet, params: Params) -> None:
    torch.manual_seed(5)
    random.seed(5)
    path = _save(tmp_path / "last.pt", model, params)
    expected = _draw()
    ckpt.restore_rng(ckpt.load_checkpoint(path)["rng"])
    got = _draw()
    assert torch.equal(got[0], expected[0])
    np.testing.assert_array_equal(got[1], expected[1])
    assert got[2] == expected[2]


def _one_line_error(path: Path) -> str:
    with pytest.raises(ckpt.CheckpointError) as info:
        ckpt.load_model(path, torch.device("cpu"))
    message = str(info.value)
    assert "\n" not in message
    assert str(path) in message
    return message


def test_missing_file(tmp_path: Path) -> None:
    assert "not found" in _one_line_error(tmp_path / "nope.pt")


def test_foreign_files(tmp_path: Path) -> None:
    text = tmp_path / "notes.pt"
    text.write_text("hello")
    assert "not a thermodepth checkpoint" in _one_line_error(text)
    plain = tmp_path / "plain.pt"
    torch.save({"state_dict": {}}, plain)
    assert "format None" in _one_line_error(plain)
    pickled = tmp_path / "module.pt"
    torch.save(torch.nn.Linear(2, 2), pickled)  # a pickled class: refused by weights_only
    assert "weights_only" in _one_line_error(pickled)


@pytest.mark.slow
def test_architecture_mismatch(tmp_path: Path, model: DepthPoseNet, params: Params) -> None:
    path = _save(tmp_path / "last.pt", model, params)
    state = torch.load(path, weights_only=True)
    key = next(iter(state["model"]))
    state["model"][key] = torch.zeros(1)
    torch.save(state, path)
    message = _one_line_error(path)
    assert "architecture mismatch" in message and key in message

    # Weights of a ResNet50 under params that say ResNet18.
    big = DepthPoseNet(dataclasses.replace(params.model, encoder="resnet50"), load_pretrained=False)
    path2 = _save(tmp_path / "other.pt", big, params)
    assert "architecture mismatch" in _one_line_error(path2)


def test_incompatible_stored_params(tmp_path: Path, model: DepthPoseNet, params: Params) -> None:
    path = _save(tmp_path / "last.pt", model, params)
    state = torch.load(path, weights_only=True)
    state["params"]["train"]["no_such_key"] = 1
    torch.save(state, path)
    assert "no_such_key" in _one_line_error(path)


@pytest.mark.slow
def test_keys_added_later_get_their_former_behaviour(
    tmp_path: Path, model: DepthPoseNet, params: Params
) -> None:
    # A checkpoint written before model.pose_inputs (and the other added keys) existed; the
    # network of that time had the squeeze_each pose head.
    old = DepthPoseNet(
        dataclasses.replace(params.model, pose_net="squeeze_each"), load_pretrained=False
    )
    path = _save(tmp_path / "old.pt", old, params)
    state = torch.load(path, weights_only=True)
    for section, key in ckpt.KEYS_ADDED:
        del state["params"][section][key]
    torch.save(state, path)
    _, stored = ckpt.load_model(path, torch.device("cpu"))
    for (section, key), value in ckpt.KEYS_ADDED.items():
        got = getattr(getattr(stored, section), key)
        # a nested section (train.distributed) comes back as its dataclass
        got = config.to_dict(got) if dataclasses.is_dataclass(got) else got
        assert got == value, (section, key)
    # Only those keys: any other missing key still refuses the checkpoint, naming the key.
    del state["params"]["train"]["lr"]
    torch.save(state, path)
    assert "train.lr" in _one_line_error(path)


def test_failed_save_keeps_previous(
    tmp_path: Path, model: DepthPoseNet, params: Params, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = _save(tmp_path / "last.pt", model, params, epoch=1)

    def broken_save(obj: object, f: object) -> None:
        Path(str(f)).write_bytes(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError):
        _save(path, model, params, epoch=2)
    monkeypatch.undo()
    assert ckpt.load_checkpoint(path)["epoch"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]
