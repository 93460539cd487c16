"""Causal 3D CNN pilots: temporal convolutions that see only the past, so they stream exactly.

DonkeyCar's 3D CNN pads time with 'same': the output for the newest frame depends on zero
padding past the window's end and on where the window starts, so running it one frame per
tick cannot reproduce it. These variants use *valid* temporal convolutions (space keeps
Keras 'same'): a layer with temporal kernel k turns n time slices into n - k + 1. With
temporal receptive field R = 1 + sum(k - 1) over the temporal convolutions, a window of
`seq_len` frames yields `head_steps = seq_len - R + 1` trunk slices, which the dense head
flattens as DonkeyCar's head flattens its T slices. So `cnn3d_causal` at
`seq_len = T + R - 1` is the causal counterpart of `cnn3d` at T: trained on T + R - 1 frames,
its head sees T time slices, and the function it learns is exactly what a one-frame-per-tick
evaluation computes (`stream_step`), carrying the last k - 1 inputs of every temporal
convolution and the last T trunk slices as state. docs/streaming.md has the derivation.

`seq_len` means what it means for every architecture in the registry, the frames in one
window, so datasets, contract drafts and window export need nothing special.

Both forms share the same modules and weights: `forward` (the window, layout NCTHW) for
training and window export, `stream_step` for stream export (export/stream_export.py).
Importing this module registers `cnn3d_causal` and `cnn3d_res_causal`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from mac_runtime.errors import UserError
from training.architectures import (
    ARCHITECTURES,
    KERAS_LEAKY_RELU_SLOPE,
    OUTPUTS,
    ArchInfo,
    keras_batchnorm,
    keras_initialise,
    register_architecture,
    same_padding,
)

# DonkeyCar's 3D CNN (REFERENCE.md, build_3d_cnn): stage widths, Dense 256, first stride 3.
DONKEY_FILTERS = (16, 32, 64, 128)
DONKEY_DENSE_UNITS = 256
DONKEY_FIRST_STRIDE = 3
TEMPORAL_KERNEL = 3  # DonkeyCar's Conv3D kernel is 3 in every dimension
# Head steps T of the default window: DonkeyCar's SEQUENCE_LENGTH = 3 (REFERENCE.md).
DEFAULT_HEAD_STEPS = 3


@dataclass(frozen=True)
class StreamStateShape:
    """One state tensor of the streaming form: its name and its shape at batch 1."""

    name: str
    shape: tuple[int, ...]


class CausalConv3d(nn.Module):
    """Conv3d, valid in time (sees only the past), Keras 'same' padding in space.

    `forward` maps (N, C, n, H, W) to (N, C', n - k + 1, H', W'). `step` computes the one
    output slice for a new input slice from the previous k - 1 input slices (the buffer),
    with the same weights, and returns the shifted buffer.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        temporal_kernel: int,
        spatial_kernel: int,
        spatial_stride: int,
        input_size: tuple[int, int],
        bias: bool = True,
    ) -> None:
        super().__init__()
        if temporal_kernel < 1:
            raise UserError(f"temporal kernel must be >= 1, not {temporal_kernel}")
        self.temporal_kernel = temporal_kernel
        (top, bottom), (left, right) = (
            same_padding(size, spatial_kernel, spatial_stride) for size in input_size
        )
        if top == bottom and left == right:
            self.pad: nn.Module = nn.Identity()
            padding = (0, top, left)
        else:
            # ConstantPad3d takes (w_before, w_after, h_before, h_after, t_before, t_after).
            self.pad = nn.ConstantPad3d((left, right, top, bottom, 0, 0), 0.0)
            padding = (0, 0, 0)
        self.conv = nn.Conv3d(
            in_channels,
            out_channels,
            kernel_size=(temporal_kernel, spatial_kernel, spatial_kernel),
            stride=(1, spatial_stride, spatial_stride),
            padding=padding,
            bias=bias,
        )
        self.output_size = tuple(-(-size // spatial_stride) for size in input_size)

    @property
    def buffer_slices(self) -> int:
        return self.temporal_kernel - 1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(self.pad(x))

    def step(
        self, x_new: torch.Tensor, buffer: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """x_new (N, C, 1, H, W), buffer (N, C, k - 1, H, W) or None when k == 1."""
        if buffer is None:
            return self.forward(x_new), None
        context = torch.cat((buffer, x_new), dim=2)
        return self.forward(context), context[:, :, 1:]


class _CausalStage(nn.Module):
    """A stage of temporal convolutions whose stream buffers it owns, in `convs` order."""

    convs: list[CausalConv3d]
    in_channels: int
    input_size: tuple[int, int]
    out_channels: int
    output_size: tuple[int, int]

    @property
    def receptive_field(self) -> int:
        return 1 + sum(conv.buffer_slices for conv in self.convs)

    def buffer_shapes(self) -> list[tuple[int, ...]]:
        shapes = []
        for conv in self.convs:
            if conv.buffer_slices:
                channels = conv.conv.in_channels
                shapes.append((1, channels, conv.buffer_slices, *self._conv_input_size(conv)))
        return shapes

    @property
    def buffer_count(self) -> int:
        return sum(1 for conv in self.convs if conv.buffer_slices)

    def _conv_input_size(self, conv: CausalConv3d) -> tuple[int, int]:
        raise NotImplementedError

    def step(
        self, x: torch.Tensor, buffers: Sequence[torch.Tensor]
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        raise NotImplementedError


def _step_conv(
    conv: CausalConv3d, x: torch.Tensor, buffers: list[torch.Tensor], updated: list[torch.Tensor]
) -> torch.Tensor:
    """Step one conv, taking its buffer from the front of `buffers` when it has one."""
    if not conv.buffer_slices:
        return conv.step(x, None)[0]
    y, buffer = conv.step(x, buffers.pop(0))
    updated.append(buffer)
    return y


class PlainStage(_CausalStage):
    """DonkeyCar's 3D CNN stage with a causal convolution: Conv3D k -> ReLU -> MaxPool
    (1, 2, 2) 'valid'."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        temporal_kernel: int,
        spatial_stride: int,
        input_size: tuple[int, int],
    ) -> None:
        super().__init__()
        self.conv = CausalConv3d(
            in_channels, out_channels, temporal_kernel, 3, spatial_stride, input_size
        )
        self.convs = [self.conv]
        self.activation = nn.ReLU()
        self.pool = nn.MaxPool3d((1, 2, 2))
        self.in_channels, self.out_channels = in_channels, out_channels
        self.input_size = input_size
        height, width = self.conv.output_size
        self.output_size = (height // 2, width // 2)

    def _conv_input_size(self, conv: CausalConv3d) -> tuple[int, int]:
        return self.input_size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.pool(self.activation(self.conv(x)))

    def step(
        self, x: torch.Tensor, buffers: Sequence[torch.Tensor]
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        pending, updated = list(buffers), []
        y = _step_conv(self.conv, x, pending, updated)
        return self.pool(self.activation(y)), updated


class ResidualStage(_CausalStage):
    """The residual block of `cnn3d_res` made causal, then MaxPool (1, 2, 2).

    y = LeakyReLU(F(x) + S(x)), F = conv (k1, 3, 3) stride s -> BN -> LeakyReLU ->
    conv (k2, 3, 3) -> BN, S = 1x1x1 projection (stride s) -> BN, or identity when shapes
    match. F's output slice t sees input slices t - (k1 - 1) - (k2 - 1) .. t; the shortcut
    takes slice t itself, so in the window the first (k1 - 1) + (k2 - 1) input slices are
    dropped from the shortcut, and in the stream it takes the new slice. Convolutions before
    BatchNorm carry no bias (BN's shift replaces it), as in `cnn3d_res`.
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        temporal_kernels: tuple[int, int],
        spatial_stride: int,
        input_size: tuple[int, int],
        negative_slope: float,
    ) -> None:
        super().__init__()
        first, second = temporal_kernels
        self.conv1 = CausalConv3d(
            in_channels, out_channels, first, 3, spatial_stride, input_size, bias=False
        )
        self.bn1 = keras_batchnorm(nn.BatchNorm3d, out_channels)
        self.conv2 = CausalConv3d(
            out_channels, out_channels, second, 3, 1, self.conv1.output_size, bias=False
        )
        self.bn2 = keras_batchnorm(nn.BatchNorm3d, out_channels)
        self.convs = [self.conv1, self.conv2]
        self.activation = nn.LeakyReLU(negative_slope)
        if in_channels != out_channels or spatial_stride != 1:
            shortcut_conv = CausalConv3d(
                in_channels, out_channels, 1, 1, spatial_stride, input_size, bias=False
            )
            self.shortcut: nn.Module = nn.Sequential(
                shortcut_conv, keras_batchnorm(nn.BatchNorm3d, out_channels)
            )
        else:
            self.shortcut = nn.Identity()
        self.pool = nn.MaxPool3d((1, 2, 2))
        self.in_channels, self.out_channels = in_channels, out_channels
        self.input_size = input_size
        height, width = self.conv2.output_size
        self.output_size = (height // 2, width // 2)

    def _conv_input_size(self, conv: CausalConv3d) -> tuple[int, int]:
        return self.input_size if conv is self.conv1 else self.conv1.output_size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        hidden = self.activation(self.bn1(self.conv1(x)))
        residual = self.bn2(self.conv2(hidden))
        aligned = x[:, :, self.receptive_field - 1 :]
        return self.pool(self.activation(residual + self.shortcut(aligned)))

    def step(
        self, x: torch.Tensor, buffers: Sequence[torch.Tensor]
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        pending, updated = list(buffers), []
        hidden = self.activation(self.bn1(_step_conv(self.conv1, x, pending, updated)))
        residual = self.bn2(_step_conv(self.conv2, hidden, pending, updated))
        return self.pool(self.activation(residual + self.shortcut(x))), updated


class CausalCnn3dPilot(nn.Module):
    """Input (N, C, seq_len, H, W): causal stages, then the dense head over the last
    `head_steps` trunk slices. `stream_step` is the same function one frame at a time."""

    layout = "NCTHW"

    def __init__(
        self,
        stages: Sequence[_CausalStage],
        head: nn.Module,
        seq_len: int,
        channels: int,
        height: int,
        width: int,
    ) -> None:
        super().__init__()
        self.stages = nn.ModuleList(stages)
        self.head = head
        self.seq_len = seq_len
        self.channels = channels
        self.height = height
        self.width = width

    @property
    def receptive_field(self) -> int:
        """R: the frames one trunk output slice depends on."""
        return 1 + sum(stage.receptive_field - 1 for stage in self.stages)

    @property
    def head_steps(self) -> int:
        """T: trunk slices the dense head flattens (seq_len - R + 1)."""
        return self.seq_len - self.receptive_field + 1

    def stream_state_shapes(self) -> list[StreamStateShape]:
        """Every state tensor of `stream_step`, in its argument order."""
        shapes = []
        for stage_index, stage in enumerate(self.stages):
            for buffer_index, shape in enumerate(stage.buffer_shapes()):
                shapes.append(StreamStateShape(f"stage{stage_index}_buffer{buffer_index}", shape))
        last = self.stages[-1]
        history = (1, last.out_channels, self.head_steps, *last.output_size)
        shapes.append(StreamStateShape("trunk_history", history))
        return shapes

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """frames (N, C, seq_len, H, W), normalised float32 -> (N, 2)."""
        x = frames
        for stage in self.stages:
            x = stage(x)
        return self.head(x)

    def stream_step(self, frame: torch.Tensor, *states: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """A new frame (N, C, 1, H, W) and the states (`stream_state_shapes` order) ->
        (controls (N, 2), *new states). Equal to `forward` on the last seq_len frames once
        seq_len frames have been pushed since the states were zero."""
        pending = list(states)
        new_states: list[torch.Tensor] = []
        x = frame
        for stage in self.stages:
            count = stage.buffer_count
            x, updated = stage.step(x, pending[:count])
            del pending[:count]
            new_states.extend(updated)
        (history,) = pending
        history = torch.cat((history[:, :, 1:], x), dim=2)
        new_states.append(history)
        return (self.head(history), *new_states)


def _dense_head(flat_features: int, units: int, dropout: float, activation: nn.Module) -> nn.Module:
    """DonkeyCar's head: Flatten -> [Dense -> BatchNorm -> activation -> Dropout] x 2 ->
    Dense 2 (linear)."""
    return nn.Sequential(
        nn.Flatten(),
        nn.Linear(flat_features, units),
        keras_batchnorm(nn.BatchNorm1d, units),
        activation,
        nn.Dropout(dropout),
        nn.Linear(units, units),
        keras_batchnorm(nn.BatchNorm1d, units),
        activation,
        nn.Dropout(dropout),
        nn.Linear(units, OUTPUTS),
    )


def _finish(
    arch: str,
    stages: list[_CausalStage],
    head_activation: nn.Module,
    *,
    seq_len: int,
    channels: int,
    height: int,
    width: int,
    dropout: float,
    dense_units: int,
) -> CausalCnn3dPilot:
    receptive_field = 1 + sum(stage.receptive_field - 1 for stage in stages)
    if seq_len < receptive_field:
        raise UserError(
            f"architecture {arch!r}: seq_len {seq_len} is shorter than the temporal receptive "
            f"field {receptive_field}; use seq_len = T + {receptive_field - 1} for a head over "
            f"T time steps (e.g. {DEFAULT_HEAD_STEPS + receptive_field - 1})"
        )
    for index, stage in enumerate(stages):
        if min(stage.output_size) < 1:
            raise UserError(
                f"architecture {arch!r}: input {height}x{width} is too small, the feature map "
                f"after stage {index + 1} would be {stage.output_size}; use a larger height/width"
            )
    last = stages[-1]
    head_steps = seq_len - receptive_field + 1
    flat_features = last.out_channels * head_steps * last.output_size[0] * last.output_size[1]
    head = _dense_head(flat_features, dense_units, dropout, head_activation)
    model = CausalCnn3dPilot(stages, head, seq_len, channels, height, width)
    keras_initialise(model)
    return model


def build_cnn3d_causal(
    *,
    seq_len: int,
    channels: int,
    height: int,
    width: int,
    filters: Sequence[int] = DONKEY_FILTERS,
    temporal_kernel: int = TEMPORAL_KERNEL,
    dropout: float = 0.5,  # DonkeyCar build_3d_cnn drop
    dense_units: int = DONKEY_DENSE_UNITS,
) -> nn.Module:
    """DonkeyCar's 3D CNN layer for layer with valid temporal convolutions."""
    stages: list[_CausalStage] = []
    size = (height, width)
    in_channels = channels
    for index, out_channels in enumerate(filters):
        stride = DONKEY_FIRST_STRIDE if index == 0 else 1
        stage = PlainStage(in_channels, int(out_channels), temporal_kernel, stride, size)
        stages.append(stage)
        size = stage.output_size
        in_channels = int(out_channels)
        if min(size) < 1:
            break
    return _finish(
        "cnn3d_causal",
        stages,
        nn.ReLU(),
        seq_len=seq_len,
        channels=channels,
        height=height,
        width=width,
        dropout=dropout,
        dense_units=dense_units,
    )


def build_cnn3d_res_causal(
    *,
    seq_len: int,
    channels: int,
    height: int,
    width: int,
    stages: Sequence[int] = DONKEY_FILTERS,
    temporal_kernels: Sequence[int] = (TEMPORAL_KERNEL, 1),
    dropout: float = 0.5,
    dense_units: int = DONKEY_DENSE_UNITS,
    negative_slope: float = KERAS_LEAKY_RELU_SLOPE,
) -> nn.Module:
    """The paper's residual 3D CNN (`cnn3d_res`) with causal temporal convolutions.

    `temporal_kernels` = (k1, k2) of each block's two convolutions. The default (3, 1)
    makes only the first convolution temporal, so a block adds 2 to the receptive field as
    one DonkeyCar stage does (R = 9 for four stages, like `cnn3d_causal`); (3, 3) mirrors
    `cnn3d_res` exactly at R = 17.
    """
    if len(temporal_kernels) != 2:
        raise UserError(
            f"architecture 'cnn3d_res_causal': temporal_kernels needs two values (one per "
            f"block convolution), not {list(temporal_kernels)}"
        )
    kernels = (int(temporal_kernels[0]), int(temporal_kernels[1]))
    built: list[_CausalStage] = []
    size = (height, width)
    in_channels = channels
    for index, out_channels in enumerate(stages):
        stride = DONKEY_FIRST_STRIDE if index == 0 else 1
        stage = ResidualStage(in_channels, int(out_channels), kernels, stride, size, negative_slope)
        built.append(stage)
        size = stage.output_size
        in_channels = int(out_channels)
        if min(size) < 1:
            break
    if not built:
        raise UserError("architecture 'cnn3d_res_causal': stages must name at least one width")
    return _finish(
        "cnn3d_res_causal",
        built,
        nn.LeakyReLU(negative_slope),
        seq_len=seq_len,
        channels=channels,
        height=height,
        width=width,
        dropout=dropout,
        dense_units=dense_units,
    )


# R = 9 for the default four stages of temporal kernel 3: seq_len 11 gives a head over
# DonkeyCar's SEQUENCE_LENGTH = 3 time steps.
DEFAULT_RECEPTIVE_FIELD = 1 + len(DONKEY_FILTERS) * (TEMPORAL_KERNEL - 1)
DEFAULT_CAUSAL_SEQ_LEN = DEFAULT_HEAD_STEPS + DEFAULT_RECEPTIVE_FIELD - 1

CAUSAL_ARCHITECTURES = (
    (
        ArchInfo(
            "cnn3d_causal",
            "NCTHW",
            DEFAULT_CAUSAL_SEQ_LEN,
            "adam",
            "DonkeyCar 3D CNN with causal (valid) temporal convolutions: streams exactly",
        ),
        build_cnn3d_causal,
    ),
    (
        ArchInfo(
            "cnn3d_res_causal",
            "NCTHW",
            DEFAULT_CAUSAL_SEQ_LEN,
            "adam",
            "the residual 3D CNN with causal (valid) temporal convolutions: streams exactly",
        ),
        build_cnn3d_res_causal,
    ),
)


def register_causal_architectures() -> None:
    """Add the causal variants to the registry (once; importing this module does it)."""
    for info, builder in CAUSAL_ARCHITECTURES:
        if info.name not in ARCHITECTURES:
            register_architecture(info, builder)


register_causal_architectures()


def seq_len_for_head_steps(head_steps: int, receptive_field: int = DEFAULT_RECEPTIVE_FIELD) -> int:
    """The window length (seq_len) whose head sees `head_steps` slices: T + R - 1."""
    return head_steps + receptive_field - 1
