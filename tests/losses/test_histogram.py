import math

import torch

from nfe_engine.labels import label_index
from nfe_engine.losses.histogram import BINS, hellinger, part_histogram_loss, rgb_uv_histogram


def _bin(value: float) -> int:
    centres = torch.linspace(-3, 3, BINS)
    return int((centres - value).abs().argmin())


def test_single_colour_votes_at_its_log_chroma():
    img = torch.tensor([0.5, 0.25, 0.125]).reshape(1, 3, 1, 1).expand(1, 3, 4, 4)
    h = rgb_uv_histogram(img)
    assert h.shape == (1, 3, BINS, BINS)
    torch.testing.assert_close(h.sum(), torch.tensor(1.0))
    # R plane: u = log(R/G) = log 2, v = log(R/B) = log 4; B plane: u = log(B/R) = -log 4, v = log(B/G) = -log 2
    r = h[0, 0]
    assert divmod(int(r.argmax()), BINS) == (_bin(math.log(2)), _bin(math.log(4)))
    b = h[0, 2]
    assert divmod(int(b.argmax()), BINS) == (_bin(-math.log(4)), _bin(-math.log(2)))
    g = h[0, 1]  # G plane: u = log(G/R) = -log 2, v = log(G/B) = log 2
    assert divmod(int(g.argmax()), BINS) == (_bin(-math.log(2)), _bin(math.log(2)))


def test_hellinger_is_zero_for_equal_and_one_for_disjoint():
    a = rgb_uv_histogram(torch.tensor([0.8, 0.2, 0.1]).reshape(1, 3, 1, 1))
    b = rgb_uv_histogram(torch.tensor([0.1, 0.2, 0.8]).reshape(1, 3, 1, 1))
    assert hellinger(a, a).item() < 1e-4
    assert 0.95 < hellinger(a, b).item() <= 1.0


def test_mask_selects_pixels_and_gradients_flow():
    img = torch.rand(1, 3, 8, 8, requires_grad=True)
    mask = torch.zeros(1, 8, 8)
    mask[0, :4] = 1
    h = rgb_uv_histogram(img, mask)
    h_top = rgb_uv_histogram(img[:, :, :4])
    torch.testing.assert_close(h, h_top)
    hellinger(h, rgb_uv_histogram(torch.rand(1, 3, 8, 8))).sum().backward()
    assert img.grad is not None and img.grad[:, :, 4:].abs().sum() == 0 and img.grad[:, :, :4].abs().sum() > 0


def test_part_loss_is_zero_for_identical_parts_and_weighted_by_label():
    labels = torch.zeros(3, 8, 8, dtype=torch.long)
    labels[:, :4] = label_index("hair")
    labels[:, 4:] = label_index("skin")
    img = torch.rand(1, 3, 8, 8).expand(3, -1, -1, -1).clone()
    assert part_histogram_loss(img, labels).item() < 1e-3
    changed = img.clone()
    changed[1, :, :4] = torch.tensor([0.9, 0.1, 0.1]).reshape(3, 1, 1)  # hair of sample 1 turns red
    loss = part_histogram_loss(changed, labels)
    only_hair = part_histogram_loss(changed, labels, weights={"hair": 5 / 15})
    torch.testing.assert_close(loss, only_hair, atol=1e-3, rtol=0)
    assert loss.item() > 0.05
