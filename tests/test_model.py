"""Tests of core.model: shapes, Table 1 parameter count, ConvGRU equations, training, streaming."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from core.errors import ModelConfigError
from core.model import (
    ConvGRUCell,
    Encoder,
    ModelConfig,
    OnlyCNN,
    PoseConvGRU,
    PoseHead,
    StackedConvGRU,
    build_model,
    encoder_output_size,
    init_weights,
    min_input_size,
)

VARIANTS = ["PoseConvGRU", "onlyCNN"]

# Small, fast configuration: width 1/16, 128 x 256 input -> 1 x 2 encoder map.
SMALL = {"width": 1 / 16, "image_height": 128, "image_width": 256}


def small_cfg(variant: str, **kw) -> ModelConfig:
    return ModelConfig(variant=variant, **{**SMALL, **kw})


def clip(b: int, t: int, h: int, w: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, t, 3, h, w, generator=g) - 0.5


@pytest.fixture(scope="module")
def encoder_w1() -> Encoder:
    torch.manual_seed(0)
    return Encoder(1.0)


# ----------------------------------------------------------------------------------------------
# Shapes


def test_encoder_output_size_paper():
    assert encoder_output_size(384, 1280) == (3, 10)
    assert min_input_size() == 65
    assert encoder_output_size(64, 64) == (0, 0)
    assert encoder_output_size(65, 65) == (1, 1)


def test_paper_size_shapes():
    torch.manual_seed(0)
    frames = clip(1, 2, 384, 1280)
    with torch.no_grad():
        model = PoseConvGRU(ModelConfig())
        feats = model.encoder(torch.cat([frames[:, 0], frames[:, 1]], dim=1))
        assert feats.shape == (1, 1024, 3, 10)
        poses, state = model(frames)
    assert poses.shape == (1, 1, 6)
    assert len(state) == 3
    assert all(s.shape == (1, 1024, 3, 10) for s in state)
    assert torch.isfinite(poses).all()


@pytest.mark.parametrize("variant", VARIANTS)
def test_small_shapes(variant):
    cfg = small_cfg(variant)
    model = build_model(cfg)
    assert isinstance(model, PoseConvGRU if variant == "PoseConvGRU" else OnlyCNN)
    frames = clip(2, 4, 128, 256)
    feats = model.encoder(torch.cat([frames[:, 0], frames[:, 1]], dim=1))
    assert feats.shape == (2, 64, 1, 2)
    poses, state = model(frames)
    assert poses.shape == (2, 3, 6)
    if variant == "PoseConvGRU":
        assert len(state) == cfg.gru_layers
        assert all(s.shape == (2, cfg.hidden_channels, 1, 2) for s in state)
    else:
        assert state is None


def test_encoder_state_dict_keys_match_between_variants():
    a = build_model(small_cfg("PoseConvGRU"))
    b = build_model(small_cfg("onlyCNN"))
    assert a.encoder.state_dict().keys() == b.encoder.state_dict().keys()
    a.encoder.load_state_dict(b.encoder.state_dict())
    for k, v in a.encoder.state_dict().items():
        assert torch.equal(v, b.encoder.state_dict()[k])
    names = [n for n, _ in a.encoder.named_children() if n.startswith("conv")]
    assert names == [
        "conv1", "conv2", "conv3", "conv3_1", "conv4", "conv4_1",
        "conv5", "conv5_1", "conv6", "conv6_1",
    ]  # fmt: skip


# ----------------------------------------------------------------------------------------------
# Parameter count and init


def test_encoder_parameter_count_matches_table_1(encoder_w1):
    # Table 1 of the paper: (kernel size, c_in, c_out).
    table = [
        (7, 6, 64),
        (5, 64, 128),
        (5, 128, 256),
        (3, 256, 256),
        (3, 256, 512),
        (3, 512, 512),
        (3, 512, 512),
        (3, 512, 512),
        (3, 512, 1024),
        (3, 1024, 1024),
    ]
    expected = sum(k * k * ci * co for k, ci, co in table) + sum(co for _, _, co in table)
    assert expected == 24_050_752
    assert sum(p.numel() for p in encoder_w1.parameters()) == expected


def test_init_zero_bias_and_xavier_std(encoder_w1):
    torch.manual_seed(0)
    model = build_model(small_cfg("PoseConvGRU"))
    for name, p in model.named_parameters():
        if name.endswith("bias"):
            assert torch.count_nonzero(p) == 0, name
    # One large layer: conv6_1 at width 1, 1024 -> 1024, 3x3, followed by a ReLU: gain sqrt(2).
    w = encoder_w1.conv6_1.weight
    fan_in = fan_out = 1024 * 9
    expected_std = math.sqrt(2.0) * math.sqrt(2.0 / (fan_in + fan_out))
    assert w.std().item() == pytest.approx(expected_std, rel=0.02)
    bound = math.sqrt(2.0) * math.sqrt(6.0 / (fan_in + fan_out))
    assert w.abs().max().item() <= bound + 1e-7
    # The head: fc1 feeds a ReLU (gain sqrt(2)), fc2 gives the poses (gain 1).
    for fc, gain in ((model.head.fc1.weight, math.sqrt(2.0)), (model.head.fc2.weight, 1.0)):
        expected_fc = gain * math.sqrt(2.0 / (fc.shape[0] + fc.shape[1]))
        assert fc.std().item() == pytest.approx(expected_fc, rel=0.15)
    # a GRU gate (sigmoid / tanh): plain Xavier
    g = model.gru.cells[0].conv_xz.weight
    fan = (g.shape[0] + g.shape[1]) * 9
    assert g.std().item() == pytest.approx(math.sqrt(2.0 / fan), rel=0.1)


def test_activations_keep_their_scale_through_the_encoder():
    # the reason for the ReLU gain: with gain 1 the output was ~1e-3 of the input's scale
    torch.manual_seed(0)
    enc = build_model(small_cfg("onlyCNN")).encoder
    x = torch.rand(2, 6, 96, 320) - 0.5
    assert enc(x).std().item() > 0.02 * x.std().item()


def test_init_weights_resets_module():
    lin = torch.nn.Linear(50, 40)
    torch.nn.init.constant_(lin.bias, 3.0)
    init_weights(lin)
    assert torch.count_nonzero(lin.bias) == 0
    assert lin.weight.abs().max().item() <= math.sqrt(6.0 / 90) + 1e-7


# ----------------------------------------------------------------------------------------------
# ConvGRU equations


def reference_convgru(cell: ConvGRUCell, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """The paper's equation written out with F.conv2d and the cell's own weights."""

    def conv(mod, inp):
        return F.conv2d(inp, mod.weight, mod.bias, padding=mod.weight.shape[-1] // 2)

    z = torch.sigmoid(conv(cell.conv_hz, h) + conv(cell.conv_xz, x))
    r = torch.sigmoid(conv(cell.conv_hr, h) + conv(cell.conv_xr, x))
    h_hat = torch.tanh(conv(cell.conv_hh, r * h) + conv(cell.conv_xh, x))
    return (1 - z) * h + z * h_hat


def test_convgru_cell_matches_equations():
    torch.manual_seed(0)
    cell = ConvGRUCell(5, 7, kernel_size=3)
    # Nonzero biases so that they are exercised too.
    for mod in (cell.conv_xz, cell.conv_xr, cell.conv_xh):
        torch.nn.init.normal_(mod.bias)
    assert cell.conv_hz.bias is None and cell.conv_hr.bias is None and cell.conv_hh.bias is None
    x = torch.randn(2, 5, 4, 6, dtype=torch.float64)
    h = torch.randn(2, 7, 4, 6, dtype=torch.float64)
    cell = cell.double()
    with torch.no_grad():
        out = cell(x, h)
        ref = reference_convgru(cell, x, h)
    assert out.shape == (2, 7, 4, 6)
    torch.testing.assert_close(out, ref, atol=1e-6, rtol=0)
    # And in float32.
    cell, x, h = cell.float(), x.float(), h.float()
    with torch.no_grad():
        torch.testing.assert_close(cell(x, h), reference_convgru(cell, x, h), atol=1e-6, rtol=0)


def test_stacked_convgru_feeds_hidden_state_upward():
    torch.manual_seed(0)
    gru = StackedConvGRU(4, 6, layers=3)
    xs = torch.randn(2, 3, 4, 2, 3)
    with torch.no_grad():
        out, state = gru(xs)
        hs = [torch.zeros(2, 6, 2, 3) for _ in range(3)]
        for t in range(3):
            inp = xs[:, t]
            for i, cell in enumerate(gru.cells):
                hs[i] = reference_convgru(cell, inp, hs[i])
                inp = hs[i]
            torch.testing.assert_close(out[:, t], hs[-1], atol=1e-6, rtol=0)
    for s, ref in zip(state, hs, strict=True):
        torch.testing.assert_close(s, ref, atol=1e-6, rtol=0)


# ----------------------------------------------------------------------------------------------
# Gradients and training


@pytest.mark.parametrize("variant", VARIANTS)
def test_gradients_reach_every_parameter(variant):
    torch.manual_seed(0)
    model = build_model(small_cfg(variant, dropout=0.0))
    poses, _ = model(clip(2, 3, 128, 256))  # T = 3: the second step has a nonzero state
    poses.pow(2).sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.count_nonzero(p.grad) > 0, name


@pytest.mark.parametrize("variant", VARIANTS)
def test_amsgrad_steps_lower_loss(variant):
    torch.manual_seed(0)
    model = build_model(small_cfg(variant, dropout=0.1))
    frames = clip(2, 3, 128, 256, seed=1)
    target = torch.randn(2, 2, 6, generator=torch.Generator().manual_seed(2))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3, amsgrad=True)

    def eval_loss() -> float:
        model.eval()
        with torch.no_grad():
            return F.mse_loss(model(frames)[0], target).item()

    before = eval_loss()
    model.train()
    for _ in range(15):
        opt.zero_grad()
        loss = F.mse_loss(model(frames)[0], target)
        loss.backward()
        opt.step()
    after = eval_loss()
    assert after < 0.85 * before, (before, after)


# ----------------------------------------------------------------------------------------------
# Streaming


@pytest.mark.parametrize("k", [1, 2, 4])
def test_streaming_equals_one_call(k):
    torch.manual_seed(0)
    model = build_model(small_cfg("PoseConvGRU")).eval()
    frames = clip(2, 6, 128, 256, seed=3)
    with torch.no_grad():
        full, full_state = model(frames)
        first, state = model(frames[:, : k + 1])
        second, end_state = model(frames[:, k:], state)
    torch.testing.assert_close(torch.cat([first, second], dim=1), full, atol=1e-5, rtol=0)
    for a, b in zip(end_state, full_state, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


def test_onlycnn_pairs_are_independent():
    torch.manual_seed(0)
    model = build_model(small_cfg("onlyCNN")).eval()
    frames = clip(1, 5, 128, 256, seed=4)
    with torch.no_grad():
        full, _ = model(frames)
        parts = [model(frames[:, t : t + 2])[0] for t in range(4)]
    torch.testing.assert_close(torch.cat(parts, dim=1), full, atol=1e-5, rtol=0)


def test_bad_state_shape():
    model = build_model(small_cfg("PoseConvGRU"))
    frames = clip(1, 2, 128, 256)
    with pytest.raises(ModelConfigError, match="state"):
        model(frames, [torch.zeros(1, 64, 1, 2)])
    with pytest.raises(ModelConfigError, match="state"):
        model(frames, [torch.zeros(2, 64, 1, 2)] * 3)


# ----------------------------------------------------------------------------------------------
# Config validation and bad input


def test_config_defaults_and_roundtrip():
    cfg = ModelConfig()
    assert cfg.to_dict() == {
        "variant": "PoseConvGRU",
        "width": 1.0,
        "image_height": 384,
        "image_width": 1280,
        "gru_layers": 3,
        "gru_hidden": 1024,
        "head_hidden": 256,
        "dropout": 0.5,
        "pose_mean": [0.0] * 6,
        "pose_std": [1.0] * 6,
        # the canonical camera: KITTI's (718.856 px at 1241 x 376) at 1280 x 384, centred
        "fx": pytest.approx(718.856 * 1280 / 1241),
        "fy": pytest.approx(718.856 * 384 / 376),
        "cx": 639.5,
        "cy": 191.5,
    }
    other = ModelConfig(variant="onlyCNN", width=0.25, image_height=128, dropout=0.0)
    assert ModelConfig.from_dict(other.to_dict()) == other
    one = ModelConfig.from_dict({"width": 1})
    assert isinstance(one.width, float) and one.width == 1.0
    assert ModelConfig.from_dict({}) == cfg


def test_from_dict_unknown_key():
    with pytest.raises(ModelConfigError, match=r"unknown model config key\(s\) \['hidden_size'\]; known keys"):  # fmt: skip
        ModelConfig.from_dict({"hidden_size": 3, "width": 0.5})


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"variant": "DeepVO"}, r"'variant' is 'DeepVO'; expected one of \('PoseConvGRU'"),
        ({"width": 0}, "'width' must be > 0, got 0.0"),
        ({"width": -1.0}, "'width' must be > 0, got -1.0"),
        ({"dropout": 1.0}, r"'dropout' must be in \[0, 1\), got 1.0"),
        ({"dropout": -0.1}, r"'dropout' must be in \[0, 1\), got -0.1"),
        ({"gru_layers": 0}, "'gru_layers' must be >= 1, got 0"),
        ({"gru_hidden": 0}, "'gru_hidden' must be >= 1, got 0"),
        ({"image_height": 384.0}, "'image_height' must be an integer, got 384.0"),
    ],
)
def test_bad_config_names_field(kw, message):
    with pytest.raises(ModelConfigError, match=f"^model config field {message}"):
        ModelConfig(**kw)


def test_too_small_image_mentions_minimum():
    with pytest.raises(ModelConfigError, match=r"image_height.*minimum is 65"):
        ModelConfig(image_height=64)
    with pytest.raises(ModelConfigError, match=r"image_width.*minimum is 65"):
        ModelConfig(image_width=32)
    ModelConfig(image_height=65, image_width=65)  # smallest accepted


@pytest.mark.parametrize("variant", VARIANTS)
def test_input_size_mismatch(variant):
    model = build_model(small_cfg(variant))
    with pytest.raises(ModelConfigError, match=r"96x256.*128x256"):
        model(clip(1, 2, 96, 256))
    with pytest.raises(ModelConfigError, match="T=1"):
        model(clip(1, 1, 128, 256))
    with pytest.raises(ModelConfigError, match="B, T, 3, H, W"):
        model(torch.zeros(1, 2, 1, 128, 256))


def test_pose_head_shape():
    head = PoseHead(12, hidden=8, dropout=0.5)
    assert head(torch.randn(5, 3, 2, 2)).shape == (5, 6)
