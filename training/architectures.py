"""The pilot networks the paper compares, as one registry.

Every network maps a window of T normalised frames (`mac_runtime.preprocess`) to
`(N, 2)` = [steering, throttle], a linear output as in DonkeyCar. DonkeyCar's Keras layers
(autorope/donkeycar, donkeycar/parts/keras.py: `rnn_lstm`, `build_3d_cnn`) are translated
layer for layer to channels-first PyTorch:

- Keras 'same' padding is TensorFlow's: output size ceil(n / stride), the odd pixel of
  padding after (bottom / right / later). PyTorch's `padding='same'` refuses stride > 1,
  so `SameConv3d` computes the padding from the input size it is built for.
- Keras BatchNormalization defaults: momentum 0.99 (PyTorch momentum 0.01), epsilon 1e-3.
- Keras initialisers: glorot-uniform kernels, zero biases; recurrent kernels orthogonal
  and the LSTM forget-gate bias 1 (`unit_forget_bias=True`).
- TimeDistributed(...) = fold T into the batch, run the per-frame encoder, unfold.

Layer-by-layer descriptions and counts: docs/architectures.md.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from mac_runtime.contract import LAYOUTS
from mac_runtime.errors import UserError

# Keras BatchNormalization defaults (keras.layers.BatchNormalization): momentum 0.99 there is
# the weight of the old running value; PyTorch's momentum is the weight of the new one.
KERAS_BATCHNORM_EPSILON = 1e-3
KERAS_BATCHNORM_MOMENTUM = 1.0 - 0.99
# Keras LeakyReLU default slope (alpha = 0.3); the paper's models are DonkeyCar's Keras
# models modified, so the residual networks start from Keras's default.
KERAS_LEAKY_RELU_SLOPE = 0.3

OUTPUTS = 2  # steering, throttle
CHANNEL_COUNTS = (3, 4)  # r,g,b and r,g,b,d (mac_runtime.contract.CHANNEL_SETS)


@dataclass(frozen=True)
class ArchInfo:
    name: str
    layout: str  # "NTCHW" (frames, then channels) or "NCTHW" (channels, then frames)
    default_seq_len: int
    optimiser: str  # what DonkeyCar trains it with: "rmsprop" or "adam"
    description: str


Builder = Callable[..., nn.Module]

ARCHITECTURES: dict[str, ArchInfo] = {}
_BUILDERS: dict[str, Builder] = {}
_INPUT_KWARGS = ("seq_len", "channels", "height", "width")
# RGB-D at DonkeyCar's camera size, 160x120 (REFERENCE.md: the paper's input).
_INPUT_DEFAULTS = {"channels": 4, "height": 120, "width": 160}


def register_architecture(info: ArchInfo, builder: Builder) -> None:
    """Add an architecture. `builder(*, seq_len, channels, height, width, **hyper)` must take
    every hyper-parameter as a keyword with a default: `model_kwargs` reads them from its
    signature."""
    if info.name in ARCHITECTURES:
        raise ValueError(f"architecture {info.name!r} is already registered")
    if info.layout not in LAYOUTS:
        raise ValueError(f"architecture {info.name!r}: layout {info.layout!r} not in {LAYOUTS}")
    parameters = inspect.signature(builder).parameters
    missing = [name for name in _INPUT_KWARGS if name not in parameters]
    if missing:
        raise ValueError(f"builder for {info.name!r} lacks keyword(s) {missing}")
    ARCHITECTURES[info.name] = info
    _BUILDERS[info.name] = builder


def unregister_architecture(name: str) -> None:
    """Remove an architecture added by `register_architecture` (tests, plug-ins)."""
    ARCHITECTURES.pop(name, None)
    _BUILDERS.pop(name, None)


def arch_info(name: str) -> ArchInfo:
    if name not in ARCHITECTURES:
        raise UserError(
            f"unknown architecture {name!r}; choose one of {', '.join(sorted(ARCHITECTURES))}"
        )
    return ARCHITECTURES[name]


def _json_native(value: Any) -> Any:
    """Tuples become lists so kwargs survive a JSON round trip (contract) unchanged."""
    if isinstance(value, (tuple, list)):
        return [_json_native(item) for item in value]
    return value


def model_kwargs(name: str, **given: Any) -> dict[str, Any]:
    """The complete keyword arguments, defaults filled in, that rebuild the same network.

    `seq_len=None` means the architecture's default. Unknown keys and bad input sizes raise
    UserError naming the key.
    """
    info = arch_info(name)
    parameters = inspect.signature(_BUILDERS[name]).parameters
    unknown = sorted(set(given) - set(parameters))
    if unknown:
        raise UserError(
            f"architecture {name!r} has no hyper-parameter {unknown[0]!r}; "
            f"its keywords are {', '.join(parameters)}"
        )
    kwargs: dict[str, Any] = {}
    for key, parameter in parameters.items():
        if key in given and given[key] is not None:
            kwargs[key] = _json_native(given[key])
        elif key == "seq_len":
            kwargs[key] = info.default_seq_len
        elif key in _INPUT_DEFAULTS:
            kwargs[key] = _INPUT_DEFAULTS[key]
        elif parameter.default is inspect.Parameter.empty:
            raise UserError(f"architecture {name!r}: hyper-parameter {key!r} has no default")
        else:
            kwargs[key] = _json_native(parameter.default)
    for key in _INPUT_KWARGS:
        value = kwargs[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise UserError(
                f"architecture {name!r}: {key} must be a positive integer, not {value!r}"
            )
    if kwargs["channels"] not in CHANNEL_COUNTS:
        raise UserError(
            f"architecture {name!r}: channels must be 4 (r,g,b,d) or 3 (r,g,b), "
            f"not {kwargs['channels']}"
        )
    return kwargs


def build_model(
    name: str,
    *,
    seq_len: int | None = None,
    channels: int = 4,
    height: int = 120,
    width: int = 160,
    **hyper: Any,
) -> nn.Module:
    """Build a freshly initialised network (train mode). The model remembers its registry
    name and complete kwargs as `arch_name` / `arch_kwargs`."""
    kwargs = model_kwargs(
        name, seq_len=seq_len, channels=channels, height=height, width=width, **hyper
    )
    model = _BUILDERS[name](**kwargs)
    model.arch_name = name
    model.arch_kwargs = kwargs
    return model


# --- counting ------------------------------------------------------------------------------


def count_parameters(model: nn.Module) -> int:
    return sum(parameter.numel() for parameter in model.parameters())


def _recurrent_macs(module: nn.RNNBase, sequence: torch.Tensor) -> int:
    """Multiply-accumulates of the gate matrix products: gates x hidden x (input + hidden)
    per step and layer (4 gates for LSTM, 3 for GRU); element-wise work is not counted."""
    gates = {"LSTM": 4, "GRU": 3, "RNN_TANH": 1, "RNN_RELU": 1}[module.mode]
    if module.batch_first:
        batch, steps = sequence.shape[0], sequence.shape[1]
    else:
        steps, batch = sequence.shape[0], sequence.shape[1]
    directions = 2 if module.bidirectional else 1
    total = 0
    layer_input = module.input_size
    for _layer in range(module.num_layers):
        total += gates * module.hidden_size * (layer_input + module.hidden_size) * directions
        layer_input = module.hidden_size * directions
    return total * steps * batch


def count_macs(model: nn.Module, input_shape: Sequence[int]) -> int:
    """Multiply-accumulates of one forward pass at `input_shape` (batch included, e.g.
    (1, 3, 4, 120, 160)), counted by forward hooks on Conv, Linear, LSTM and GRU layers.
    Biases, BatchNorm (folded into the convolution at export), pooling and activations
    are not counted."""
    total = 0

    def on_forward(module: nn.Module, inputs: tuple[Any, ...], output: Any) -> None:
        nonlocal total
        if isinstance(module, nn.modules.conv._ConvNd):
            kernel = 1
            for size in module.kernel_size:
                kernel *= size
            total += output.numel() * (module.in_channels // module.groups) * kernel
        elif isinstance(module, nn.Linear):
            total += output.numel() * module.in_features
        elif isinstance(module, nn.RNNBase):
            total += _recurrent_macs(module, inputs[0])

    hooks = [
        module.register_forward_hook(on_forward)
        for module in model.modules()
        if isinstance(module, (nn.modules.conv._ConvNd, nn.Linear, nn.RNNBase))
    ]
    was_training = model.training
    try:
        model.eval()
        with torch.no_grad():
            model(torch.zeros(tuple(input_shape)))
    finally:
        for hook in hooks:
            hook.remove()
        model.train(was_training)
    return total


def input_shape(name: str, kwargs: dict[str, Any], batch: int = 1) -> tuple[int, ...]:
    """The input tensor shape of architecture `name` built with `kwargs`."""
    layout = arch_info(name).layout
    seq_len, channels = kwargs["seq_len"], kwargs["channels"]
    height, width = kwargs["height"], kwargs["width"]
    if layout == "NTCHW":
        return (batch, seq_len, channels, height, width)
    return (batch, channels, seq_len, height, width)


# --- Keras semantics -----------------------------------------------------------------------


def keras_batchnorm(kind: type[nn.modules.batchnorm._BatchNorm], features: int) -> nn.Module:
    return kind(features, eps=KERAS_BATCHNORM_EPSILON, momentum=KERAS_BATCHNORM_MOMENTUM)


def keras_initialise(model: nn.Module) -> None:
    """Keras's default initialisers for the layers Keras has (keras.layers defaults)."""
    for module in model.modules():
        if isinstance(module, (nn.modules.conv._ConvNd, nn.Linear)):
            nn.init.xavier_uniform_(module.weight)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, (nn.LSTM, nn.GRU)):
            gates = 4 if isinstance(module, nn.LSTM) else 3
            hidden = module.hidden_size
            for name, parameter in module.named_parameters():
                if name.startswith("weight_ih"):
                    # Keras holds the gates as one (input, gates*hidden) glorot kernel.
                    nn.init.xavier_uniform_(parameter)
                elif name.startswith("weight_hh"):
                    for gate in range(gates):
                        nn.init.orthogonal_(parameter.data[gate * hidden : (gate + 1) * hidden])
                elif name.startswith("bias"):
                    nn.init.zeros_(parameter)
                    if gates == 4 and name.startswith("bias_ih"):
                        # PyTorch gate order i, f, g, o: the forget gate is the second block.
                        nn.init.ones_(parameter.data[hidden : 2 * hidden])


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """TensorFlow 'same' padding (before, after) for one dimension: the output has
    ceil(size / stride) elements and the odd element of padding goes after."""
    output = -(-size // stride)
    total = max((output - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


class SameConv3d(nn.Module):
    """Conv3d with Keras 'same' padding for an input of (T, H, W) = `input_size`.

    Symmetric padding is done by the convolution itself; asymmetric padding (stride > 1 on
    an odd remainder) by an explicit zero pad in front. `output_size` is ceil(n / stride).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: tuple[int, int, int],
        stride: tuple[int, int, int],
        input_size: tuple[int, int, int],
        bias: bool = True,
    ) -> None:
        super().__init__()
        pads = [
            same_padding(size, kernel, step)
            for size, kernel, step in zip(input_size, kernel_size, stride, strict=True)
        ]
        symmetric = all(before == after for before, after in pads)
        if symmetric:
            self.pad: nn.Module = nn.Identity()
            conv_padding = tuple(before for before, _ in pads)
        else:
            # ConstantPad3d takes (w_before, w_after, h_before, h_after, t_before, t_after).
            (t0, t1), (h0, h1), (w0, w1) = pads
            self.pad = nn.ConstantPad3d((w0, w1, h0, h1, t0, t1), 0.0)
            conv_padding = (0, 0, 0)
        self.conv = nn.Conv3d(
            in_channels, out_channels, kernel_size, stride=stride, padding=conv_padding, bias=bias
        )
        self.output_size = tuple(
            -(-size // step) for size, step in zip(input_size, stride, strict=True)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(self.pad(x))


def _pooled(size: tuple[int, int, int]) -> tuple[int, int, int]:
    """MaxPool3d (1, 2, 2), 'valid' as in DonkeyCar: floor halving of H and W."""
    return size[0], size[1] // 2, size[2] // 2


def _check_size(name: str, stage: str, size: Sequence[int], kwargs_text: str) -> None:
    if min(size) < 1:
        raise UserError(
            f"architecture {name!r}: input {kwargs_text} is too small, the feature map "
            f"after {stage} would be {tuple(size)}; use a larger height/width"
        )


# --- DonkeyCar RNN (rnn_lstm) and the paper's GRU variant ----------------------------------


def _conv_valid(size: int, kernel: int, stride: int) -> int:
    return (size - kernel) // stride + 1


class FrameEncoder(nn.Module):
    """DonkeyCar's TimeDistributed per-frame CNN: (N, C, H, W) -> (N, features)."""

    def __init__(
        self, channels: int, height: int, width: int, features: int, dropout: float, arch: str
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        size = (height, width)
        in_channels = channels
        # (filters, kernel, stride), Keras 'valid' padding, ReLU, then Dropout(0.3).
        for filters, kernel, stride in ((24, 5, 2), (32, 5, 2), (32, 3, 2), (32, 3, 1)):
            layers += [
                nn.Conv2d(in_channels, filters, kernel, stride=stride),
                nn.ReLU(),
                nn.Dropout(dropout),
            ]
            size = (_conv_valid(size[0], kernel, stride), _conv_valid(size[1], kernel, stride))
            _check_size(arch, f"Conv2D {filters} {kernel}x{kernel}", size, f"{height}x{width}")
            in_channels = filters
        size = (size[0] // 2, size[1] // 2)
        _check_size(arch, "MaxPooling2D 2x2", size, f"{height}x{width}")
        self.flat_features = in_channels * size[0] * size[1]  # 1280 for 120x160
        layers += [
            nn.MaxPool2d(2),
            nn.Flatten(),
            nn.Linear(self.flat_features, features),
            nn.ReLU(),
            nn.Dropout(dropout),
        ]
        self.layers = nn.Sequential(*layers)
        self.features = features

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        return self.layers(frames)


class RecurrentHead(nn.Module):
    """DonkeyCar's sequence head: RNN 128 (sequences) -> Dropout 0.1 -> RNN 128 (last) ->
    Dropout 0.1 -> Dense 128 ReLU -> Dropout 0.1 -> Dense 64 ReLU -> Dense 10 ReLU ->
    Dense 2 linear. `cell` is nn.LSTM (DonkeyCar) or nn.GRU (the paper's variant)."""

    def __init__(
        self, cell: type[nn.RNNBase], features: int, hidden_size: int, dropout: float
    ) -> None:
        super().__init__()
        self.recurrent_sequence = cell(features, hidden_size, batch_first=True)
        self.recurrent_final = cell(hidden_size, hidden_size, batch_first=True)
        self.dropout = nn.Dropout(dropout)
        self.dense = nn.Sequential(
            nn.Linear(hidden_size, 128),
            nn.ReLU(),
            nn.Dropout(dropout),
            nn.Linear(128, 64),
            nn.ReLU(),
            nn.Linear(64, 10),
            nn.ReLU(),
            nn.Linear(10, OUTPUTS),
        )

    def forward_with_states(
        self, sequence: torch.Tensor, states: tuple[Any, Any] | None = None
    ) -> tuple[torch.Tensor, tuple[Any, Any]]:
        """(N, T, features) and optional (state_sequence, state_final) -> controls (N, 2) and
        the recurrent states after the last step (an (h, c) pair per LSTM, h per GRU)."""
        first_state, final_state = states if states is not None else (None, None)
        hidden, first_state = self.recurrent_sequence(sequence, first_state)
        hidden, final_state = self.recurrent_final(self.dropout(hidden), final_state)
        last = self.dropout(hidden[:, -1])
        return self.dense(last), (first_state, final_state)

    def forward(self, sequence: torch.Tensor) -> torch.Tensor:
        return self.forward_with_states(sequence)[0]


class RecurrentPilot(nn.Module):
    """Input (N, T, C, H, W): `encoder` on every frame (T folded into the batch), `head` over
    the T feature vectors."""

    def __init__(self, encoder: FrameEncoder, head: RecurrentHead) -> None:
        super().__init__()
        self.encoder = encoder
        self.head = head

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        batch, steps = x.shape[0], x.shape[1]
        features = self.encoder(x.flatten(0, 1))
        return self.head(features.reshape(batch, steps, -1))


def _recurrent_builder(cell: type[nn.RNNBase], arch: str) -> Builder:
    """The builder of DonkeyCar's RNN with `cell` layers (LSTM: DonkeyCar's rnn_lstm; GRU:
    the paper's variant). Every hyper-parameter is a keyword with a default, as
    `model_kwargs` reads them from the signature."""

    def build(
        *,
        seq_len: int,
        channels: int,
        height: int,
        width: int,
        encoder_dropout: float = 0.3,  # DonkeyCar rnn_lstm drop_out
        head_dropout: float = 0.1,
        frame_features: int = 100,
        hidden_size: int = 128,
    ) -> nn.Module:
        # seq_len is part of every builder's signature; the recurrent head runs any T.
        encoder = FrameEncoder(channels, height, width, frame_features, encoder_dropout, arch)
        head = RecurrentHead(cell, frame_features, hidden_size, head_dropout)
        model = RecurrentPilot(encoder, head)
        keras_initialise(model)
        return model

    build.__name__ = build.__qualname__ = f"build_{arch}"
    return build


build_rnn_lstm = _recurrent_builder(nn.LSTM, "rnn_lstm")
build_rnn_gru = _recurrent_builder(nn.GRU, "rnn_gru")


# --- DonkeyCar 3D CNN (build_3d_cnn) -------------------------------------------------------


def _dense_head(
    flat_features: int, units: int, dropout: float, activation: Callable[[], nn.Module]
) -> nn.Module:
    """Flatten -> [Dense units -> BatchNorm -> activation -> Dropout] x 2 -> Dense 2."""
    return nn.Sequential(
        nn.Flatten(),
        nn.Linear(flat_features, units),
        keras_batchnorm(nn.BatchNorm1d, units),
        activation(),
        nn.Dropout(dropout),
        nn.Linear(units, units),
        keras_batchnorm(nn.BatchNorm1d, units),
        activation(),
        nn.Dropout(dropout),
        nn.Linear(units, OUTPUTS),
    )


class Cnn3dPilot(nn.Module):
    """Input (N, C, T, H, W): `features` (3D convolutions) then `head` (dense layers)."""

    def __init__(self, features: nn.Module, head: nn.Module) -> None:
        super().__init__()
        self.features = features
        self.head = head

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


def build_cnn3d(
    *,
    seq_len: int,
    channels: int,
    height: int,
    width: int,
    filters: Sequence[int] = (16, 32, 64, 128),
    dropout: float = 0.5,  # DonkeyCar build_3d_cnn drop
    dense_units: int = 256,
) -> nn.Module:
    layers: list[nn.Module] = []
    size = (seq_len, height, width)
    in_channels = channels
    for index, out_channels in enumerate(filters):
        # The first convolution strides (1, 3, 3), the others 1; all k3 'same' + ReLU, then
        # MaxPooling3D (1, 2, 2) 'valid'.
        stride = (1, 3, 3) if index == 0 else (1, 1, 1)
        conv = SameConv3d(in_channels, out_channels, (3, 3, 3), stride, size)
        size = _pooled(conv.output_size)
        _check_size("cnn3d", f"Conv3D {out_channels} + pool", size, f"{height}x{width}")
        layers += [conv, nn.ReLU(), nn.MaxPool3d((1, 2, 2))]
        in_channels = out_channels
    flat_features = in_channels * size[0] * size[1] * size[2]
    model = Cnn3dPilot(
        nn.Sequential(*layers), _dense_head(flat_features, dense_units, dropout, nn.ReLU)
    )
    keras_initialise(model)
    return model


# --- the paper's residual 3D CNN and its ablation ------------------------------------------


class ResidualBlock3d(nn.Module):
    """y = act(F(x) + S(x)), F = conv k3 (stride s) -> BN -> act -> conv k3 -> BN,
    S = identity when shapes match, else the projection conv 1x1x1 (stride s) -> BN.
    Convolutions before BatchNorm carry no bias (BN's shift replaces it)."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        stride: tuple[int, int, int],
        input_size: tuple[int, int, int],
        negative_slope: float,
    ) -> None:
        super().__init__()
        self.conv1 = SameConv3d(in_channels, out_channels, (3, 3, 3), stride, input_size, False)
        self.bn1 = keras_batchnorm(nn.BatchNorm3d, out_channels)
        self.conv2 = SameConv3d(
            out_channels, out_channels, (3, 3, 3), (1, 1, 1), self.conv1.output_size, False
        )
        self.bn2 = keras_batchnorm(nn.BatchNorm3d, out_channels)
        self.activation = nn.LeakyReLU(negative_slope)
        if in_channels != out_channels or stride != (1, 1, 1):
            # Projection: a strided 1x1x1 convolution (ResNet's option B).
            self.shortcut: nn.Module = nn.Sequential(
                SameConv3d(in_channels, out_channels, (1, 1, 1), stride, input_size, False),
                keras_batchnorm(nn.BatchNorm3d, out_channels),
            )
        else:
            self.shortcut = nn.Identity()
        self.output_size = self.conv2.output_size

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        residual = self.bn2(self.conv2(self.activation(self.bn1(self.conv1(x)))))
        return self.activation(residual + self.shortcut(x))


def _residual_builder(arch: str, default_stages: tuple[int, ...]) -> Builder:
    """The builder of the paper's residual 3D CNN with `default_stages` stage widths
    (cnn3d_res and its shallower and deeper variants). Every hyper-parameter is a keyword
    with a default, as `model_kwargs` reads them from the signature."""

    def build(
        *,
        seq_len: int,
        channels: int,
        height: int,
        width: int,
        stages: Sequence[int] = default_stages,
        dropout: float = 0.5,
        dense_units: int = 256,
        negative_slope: float = KERAS_LEAKY_RELU_SLOPE,
    ) -> nn.Module:
        if not stages:
            raise UserError(f"architecture {arch!r}: stages must name at least one stage width")
        layers: list[nn.Module] = []
        size = (seq_len, height, width)
        in_channels = channels
        for index, out_channels in enumerate(stages):
            # As DonkeyCar's 3D CNN: the first stage strides (1, 3, 3); MaxPool (1, 2, 2) after
            # every stage.
            stride = (1, 3, 3) if index == 0 else (1, 1, 1)
            block = ResidualBlock3d(in_channels, int(out_channels), stride, size, negative_slope)
            size = _pooled(block.output_size)
            _check_size(
                arch, f"stage {index + 1} ({out_channels}) + pool", size, f"{height}x{width}"
            )
            layers += [block, nn.MaxPool3d((1, 2, 2))]
            in_channels = int(out_channels)
        flat_features = in_channels * size[0] * size[1] * size[2]
        head = _dense_head(
            flat_features, dense_units, dropout, lambda: nn.LeakyReLU(negative_slope)
        )
        model = Cnn3dPilot(nn.Sequential(*layers), head)
        keras_initialise(model)
        return model

    build.__name__ = build.__qualname__ = f"build_{arch}"
    return build


build_cnn3d_res = _residual_builder("cnn3d_res", (16, 32, 64, 128))
build_cnn3d_res_minus = _residual_builder("cnn3d_res_minus", (16, 32, 64))
build_cnn3d_res_plus = _residual_builder("cnn3d_res_plus", (16, 32, 64, 128, 256))


# DonkeyCar's config template: SEQUENCE_LENGTH = 3 (REFERENCE.md); used for every network.
DONKEYCAR_SEQUENCE_LENGTH = 3

register_architecture(
    ArchInfo(
        "rnn_lstm",
        "NTCHW",
        DONKEYCAR_SEQUENCE_LENGTH,
        "rmsprop",
        "DonkeyCar RNN: per-frame 2D CNN + Dense 100, two LSTM 128, dense head",
    ),
    build_rnn_lstm,
)
register_architecture(
    ArchInfo(
        "rnn_gru",
        "NTCHW",
        DONKEYCAR_SEQUENCE_LENGTH,
        "rmsprop",
        "the paper's modified RNN: DonkeyCar RNN with GRU 128 layers in place of LSTM",
    ),
    build_rnn_gru,
)
register_architecture(
    ArchInfo(
        "cnn3d",
        "NCTHW",
        DONKEYCAR_SEQUENCE_LENGTH,
        "adam",
        "DonkeyCar 3D CNN: four Conv3D (16, 32, 64, 128) + pools, two Dense 256 + BatchNorm",
    ),
    build_cnn3d,
)
register_architecture(
    ArchInfo(
        "cnn3d_res",
        "NCTHW",
        DONKEYCAR_SEQUENCE_LENGTH,
        "adam",
        "the paper's modified 3D CNN: four residual stages (BatchNorm, LeakyReLU) + pools",
    ),
    build_cnn3d_res,
)
register_architecture(
    ArchInfo(
        "cnn3d_res_minus",
        "NCTHW",
        DONKEYCAR_SEQUENCE_LENGTH,
        "adam",
        "ablation: the modified 3D CNN with one residual stage less (16, 32, 64)",
    ),
    build_cnn3d_res_minus,
)
register_architecture(
    ArchInfo(
        "cnn3d_res_plus",
        "NCTHW",
        DONKEYCAR_SEQUENCE_LENGTH,
        "adam",
        "ablation: the modified 3D CNN with one residual stage more (16, 32, 64, 128, 256)",
    ),
    build_cnn3d_res_plus,
)


def summary_table(names: Sequence[str] | None = None) -> str:
    """Parameters and MACs of each architecture at its default input (RGB-D 120x160)."""
    rows = [f"{'architecture':<16} {'layout':<6} {'T':>3} {'params':>11} {'MACs':>14}"]
    for name in names or ARCHITECTURES:
        model = build_model(name)
        kwargs = model.arch_kwargs
        macs = count_macs(model, input_shape(name, kwargs))
        rows.append(
            f"{name:<16} {ARCHITECTURES[name].layout:<6} {kwargs['seq_len']:>3} "
            f"{count_parameters(model):>11,} {macs:>14,}"
        )
    return "\n".join(rows)


if __name__ == "__main__":
    print(summary_table())
