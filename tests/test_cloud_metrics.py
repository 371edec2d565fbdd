"""Stage-2 evaluation metrics on hand-made clouds with answers computed by hand."""
import numpy as np
import pytest
import torch

from rimr.models.cloud_metrics import chamfer_m, fscore, score_cloud, summarize, voxel_iou


def grid(nx=10, ny=6, nz=4, spacing=0.1, origin=(0.0, 0.0, 0.0)):
    """A regular grid of points at voxel centres (spacing s, first centre at origin + s/2)."""
    i, j, k = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    pts = (np.stack([i, j, k], -1).reshape(-1, 3) + 0.5) * spacing
    return pts + np.asarray(origin)


def test_identical_clouds():
    g = grid()
    assert chamfer_m(g, g) == pytest.approx(0.0, abs=1e-9)
    assert voxel_iou(g, g, 0.1) == pytest.approx(1.0, abs=1e-6)
    assert fscore(g, g, 0.01) == 1.0


def test_shift_smaller_than_half_spacing_gives_chamfer_2d():
    # every point's nearest neighbour is its own shifted copy, at distance d, both ways
    g = grid(spacing=0.1)
    for d in (0.004, 0.02, 0.049):
        assert chamfer_m(g + [d, 0, 0], g) == pytest.approx(2 * d, abs=1e-9)
        assert chamfer_m(g + [0, 0, -d], g) == pytest.approx(2 * d, abs=1e-9)
    # F-score: every distance is d, so F = 1 for a threshold above d and 0 below
    assert fscore(g + [0.03, 0, 0], g, 0.05) == 1.0
    assert fscore(g + [0.03, 0, 0], g, 0.02) == 0.0


def test_asymmetric_chamfer():
    a = np.zeros((1, 3))
    b = np.array([[1.0, 0, 0], [3.0, 0, 0]])
    # a -> b: 1; b -> a: (1 + 3) / 2 = 2
    assert chamfer_m(a, b) == pytest.approx(3.0, abs=1e-12)
    assert chamfer_m(b, a) == pytest.approx(3.0, abs=1e-12)


def test_disjoint_clouds():
    g = grid()
    far = g + [10.0, 0, 0]
    assert voxel_iou(far, g, 0.1) == 0.0
    assert fscore(far, g, 0.1) == 0.0
    # Chamfer: every nearest distance is known exactly: grid 10 x 0.1 = 1 m long, shift 10 m
    # point x in far -> nearest in g is the last column (x = 0.95): distance 10 + x_g - 0.95
    x = g[:, 0]
    expected = 2 * np.mean(10.0 + x - 0.95)
    assert chamfer_m(far, g) == pytest.approx(expected, rel=1e-12)


def test_partial_overlap_iou_and_fscore():
    a = grid(nx=10, ny=1, nz=1)                      # voxels x = 0..9
    b = grid(nx=10, ny=1, nz=1, origin=(0.5, 0, 0))  # voxels x = 5..14
    assert voxel_iou(a, b, 0.1) == pytest.approx(5 / 15, abs=1e-6)
    # coarser voxels of 0.2 m: a -> {0..4}, b -> {2..7}; shared {2, 3, 4}, union 8
    assert voxel_iou(a, b, 0.2) == pytest.approx(3 / 8, abs=1e-6)
    # pred = gt plus as many far-away points: precision 1/2, recall 1 -> F = 2/3
    pred = np.concatenate([a, a + [50.0, 0, 0]])
    assert fscore(pred, a, 0.01) == pytest.approx(2 / 3, abs=1e-12)


def test_many_points_per_voxel_count_once():
    rng = np.random.default_rng(0)
    a = rng.uniform(0.0, 0.1, (200, 3))  # all in voxel (0, 0, 0)
    b = rng.uniform(0.0, 0.1, (5, 3)) + [0.1, 0, 0]  # all in voxel (1, 0, 0)
    assert voxel_iou(a, np.concatenate([a, b]), 0.1) == pytest.approx(1 / 2, abs=1e-6)


def test_score_and_summary_agree_with_single_metrics():
    g = grid()
    p = g + [0.03, 0, 0]
    s = score_cloud(torch.as_tensor(p, dtype=torch.float32), g, voxel_sizes_m=(0.1,), thresholds_m=(0.05,))
    assert s.chamfer_m == pytest.approx(0.06, abs=1e-6)  # float32 input: ~1e-8 m rounding
    assert s.iou[0.1] == voxel_iou(p, g, 0.1)
    assert s.fscore[0.05] == 1.0
    table = summarize([s, score_cloud(g, g, (0.1,), (0.05,))])
    assert table["count"] == 2
    assert table["chamfer_m"]["mean"] == pytest.approx(0.03, abs=1e-6)
    assert table["chamfer_m"]["std"] == pytest.approx(0.03, abs=1e-6)
    assert table["fscore"]["0.05"] == 1.0


def test_bad_input_is_rejected():
    with pytest.raises(ValueError, match="cloud"):
        chamfer_m(np.zeros((0, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="non-finite"):
        chamfer_m(np.full((2, 3), np.nan), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="voxel"):
        voxel_iou(np.zeros((2, 3)), np.zeros((3, 3)), 0.0)
