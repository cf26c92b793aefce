"""Simulator throughput: `python -m pcpnet_ros.sim.speed [--scans N] [--sequences K]`.

Times SequenceSimulator.scan (ray casting, noise, dropouts, labels; no file writing) on scans
spread over K drives, and prints scans per second and rays per second.
"""

from __future__ import annotations

import argparse
import sys
import time

from pcpnet_ros.sim.simulator import SequenceSimulator, SimulationConfig

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns the exit status."""
    parser = argparse.ArgumentParser(prog="python -m pcpnet_ros.sim.speed", description=__doc__)
    parser.add_argument("--scans", type=int, default=40, help="scans to time (default 40)")
    parser.add_argument("--sequences", type=int, default=4, help="drives to spread them over")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.scans < 1 or args.sequences < 1:
        parser.error("--scans and --sequences must be at least 1")
    config = SimulationConfig()
    per_sequence = -(-args.scans // args.sequences)
    started = time.perf_counter()
    simulators = [
        SequenceSimulator(config, args.seed, n, per_sequence * 10) for n in range(args.sequences)
    ]
    setup = time.perf_counter() - started
    started = time.perf_counter()
    points = 0
    done = 0
    for simulator in simulators:
        for index in range(0, per_sequence * 10, 10):
            if done == args.scans:
                break
            points += len(simulator.scan(index).points)
            done += 1
    elapsed = time.perf_counter() - started
    rays = done * config.sensor.beams * config.sensor.azimuth_steps
    print(
        f"{done} scans in {elapsed:.2f} s: {done / elapsed:.1f} scans/s, "
        f"{rays / elapsed / 1e6:.2f} M rays/s, {points / done:.0f} points/scan "
        f"(world setup {setup / args.sequences:.2f} s per drive)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
