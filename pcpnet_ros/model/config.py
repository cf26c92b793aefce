"""PCPNet's configuration: a frozen dataclass, built from presets, JSON or an official checkpoint.

The fields mirror the MODEL and DATA_CONFIG sections of the reference implementation's YAML
config (config/parameters.yaml of Blurryface0814/PCPNet); only what changes the network or its
input/output scaling is kept. The encoder strides are fixed (ENCODER_STRIDE per DownBlock); the
two axial transformer branches collapse whatever the encoder leaves (`bottleneck_shape`), so any
geometry whose height and width the encoder strides divide builds. The geometry is checked here
so that a sensor size the network cannot take fails at configuration time with a clear message.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from pcpnet_ros.model.errors import ConfigError
from pcpnet_ros.prior import PRIORS
from pcpnet_ros.range_image import KITTI_HDL64, SensorGeometry

__all__ = [
    "BRANCH_COLLAPSE",
    "DEFAULT",
    "ENCODER_STRIDE",
    "PRESETS",
    "REALTIME",
    "SMALL",
    "PCPNetConfig",
]

ENCODER_STRIDE = (2, 4)
"""(H, W) stride of each encoder DownBlock (PCPNet's DownLayers)."""

BRANCH_COLLAPSE = (16, 128)
"""(H, W) the encoder produces at the published 64 x 2048 geometry, where the W branch collapses
16 rows (strides 4 * 4) and the H branch 128 columns (strides 4 * 4 * 8), as in the reference."""

DEFAULT_HEADS, DEFAULT_FEEDFORWARD, DEFAULT_DROPOUT = 4, 1024, 0.1
"""The reference's fixed transformer settings (not in its config files)."""

KITTI_MEAN = (10.839, 0.005, 0.494, -1.13, 0.287)
"""Input means of the reference (range, x, y, z, intensity); only the range entry is used."""

KITTI_STD = (9.314, 11.521, 8.262, 0.828, 0.14)
"""Input standard deviations of the reference, same order as KITTI_MEAN."""


@dataclass(frozen=True)
class PCPNetConfig:
    """Everything that determines a PCPNet network and the scaling of its input and output.

    `residual` (not in the authors' network, off by default): the range output is a change to
    the newest past range image and the mask logits get a prior from its hit pixels, so that the
    network learns the motion rather than the scene.

    `prior` (not in the authors' network, "" by default): a network conditioned on ego-motion.
    It takes a second input channel, the F images of that prior (pcpnet_ros.prior: "rigid_world",
    the newest scans moved by the window's poses), and predicts a change to the prior and mask
    logits around its hit pixels; it starts out as the prior (a small output layer).

    `motion_input` (with a prior, off by default): a third input channel, the distance the
    sensor moved in the window's last step (metres, the same at every pixel and step), so that
    the network tells a standing sensor from a moving one without inferring the speed from the
    images (a standing car's future is its newest scan; a moving one's is distorted and lies
    beyond the merged prior). It starts with zero weights: the network without it.

    `aligned_input` (with a prior, off by default): a range channel after the prior's, the P
    past scans each rendered into the newest scan's frame by the poses (prior.aligned_past), so
    that the static world is the same in every image and a moving object is the difference
    (in the first channel each scan is in its own frame and the network would have to undo the
    ego-motion to find one). It starts with zero weights: the network without it.

    `column_group` (not in the authors' network, 1 by default): the network's layers run at
    1 / column_group of the image width, each group of that many adjacent columns entering the
    input layer as channels and leaving the output layer as channels (space-to-depth along the
    azimuth), so that no layer runs at full resolution and no pixel's own input or output is
    lost; the input scaling and the outputs around the prior stay per pixel.
    """

    channels: tuple[int, ...] = (16, 32, 64)
    skip_if_channel_size: tuple[int, ...] = (32, 64)
    transformer_h_layers: int = 4
    transformer_w_layers: int = 4
    heads: int = DEFAULT_HEADS
    feedforward: int = DEFAULT_FEEDFORWARD
    dropout: float = DEFAULT_DROPOUT
    past_steps: int = 5
    future_steps: int = 5
    mask_threshold: float = 0.5
    circular_padding: bool = True
    residual: bool = False
    prior: str = ""
    motion_input: bool = False
    aligned_input: bool = False
    column_group: int = 1
    geometry: SensorGeometry = KITTI_HDL64
    mean: tuple[float, ...] = field(default=KITTI_MEAN)
    std: tuple[float, ...] = field(default=KITTI_STD)

    def __post_init__(self) -> None:
        # Accept lists (from JSON/YAML) but store tuples, so that the config stays hashable.
        for name in ("channels", "skip_if_channel_size", "mean", "std"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        self._check()

    def _check(self) -> None:
        if not self.channels or any(c <= 0 for c in self.channels):
            raise ConfigError(f"channels must be positive, got {list(self.channels)}")
        width = 4 * self.channels[-1]
        if self.heads <= 0 or width % self.heads:
            raise ConfigError(
                f"the transformer width 4 * channels[-1] = {width} must be divisible by "
                f"heads = {self.heads}"
            )
        if min(self.transformer_h_layers, self.transformer_w_layers) < 1 or self.feedforward < 1:
            raise ConfigError("transformer layers and feedforward width must be at least 1")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.past_steps != self.future_steps or self.past_steps < 1:
            raise ConfigError(
                "PCPNet keeps the time axis, so past_steps must equal future_steps (>= 1); got "
                f"{self.past_steps} and {self.future_steps}"
            )
        if self.prior and self.prior not in PRIORS:
            raise ConfigError(
                f"prior must be one of {', '.join(PRIORS)} or empty, got {self.prior!r}"
            )
        if self.motion_input and not self.prior:
            raise ConfigError("motion_input needs a prior (the step's motion comes with it)")
        if self.aligned_input and not self.prior:
            raise ConfigError("aligned_input needs a prior (its poses align the past scans)")
        if self.prior and self.residual:
            raise ConfigError("a network with a prior predicts around it: residual must be off")
        if not 0.0 < self.mask_threshold < 1.0:
            raise ConfigError(f"mask_threshold must be in (0, 1), got {self.mask_threshold}")
        if not self.mean or len(self.mean) != len(self.std) or min(self.std) <= 0:
            raise ConfigError("mean and std need the same number of entries and std > 0")
        if self.column_group < 1:
            raise ConfigError(f"column_group must be at least 1, got {self.column_group}")
        downs = self.downsamplings
        stride_h, stride_w = (stride**downs for stride in ENCODER_STRIDE)
        stride_w *= self.column_group
        height, width = self.geometry.shape
        if height % stride_h or width % stride_w:
            grouped = f" after column groups of {self.column_group}"
            grouped = grouped if self.column_group > 1 else ""
            raise ConfigError(
                f"range image {height} x {width} (H x W) does not fit the network: its "
                f"{downs} encoder DownBlock(s) of stride {ENCODER_STRIDE[0]} x {ENCODER_STRIDE[1]}"
                f"{grouped} need H a multiple of {stride_h} and W a multiple of {stride_w}"
            )

    @property
    def input_channels(self) -> int:
        """Input channels: the past ranges, the prior's images when there is a prior, the
        aligned past when aligned_input and the step's motion when motion_input."""
        return self.range_channels + self.motion_input

    @property
    def layer_width(self) -> int:
        """The width the network's layers run at: the image width over column_group."""
        return self.geometry.width // self.column_group

    @property
    def range_channels(self) -> int:
        """The input channels that hold ranges (standardised as ranges): the past ranges, the
        prior's images when there is a prior and the aligned past when aligned_input."""
        return 1 + bool(self.prior) + self.aligned_input

    @property
    def aligned_channel(self) -> int:
        """The input channel of the aligned past (aligned_input), after the prior's."""
        return 1 + bool(self.prior)

    @property
    def motion_channel(self) -> int:
        """The input channel of the step's motion (motion_input), after the ranges."""
        return self.range_channels

    @property
    def downsamplings(self) -> int:
        """Number of encoder DownBlocks (one per step between consecutive channel sizes)."""
        return len(self.channels) - 1

    @property
    def bottleneck_shape(self) -> tuple[int, int]:
        """(H, W) of the encoder output, which the transformer branches collapse (16 x 128 for
        the published 64 x 2048 geometry, 16 x 128 / column_group)."""
        downs = self.downsamplings
        return (
            self.geometry.height // ENCODER_STRIDE[0] ** downs,
            self.layer_width // ENCODER_STRIDE[1] ** downs,
        )

    @property
    def min_range(self) -> float:
        """Lower end of the predicted range, metres."""
        return self.geometry.min_range

    @property
    def max_range(self) -> float:
        """Upper end of the predicted range, metres."""
        return self.geometry.max_range

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (lists, numbers, a geometry dict), as stored in model-file metadata."""
        values = asdict(self)
        values["geometry"] = self.geometry.to_dict()
        for name in ("channels", "skip_if_channel_size", "mean", "std"):
            values[name] = list(values[name])
        return values

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> PCPNetConfig:
        """Inverse of to_dict; unknown keys are an error (they would be silently ignored)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"unknown PCPNet config keys {unknown}")
        kwargs = dict(values)
        if "geometry" in kwargs:
            try:
                kwargs["geometry"] = SensorGeometry.from_dict(kwargs["geometry"])
            except (TypeError, ValueError) as error:
                raise ConfigError(f"bad geometry in PCPNet config: {error}") from None
        try:
            return cls(**kwargs)
        except TypeError as error:
            raise ConfigError(f"bad PCPNet config: {error}") from None

    @classmethod
    def from_hyper_parameters(cls, hyper_parameters: Mapping[str, Any]) -> PCPNetConfig:
        """Config of an official checkpoint from its hyper_parameters (the whole YAML config).

        MODEL gives the network; DATA_CONFIG, when present, the geometry, range limits and input
        mean/std. Options this implementation does not cover (other norms, xyz/intensity inputs)
        raise ConfigError instead of silently building a different network.
        """
        model = hyper_parameters.get("MODEL")
        if not isinstance(model, Mapping):
            raise ConfigError("hyper_parameters have no MODEL section: not a PCPNet config")
        norm = model.get("NORM", "batch")
        if norm != "batch":
            raise ConfigError(f"MODEL.NORM = {norm!r} is not supported (only 'batch')")
        use = model.get("USE") or {}
        if use.get("XYZ") or use.get("INTENSITY"):
            raise ConfigError("MODEL.USE.XYZ / INTENSITY inputs are not supported (range only)")
        try:
            data = hyper_parameters.get("DATA_CONFIG")
            sensor: dict[str, Any] = {}
            if isinstance(data, Mapping):
                sensor["geometry"] = SensorGeometry(
                    height=int(data["HEIGHT"]),
                    width=int(data["WIDTH"]),
                    fov_up_deg=float(data["FOV_UP"]),
                    fov_down_deg=float(data["FOV_DOWN"]),
                    min_range=float(data["MIN_RANGE"]),
                    max_range=float(data["MAX_RANGE"]),
                )
                sensor["mean"] = tuple(float(v) for v in data.get("MEAN", KITTI_MEAN))
                sensor["std"] = tuple(float(v) for v in data.get("STD", KITTI_STD))
            return cls(
                channels=tuple(int(c) for c in model["CHANNELS"]),
                skip_if_channel_size=tuple(int(c) for c in model["SKIP_IF_CHANNEL_SIZE"]),
                transformer_h_layers=int(model["TRANSFORMER_H_LAYERS"]),
                transformer_w_layers=int(model["TRANSFORMER_W_LAYERS"]),
                past_steps=int(model["N_PAST_STEPS"]),
                future_steps=int(model["N_FUTURE_STEPS"]),
                mask_threshold=float(model.get("MASK_THRESHOLD", 0.5)),
                circular_padding=bool(model.get("CIRCULAR_PADDING", True)),
                # not in the authors' config (their values are the defaults); `train` writes them
                heads=int(model.get("N_HEADS", DEFAULT_HEADS)),
                feedforward=int(model.get("FEEDFORWARD", DEFAULT_FEEDFORWARD)),
                dropout=float(model.get("DROPOUT", DEFAULT_DROPOUT)),
                residual=bool(model.get("RESIDUAL", False)),
                prior=str(model.get("PRIOR", "")),
                motion_input=bool(model.get("MOTION_INPUT", False)),
                aligned_input=bool(model.get("ALIGNED_INPUT", False)),
                column_group=int(model.get("COLUMN_GROUP", 1)),
                **sensor,
            )
        except KeyError as error:
            raise ConfigError(f"hyper_parameters lack {error.args[0]!r}") from None
        except ConfigError:
            raise
        except (TypeError, ValueError) as error:
            raise ConfigError(f"bad hyper_parameters: {error}") from None


DEFAULT = PCPNetConfig()
"""The published configuration (config/parameters.yaml): 22,613,530 parameters."""

SMALL = PCPNetConfig(
    channels=(4, 8, 16),
    skip_if_channel_size=(8, 16),
    transformer_h_layers=2,
    transformer_w_layers=2,
)
"""The configuration of the small fixture checkpoint: 1,616,730 parameters."""

REALTIME = PCPNetConfig(
    channels=(2, 4, 8),
    skip_if_channel_size=(4, 8),
    transformer_h_layers=1,
    transformer_w_layers=1,
    feedforward=32,
)
"""The fewest channels at the full KITTI geometry: the cheapest forward pass, for exercising the
node at 10 Hz (not for predicting anything; `benchmark model --preset realtime` times it)."""

PRESETS: dict[str, PCPNetConfig] = {"default": DEFAULT, "small": SMALL, "realtime": REALTIME}
