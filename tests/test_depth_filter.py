"""Flying-pixel removal on hand-made depth images with known answers."""
import torch

from rimr.models.depth_filter import drop_flying_pixels


def _image():
    d = torch.zeros(1, 20, 20)
    d[0, 4:16, 4:16] = 1.2   # outer blend ring (flying)
    d[0, 5:15, 5:15] = 2.5   # inner blend ring (flying)
    d[0, 6:14, 6:14] = 4.0   # the object
    d[0, 8:10, 8:10] = 3.5   # a part standing 0.5 m proud inside the object (a real depth step)
    return d


def test_blend_rings_go_object_and_inner_step_stay():
    d = _image()
    out = drop_flying_pixels(d, jump_m=0.3)
    expected = torch.zeros_like(d)
    expected[0, 6:14, 6:14] = 4.0
    expected[0, 8:10, 8:10] = 3.5
    assert torch.equal(out, expected)


def test_a_sharp_silhouette_is_kept_whole():
    d = torch.zeros(2, 10, 10)
    d[:, 2:8, 2:8] = 5.0
    d[1, 2:8, 2:5] = 5.2  # a tilted surface: small steps stay
    assert torch.equal(drop_flying_pixels(d, jump_m=0.3), d)


def test_off_and_iteration_limit():
    d = _image()
    assert torch.equal(drop_flying_pixels(d, jump_m=0.0), d)
    one = drop_flying_pixels(d, jump_m=0.3, iterations=1)  # only the outer ring goes
    assert torch.all(one[0, 4, 4:16] == 0) and torch.all(one[0, 5, 5:15] == 2.5)
