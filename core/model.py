"""PoseConvGRU: the network that maps a clip of monocular RGB frames to relative 6-DoF poses.

Two modules, as in the paper (Table 1, "Feature-encoding module", "Memory-propagating module"):

* :class:`Encoder`, the FlowNetSimple convolution encoder (10 conv layers, each followed by a
  ReLU, "same" padding ``k // 2``) plus a 2x2 / stride-2 max-pool. Frames t and t+1 are stacked
  along channels (6 channels); at the paper's 1280x384 input it gives a 1024 x 3 x 10 (C x H x W)
  feature map per frame pair. All pairs of a clip go through the same (weight-shared) encoder.
* :class:`StackedConvGRU`, three stacked :class:`ConvGRUCell` (3x3 convolutions) that carry a
  "visual memory" over the pairs of a clip, starting from a zero state. Cell k's input is cell
  k-1's new hidden state; cell 1's input is the encoder map.

A :class:`PoseHead` (flatten -> Linear -> ReLU -> Dropout -> Linear(6)) turns the last cell's
hidden state at every step into ``(dx, dy, dz, rx, ry, rz)``: translation in metres and Euler
angles in radians, in the convention of ``core.geometry``.

:class:`OnlyCNN` is the pre-training variant (encoder + head, no recurrence). Both variants expose
the encoder as ``model.encoder`` with identical ``state_dict`` keys, so the pre-trained encoder is
loaded into PoseConvGRU with ``pcg.encoder.load_state_dict(cnn.encoder.state_dict())``.

Forward API (both variants)::

    poses, state = model(frames, state=None)

``frames`` is a float tensor ``[B, T, 3, H, W]`` (T >= 2) normalised by the caller as
``uint8 / 255 - 0.5`` (values in [-0.5, 0.5]), with H x W equal to the config's
``image_height`` x ``image_width``. ``poses`` is ``[B, T-1, 6]``, one pose per consecutive pair.
``state`` is the list of per-cell hidden tensors ``[B, hidden, h, w]`` after the last pair (None for
OnlyCNN); pass it back with the next chunk of frames, whose first frame is the previous chunk's
last frame, to continue a sequence (streaming inference).

Weights are Xavier-uniform initialised and biases zero (paper, training details), with the ReLU
gain sqrt(2) on the layers followed by a ReLU (see :data:`RELU_GAIN` for why).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from core.camera import MATCH_PX, Pinhole
from core.errors import ModelConfigError

VARIANTS = ("PoseConvGRU", "onlyCNN", "PoseConvGRU-cons", "onlyCNN-cons")
"""The paper's four branches. "-cons" trains the same network with the mirror-like constraint
(the loss of the time-reversed clip added, see ``core.loss.consistency_loss``)."""

IN_CHANNELS = 6  # two RGB frames stacked along channels

# Table 1 of the paper: (name, kernel size, stride, input channels, output channels) at width 1.
# Every layer uses padding kernel // 2 and is followed by a ReLU.
ENCODER_LAYERS: tuple[tuple[str, int, int, int, int], ...] = (
    ("conv1", 7, 2, IN_CHANNELS, 64),
    ("conv2", 5, 2, 64, 128),
    ("conv3", 5, 2, 128, 256),
    ("conv3_1", 3, 1, 256, 256),
    ("conv4", 3, 2, 256, 512),
    ("conv4_1", 3, 1, 512, 512),
    ("conv5", 3, 2, 512, 512),
    ("conv5_1", 3, 1, 512, 512),
    ("conv6", 3, 2, 512, 1024),
    ("conv6_1", 3, 1, 1024, 1024),
)
POOL_KERNEL = 2
POOL_STRIDE = 2
POSE_DIM = 6


def scale_channels(channels: int, width: float) -> int:
    """Channel count of a layer at channel multiplier ``width``: ``max(1, round(c * width))``."""
    return max(1, round(channels * width))


def _encoder_output_len(n: int) -> int:
    for _, k, s, _, _ in ENCODER_LAYERS:
        n = (n + 2 * (k // 2) - k) // s + 1
        if n < 1:
            return 0
    return (n - POOL_KERNEL) // POOL_STRIDE + 1 if n >= POOL_KERNEL else 0


def encoder_output_size(height: int, width: int) -> tuple[int, int]:
    """(h, w) of the encoder's output map (after the max-pool) for an input of height x width.

    A size of 0 means the input is too small for the encoder. 384 x 1280 gives (3, 10).
    """
    return _encoder_output_len(height), _encoder_output_len(width)


def min_input_size() -> int:
    """Smallest input side (pixels) for which the encoder's output is at least 1 (it is 65)."""
    n = 1
    while _encoder_output_len(n) < 1:
        n += 1
    return n


@dataclass
class ModelConfig:
    """Hyper-parameters of the network; paper defaults. Stored by the trainer as a flat TOML table."""

    variant: str = "PoseConvGRU"
    """``"PoseConvGRU"`` (encoder + stacked ConvGRU + head) or ``"onlyCNN"`` (encoder + head, the
    pre-training stage), each optionally ``"-cons"`` (trained with the reversed-clip loss)."""

    @property
    def architecture(self) -> str:
        """The network: ``"PoseConvGRU"`` or ``"onlyCNN"`` (the variant without "-cons")."""
        return self.variant.removesuffix("-cons")

    @property
    def consistency(self) -> bool:
        """True for the "-cons" variants: the loss adds the time-reversed clip's loss."""
        return self.variant.endswith("-cons")

    width: float = 1.0
    """Channel multiplier for every conv, ConvGRU and FC layer (``max(1, round(c * width))``); 1.0
    is the paper's network, small values (e.g. 1/16) are for tests and the CPU demo."""

    image_height: int = 384
    """Input frame height in pixels (the paper resizes KITTI frames to 1280 x 384)."""

    image_width: int = 1280
    """Input frame width in pixels."""

    fx: float | None = None
    """The canonical camera (``core.camera``) every frame is resampled into before the network
    sees it: horizontal focal length, pixels at ``image_width`` x ``image_height``. None (or a
    config without the key, as every config before the canonical camera) means the paper's
    practice: KITTI's camera (fx = fy = 718.856 px at 1241 x 376) resized to the input size,
    ``718.856 * image_width / 1241`` (741.46 at 1280 x 384)."""

    fy: float | None = None
    """Canonical camera, vertical focal length, pixels; None: ``718.856 * image_height / 376``."""

    cx: float | None = None
    """Canonical camera, principal point column, pixels (pixel centres at integers). It must be
    the image centre ``(image_width - 1) / 2`` (the default): only a centred camera is its own
    mirror image, so only then is the horizontal-flip augmentation the mirrored scene seen by
    the same camera (``core.camera.mirror_intrinsics``)."""

    cy: float | None = None
    """Canonical camera, principal point row, pixels; must be ``(image_height - 1) / 2``."""

    gru_layers: int = 3
    """Number of stacked ConvGRU cells (the paper uses 3)."""

    gru_hidden: int = 1024
    """Hidden channels of each ConvGRU cell at width 1 (scaled by ``width``). The paper does not
    state it; 1024 keeps the encoder's channel count (its 10 x 3 x 1024 maps are "propagated into
    the stacked ConvGRU"), so every cell maps 1024 -> 1024 channels."""

    head_hidden: int = 256
    """Units of the pose head's hidden FC layer at width 1 (scaled by ``width``, at least 8). Not
    stated in the paper."""

    dropout: float = 0.5
    """Dropout probability in the pose head, between its two FC layers; in [0, 1)."""

    pose_mean: list[float] = field(default_factory=lambda: [0.0] * POSE_DIM)
    """Target normalisation, mean of (tx, ty, tz, rx, ry, rz) (metres, radians): the head's last
    layer predicts ``(pose - pose_mean) / pose_std`` and the model returns ``pose`` (so callers,
    exported packages included, always see metres and radians). The trainer fills both from the
    training set's pairs when ``optim.normalise_targets`` is on; the defaults are the identity."""

    pose_std: list[float] = field(default_factory=lambda: [1.0] * POSE_DIM)
    """Target normalisation, per-component standard deviation (metres, radians; > 0)."""

    def __post_init__(self) -> None:
        for name in ("width", "dropout"):  # accept ints (TOML may write 1.0 as 1), store floats
            value = getattr(self, name)
            if isinstance(value, int) and not isinstance(value, bool):
                setattr(self, name, float(value))
        for name in ("pose_mean", "pose_std"):
            value = getattr(self, name)
            if isinstance(value, (list, tuple)):
                setattr(self, name, [float(v) for v in value])
        self._fill_camera()
        self.validate()

    def _fill_camera(self) -> None:
        """Unset camera fields take the KITTI default at the input size (``Pinhole.kitti``)."""
        if not all(
            isinstance(getattr(self, n), int) and not isinstance(getattr(self, n), bool)
            for n in ("image_width", "image_height")
        ):
            return  # validate() names the bad size
        default = Pinhole.kitti(self.image_width, self.image_height)
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if value is None:
                setattr(self, name, getattr(default, name))
            elif isinstance(value, int) and not isinstance(value, bool):
                setattr(self, name, float(value))

    @property
    def camera(self) -> Pinhole:
        """The canonical camera: (fx, fy, cx, cy) at image_width x image_height."""
        return Pinhole(self.fx, self.fy, self.cx, self.cy, self.image_width, self.image_height)

    def validate(self) -> None:
        """Raise :class:`ModelConfigError` naming the first field that is invalid."""
        if not isinstance(self.variant, str) or self.variant not in VARIANTS:
            raise ModelConfigError(
                f"model config field 'variant' is {self.variant!r}; expected one of {VARIANTS}"
            )
        if isinstance(self.width, bool) or not isinstance(self.width, (int, float)):
            raise ModelConfigError(
                f"model config field 'width' must be a number, got {self.width!r}"
            )
        if not math.isfinite(self.width) or self.width <= 0:
            raise ModelConfigError(f"model config field 'width' must be > 0, got {self.width!r}")
        for name in ("image_height", "image_width", "gru_layers", "gru_hidden", "head_hidden"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ModelConfigError(
                    f"model config field {name!r} must be an integer, got {value!r}"
                )
            if value < 1:
                raise ModelConfigError(f"model config field {name!r} must be >= 1, got {value}")
        if isinstance(self.dropout, bool) or not isinstance(self.dropout, (int, float)):
            raise ModelConfigError(
                f"model config field 'dropout' must be a number, got {self.dropout!r}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ModelConfigError(
                f"model config field 'dropout' must be in [0, 1), got {self.dropout!r}"
            )
        for name in ("pose_mean", "pose_std"):
            value = getattr(self, name)
            if (
                not isinstance(value, list)
                or len(value) != POSE_DIM
                or not all(math.isfinite(v) for v in value)
            ):
                raise ModelConfigError(
                    f"model config field {name!r} must be {POSE_DIM} finite numbers "
                    f"(tx, ty, tz, rx, ry, rz), got {value!r}"
                )
        if min(self.pose_std) <= 0:
            raise ModelConfigError(
                f"model config field 'pose_std' must be > 0, got {self.pose_std}"
            )
        self._validate_camera()
        minimum = min_input_size()
        for name in ("image_height", "image_width"):
            value = getattr(self, name)
            if _encoder_output_len(value) < 1:
                raise ModelConfigError(
                    f"model config field {name!r} is {value} pixels, too small for the encoder "
                    f"(six stride-2 convolutions and a 2x2 max-pool): the minimum is {minimum}"
                )

    def _validate_camera(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, float) or not math.isfinite(value):
                raise ModelConfigError(
                    f"model config field {name!r} must be a finite number of pixels, got {value!r}"
                )
        for name in ("fx", "fy"):
            if getattr(self, name) <= 0:
                raise ModelConfigError(
                    f"model config field {name!r} must be > 0 pixels, got {getattr(self, name)}"
                )
        for name, size, size_name in (
            ("cx", self.image_width, "image_width"),
            ("cy", self.image_height, "image_height"),
        ):
            centre = (size - 1) / 2
            if abs(getattr(self, name) - centre) > MATCH_PX:
                raise ModelConfigError(
                    f"model config field {name!r} is {getattr(self, name)} px; the canonical "
                    f"camera's principal point must be centred, ({size_name} - 1) / 2 = {centre} "
                    f"(so a horizontal flip is the mirrored scene through the same camera). Set "
                    f"it so, or leave fx, fy, cx, cy out for the KITTI camera at this size"
                )

    # Derived sizes -------------------------------------------------------------------------

    @property
    def encoder_channels(self) -> int:
        """Channels of the encoder's output map (1024 at width 1)."""
        return scale_channels(ENCODER_LAYERS[-1][4], self.width)

    @property
    def hidden_channels(self) -> int:
        """Hidden channels of each ConvGRU cell (``gru_hidden`` scaled by ``width``)."""
        return scale_channels(self.gru_hidden, self.width)

    @property
    def head_units(self) -> int:
        """Units of the pose head's hidden layer (``head_hidden`` scaled by ``width``, >= 8)."""
        return max(8, round(self.head_hidden * self.width))

    @property
    def feature_size(self) -> tuple[int, int]:
        """(h, w) of the encoder's output map for this config's image size."""
        return encoder_output_size(self.image_height, self.image_width)

    # (De)serialisation ---------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Flat dict of plain values (str, int, float), suitable for TOML."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """Build (and validate) a config from a flat dict; unknown keys raise ModelConfigError."""
        if not isinstance(d, dict):
            raise ModelConfigError(f"model config must be a table/dict, got {type(d).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ModelConfigError(
                f"unknown model config key(s) {unknown}; known keys are {sorted(known)}"
            )
        return cls(**d)


RELU_GAIN = math.sqrt(2.0)
"""Xavier gain of layers followed by a ReLU (``nn.init.calculate_gain("relu")``). With gain 1,
each conv + ReLU halves the activations' variance: measured on synthetic frames at width 0.25,
the encoder's output at init was 1e-3 of its input's scale and the poses 1e-5, so the network
started blind to its input, fitted the mean pose through its biases and lost most ReLUs of
conv2 and conv6_1 for good (3-6 % active after a few epochs). The gain keeps the scale."""


def init_weights(module: nn.Module, gain: float = 1.0) -> None:
    """Xavier-uniform init of every Conv2d / Linear weight in ``module`` (``gain``: 1 for linear,
    sigmoid and tanh outputs, :data:`RELU_GAIN` before a ReLU), zero biases."""
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.Linear)):
            nn.init.xavier_uniform_(m.weight, gain=gain)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


class Encoder(nn.Module):
    """FlowNetSimple encoder of Table 1 plus a 2x2 / stride-2 max-pool.

    Input ``[N, 6, H, W]`` (two stacked RGB frames), output ``[N, C, h, w]`` with
    ``C = scale_channels(1024, width)`` and ``(h, w) = encoder_output_size(H, W)``. Layers are
    attributes ``conv1, conv2, conv3, conv3_1, ..., conv6_1`` (each an ``nn.Conv2d``).
    """

    def __init__(self, width: float = 1.0) -> None:
        super().__init__()
        self.layer_names = [name for name, *_ in ENCODER_LAYERS]
        for name, k, s, c_in, c_out in ENCODER_LAYERS:
            c_in = c_in if name == "conv1" else scale_channels(c_in, width)
            conv = nn.Conv2d(c_in, scale_channels(c_out, width), k, stride=s, padding=k // 2)
            setattr(self, name, conv)
        self.out_channels = scale_channels(ENCODER_LAYERS[-1][4], width)
        self.pool = nn.MaxPool2d(POOL_KERNEL, POOL_STRIDE)
        init_weights(self, RELU_GAIN)  # every conv is followed by a ReLU

    def forward(self, x: Tensor) -> Tensor:
        for name in self.layer_names:
            x = F.relu(getattr(self, name)(x))
        return self.pool(x)


class ConvGRUCell(nn.Module):
    """One ConvGRU cell, exactly the paper's equation (``*`` is a 2-D convolution)::

        z = sigmoid(W_hz * h + W_xz * x + b_z)
        r = sigmoid(W_hr * h + W_xr * x + b_r)
        h_hat = tanh(W_h * (r . h) + W_x * x + b)
        h_new = (1 - z) . h + z . h_hat

    Each W is its own ``nn.Conv2d`` (``kernel_size``, "same" padding): ``conv_xz, conv_xr, conv_xh``
    act on x and carry the biases b_z, b_r, b; ``conv_hz, conv_hr, conv_hh`` act on h and have no
    bias (a second bias would be redundant).
    """

    def __init__(self, in_ch: int, hidden_ch: int, kernel_size: int = 3) -> None:
        super().__init__()
        if kernel_size % 2 != 1:
            raise ModelConfigError(f"ConvGRU kernel_size must be odd, got {kernel_size}")
        self.in_ch = in_ch
        self.hidden_ch = hidden_ch
        p = kernel_size // 2

        def conv(c_in: int, bias: bool) -> nn.Conv2d:
            return nn.Conv2d(c_in, hidden_ch, kernel_size, padding=p, bias=bias)

        self.conv_xz = conv(in_ch, True)
        self.conv_hz = conv(hidden_ch, False)
        self.conv_xr = conv(in_ch, True)
        self.conv_hr = conv(hidden_ch, False)
        self.conv_xh = conv(in_ch, True)
        self.conv_hh = conv(hidden_ch, False)
        init_weights(self)

    def forward(self, x: Tensor, h: Tensor) -> Tensor:
        """One step: input ``x`` ``[B, in_ch, h, w]``, previous state ``h`` ``[B, hidden_ch, h, w]``."""
        z = torch.sigmoid(self.conv_hz(h) + self.conv_xz(x))
        r = torch.sigmoid(self.conv_hr(h) + self.conv_xr(x))
        h_hat = torch.tanh(self.conv_hh(r * h) + self.conv_xh(x))
        return (1 - z) * h + z * h_hat

    def input_gates(self, xs: Tensor) -> Tensor:
        """``W_xz * x + b_z``, ``W_xr * x + b_r`` and ``W_x * x + b`` of many inputs at once:
        ``xs`` ``[N, in_ch, h, w]`` -> ``[N, 3 * hidden_ch, h, w]``. One convolution with the
        three weights stacked: on the ConvGRU's tiny maps (3 x 10 at the paper's size) a call's
        fixed cost outweighs its arithmetic, so fewer, larger calls are what runs fast."""
        w = torch.cat([self.conv_xz.weight, self.conv_xr.weight, self.conv_xh.weight])
        b = torch.cat([self.conv_xz.bias, self.conv_xr.bias, self.conv_xh.bias])
        return F.conv2d(xs, w, b, padding=self.conv_xz.padding)

    def step(self, gx: Tensor, h: Tensor) -> Tensor:
        """:meth:`forward` with the input gates precomputed (``gx``, one row of
        :meth:`input_gates`): the same equations, the two gates on h in one convolution."""
        n = self.hidden_ch
        wh = torch.cat([self.conv_hz.weight, self.conv_hr.weight])
        gh = F.conv2d(h, wh, None, padding=self.conv_hz.padding)
        z = torch.sigmoid(gh[:, :n] + gx[:, :n])
        r = torch.sigmoid(gh[:, n:] + gx[:, n : 2 * n])
        h_hat = torch.tanh(self.conv_hh(r * h) + gx[:, 2 * n :])
        return (1 - z) * h + z * h_hat


class StackedConvGRU(nn.Module):
    """``layers`` ConvGRU cells; cell k's input is cell k-1's new hidden state."""

    def __init__(self, in_ch: int, hidden_ch: int, layers: int = 3, kernel_size: int = 3) -> None:
        super().__init__()
        self.hidden_ch = hidden_ch
        self.cells = nn.ModuleList(
            ConvGRUCell(in_ch if i == 0 else hidden_ch, hidden_ch, kernel_size)
            for i in range(layers)
        )

    def zero_state(self, like: Tensor) -> list[Tensor]:
        """Zero hidden states for an input sequence ``like`` of shape ``[B, S, C, h, w]``."""
        b, _, _, hh, ww = like.shape
        return [like.new_zeros(b, self.hidden_ch, hh, ww) for _ in self.cells]

    def forward(self, xs: Tensor, state: list[Tensor] | None = None) -> tuple[Tensor, list[Tensor]]:
        """Run over ``xs`` ``[B, S, C, h, w]``; returns the last cell's hidden state at every step
        ``[B, S, hidden, h, w]`` and the final per-cell states."""
        b, _, _, hh, ww = xs.shape
        if state is None:
            state = self.zero_state(xs)
        else:
            expected = (b, self.hidden_ch, hh, ww)
            if len(state) != len(self.cells):
                raise ModelConfigError(
                    f"state has {len(state)} tensors, the model has {len(self.cells)} ConvGRU cells"
                )
            for i, s in enumerate(state):
                if tuple(s.shape) != expected:
                    raise ModelConfigError(
                        f"state[{i}] has shape {tuple(s.shape)}, expected {expected}"
                    )
        state = list(state)
        # Cell by cell rather than step by step (the same recurrence: cell i at step t needs
        # cell i-1 at t and itself at t-1), so each cell's input gates for every step are one
        # convolution over B x S maps, and only the gates on h stay inside the time loop.
        seq = xs
        for i, cell in enumerate(self.cells):
            steps = seq.shape[1]
            gx = cell.input_gates(seq.reshape(b * steps, *seq.shape[2:]))
            gx = gx.reshape(b, steps, *gx.shape[1:])
            h, outputs = state[i], []
            for t in range(steps):
                h = cell.step(gx[:, t], h)
                outputs.append(h)
            state[i] = h
            seq = torch.stack(outputs, dim=1)
        return seq, state


class PoseHead(nn.Module):
    """flatten -> Linear(in_features, hidden) -> ReLU -> Dropout -> Linear(hidden, 6), then
    ``* pose_std + pose_mean`` (the target normalisation, see :class:`ModelConfig`): fc2 works in
    units of the training set's spread, and with its zero bias the model starts at the mean
    motion. The two vectors are buffers rebuilt from the config (not in the state_dict)."""

    def __init__(
        self,
        in_features: int,
        hidden: int = 256,
        dropout: float = 0.5,
        mean: list[float] | None = None,
        std: list[float] | None = None,
    ) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden)
        self.dropout = nn.Dropout(dropout)
        self.fc2 = nn.Linear(hidden, POSE_DIM)
        init_weights(self.fc1, RELU_GAIN)
        init_weights(self.fc2)
        mean = torch.tensor(mean if mean is not None else [0.0] * POSE_DIM, dtype=torch.float32)
        std = torch.tensor(std if std is not None else [1.0] * POSE_DIM, dtype=torch.float32)
        self.register_buffer("pose_mean", mean, persistent=False)
        self.register_buffer("pose_std", std, persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        """``x`` ``[N, ...]`` -> poses ``[N, 6]`` (metres, radians)."""
        x = torch.flatten(x, start_dim=1)
        return self.fc2(self.dropout(F.relu(self.fc1(x)))) * self.pose_std + self.pose_mean


def _frame_pairs(cfg: ModelConfig, frames: Tensor) -> Tensor:
    """Check ``frames`` ``[B, T, 3, H, W]`` against ``cfg``; return pairs ``[B, T-1, 6, H, W]``."""
    if frames.ndim != 5 or frames.shape[2] != 3:
        raise ModelConfigError(
            f"frames must have shape [B, T, 3, H, W] (RGB clips), got {tuple(frames.shape)}"
        )
    _, t, _, h, w = frames.shape
    if (h, w) != (cfg.image_height, cfg.image_width):
        raise ModelConfigError(
            f"input frames are {h}x{w} (HxW) but the model config expects "
            f"image_height x image_width = {cfg.image_height}x{cfg.image_width}"
        )
    if t < 2:
        raise ModelConfigError(f"a clip needs at least 2 frames (T >= 2) to form a pair, got T={t}")
    return torch.cat([frames[:, :-1], frames[:, 1:]], dim=2)


def _encode(encoder: Encoder, pairs: Tensor) -> Tensor:
    b, s = pairs.shape[:2]
    feats = encoder(pairs.reshape(b * s, *pairs.shape[2:]))
    return feats.reshape(b, s, *feats.shape[1:])


class PoseConvGRU(nn.Module):
    """Encoder + stacked ConvGRU + pose head; see the module docstring for the forward API."""

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        cfg = cfg if cfg is not None else ModelConfig()
        cfg.validate()
        self.config = cfg
        fh, fw = cfg.feature_size
        self.encoder = Encoder(cfg.width)
        self.gru = StackedConvGRU(cfg.encoder_channels, cfg.hidden_channels, cfg.gru_layers)
        self.head = PoseHead(
            cfg.hidden_channels * fh * fw, cfg.head_units, cfg.dropout, cfg.pose_mean, cfg.pose_std
        )

    def forward(
        self, frames: Tensor, state: list[Tensor] | None = None
    ) -> tuple[Tensor, list[Tensor] | None]:
        """``frames`` ``[B, T, 3, H, W]`` -> (poses ``[B, T-1, 6]``, final per-cell states)."""
        feats = _encode(self.encoder, _frame_pairs(self.config, frames))
        hidden, state = self.gru(feats, state)
        b, s = hidden.shape[:2]
        poses = self.head(hidden.reshape(b * s, *hidden.shape[2:]))
        return poses.reshape(b, s, POSE_DIM), state


class OnlyCNN(nn.Module):
    """Encoder + pose head on each pair, no recurrence (the paper's pre-training stage).

    Same forward API as :class:`PoseConvGRU`; ``state`` is ignored and None is returned.
    """

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        cfg = cfg if cfg is not None else ModelConfig(variant="onlyCNN")
        cfg.validate()
        self.config = cfg
        fh, fw = cfg.feature_size
        self.encoder = Encoder(cfg.width)
        self.head = PoseHead(
            cfg.encoder_channels * fh * fw, cfg.head_units, cfg.dropout, cfg.pose_mean, cfg.pose_std
        )

    def forward(
        self, frames: Tensor, state: list[Tensor] | None = None
    ) -> tuple[Tensor, list[Tensor] | None]:
        """``frames`` ``[B, T, 3, H, W]`` -> (poses ``[B, T-1, 6]``, None)."""
        feats = _encode(self.encoder, _frame_pairs(self.config, frames))
        b, s = feats.shape[:2]
        poses = self.head(feats.reshape(b * s, *feats.shape[2:]))
        return poses.reshape(b, s, POSE_DIM), None


def build_model(cfg: ModelConfig) -> nn.Module:
    """The network named by ``cfg.variant``: :class:`PoseConvGRU` or :class:`OnlyCNN` (a "-cons"
    variant is the same network; only its training loss differs)."""
    cfg.validate()
    if cfg.architecture == "PoseConvGRU":
        return PoseConvGRU(cfg)
    return OnlyCNN(cfg)
