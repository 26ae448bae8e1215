"""LF-DNN shapes and size; hybrid loss on hand-computed cases."""

import math

import pytest
import torch

from lftrain.lfdnn.loss import hybrid_loss, nonzero_weight, quality, weighted_mae
from lftrain.lfdnn.model import LFDNN, ModelSpec, model_size_mb, parameter_count


def test_shapes_any_input_size_and_upsampling():
    m = LFDNN(views=9, slices=5, spec=ModelSpec.preset("tiny"))
    for h, w in ((7, 7), (12, 9)):
        assert m(torch.zeros(2, 9, h, w)).shape == (2, 5, h, w)
    m2 = LFDNN(views=4, slices=3, spec=ModelSpec.preset("tiny"), upsample=2)
    assert m2(torch.zeros(1, 4, 5, 6)).shape == (1, 3, 10, 12)
    with pytest.raises(ValueError, match="expected input"):
        m(torch.zeros(1, 8, 5, 5))


def test_paper_preset_parameter_count():
    # stem 324*256*9 + 256, seven residual blocks of two 256x256 3x3 convs, the up conv, head to 71
    m = LFDNN(views=324, slices=71, spec=ModelSpec.preset("paper"))
    conv = lambda i, o: i * o * 9 + o  # noqa: E731
    want = conv(324, 256) + 7 * 2 * conv(256, 256) + conv(256, 256) + conv(256, 71)
    assert parameter_count(m) == want
    # 746,752 + 15 x 590,080 + 163,655: ~9.8 M (the paper reports ~30 M; see docs/model.md)
    assert want == 9_761_607
    assert model_size_mb(m) == pytest.approx(want * 4 / 1e6)


def test_config_round_trip():
    m = LFDNN(views=6, slices=4, spec=ModelSpec(8, 1, 2), upsample=3)
    again = LFDNN.from_config(m.config())
    assert again.config() == m.config()


def test_nonzero_weight_rule():
    assert float(nonzero_weight(0.1)) == pytest.approx(100.0)
    assert float(nonzero_weight(1.0)) == pytest.approx(5.0)
    assert float(nonzero_weight(0.5)) == pytest.approx(100 * 5 ** (-math.log10(20)))
    assert float(nonzero_weight(0.01)) == pytest.approx(100.0)  # clipped
    assert float(nonzero_weight(3.0)) == pytest.approx(5.0)


def test_quality_hand_computed():
    t = torch.tensor([[1.0, 0.0, 2.0, 0.0]])
    assert float(quality(t, t)) == pytest.approx(1.0, abs=1e-6)
    p = torch.tensor([[0.0, 1.0, 0.0, 1.0]])
    assert float(quality(p, t)) == 0.0
    p = torch.tensor([[1.0, 1.0, 1.0, 0.0]])
    # (1 + 2) / sqrt(5 * 3)
    assert float(quality(p, t)) == pytest.approx(3 / math.sqrt(15), rel=1e-5)


def test_weighted_mae_hand_computed():
    t = torch.tensor([[0.0, 0.5, 0.0, 1.0]])
    p = torch.tensor([[0.1, 0.25, 0.0, 0.5]])
    # zero voxels: 0.1 + 0; non-zero: w (0.25 + 0.5); over N = 4
    got = weighted_mae(p, t, torch.tensor([10.0]))
    assert float(got) == pytest.approx((0.1 + 10 * 0.75) / 4)


def test_hybrid_loss_hand_computed_and_safe():
    t = torch.tensor([[[0.0, 1.0], [0.0, 0.0]]])
    p = torch.tensor([[[0.0, 0.5], [0.5, 0.0]]])
    mae = (0.5 + 5 * 0.5) / 4  # C = 1: w_n = 5
    q = 0.5 / math.sqrt((1 + 1e-6) * (0.5 + 1e-6))
    assert float(hybrid_loss(p, t, 1.0)) == pytest.approx(mae + 2 * (1 - q), rel=1e-5)
    # all-zero prediction, empty target, both: finite values and finite gradients
    for pred, targ in (
        (torch.zeros(1, 2, 2), t),
        (p, torch.zeros(1, 2, 2)),
        (torch.zeros(1, 2, 2), torch.zeros(1, 2, 2)),
    ):
        x = pred.clone().requires_grad_(True)
        loss = hybrid_loss(x, targ, 0.5)
        loss.backward()
        assert torch.isfinite(loss) and torch.isfinite(x.grad).all()


def test_loss_is_float32_under_autocast():
    m = LFDNN(views=3, slices=2, spec=ModelSpec.preset("tiny"))
    x = torch.rand(2, 3, 6, 6)
    t = (torch.rand(2, 2, 6, 6) > 0.9).float()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = m(x)
        loss = hybrid_loss(out, t, torch.tensor([0.1, 1.0]))
    assert out.dtype == torch.bfloat16 and loss.dtype == torch.float32 and torch.isfinite(loss)
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters())
