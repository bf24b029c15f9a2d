"""Mapping cache (map stage): group definition, writer/reader round trip, atomicity, stage."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from thermodepth.mapcache import group_positions, open_cache, write_cache
from thermodepth.mapping import apply_method, map_group
from thermodepth.params import MappingParams

ROOT = Path(__file__).resolve().parents[1]
H, W = 16, 20

PARAMS = MappingParams(
    method="tctr_lde",
    n_bins=30,
    clip_limit={"indoor": 3.0, "outdoor": 2.0},
    tile_grid=2,
    sequence_length=3,
    interval=2,
    workers=1,
)


def _write_sequence(root: Path, name: str, num_frames: int, seed: int) -> np.ndarray:
    """Processed-layout sequence (uint16 frames, poses, K); returns the frames ``[N, H, W]``."""
    rng = np.random.default_rng(seed)
    frames = rng.integers(7900, 8100, (num_frames, H, W)).astype(np.uint16)
    frames[:, 2:5, 3:7] += np.arange(num_frames, dtype=np.uint16)[:, None, None] * 200  # hot spot
    thermal = root / name / "Thermal"
    thermal.mkdir(parents=True)
    for i, frame in enumerate(frames, start=1):
        assert cv2.imwrite(str(thermal / f"{i:06d}.png"), frame)
    pose = np.hstack([np.eye(3), [[0.0], [0.0], [0.1]]]).ravel()
    np.savetxt(root / name / "poses_T.txt", np.tile(pose, (num_frames, 1)))
    np.savetxt(root / name / "cam_T.txt", [[20.0, 0, W / 2], [0, 20.0, H / 2], [0, 0, 1]])
    return frames


@pytest.fixture
def processed(tmp_path: Path) -> tuple[Path, dict[str, np.ndarray]]:
    root = tmp_path / "processed"
    seqs = {
        "indoor_a": _write_sequence(root, "indoor_a", 9, 0),
        "indoor_b": _write_sequence(root, "indoor_b", 6, 1),
        "indoor_v": _write_sequence(root, "indoor_v", 5, 2),
        "indoor_short": _write_sequence(root, "indoor_short", 4, 3),
    }
    (root / "train_indoor.txt").write_text("indoor_a\n# a comment\nindoor_b\n\n")
    (root / "val_indoor.txt").write_text("indoor_v\nindoor_short\n")
    return root, seqs


# --- groups -------------------------------------------------------------------------------------
def test_group_positions_by_hand() -> None:
    np.testing.assert_array_equal(group_positions(12, 3, 5), [[0, 5, 10], [1, 6, 11]])
    np.testing.assert_array_equal(group_positions(11, 3, 5), [[0, 5, 10]])
    np.testing.assert_array_equal(group_positions(9, 5, 2), [[0, 2, 4, 6, 8]])
    np.testing.assert_array_equal(group_positions(5, 3, 1), [[0, 1, 2], [1, 2, 3], [2, 3, 4]])
    empty = group_positions(10, 3, 5)
    assert empty.shape == (0, 3) and empty.dtype == np.int64
    with pytest.raises(ValueError, match="odd"):
        group_positions(10, 4, 1)
    with pytest.raises(ValueError, match="interval"):
        group_positions(10, 3, 0)


@pytest.mark.parametrize("length", [2, 1])
def test_params_reject_even_or_too_short_groups(length: int) -> None:
    with pytest.raises(ValueError, match="sequence_length"):
        dataclasses.replace(PARAMS, sequence_length=length)


def test_params_need_both_clip_limits() -> None:
    with pytest.raises(ValueError, match="clip_limit"):
        dataclasses.replace(PARAMS, clip_limit={"indoor": 3.0})
    with pytest.raises(ValueError, match=r"clip_limit\.outdoor"):
        dataclasses.replace(PARAMS, clip_limit={"indoor": 3.0, "outdoor": 0.0})


# --- writer / reader ----------------------------------------------------------------------------
@pytest.mark.parametrize("workers", [1, 2])
def test_roundtrip_matches_independent_mapping(
    processed: tuple[Path, dict[str, np.ndarray]], tmp_path: Path, workers: int
) -> None:
    root, seqs = processed
    out = tmp_path / "mapped" / "indoor"
    manifest = write_cache(root, out, "indoor", dataclasses.replace(PARAMS, workers=workers))
    cache = open_cache(out)
    assert cache.manifest == manifest == json.loads((out / "manifest.json").read_text())
    assert manifest["clip_limit"] == 3.0 and manifest["scene"] == "indoor"
    assert cache.sequences == sorted(seqs)
    assert cache.sequences_in("train") == ["indoor_a", "indoor_b"]
    assert cache.sequences_in("val") == ["indoor_short", "indoor_v"]
    # N frames, span (L-1)·interval = 4 → N - 4 groups (indoor_short has 4 frames: none).
    expected_groups = {"indoor_a": 5, "indoor_b": 2, "indoor_v": 1, "indoor_short": 0}
    for name, frames in seqs.items():
        groups, index = cache.groups(name), cache.index(name)
        n = expected_groups[name]
        assert manifest["sequences"][name]["groups"] == n
        assert groups.shape == (n, 3, H, W) and groups.dtype == np.uint8
        expected_index = np.array([[t - 2, t, t + 2] for t in range(2, 2 + n)]).reshape(n, 3)
        np.testing.assert_array_equal(index, expected_index)
        for g in range(n):
            # Recomputed from the raw frames of the group, indoor clip limit 3.
            expected = map_group(frames[index[g]], 30, 3.0, 2)
            np.testing.assert_array_equal(groups[g], expected)
    assert isinstance(cache.groups("indoor_a"), np.memmap)
    # The middle frame of overlapping groups differs with the group (group-wise mapping).
    a = cache.groups("indoor_a")
    assert not np.array_equal(a[0, 2], a[2, 0])  # frame 4 in group 0 and group 2


def test_other_method_and_scene_clip(
    processed: tuple[Path, dict[str, np.ndarray]], tmp_path: Path
) -> None:
    root, seqs = processed
    for split in ("train", "val"):
        (root / f"{split}_outdoor.txt").write_text("indoor_a\n" if split == "train" else "")
    outdoor = write_cache(root, tmp_path / "o", "outdoor", PARAMS)
    assert outdoor["clip_limit"] == 2.0
    np.testing.assert_array_equal(
        open_cache(tmp_path / "o").groups("indoor_a")[0],
        map_group(seqs["indoor_a"][[0, 2, 4]], 30, 2.0, 2),
    )
    write_cache(root, tmp_path / "r", "indoor", dataclasses.replace(PARAMS, method="raw"))
    np.testing.assert_array_equal(
        open_cache(tmp_path / "r").groups("indoor_b")[1],
        apply_method(seqs["indoor_b"][[1, 3, 5]], "raw", 30, 3.0, 2),
    )


def test_check_params(processed: tuple[Path, dict[str, np.ndarray]], tmp_path: Path) -> None:
    root, _ = processed
    write_cache(root, tmp_path / "c", "indoor", PARAMS)
    cache = open_cache(tmp_path / "c")
    cache.check_params(dataclasses.replace(PARAMS, workers=7), "indoor")  # workers: no effect
    with pytest.raises(ValueError, match=r"n_bins=30 \(params: 20\)"):
        cache.check_params(dataclasses.replace(PARAMS, n_bins=20), "indoor")
    with pytest.raises(ValueError, match="scene"):
        cache.check_params(PARAMS, "outdoor")


def test_failed_write_leaves_previous_cache(
    processed: tuple[Path, dict[str, np.ndarray]], tmp_path: Path
) -> None:
    root, _ = processed
    out = tmp_path / "mapped" / "indoor"
    write_cache(root, out, "indoor", PARAMS)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    # A corrupt frame in the last sequence: the run fails after writing the earlier ones.
    (root / "indoor_v" / "Thermal" / "000003.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match=r"000003\.png"):
        write_cache(root, out, "indoor", dataclasses.replace(PARAMS, n_bins=10))
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in out.parent.iterdir()) == ["indoor"]  # no temp dirs left
    with pytest.raises(ValueError):
        write_cache(root, tmp_path / "fresh", "indoor", PARAMS)
    assert not (tmp_path / "fresh").exists()


def test_bad_splits(processed: tuple[Path, dict[str, np.ndarray]], tmp_path: Path) -> None:
    root, _ = processed
    (root / "val_indoor.txt").write_text("indoor_a\n")
    with pytest.raises(ValueError, match="listed in both"):
        write_cache(root, tmp_path / "x", "indoor", PARAMS)
    (root / "val_indoor.txt").write_text("indoor_missing\n")
    with pytest.raises(ValueError, match="processed sequence not found"):
        write_cache(root, tmp_path / "x", "indoor", PARAMS)
    with pytest.raises(FileNotFoundError, match=r"train_outdoor\.txt"):
        write_cache(root, tmp_path / "x", "outdoor", PARAMS)


def test_open_cache_rejects_incomplete_caches(
    processed: tuple[Path, dict[str, np.ndarray]], tmp_path: Path
) -> None:
    root, _ = processed
    out = tmp_path / "c"
    with pytest.raises(ValueError, match="manifest not found"):
        open_cache(out)
    write_cache(root, out, "indoor", PARAMS)
    np.save(out / "indoor_b.index.npy", np.zeros((2, 3), dtype=np.int64))
    with pytest.raises(ValueError, match=r"indoor_b\.index\.npy: rows are not t \+ 2"):
        open_cache(out)
    np.save(out / "indoor_b.index.npy", np.zeros((3, 3), dtype=np.int64))
    with pytest.raises(ValueError, match=r"expected int64 \[2, 3\]"):
        open_cache(out)
    (out / "indoor_b.index.npy").unlink()
    with pytest.raises(ValueError, match=r"indoor_b\.index\.npy: missing"):
        open_cache(out)
    (out / "manifest.json").write_text('{"method": "tctr_lde"}')
    with pytest.raises(ValueError, match="manifest needs the keys"):
        open_cache(out)


# --- the stage ----------------------------------------------------------------------------------
def _stage_params(tmp_path: Path) -> Path:
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    params["mapping"].update(tile_grid=2, interval=2, workers=1)
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(params))
    return path


def test_stage_script(processed: tuple[Path, dict[str, np.ndarray]], tmp_path: Path) -> None:
    root, _ = processed
    params = _stage_params(tmp_path)
    script = str(ROOT / "pipeline" / "map_groups.py")
    out = tmp_path / "mapped" / "indoor"
    cmd = [
        sys.executable,
        script,
        str(root),
        str(out),
        "--scene",
        "indoor",
        "--params",
        str(params),
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    assert "8 groups from 4 sequences" in done.stdout
    assert open_cache(out).manifest["clip_limit"] == 3.0
    (root / "val_indoor.txt").unlink()
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    assert done.returncode == 1
    assert done.stderr.strip().splitlines()[-1].startswith("error: ")
    assert "val_indoor.txt" in done.stderr and "Traceback" not in done.stderr


def test_dvc_map_stage_depends_on_mapping_params_only() -> None:
    """Editing train.* (or mapping.workers) must not rerun the map stage; every other mapping
    key (and this scene's clip limit) must."""
    stage = yaml.safe_load((ROOT / "dvc.yaml").read_text())["stages"]["map"]
    assert stage["foreach"] == ["indoor", "outdoor"]
    keys = set(stage["do"]["params"])
    fields = {f.name for f in dataclasses.fields(MappingParams)} - {"workers", "clip_limit"}
    assert keys == {f"mapping.{f}" for f in fields} | {"mapping.clip_limit.${item}"}
    deps = stage["do"]["deps"]
    assert "data/processed" in deps and "src/thermodepth/mapcache.py" in deps
    assert not any("train" in d for d in deps)
