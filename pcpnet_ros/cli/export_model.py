"""export_model: a PCPNet checkpoint (or seeded random weights) in, a TorchScript model file out.

export_model CHECKPOINT --out FILE [--check-input NPZ]
export_model --random small --seed 0 [--prior rigid_world] --out FILE
export_model CKPT --prior moving_world --out FILE   a conditioned network around another prior
export_model --rangenet DIR --out FILE [--check-input NPZ]   (a lidar-bonnetal RangeNet++)
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.model.checkpoint import load_model
from pcpnet_ros.model.config import PRESETS
from pcpnet_ros.model.errors import ModelError
from pcpnet_ros.model.export import PARITY_TOLERANCE, export_model, npz_input
from pcpnet_ros.model.pcpnet import PCPNet
from pcpnet_ros.prior import PRIORS
from pcpnet_ros.semantics.bonnetal import load_bonnetal
from pcpnet_ros.semantics.errors import SemanticsError
from pcpnet_ros.semantics.export import PARITY_TOLERANCE as SEMANTIC_PARITY_TOLERANCE
from pcpnet_ros.semantics.export import export_semantic_model


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="export_model",
        description="Export PCPNet to a self-describing TorchScript file for the pcpnet_ros node.",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "checkpoint", nargs="?", type=Path, help="the authors' (Lightning) PCPNet checkpoint"
    )
    source.add_argument(
        "--random", choices=sorted(PRESETS), help="untrained, seeded random weights of a preset"
    )
    source.add_argument(
        "--rangenet",
        type=Path,
        metavar="DIR",
        help="export the semantic network of a lidar-bonnetal RangeNet++ model directory instead",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed for --random (default 0)")
    parser.add_argument(
        "--prior",
        choices=PRIORS,
        help="with --random: a network conditioned on ego-motion, predicting around this prior; "
        "with a conditioned checkpoint: the prior it runs around",
    )
    parser.add_argument(
        "--motion-input",
        action="store_true",
        help="with --random --prior: the network also takes the step's motion (zero weights)",
    )
    parser.add_argument("--out", type=Path, required=True, help="TorchScript file to write")
    parser.add_argument(
        "--check-input",
        type=Path,
        help="npz whose past_range [P, H, W] (and prior [F, H, W] for a network with a prior, "
        "motion (metres) for one with the step's motion; with --rangenet: range [H, W] or "
        "channels [5, H, W]) the parity self-check runs on (default: synthetic)",
    )
    return parser


def _rangenet_check_input(path: Path | None) -> torch.Tensor | None:
    """The raw channels [1, C, H, W] of an npz's `channels` [C, H, W] or `range` [H, W]."""
    if path is None:
        return None
    try:
        with np.load(path) as archive:
            key = "channels" if "channels" in archive.files else "range"
            values = np.asarray(archive[key], dtype=np.float32)
    except (OSError, KeyError, ValueError) as error:
        raise SemanticsError(f"{path}: cannot read channels or range from it: {error}") from None
    tensor = torch.from_numpy(values)
    return tensor[None, None] if tensor.dim() == 2 else tensor[None]


def _export_rangenet(directory: Path, out: Path, check_input: Path | None) -> int:
    """export_model --rangenet: a lidar-bonnetal directory in, a semantic TorchScript file out."""
    try:
        print(f"[rangenet] reading {directory} (weights only, safe unpickling)")
        network, model = load_bonnetal(directory)
        parameters = sum(p.numel() for p in network.parameters())
        print(
            f"[rangenet] {model.config.backbone}, input {', '.join(model.channels)}, "
            f"{model.geometry['height']} x {model.geometry['width']}, "
            f"{model.config.n_classes} classes, {parameters:,} parameters"
        )
        result = export_semantic_model(
            network, model, out, check_input=_rangenet_check_input(check_input)
        )
    except PcpnetError as error:
        print(f"export_model: error: {error}", file=sys.stderr)
        return 2
    size = result.path.stat().st_size / 1e6
    print(f"[done] wrote {result.path} ({size:.1f} MB)")
    print(
        "parity self-check (exported vs eager, fp32, max abs): probabilities "
        f"{result.max_abs_probability:.2e}, within {SEMANTIC_PARITY_TOLERANCE:g}: OK"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """Console entry point; returns the exit status."""
    args = _parser().parse_args(argv)
    if args.rangenet is not None:
        return _export_rangenet(args.rangenet, args.out, args.check_input)
    try:
        if args.random:
            print(f"[model] {args.random} PCPNet with random weights, seed {args.seed} (UNTRAINED)")
            torch.manual_seed(args.seed)
            preset = PRESETS[args.random]
            config = replace(preset, prior=args.prior or "", motion_input=args.motion_input)
            model = PCPNet(config).eval()
            weights = {
                "source": "random",
                "preset": args.random,
                "seed": args.seed,
                "trained": False,
            }
        elif args.motion_input:
            raise ModelError("--motion-input goes with --random (a checkpoint keeps its network)")
        else:
            print(f"[model] reading checkpoint {args.checkpoint} (weights only, safe unpickling)")
            model, checkpoint = load_model(args.checkpoint)
            if args.prior and args.prior != model.config.prior:
                if not model.config.prior:
                    raise ModelError(
                        "--prior with a checkpoint needs a network conditioned on ego-motion "
                        "(it predicts a change to any prior it is given); this one has none"
                    )
                print(f"[model] trained around {model.config.prior}, runs around {args.prior}")
                model = PCPNet(replace(model.config, prior=args.prior)).eval()
                model.load_state_dict(checkpoint.state_dict)  # the prior is no layer's shape
            weights = checkpoint.provenance()
        config = model.config
        parameters = sum(p.numel() for p in model.parameters())
        print(
            f"[model] channels {list(config.channels)}, transformer layers "
            f"{config.transformer_h_layers}+{config.transformer_w_layers}, P = F = "
            f"{config.past_steps}, {config.geometry.height} x {config.geometry.width}, "
            f"{parameters:,} parameters"
        )
        check = None if args.check_input is None else npz_input(args.check_input, config)
        result = export_model(model, weights, args.out, check_input=check)
    except PcpnetError as error:
        print(f"export_model: error: {error}", file=sys.stderr)
        return 2
    size = result.path.stat().st_size / 1e6
    print(f"[done] wrote {result.path} ({size:.1f} MB)")
    float64 = result.metadata.export["parity"].get("float64")
    verdict = (
        f"within {PARITY_TOLERANCE:g}"
        if float64 is None
        else "beyond {tolerance:g} but within fp32 rounding (error vs float64: exported "
        "{exported_range:.2e} m, eager {eager_range:.2e} m)".format(
            tolerance=PARITY_TOLERANCE, **float64
        )
    )
    print(
        "parity self-check (exported vs eager, fp32, max abs): "
        f"range {result.max_abs_range:.2e} m, mask logits {result.max_abs_mask_logits:.2e}, "
        f"{verdict}: OK"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
