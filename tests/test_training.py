"""Training stage: augmentation geometry, sample schema, determinism, resume after SIGKILL,
MLflow read-back — on a tiny processed dataset made the real way (raw → extract → map)."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch

from conftest import make_processed_vivid, tiny_train_params, train_paths, train_stage_call
from thermodepth.camera import scale_intrinsics
from thermodepth.checkpoint import load_checkpoint, load_model
from thermodepth.data.layout import PROC_POSES, read_split
from thermodepth.data.preprocess import raw_to_input
from thermodepth.data.processed import load_sequence
from thermodepth.mapcache import open_cache, write_cache
from thermodepth.mapping import GroupMapping, map_group
from thermodepth.params import Params
from thermodepth.training import dataset as ds
from thermodepth.training.dataset import processed_sequences
from thermodepth.training.loop import TrainPaths, data_fingerprint, device_label, train
from thermodepth.training.resume import (
    decide_resume,
    epoch_times_path,
    previous_dir,
    read_epoch_times,
    write_epoch_times,
)

ROOT = Path(__file__).resolve().parents[1]
SCENE = "indoor"
TRAIN_SEQ = "indoor_robust_global"


# --- fixtures ---------------------------------------------------------------------------------
@pytest.fixture(scope="module", autouse=True)
def one_thread() -> Iterator[None]:
    """One intra-op thread here and in the killed subprocess (OMP_NUM_THREADS below): bit-exact
    comparisons need the same reduction order, and 2 threads on a busy 2-core box crawl."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def tiny_params() -> Params:
    return tiny_train_params(batch_size=2, epoch_size=2, num_val_images=1)


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory, tiny_params: Params) -> tuple[Path, Path]:
    """(processed root, mapping cache) of 8-frame 40×56 sequences; 6 groups per sequence."""
    base = tmp_path_factory.mktemp("data")
    processed = make_processed_vivid(base, n_frames=8, h=40, w=56)
    cache = base / "mapped" / SCENE
    write_cache(processed, cache, SCENE, tiny_params.mapping)
    return processed, cache


_paths = train_paths


@pytest.fixture(scope="module")
def reference(
    tmp_path_factory: pytest.TempPathFactory, data: tuple[Path, Path], tiny_params: Params
) -> Iterator[tuple[TrainPaths, dict[str, Any], str]]:
    """One uninterrupted run with MLflow on (a temporary sqlite store)."""
    out = tmp_path_factory.mktemp("reference")
    uri = f"sqlite:///{out / 'mlflow.db'}"
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MLFLOW_TRACKING_URI", uri)
        mp.setenv("THERMODEPTH_TRACKING", "on")
        mp.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
        paths = _paths(data, out)
        result = train(paths, SCENE, tiny_params, project_root=out, progress=False)
    yield paths, result, uri


@pytest.fixture
def no_tracking(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("THERMODEPTH_TRACKING", "off")


def _assert_same_run(a: Path, b: Path) -> None:
    """Two checkpoint folders hold bit-identical weights, optimizer state and metrics."""
    sa, sb = load_checkpoint(a / "last.pt"), load_checkpoint(b / "last.pt")
    assert (sa["epoch"], sa["global_step"]) == (sb["epoch"], sb["global_step"])
    assert sa["model"].keys() == sb["model"].keys()
    for key in sa["model"]:
        assert torch.equal(sa["model"][key], sb["model"][key]), key
    for pid, state in sa["optimizer"]["state"].items():
        for name, value in state.items():
            assert torch.equal(value, sb["optimizer"]["state"][pid][name]), (pid, name)
    assert sa["metrics"] == sb["metrics"]
    assert sa["best"] == sb["best"]
    assert torch.equal(sa["history"]["step_loss"], sb["history"]["step_loss"])


# --- augmentation geometry (analytic) -------------------------------------------------------
def _K() -> np.ndarray:
    return np.array([[60.0, 0.0, 27.5], [0.0, 58.0, 19.5], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("flip", [False, True])
def test_window_intrinsics_follow_the_pixels(flip: bool) -> None:
    """A ramp image I(x, y) = x (or y) tells where every output pixel came from; the adjusted K
    must send the ray of that source pixel to the output pixel."""
    h, w = 40, 56
    K = _K()
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    window = ds.CropWindow(flip=flip, x0=3, y0=2, crop_w=49, crop_h=35)
    # Enlarging is bilinear (exact on a ramp); shrinking is area averaging, which treats pixels
    # as constant boxes, so a non-integer footprint lands up to ~0.05 px off the ramp.
    for out_h, out_w, tol in ((48, 64, 2e-3), (24, 32, 0.06)):
        src_x = ds.apply_window(xx[None], window, out_h, out_w)[0]
        src_y = ds.apply_window(yy[None], window, out_h, out_w)[0]
        K2 = ds.window_intrinsics(K, window, w, out_h, out_w)
        v, u = np.mgrid[2 : out_h - 2, 2 : out_w - 2]  # interior: no border clamping
        # Normalized ray of the source pixel, mirrored in x for a flip (the scene is mirrored).
        ray_x = (src_x[v, u] - K[0, 2]) / K[0, 0] * (-1 if flip else 1)
        ray_y = (src_y[v, u] - K[1, 2]) / K[1, 1]
        np.testing.assert_allclose(K2[0, 0] * ray_x + K2[0, 2], u, atol=tol)
        np.testing.assert_allclose(K2[1, 1] * ray_y + K2[1, 2], v, atol=tol)


def test_draw_window_bounds() -> None:
    aug = ds.Augmentation(48, 64, flip=True, max_scale_crop=0.15)
    flips = []
    for i in range(200):
        win = ds.draw_window(np.random.default_rng(i), aug, 40, 56)
        assert 40 / 1.15 - 1 <= win.crop_h <= 40 and 56 / 1.15 - 1 <= win.crop_w <= 56
        assert 0 <= win.x0 <= 56 - win.crop_w and 0 <= win.y0 <= 40 - win.crop_h
        flips.append(win.flip)
    assert 0.3 < np.mean(flips) < 0.7
    off = ds.draw_window(np.random.default_rng(0), dataclasses.replace(aug, enabled=False), 40, 56)
    assert off == ds.CropWindow(False, 0, 0, 56, 40)


# --- dataset -----------------------------------------------------------------------------------
def _dataset(data: tuple[Path, Path], params: Params, **kw: Any) -> ds.GroupDataset:
    cache = open_cache(data[1])
    seqs = ds.processed_sequences(data[0], cache.sequences_in("train"))
    tp = params.train
    aug = kw.pop("augmentation", ds.Augmentation(tp.height, tp.width, tp.flip, tp.max_scale_crop))
    return ds.GroupDataset(
        seqs,
        cache,
        aug,
        params.model.input_mean,
        params.model.input_std,
        params.model.input_normalization,
        params.model.input_units,
        seed=7,
        **kw,
    )


def test_sample_schema_and_unaugmented_content(
    data: tuple[Path, Path], tiny_params: Params
) -> None:
    same_size = ds.Augmentation(40, 56, flip=False, max_scale_crop=0.0, enabled=False)
    dset = _dataset(data, tiny_params, augmentation=same_size, with_depth=True)
    assert len(dset) == 6  # one training sequence of 8 frames, interval 1
    sample = dset[(0, 2)]
    assert sample["inputs"].shape == (3, 1, 40, 56) and sample["inputs"].dtype == torch.float32
    assert sample["images"].shape == (3, 1, 40, 56)
    assert sample["K"].shape == (3, 3) and sample["depth"].shape == (1, 40, 56)
    cache = open_cache(data[1])
    seq = load_sequence(data[0], TRAIN_SEQ)
    positions = cache.index(TRAIN_SEQ)[2]
    raw = np.stack([seq.read_thermal(int(p)) for p in positions])
    m = tiny_params.model
    np.testing.assert_allclose(
        sample["inputs"][:, 0].numpy(),
        raw_to_input(raw, m.input_mean, m.input_std, m.input_normalization, m.input_units),
        rtol=1e-6,
    )
    np.testing.assert_allclose(
        sample["images"][:, 0].numpy(), cache.groups(TRAIN_SEQ)[2] / 255.0, atol=1e-6
    )
    np.testing.assert_allclose(sample["K"].numpy(), seq.K, rtol=1e-6)
    np.testing.assert_array_equal(sample["depth"][0].numpy(), seq.read_depth(int(positions[1])))


def test_inputs_and_loss_images_share_the_augmentation(
    data: tuple[Path, Path], tiny_params: Params
) -> None:
    """With a mapper that is linear in the raw counts, the loss image must be the same affine
    function of the network input after augmentation, pixel for pixel (same flip, crop, size)."""
    lo, step = 8000 - 128 * 16, 16  # fixture counts are 8000 + [-700, 1700]: inside the range

    def mapper(raw: np.ndarray) -> np.ndarray:
        return np.clip((raw.astype(np.int64) - lo) // step, 0, 255).astype(np.uint8)

    # the fixed input is affine in the counts (robust, the default, is not: asinh per frame)
    fixed = dataclasses.replace(
        tiny_params, model=dataclasses.replace(tiny_params.model, input_normalization="fixed")
    )
    dset = _dataset(data, fixed, mapper=mapper)
    m = fixed.model
    flips = set()
    for index in range(len(dset)):
        s = dset[(1, index)]
        raw_resized = (s["inputs"].numpy() * m.input_std + m.input_mean) * 2**14
        expected = (raw_resized - lo) / step / 255.0
        assert expected.min() > 0 and expected.max() < 1
        # The mapper floors to whole levels (up to 1 level low), the raw path rounds counts.
        diff = expected - s["images"].numpy()
        assert diff.min() > -0.1 / 255 and diff.max() < 1.1 / 255
        flips.add(bool(s["K"][0, 2] < 31.5 - 3))  # principal point moved by a flip
    assert len(flips) == 2  # both flipped and unflipped samples were checked


def test_pose_inputs_are_the_same_window_at_the_pose_resolution(
    data: tuple[Path, Path], tiny_params: Params
) -> None:
    """model.pose_input_scale 2: each sample also holds the group at twice the size, cut by the
    same flip and scale-crop window (its 2×2 mean ≈ the network input) with the matching K."""
    h, w = tiny_params.train.height, tiny_params.train.width
    assert "pose_inputs" not in _dataset(data, tiny_params)[(1, 0)]
    dset = _dataset(data, tiny_params, pose_input_scale=2)
    flips = set()
    for index in range(len(dset)):
        s = dset[(1, index)]
        hi, lo = s["pose_inputs"], s["inputs"]
        assert hi.shape == (3, 1, 2 * h, 2 * w) and hi.dtype == torch.float32
        pooled = torch.nn.functional.avg_pool2d(hi, 2)
        assert (pooled - lo).abs().mean() < 0.1 * (lo - lo.mean()).abs().mean()
        expected_K = scale_intrinsics(s["K"].numpy().astype(np.float64), (h, w), (2 * h, 2 * w))
        np.testing.assert_allclose(s["pose_K"].numpy(), expected_K, rtol=1e-5)
        flips.add(bool(s["K"][0, 2] < (w - 1) / 2 - 3))
    assert len(flips) == 2  # flipped and unflipped windows were both checked


@pytest.mark.slow
def test_pose_network_at_twice_the_resolution_trains_and_evaluates(
    tmp_path: Path, data: tuple[Path, Path], tiny_params: Params, no_tracking: None
) -> None:
    """A whole tiny run with model.pose_input_scale 2 (training steps, validation ATE through
    consecutive_relative_poses), and the stored model rebuilds with the pose network's size."""
    model = dataclasses.replace(tiny_params.model, pose_net="separate_encoder", pose_input_scale=2)
    params = dataclasses.replace(
        tiny_params, model=model, train=dataclasses.replace(tiny_params.train, epochs=1)
    )
    paths = _paths(data, tmp_path)
    result = train(paths, SCENE, params, project_root=tmp_path, progress=False)
    assert np.isfinite(result["final"]["ate"])
    net, stored = load_model(paths.checkpoint_dir / "last.pt", torch.device("cpu"))
    assert stored.model.pose_input_scale == 2 and net.pose_input_scale == 2


def test_a_shallow_alignment_pyramid_is_pointed_out_and_stored(
    tmp_path: Path,
    data: tuple[Path, Path],
    tiny_params: Params,
    no_tracking: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """One alignment level at 48×64 leaves the coarsest level at 48 px a side: training says so
    in one line, and the checkpoint's model aligns with that level count."""
    model = dataclasses.replace(
        tiny_params.model, pose_prior="rotation_from_alignment", alignment_levels=1
    )
    params = dataclasses.replace(
        tiny_params, model=model, train=dataclasses.replace(tiny_params.train, epochs=1)
    )
    paths = _paths(data, tmp_path)
    train(paths, SCENE, params, project_root=tmp_path, progress=False)
    printed = capsys.readouterr().out
    assert "note: model.alignment_levels 1 stops" in printed and "48 px side for 48×64" in printed
    net, stored = load_model(paths.checkpoint_dir / "last.pt", torch.device("cpu"))
    assert stored.model.alignment_levels == 1 and net.alignment_levels == 1


def test_augmentation_is_deterministic_per_key(
    data: tuple[Path, Path], tiny_params: Params
) -> None:
    dset = _dataset(data, tiny_params)
    a, b, c = dset[(0, 3)], dset[(0, 3)], dset[(1, 3)]
    assert torch.equal(a["inputs"], b["inputs"]) and torch.equal(a["K"], b["K"])
    assert not torch.equal(a["K"], c["K"])  # another epoch, another crop


@pytest.mark.parametrize("order", ds.LOSS_IMAGE_ORDERS)
def test_workers_give_identical_batches(
    data: tuple[Path, Path], tiny_params: Params, order: str
) -> None:
    dset = _ordered_dataset(data, tiny_params, order)
    in_process = list(ds.make_loader(dset, 2, 6, seed=3, epoch=4, num_workers=0))
    workers = list(ds.make_loader(dset, 2, 6, seed=3, epoch=4, num_workers=2))
    assert len(in_process) == len(workers) == 3
    for x, y in zip(in_process, workers, strict=True):
        assert torch.equal(x["inputs"], y["inputs"]) and torch.equal(x["images"], y["images"])
        assert torch.equal(x["group"], y["group"])


def test_one_loader_with_persistent_workers_serves_every_epoch(
    data: tuple[Path, Path], tiny_params: Params
) -> None:
    """The training's loader is made once (its spawned workers persist) and pointed at each
    epoch: its batches are those of a fresh in-process loader of that epoch."""
    dset = _dataset(data, tiny_params)
    loader = ds.make_loader(dset, 2, 4, seed=3, epoch=0, num_workers=1)
    assert loader.persistent_workers
    orders = {}
    for epoch in (0, 1, 5):
        fresh = list(ds.make_loader(dset, 2, 4, seed=3, epoch=epoch, num_workers=0))
        served = list(ds.set_epoch(loader, epoch))
        assert len(served) == len(fresh) == 2
        for x, y in zip(fresh, served, strict=True):
            assert torch.equal(x["inputs"], y["inputs"]) and torch.equal(x["group"], y["group"])
        orders[epoch] = torch.cat([b["group"] for b in served]).tolist()
    assert len({tuple(o) for o in orders.values()}) > 1, orders  # the epoch does change them
    with pytest.raises(TypeError, match="set_epoch: a make_loader loader"):
        ds.set_epoch(torch.utils.data.DataLoader(dset), 1)


def test_a_pickled_dataset_carries_the_cache_paths_not_its_arrays(
    data: tuple[Path, Path], tiny_params: Params
) -> None:
    """What a spawned worker receives: the memory-mapped groups re-mapped from the cache's
    files, not pickled as their bytes (356 MB per worker and epoch indoors at 256x320)."""
    import pickle

    dset = _dataset(data, tiny_params)
    mapped_bytes = sum(int(g.nbytes) for g in dset._groups)
    blob = pickle.dumps(dset)
    assert len(blob) < mapped_bytes / 4, (len(blob), mapped_bytes)
    again = pickle.loads(blob)
    assert all(isinstance(g, np.memmap) for g in again._groups)
    for key in [(0, 0), (1, len(dset) - 1)]:
        a, b = dset[key], again[key]
        assert all(np.array_equal(np.asarray(a[k]), np.asarray(b[k])) for k in a)


# --- loss image order (train.loss_image_order) -----------------------------------------------
def _ordered_dataset(
    data: tuple[Path, Path], params: Params, order: str, **kw: Any
) -> ds.GroupDataset:
    mapper = (
        GroupMapping.from_params(params.mapping, SCENE) if order != "map_then_augment" else None
    )
    return _dataset(data, params, loss_image_order=order, mapper=mapper, **kw)


def _group_raw(data: tuple[Path, Path], index: int) -> np.ndarray:
    """uint16 [L, 40, 56]: the raw frames of training group ``index`` (one training sequence)."""
    seq = load_sequence(data[0], TRAIN_SEQ)
    positions = open_cache(data[1]).index(TRAIN_SEQ)[index]
    return np.stack([seq.read_thermal(int(p)) for p in positions])


def test_group_mapping_is_the_map_stage_mapping(
    data: tuple[Path, Path], tiny_params: Params
) -> None:
    mapping = GroupMapping.from_params(tiny_params.mapping, SCENE)
    assert mapping.clip_limit == tiny_params.mapping.clip_limit[SCENE]
    cache = open_cache(data[1])
    for g in range(cache.groups(TRAIN_SEQ).shape[0]):
        np.testing.assert_array_equal(mapping(_group_raw(data, g)), cache.groups(TRAIN_SEQ)[g])


def test_loss_image_orders_agree_without_augmentation(
    data: tuple[Path, Path], tiny_params: Params
) -> None:
    """No flip/crop and training size == processed size: the orders must give the same bits."""
    same_size = ds.Augmentation(40, 56, flip=True, max_scale_crop=0.15, enabled=False)
    cached, fly = (
        _ordered_dataset(data, tiny_params, order, augmentation=same_size)
        for order in ("map_then_augment", "augment_then_map")
    )
    for index in range(len(cached)):
        a, b = cached[(0, index)], fly[(0, index)]
        assert torch.equal(a["images"], b["images"]) and torch.equal(a["inputs"], b["inputs"])
        assert torch.equal(a["K"], b["K"])


def test_augment_then_map_maps_the_augmented_raw_group(
    data: tuple[Path, Path], tiny_params: Params
) -> None:
    """Loss images = map_group(flip → crop → bilinear upsize of the raw counts) / 255, recomputed
    here with numpy/OpenCV directly; the network input is made of the same augmented counts."""
    mp, tp, m = tiny_params.mapping, tiny_params.train, tiny_params.model
    assert mp.method == "tctr_lde" and (tp.height, tp.width) == (48, 64)  # upsizing from 40×56
    dset = _ordered_dataset(data, tiny_params, "augment_then_map")
    flips = set()
    for index in range(len(dset)):
        win = ds.draw_window(dset.rng(2, index), dset.augmentation, 40, 56)
        raw = _group_raw(data, index)
        if win.flip:
            raw = raw[:, :, ::-1]
        crop = raw[:, win.y0 : win.y0 + win.crop_h, win.x0 : win.x0 + win.crop_w]
        up = [
            cv2.resize(f.astype(np.float32), (64, 48), interpolation=cv2.INTER_LINEAR) for f in crop
        ]
        raw_aug = np.rint(np.stack(up)).astype(np.uint16)
        expected = map_group(raw_aug, mp.n_bins, mp.clip_limit[SCENE], mp.tile_grid) / 255.0
        s = dset[(2, index)]
        np.testing.assert_array_equal(s["images"][:, 0].numpy(), expected.astype(np.float32))
        np.testing.assert_array_equal(
            s["inputs"][:, 0].numpy(),
            raw_to_input(raw_aug, m.input_mean, m.input_std, m.input_normalization, m.input_units),
        )
        flips.add(win.flip)
    assert flips == {False, True}


def test_loss_image_orders_differ_under_flip_and_crop(
    data: tuple[Path, Path], tiny_params: Params
) -> None:
    """The point of the switch: same inputs, same geometry, different loss images."""
    cached, fly = (
        _ordered_dataset(data, tiny_params, order)
        for order in ("map_then_augment", "augment_then_map")
    )
    worst = 0.0
    for index in range(len(cached)):
        a, b = cached[(3, index)], fly[(3, index)]
        assert torch.equal(a["inputs"], b["inputs"]) and torch.equal(a["K"], b["K"])
        diff = (a["images"] - b["images"]).abs()
        assert diff.mean() > 3 / 255, index  # not rounding: several whole levels on average
        worst = max(worst, float(diff.max()))
    assert worst > 20 / 255


def test_augment_then_map_is_deterministic_per_key(
    data: tuple[Path, Path], tiny_params: Params
) -> None:
    a, b = (_ordered_dataset(data, tiny_params, "augment_then_map") for _ in range(2))
    for index in range(len(a)):
        x, y = a[(5, index)], b[(5, index)]
        assert torch.equal(x["images"], y["images"]) and torch.equal(x["inputs"], y["inputs"])
    assert not torch.equal(a[(5, 0)]["images"], a[(6, 0)]["images"])  # another epoch, another crop


def test_loss_image_order_is_checked(data: tuple[Path, Path], tiny_params: Params) -> None:
    with pytest.raises(ValueError, match="needs a mapper"):
        _dataset(data, tiny_params, loss_image_order="augment_then_map")
    with pytest.raises(ValueError, match="unknown loss_image_order"):
        _dataset(data, tiny_params, loss_image_order="map_after_augment")


def test_sampler_covers_the_dataset() -> None:
    keys = list(ds.EpochSampler(5, 12, seed=0, epoch=2))
    assert len(keys) == 12 and {e for e, _ in keys} == {2}
    idx = [i for _, i in keys]
    assert sorted(idx[:5]) == list(range(5)) and sorted(idx[5:10]) == list(range(5))
    assert idx != [i for _, i in ds.EpochSampler(5, 12, seed=0, epoch=3)]


# --- the loop ---------------------------------------------------------------------------------
@pytest.mark.slow
def test_reference_run_outputs(reference: tuple[TrainPaths, dict[str, Any], str]) -> None:
    paths, result, _ = reference
    assert result["epochs"] == 3 and result["global_step"] == 6
    on_disk = json.loads(paths.metrics_path.read_text())
    assert on_disk["constant_baseline"]["abs_rel"] == pytest.approx(
        result["constant_baseline"]["abs_rel"]
    )
    for key in ("abs_rel", "a1", "ate", "re", "loss"):
        assert np.isfinite(on_disk["final"][key]), key
    assert on_disk["best"]["abs_rel"] <= on_disk["final"]["abs_rel"]
    assert paths.figure_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for name in ("last", "best_depth", "best_pose"):
        _, stored = load_model(paths.checkpoint_dir / f"{name}.pt", torch.device("cpu"))
        assert stored.train.height == 48
    assert load_checkpoint(paths.checkpoint_dir / "best_depth.pt")["optimizer"] is None
    # the training input range infer checks against (thermodepth.data.units), in every checkpoint:
    # that of the training split's frames, recomputed here
    from thermodepth.data.units import InputRange, training_input_range

    train_seqs = ds.processed_sequences(
        paths.processed_root, open_cache(paths.cache_dir).sequences_in("train")
    )
    expected = training_input_range(
        [len(q) for q in train_seqs], lambda q, i: train_seqs[q].read_thermal(i), "counts14"
    )
    assert 7000 < expected.median_low <= expected.median_high < 9500  # fixture counts ~8000
    for name in ("last", "best_depth", "best_pose"):
        stored = load_checkpoint(paths.checkpoint_dir / f"{name}.pt")["input_range"]
        assert InputRange.from_dict(stored, name) == expected


@pytest.mark.slow
def test_curves_tsv_holds_every_epoch(reference: tuple[TrainPaths, dict[str, Any], str]) -> None:
    """metrics/train_<scene>.tsv: one row per epoch, the epoch records' values, wall seconds."""
    import csv

    paths, result, _ = reference
    assert paths.curves == paths.metrics_path.with_suffix(".tsv")
    with paths.curves.open(newline="") as fh:
        rows = list(csv.DictReader(fh, delimiter="\t"))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3]
    state = load_checkpoint(paths.checkpoint_dir / "last.pt")
    for row, record in zip(rows, state["history"]["epochs"], strict=True):
        for key in ("abs_rel", "ate", "re", "loss", "layout_prior_abs_rel", "static_ate"):
            assert float(row[key]) == record[key], key  # repr: exact round trip
    last = rows[-1]
    assert float(last["abs_rel"]) == result["final"]["abs_rel"]
    seconds = [float(r["seconds"]) for r in rows]
    assert all(s > 0 for s in seconds)
    # the wall times live beside the checkpoint folder, keyed by last.pt's bytes, not in it
    assert "epoch_seconds" not in state["history"]
    sidecar = json.loads(epoch_times_path(paths.checkpoint_dir).read_text())
    assert sidecar["last_sha256"] == _sha256(paths.checkpoint_dir / "last.pt")
    assert seconds == pytest.approx(sidecar["epoch_seconds"], abs=1e-3)


def test_epoch_times_belong_to_their_last_pt(tmp_path: Path) -> None:
    """Wall times are read back only for the last.pt they were written with (by its sha256);
    an older last.pt's own history.epoch_seconds is the fallback, else NaN."""
    ckdir = tmp_path / "checkpoints" / "indoor"
    sha, other = "a" * 64, "b" * 64
    write_epoch_times(ckdir, sha, [1.5, 2.5])
    assert epoch_times_path(ckdir) == tmp_path / "checkpoints" / "indoor.epoch_seconds.json"
    assert not ckdir.exists()  # beside the DVC output, never inside it
    assert read_epoch_times(ckdir, sha, 2) == [1.5, 2.5]
    assert read_epoch_times(ckdir, sha, 1) == [1.5]
    assert read_epoch_times(ckdir, sha, 3, stored=[9.0])[:2] == [1.5, 2.5]
    unknown = read_epoch_times(ckdir, other, 2)
    assert len(unknown) == 2 and all(np.isnan(unknown))
    assert read_epoch_times(ckdir, other, 2, stored=[7.0, 8.0]) == [7.0, 8.0]
    epoch_times_path(ckdir).write_text("{not json")
    assert np.isnan(read_epoch_times(ckdir, sha, 1)).all()


def test_set_aside_keeps_the_newest_runs(tmp_path: Path) -> None:
    from thermodepth.training.resume import previous_dir, prune_previous, set_aside

    ckdir = tmp_path / "checkpoints" / "indoor"
    previous = previous_dir(ckdir)
    for name in ("20261201T000000Z", "20261202T000000Z", "20261202T000000Z-2", "notes"):
        (previous / name).mkdir(parents=True)
    ckdir.mkdir()
    (ckdir / "last.pt").write_bytes(b"x")
    moved = set_aside(ckdir, keep=2)
    assert moved is not None and (moved / "last.pt").read_bytes() == b"x"
    assert sorted(p.name for p in previous.iterdir()) == sorted(
        ["20261202T000000Z-2", moved.name, "notes"]  # the 2 newest runs; foreign folders stay
    )
    assert not list(ckdir.glob("*.pt"))
    assert prune_previous(ckdir, 0) == [previous / "20261202T000000Z-2", moved]
    assert [p.name for p in previous.iterdir()] == ["notes"]
    (ckdir / "last.pt").write_bytes(b"y")
    assert set_aside(ckdir, keep=0) is None  # keep 0: moved and deleted at once
    assert [p.name for p in previous.iterdir()] == ["notes"]


@pytest.mark.slow
def test_mlflow_holds_the_run(reference: tuple[TrainPaths, dict[str, Any], str]) -> None:
    from mlflow.tracking import MlflowClient

    paths, result, uri = reference
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(f"train_{SCENE}")
    assert exp is not None
    # the training run (eval runs of its checkpoints may share the experiment)
    runs = client.search_runs([exp.experiment_id], "attributes.run_name = 'train'")
    assert len(runs) == 1
    run = runs[0]
    assert run.info.status == "FINISHED"
    assert run.data.params["train.height"] == "48"
    assert run.data.params["loss.lambda_gc"] == str(0.5)
    losses = client.get_metric_history(run.info.run_id, "train/loss")
    assert sorted(m.step for m in losses) == list(range(1, 7))
    for key in ("train/loss_photometric", "train/valid_pixels", "train/degenerate_terms"):
        assert len(client.get_metric_history(run.info.run_id, key)) == 6, key
    val = client.get_metric_history(run.info.run_id, "val/abs_rel")
    assert [m.step for m in sorted(val, key=lambda m: m.step)] == [1, 2, 3]
    assert sorted(val, key=lambda m: m.step)[-1].value == pytest.approx(result["final"]["abs_rel"])
    assert run.data.metrics["val/baseline_abs_rel"] == pytest.approx(
        result["constant_baseline"]["abs_rel"]
    )
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"checkpoints", "val_images", "train.json", "train.png"} <= artifacts
    val_images = client.list_artifacts(run.info.run_id, "val_images")
    assert len(val_images) == 3
    assert "train.tsv" in artifacts
    # best_depth.pt is stored once, inside the registered model, not also under checkpoints/
    logged = [a.path for a in client.list_artifacts(run.info.run_id, "checkpoints")]
    assert logged == ["checkpoints/best_pose.pt"]
    run_id = run.info.run_id
    # lineage: the run is tagged with the content hash of each checkpoint it wrote (the
    # checkpoints themselves name no run); the best depth model is registered from it
    for name in ("last", "best_depth", "best_pose"):
        path = paths.checkpoint_dir / f"{name}.pt"
        assert run.data.tags[f"thermodepth.checkpoint_sha256.{name}"] == _sha256(path), name
        assert "mlflow_run_id" not in load_checkpoint(path)
    version = MlflowClient(tracking_uri=uri, registry_uri=uri).get_model_version_by_alias(
        f"thermodepth-{SCENE}", "best"
    )
    assert version.run_id == run_id


@pytest.mark.slow
def test_eval_links_the_training_run_by_checkpoint_hash(
    reference: tuple[TrainPaths, dict[str, Any], str],
    data: tuple[Path, Path],
    tiny_params: Params,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The eval stage finds the training run that wrote its checkpoint by the checkpoint's
    sha256 (a tag of the training run) and nests its own run under it; in a store without
    that training run it still evaluates, unlinked, and says so in one line."""
    import shutil

    from mlflow.tracking import MlflowClient

    from thermodepth import tracking
    from thermodepth.evaluation.depth import evaluate_depth

    paths, _, uri = reference
    params = dataclasses.replace(
        tiny_params, eval=dataclasses.replace(tiny_params.eval, device="cpu", num_figure_frames=1)
    )
    name = params.eval.checkpoint
    monkeypatch.setenv("THERMODEPTH_TRACKING", "on")
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    monkeypatch.delenv("DVC_ROOT", raising=False)
    monkeypatch.chdir(tmp_path)
    stores = {"same": uri, "other": f"sqlite:///{tmp_path / 'other.db'}"}
    for store, store_uri in stores.items():
        monkeypatch.setenv("MLFLOW_TRACKING_URI", store_uri)
        out = tmp_path / store
        evaluate_depth(data[0], paths.checkpoint_dir, SCENE, params, out / "d.json", out / "d.png")
    printed = capsys.readouterr().out
    sha = _sha256(paths.checkpoint_dir / f"{name}.pt")
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(f"train_{SCENE}")
    assert exp is not None
    (train_run,) = client.search_runs([exp.experiment_id], "attributes.run_name = 'train'")
    (linked,) = client.search_runs([exp.experiment_id], "tags.stage = 'eval_depth'")
    assert train_run.data.tags[tracking.checkpoint_tag(name)] == sha
    assert linked.data.tags[tracking.TAG_TRAIN_RUN] == train_run.info.run_id
    assert linked.data.tags[tracking.TAG_PARENT_RUN] == train_run.info.run_id
    assert linked.data.tags[tracking.TAG_EVALUATED_SHA256] == sha
    other = MlflowClient(tracking_uri=stores["other"])
    other_exp = other.get_experiment_by_name(f"train_{SCENE}")
    assert other_exp is not None
    (alone,) = other.search_runs([other_exp.experiment_id], "tags.stage = 'eval_depth'")
    assert tracking.TAG_TRAIN_RUN not in alone.data.tags
    assert alone.data.tags[tracking.TAG_EVALUATED_SHA256] == sha
    unlinked = [line for line in printed.splitlines() if "not linked" in line]
    assert unlinked == [
        f"eval_depth {SCENE}: no training run in {stores['other']} wrote {name}.pt "
        f"(sha256 {sha[:12]}); eval run not linked"
    ]
    # the same bytes elsewhere are the same checkpoint: a copy links to the same run
    copy = tmp_path / "copy"
    shutil.copytree(paths.checkpoint_dir, copy)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    evaluate_depth(data[0], copy, SCENE, params, tmp_path / "c.json", tmp_path / "c.png")
    runs = client.search_runs([exp.experiment_id], "tags.stage = 'eval_depth'")
    assert [r.data.tags[tracking.TAG_TRAIN_RUN] for r in runs] == [train_run.info.run_id] * 2


@pytest.mark.slow
def test_same_seed_same_weights(
    tmp_path: Path,
    data: tuple[Path, Path],
    tiny_params: Params,
    reference: tuple,
    no_tracking: None,
) -> None:
    paths = _paths(data, tmp_path)
    result = train(paths, SCENE, tiny_params, project_root=tmp_path, progress=False)
    _assert_same_run(reference[0].checkpoint_dir, paths.checkpoint_dir)
    assert result == reference[1]


@pytest.mark.slow
def test_resume_after_stop_equals_uninterrupted(
    tmp_path: Path,
    data: tuple[Path, Path],
    tiny_params: Params,
    reference: tuple,
    no_tracking: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    paths = _paths(data, tmp_path)
    train(paths, SCENE, tiny_params, project_root=tmp_path, progress=False, stop_after_epoch=1)
    assert load_checkpoint(paths.checkpoint_dir / "last.pt")["epoch"] == 1
    assert not paths.metrics_path.exists()
    result = train(paths, SCENE, tiny_params, project_root=tmp_path, progress=False)
    printed = capsys.readouterr().out
    assert "resuming from" in printed and "was trained on" not in printed  # same device type
    _assert_same_run(reference[0].checkpoint_dir, paths.checkpoint_dir)
    assert result == reference[1]
    _assert_same_bytes(reference[0].checkpoint_dir, paths.checkpoint_dir)
    # the stopped run's wall time of epoch 1 survives the resume (last.pt does not hold it)
    seconds = [float(row.split("\t")[-1]) for row in paths.curves.read_text().splitlines()[1:]]
    assert len(seconds) == 3 and all(s > 0 for s in seconds), seconds  # NaN > 0 is False
    # the finished run again with keep_complete: nothing trains, the same outputs come back
    last = (paths.checkpoint_dir / "last.pt").read_bytes()
    paths.metrics_path.unlink()
    again = train(paths, SCENE, tiny_params, project_root=tmp_path, progress=False,
                  keep_complete=True)  # fmt: skip
    assert "kept, not retrained" in capsys.readouterr().out
    assert again == reference[1] and json.loads(paths.metrics_path.read_text()) == again
    assert (paths.checkpoint_dir / "last.pt").read_bytes() == last
    assert not previous_dir(paths.checkpoint_dir).exists()


def test_device_label_names_the_cpu_kernels(monkeypatch: pytest.MonkeyPatch) -> None:
    """What the checkpoint's ``devices`` record keeps: a CPU with the kernels it computes with
    (the test processes run the default, portable ones: tests/conftest.py), a CPU whose
    environment does not pin them with its vector instructions, another device by its type (no
    GPU needed to build the label)."""
    assert device_label(torch.device("cpu")) == "cpu:portable"
    monkeypatch.delenv("MKL_CBWR")
    assert device_label(torch.device("cpu")) == f"cpu:{torch.backends.cpu.get_cpu_capability()}"
    assert device_label(torch.device("cuda", 1)) == "cuda"
    assert device_label(torch.device("mps")) == "mps"


@pytest.mark.slow
def test_resume_on_another_device_type_is_noted_and_recorded(
    tmp_path: Path,
    data: tuple[Path, Path],
    tiny_params: Params,
    reference: tuple,
    no_tracking: None,
    capsys: pytest.CaptureFixture[str],
) -> None:
    # An uninterrupted CPU run says so in every checkpoint, with the kernels it computed with.
    here = "cpu:portable"
    assert here == device_label(torch.device("cpu"))
    for name in ("last", "best_depth", "best_pose"):
        assert load_checkpoint(reference[0].checkpoint_dir / f"{name}.pt")["devices"] == [here]
    # As if epoch 1 had run on a GPU, or on a CPU with its native kernels: resuming it here
    # must say that the run now mixes kinds of device.
    for i, before in enumerate(("cuda", "cpu:AVX512")):
        paths = _paths(data, tmp_path / str(i))
        train(paths, SCENE, tiny_params, project_root=tmp_path, progress=False, stop_after_epoch=1)
        last = paths.checkpoint_dir / "last.pt"
        state = torch.load(last, map_location="cpu", weights_only=True)
        state["devices"] = [before]
        torch.save(state, last)
        capsys.readouterr()
        train(paths, SCENE, tiny_params, project_root=tmp_path, progress=False)
        out = capsys.readouterr().out
        assert "resuming from" in out
        assert f"note: {last} was trained on {before}; its remaining epochs run on {here}" in out
        assert load_checkpoint(last)["devices"] == sorted([before, here])
    # a last.pt from before the instruction set was recorded ("cpu"): the same device type, no
    # note; and one from before the record: its epochs stay "unknown", with nothing to note
    for i, record in enumerate((["cpu"], None)):
        older = _paths(data, tmp_path / f"older{i}")
        train(older, SCENE, tiny_params, project_root=tmp_path, progress=False, stop_after_epoch=1)
        last = older.checkpoint_dir / "last.pt"
        state = torch.load(last, map_location="cpu", weights_only=True)
        if record is None:
            del state["devices"]
        else:
            state["devices"] = record
        torch.save(state, last)
        capsys.readouterr()
        train(older, SCENE, tiny_params, project_root=tmp_path, progress=False)
        assert "was trained on" not in capsys.readouterr().out
        expected = sorted([*(record or ["unknown"]), here])
        assert load_checkpoint(last)["devices"] == expected


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _assert_same_bytes(a: Path, b: Path) -> None:
    """Byte for byte, the files DVC hashes: nothing in a checkpoint depends on the run (the
    reference run is tracked, the other not, and their wall times differ), so a resumed or
    repeated training gives checkpoints/<scene> the same DVC hash as an uninterrupted one."""
    for name in ("last", "best_depth", "best_pose"):
        assert (a / f"{name}.pt").read_bytes() == (b / f"{name}.pt").read_bytes(), name


@pytest.mark.slow
def test_resume_after_sigkill_equals_uninterrupted(
    tmp_path: Path,
    data: tuple[Path, Path],
    tiny_params: Params,
    reference: tuple,
    no_tracking: None,
) -> None:
    paths, cmd, env = train_stage_call(data, tmp_path, tiny_params, SCENE)
    proc = subprocess.Popen(
        cmd, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    last = paths.checkpoint_dir / "last.pt"
    try:
        while proc.poll() is None and not last.exists():
            time.sleep(0.01)
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    killed_at = load_checkpoint(last)["epoch"]
    assert 1 <= killed_at < 3  # killed mid-run: something is left to resume
    assert not paths.metrics_path.exists()
    train(paths, SCENE, tiny_params, project_root=tmp_path, progress=False)
    _assert_same_run(reference[0].checkpoint_dir, paths.checkpoint_dir)
    _assert_same_bytes(reference[0].checkpoint_dir, paths.checkpoint_dir)


@pytest.mark.slow
def test_time_limit_stops_after_a_whole_epoch_and_resumes_to_the_same_run(
    tmp_path: Path,
    data: tuple[Path, Path],
    tiny_params: Params,
    reference: tuple,
    no_tracking: None,
) -> None:
    """``--time-limit``: after epoch 1 the next epoch cannot fit in a microsecond, so the stage
    stops there with exit 75, last.pt at epoch 1 and no final output; a resume under a limit
    it fits in ends as the uninterrupted run, byte for byte."""
    paths, cmd, env = train_stage_call(data, tmp_path, tiny_params, SCENE)
    proc = subprocess.run(
        [*cmd, "--time-limit", "1e-8"], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert proc.returncode == 75, proc.stderr
    assert "stopped after epoch 1/3" in proc.stderr and "resume" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert load_checkpoint(paths.checkpoint_dir / "last.pt")["epoch"] == 1
    for final in (paths.metrics_path, paths.figure_path, paths.curves):
        assert not final.exists(), final
    result = train(paths, SCENE, tiny_params, project_root=tmp_path, progress=False,
                   time_limit_s=3600.0)  # fmt: skip
    assert result == reference[1]
    _assert_same_bytes(reference[0].checkpoint_dir, paths.checkpoint_dir)
    bad = subprocess.run([*cmd, "--time-limit", "0"], env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and "--time-limit: expected minutes > 0" in bad.stderr


def test_data_fingerprint_follows_the_data_not_its_place(
    tmp_path: Path, data: tuple[Path, Path]
) -> None:
    """The same files elsewhere (a moved project) fingerprint the same; a changed pose file
    does not (resume decisions and ``last.pt``'s bytes depend on it)."""
    import shutil

    def fingerprint(processed: Path, cache: Path) -> str:
        names = open_cache(cache).sequences_in("train") + read_split(processed, "val", SCENE)
        paths = TrainPaths(processed, cache, tmp_path / "c", tmp_path / "m.json", tmp_path / "f")
        return data_fingerprint(paths, SCENE, processed_sequences(processed, names))

    base = data[0].parent
    moved = tmp_path / "moved" / "deeper"
    shutil.copytree(base, moved)
    here = fingerprint(*data)
    assert fingerprint(moved / data[0].name, moved / data[1].relative_to(base)) == here
    poses = moved / data[0].name / open_cache(data[1]).sequences_in("train")[0] / PROC_POSES
    poses.write_text(poses.read_text() + "\n")
    assert fingerprint(moved / data[0].name, moved / data[1].relative_to(base)) != here


@pytest.mark.slow
def test_changed_params_start_fresh_and_keep_the_old(
    tmp_path: Path, tiny_params: Params, reference: tuple
) -> None:
    import shutil

    fingerprint = load_checkpoint(reference[0].checkpoint_dir / "last.pt")["data_fingerprint"]
    ckdir = tmp_path / "checkpoints"
    shutil.copytree(reference[0].checkpoint_dir, ckdir)
    changed = dataclasses.replace(
        tiny_params, train=dataclasses.replace(tiny_params.train, lr=3e-4)
    )
    decision = decide_resume(ckdir, changed, SCENE, fingerprint)
    assert decision.state is None and "train.lr" in decision.message
    assert decision.moved_to is not None and (decision.moved_to / "last.pt").is_file()
    assert not list(ckdir.glob("*.pt"))

    # Same params but a finished run: retrain (and again keep the old one) ...
    shutil.copytree(reference[0].checkpoint_dir, ckdir, dirs_exist_ok=True)
    kept = decide_resume(ckdir, tiny_params, SCENE, fingerprint, keep_complete=True)
    assert kept.state is not None and "kept, not retrained" in kept.message  # ... unless asked
    assert kept.moved_to is None and (ckdir / "last.pt").is_file()
    assert decide_resume(ckdir, tiny_params, SCENE, "other data", True).state is None
    shutil.copytree(reference[0].checkpoint_dir, ckdir, dirs_exist_ok=True)
    decision = decide_resume(ckdir, tiny_params, SCENE, fingerprint)
    assert decision.state is None and "complete" in decision.message
    # Irrelevant keys (DataLoader workers, the other scene's clip limit) do not block a resume.
    state = load_checkpoint(decision.moved_to / "last.pt")
    state["epoch"] = 1
    torch.save(state, ckdir / "last.pt")
    other = dataclasses.replace(
        tiny_params,
        train=dataclasses.replace(tiny_params.train, num_workers=2),
        mapping=dataclasses.replace(
            tiny_params.mapping, clip_limit={"indoor": 3.0, "outdoor": 9.0}
        ),
    )
    decision = decide_resume(ckdir, other, SCENE, fingerprint)
    assert decision.state is not None and "resuming" in decision.message
    decision = decide_resume(ckdir, tiny_params, SCENE, "other data")
    assert decision.state is None and "data" in decision.message


def test_train_fixes_the_intra_op_thread_count(
    tmp_path: Path, data: tuple[Path, Path], tiny_params: Params, monkeypatch: pytest.MonkeyPatch
) -> None:
    """train.threads is applied before anything is computed (the weights depend on it)."""
    from thermodepth.training import loop

    seen: list[int] = []

    def stop(name: str) -> torch.device:  # the first call after the thread setting
        seen.append(torch.get_num_threads())
        raise InterruptedError

    monkeypatch.setattr(loop, "resolve_device", stop)
    params = dataclasses.replace(
        tiny_params, train=dataclasses.replace(tiny_params.train, threads=3)
    )
    try:
        with pytest.raises(InterruptedError):
            train(_paths(data, tmp_path), SCENE, params, project_root=tmp_path, progress=False)
    finally:
        torch.set_num_threads(1)
    assert seen == [3]


def test_training_curves_draw_each_baseline_beside_the_model(tmp_path: Path) -> None:
    import matplotlib.pyplot as plt

    from thermodepth.training import figures

    records = [
        {"epoch": 1, "abs_rel": 0.30, "baseline_abs_rel": 0.33, "layout_prior_abs_rel": 0.28},
        {"epoch": 2, "abs_rel": 0.27, "baseline_abs_rel": 0.33, "layout_prior_abs_rel": 0.28},
    ]
    fig, ax = plt.subplots()
    for key, style, label in figures._BASELINES["abs_rel"]:
        figures._baseline_line(ax, [1, 2], records, key, style, label)
    drawn = {line.get_label(): list(line.get_ydata()) for line in ax.get_lines()}
    assert drawn == {"constant depth": [0.33, 0.33], "layout prior": [0.28, 0.28]}
    figures._baseline_line(ax, [1, 2], records, "static_ate", "k--", "static camera")
    assert len(ax.get_lines()) == 2  # records without the key (older runs): nothing drawn
    plt.close(fig)
    path = figures.save_training_curves(
        [{**r, "ate": 0.1, "static_ate": 0.2} for r in records],
        np.linspace(1.0, 0.5, 10),
        tmp_path / "curves.png",
        "test",
    )
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
