import torch

from nfe_engine.model.triplane import prepare_planes, sample_from_planes, sample_from_planes_reference


def test_fast_sampling_equals_reference_including_outside_box():
    planes = torch.randn(2, 3, 7, 16, 16)
    pts = torch.rand(2, 500, 3) * 1.4 - 0.7  # partly outside the unit box: zero padding
    ref = sample_from_planes_reference(planes, pts, box_warp=1.0)
    torch.testing.assert_close(sample_from_planes(planes, pts, 1.0), ref)
    torch.testing.assert_close(sample_from_planes(prepare_planes(planes), pts, 1.0), ref)


def test_planes_are_xy_xz_zx_as_in_eg3d():
    # A plane whose value encodes its u (width) coordinate reveals which world axis feeds it.
    n = 64
    u = torch.linspace(-1, 1, n).expand(n, n)  # value = normalised u
    planes = u.expand(1, 3, 1, n, n).clone()
    pt = torch.tensor([[[0.1, 0.2, 0.3]]])  # world; grid coordinate = 2 * world
    f = sample_from_planes_reference(planes, pt, box_warp=1.0)[0, :, 0, 0]
    torch.testing.assert_close(f, torch.tensor([0.2, 0.2, 0.6]), atol=0.02, rtol=0)  # u = x, x, z
