"""The hyper_parameters entry of train's checkpoints: the reference implementation's YAML config
(MODEL, DATA_CONFIG, TRAIN), as the authors' Lightning checkpoints hold it and
model/checkpoint.py reads it back."""

from __future__ import annotations

from typing import Any

from pcpnet_ros.model.config import PCPNetConfig

__all__ = ["hyper_parameters"]


def hyper_parameters(config: PCPNetConfig, training: dict[str, Any]) -> dict[str, Any]:
    """The YAML config of the reference implementation for `config` (MODEL, DATA_CONFIG, TRAIN),
    with the heads, feed-forward width and dropout it hard-codes recorded too."""
    geometry = config.geometry
    model = {
        "N_PAST_STEPS": config.past_steps,
        "N_FUTURE_STEPS": config.future_steps,
        "MASK_THRESHOLD": config.mask_threshold,
        "USE": {"XYZ": False, "INTENSITY": False},
        "CHANNELS": list(config.channels),
        "SKIP_IF_CHANNEL_SIZE": list(config.skip_if_channel_size),
        "TRANSFORMER_H_LAYERS": config.transformer_h_layers,
        "TRANSFORMER_W_LAYERS": config.transformer_w_layers,
        "CIRCULAR_PADDING": config.circular_padding,
        "NORM": "batch",
        "N_HEADS": config.heads,
        "FEEDFORWARD": config.feedforward,
        "DROPOUT": config.dropout,
        "RESIDUAL": config.residual,
        "PRIOR": config.prior,
        "MOTION_INPUT": config.motion_input,
        "ALIGNED_INPUT": config.aligned_input,
        "COLUMN_GROUP": config.column_group,
    }
    data = {
        "HEIGHT": geometry.height,
        "WIDTH": geometry.width,
        "FOV_UP": geometry.fov_up_deg,
        "FOV_DOWN": geometry.fov_down_deg,
        "MIN_RANGE": geometry.min_range,
        "MAX_RANGE": geometry.max_range,
        "MEAN": list(config.mean),
        "STD": list(config.std),
    }
    train = {
        "LR": training["lr"],
        "LR_EPOCH": 1,
        "LR_DECAY": training["gamma"],
        "MAX_EPOCH": training["epochs"],
        "BATCH_SIZE": training["batch_size"],
        "ACC_BATCHES": training["accumulate"],
        "LOSS_WEIGHT_CHAMFER_DISTANCE": training["chamfer_weight"],
        "LOSS_WEIGHT_SEMANTIC": training.get("semantic_weight") or 0.0,
    }
    return {"MODEL": model, "DATA_CONFIG": data, "TRAIN": train}
