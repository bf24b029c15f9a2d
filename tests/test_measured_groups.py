"""thermodepth.measured_groups: the groups the loss diagnostics walk, with their GT."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from diagnostics_helpers import tiny_measured_data
from thermodepth.data.processed import load_split
from thermodepth.mapcache import open_cache
from thermodepth.measured_groups import measured_groups
from thermodepth.params import load_params


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    return tiny_measured_data(tmp_path_factory.mktemp("groups"))


def _homogeneous(pose: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :] = pose
    return out


@pytest.mark.parametrize("stride", [1, 2, 4])
def test_every_stride_th_group_with_its_gt(data: tuple[Path, Path, Path], stride: int) -> None:
    processed, cache_dir, params_file = data
    params = load_params(params_file)
    cache = open_cache(cache_dir)
    val = load_split(processed, "val", "indoor")
    prior = np.linspace(1.0, 5.0, val[0].shape[0])[:, None] * np.ones(val[0].shape)
    groups = list(measured_groups(val, cache, prior, params, stride, "test"))
    index = cache.index("indoor_val1")
    assert [g.group for g in groups] == list(range(0, len(index), stride))
    for g in groups:
        assert g.positions == [int(p) for p in index[g.group]]
        assert g.gt.shape == (3, params.train.height, params.train.width)
        assert g.prior.shape == (params.train.height, params.train.width)
        # the prior's rows keep their order (a resize, not a shuffle)
        assert np.all(np.diff(g.prior[:, 0]) >= 0)
        # the GT transforms, recomputed from the poses: ref_T_tgt = inv(world_T_ref) world_T_tgt
        world = [_homogeneous(g.sequence.poses[p]) for p in g.positions]
        for ref in range(3):
            expected = np.linalg.inv(world[ref]) @ world[1]
            np.testing.assert_allclose(g.ref_T_tgt[ref], expected, atol=1e-9)
        np.testing.assert_allclose(g.ref_T_tgt[1], np.eye(4), atol=1e-12)


def test_bad_stride_and_prior_are_refused(data: tuple[Path, Path, Path]) -> None:
    processed, cache_dir, params_file = data
    params = load_params(params_file)
    cache = open_cache(cache_dir)
    val = load_split(processed, "val", "indoor")
    prior = np.ones(val[0].shape)
    with pytest.raises(ValueError, match="stride >= 1"):
        next(measured_groups(val, cache, prior, params, 0, "test"))
    with pytest.raises(ValueError, match=r"indoor_val1.*layout prior is"):
        next(measured_groups(val, cache, np.ones((5, 5)), params, 1, "test"))
