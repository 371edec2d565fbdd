"""Differentiable Stage-2 losses: chunked Chamfer against brute force, soft voxel IoU against hard IoU."""
import pytest
import torch

from rimr.models.cloud_losses import chamfer_distance, lsgan_loss, nearest_distances, soft_voxel_iou
from rimr.models.cloud_metrics import voxel_iou


def brute_chamfer(a, b):
    d = torch.cdist(a.double(), b.double(), compute_mode="donot_use_mm_for_euclid_dist")
    return d.min(2)[0].mean(1) + d.min(1)[0].mean(1)


@pytest.mark.parametrize("chunk", [7, 1 << 22])
def test_chamfer_matches_brute_force_for_any_chunking(chunk):
    g = torch.Generator().manual_seed(1)
    a, b = torch.rand(3, 301, 3, generator=g), torch.rand(3, 197, 3, generator=g)
    got = chamfer_distance(a, b, chunk_elements=chunk)
    assert torch.allclose(got.double(), brute_chamfer(a, b), atol=1e-6)


def test_chamfer_gradient_matches_brute_force():
    g = torch.Generator().manual_seed(2)
    a = torch.rand(2, 64, 3, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.rand(2, 80, 3, generator=g, dtype=torch.float64)
    chamfer_distance(a, b, chunk_elements=100).sum().backward()
    ours = a.grad.clone()
    a.grad = None
    brute_chamfer(a, b).sum().backward()
    assert torch.allclose(ours, a.grad, atol=1e-10)


def test_chamfer_identical_and_shifted():
    pts = torch.stack(torch.meshgrid(*[torch.arange(5.0)] * 3, indexing="ij"), -1).reshape(1, -1, 3) * 0.1
    assert chamfer_distance(pts, pts).item() == pytest.approx(0.0, abs=1e-6)
    shifted = pts + torch.tensor([0.0, 0.03, 0.0])
    assert chamfer_distance(shifted, pts).item() == pytest.approx(0.06, abs=1e-6)
    # a zero distance must not give a NaN gradient (sqrt at 0)
    x = pts.clone().requires_grad_(True)
    chamfer_distance(x, pts).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_nearest_distances_shapes():
    d_ab, d_ba = nearest_distances(torch.rand(2, 5, 3), torch.rand(2, 9, 3))
    assert d_ab.shape == (2, 5) and d_ba.shape == (2, 9)
    with pytest.raises(ValueError, match="clouds"):
        nearest_distances(torch.rand(5, 3), torch.rand(9, 3))


def test_soft_iou_identical_disjoint_and_bounds():
    g = torch.Generator().manual_seed(3)
    a = torch.rand(1, 200, 3, generator=g)
    same = soft_voxel_iou(a, a, 0.25, sharpness=4096, mass_gain=20).item()
    assert same == pytest.approx(1.0, abs=1e-3)
    far = soft_voxel_iou(a + 10.0, a, 0.25).item()
    assert far == 0.0
    soft = soft_voxel_iou(a, torch.rand(1, 150, 3, generator=g), 0.25).item()
    assert 0.0 < soft < 1.0


def test_soft_iou_has_gradient_for_both_clouds():
    g = torch.Generator().manual_seed(4)
    a = torch.rand(2, 100, 3, generator=g, requires_grad=True)
    b = torch.rand(2, 120, 3, generator=g, requires_grad=True)
    soft_voxel_iou(a, b, 0.2).sum().backward()
    assert torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0
    assert torch.isfinite(b.grad).all() and b.grad.abs().sum() > 0


def test_soft_iou_gradient_moves_points_towards_overlap():
    # a single predicted point off the centre of the target's voxel, above it on every axis:
    # descending 1 - IoU moves it down on every axis, and a small step raises the IoU
    target = torch.tensor([[[0.05, 0.05, 0.05]]])
    p = torch.tensor([[[0.12, 0.06, 0.053]]], requires_grad=True)
    loss = 1 - soft_voxel_iou(p, target, 0.1)
    loss.sum().backward()
    assert (p.grad > 0).all()
    with torch.no_grad():
        assert soft_voxel_iou(p - 1e-3 * p.grad / p.grad.norm(), target, 0.1) > 1 - loss


def test_soft_iou_tends_to_hard_iou_as_splat_sharpens():
    g = torch.Generator().manual_seed(5)
    a = torch.rand(500, 3, generator=g, dtype=torch.float64)
    b = torch.rand(400, 3, generator=g, dtype=torch.float64) * 1.2
    hard = voxel_iou(a.numpy(), b.numpy(), 0.2)
    errors = [abs(soft_voxel_iou(a[None], b[None], 0.2, sharpness=s, mass_gain=k).item() - hard)
              for s, k in ((1, 1), (64, 20), (4096, 20), (2 ** 16, 20))]
    assert errors[0] > 0.02  # trilinear with unit gain is a genuinely soft score
    assert errors[0] > errors[1] > errors[2] > errors[3]
    # the limit: only points within ~1e-5 voxel of a voxel face still split their mass
    assert errors[3] < 1e-6


def test_lsgan_loss():
    s = torch.tensor([1.0, 0.0, 0.5])
    assert lsgan_loss(s, real=True).item() == pytest.approx((0 + 1 + 0.25) / 3)
    assert lsgan_loss(s, real=False).item() == pytest.approx((1 + 0 + 0.25) / 3)
