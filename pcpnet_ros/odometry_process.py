"""A StreamOdometry in a process of its own, for the predictor node.

KISS-ICP's registration holds Python's GIL for tens of milliseconds at a time. In the node's
process that starved the DDS executor, which then lost scans in transport (71 of 100 received
at 10 Hz against 100 of 100 without odometry), and the network's Python between its operators.
`OdometryProcess` has StreamOdometry's interface and runs it in a child (`python -m
pcpnet_ros.odometry_process FD ...`, importing only numpy and kiss-icp), talking over a socket
pair: a scan's x, y, z go as raw float32 bytes, the pose comes back. The child ignores Ctrl-C
(the node closes it) and ends when the node's end of the socket closes.
"""

from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import sys
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
import numpy.typing as npt

from pcpnet_ros.odometry import (
    MAX_RANGE,
    MIN_RANGE,
    VOXEL_SIZE,
    OdometryError,
    StreamOdometry,
    scan_xyz,
)

__all__ = ["POINT_STRIDE", "OdometryProcess"]

POINT_STRIDE = 2
"""The node registers every second point of a scan: on simulated drives with true poses the step
errors stay those of every point (median 14-20 mm against 17-25, voxel 1.0) and a real KITTI scan
registers in about 25 instead of 45 ms (README, Ego-motion)."""

CLOSE_TIMEOUT_S = 5.0
"""How long `close` waits for the child before killing it."""


class OdometryProcess:
    """StreamOdometry's register / coast / reset, run in a child process, registering every
    `point_stride`-th point of a scan; `close` at the end. OdometryError as StreamOdometry
    raises it, or when the child is gone."""

    def __init__(
        self,
        max_range: float = MAX_RANGE,
        min_range: float = MIN_RANGE,
        voxel_size: float = VOXEL_SIZE,
        point_stride: int = 1,
    ) -> None:
        if point_stride < 1:
            raise ValueError(f"point_stride must be >= 1, got {point_stride}")
        self.point_stride = point_stride
        ours, theirs = socket.socketpair()
        command = [
            sys.executable, "-m", "pcpnet_ros.odometry_process", str(theirs.fileno()),
            "--max-range", repr(max_range), "--min-range", repr(min_range),
            "--voxel-size", repr(voxel_size),
        ]  # fmt: skip
        self._process = subprocess.Popen(command, pass_fds=(theirs.fileno(),))
        theirs.close()
        self._connection = Connection(ours.detach())
        self.scans = 0

    @property
    def can_coast(self) -> bool:
        """Whether `coast` can extrapolate: two scans registered since the last reset."""
        return self.scans >= 2

    def register(self, points: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """The pose [4, 4] of the scan `points` [N, >=3] after the ones before."""
        try:
            xyz = scan_xyz(points)
        except OdometryError:
            self.reset()
            raise
        xyz = np.ascontiguousarray(xyz[:: self.point_stride], dtype=np.float32)
        return self._pose(self._call("register", xyz))

    def coast(self) -> npt.NDArray[np.float64]:
        """The pose of a scan not registered, extrapolated at the last step's motion."""
        return self._pose(self._call("coast"))

    def reset(self) -> None:
        """Forget the map: the next scan registered is the identity."""
        self._call("reset")
        self.scans = 0

    def _pose(self, answer: tuple[int, npt.NDArray[np.float64]]) -> npt.NDArray[np.float64]:
        self.scans, pose = answer
        return pose

    def _call(self, request: str, points: npt.NDArray[np.float32] | None = None) -> Any:
        """Send one request (with a scan's points as raw bytes) and return the child's answer."""
        try:
            self._connection.send((request, 0 if points is None else len(points)))
            if points is not None:
                self._connection.send_bytes(points.tobytes())
            failed, value = self._connection.recv()
        except (EOFError, OSError):
            raise OdometryError(
                f"the odometry process ended (exit code {self._process.poll()})"
            ) from None
        if failed:
            self.scans = 0  # StreamOdometry resets on every error it raises
            raise OdometryError(value)
        return value

    def close(self) -> None:
        """End the child: close its socket, wait for it, kill it if it hangs."""
        self._connection.close()
        try:
            self._process.wait(CLOSE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()


def _serve(connection: Connection, odometry: StreamOdometry) -> None:
    """Answer the node's requests until its end of the socket closes."""
    while True:
        try:
            request, size = connection.recv()
        except (EOFError, OSError):
            return
        try:
            if request == "register":
                buffer = connection.recv_bytes()
                points = np.frombuffer(buffer, dtype=np.float32).reshape(size, 3)
                pose = odometry.register(points)
                answer: Any = (odometry.scans, pose)
            elif request == "coast":
                pose = odometry.coast()
                answer = (odometry.scans, pose)
            else:
                odometry.reset()
                answer = None
        except OdometryError as error:
            connection.send((True, str(error)))
        else:
            connection.send((False, answer))


def main(argv: list[str] | None = None) -> int:
    """The child: a StreamOdometry serving the socket whose descriptor is the first argument."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the node ends it (Ctrl-C reaches the group)
    parser = argparse.ArgumentParser(prog="pcpnet_ros.odometry_process")
    parser.add_argument("fd", type=int)
    parser.add_argument("--max-range", type=float, default=MAX_RANGE)
    parser.add_argument("--min-range", type=float, default=MIN_RANGE)
    parser.add_argument("--voxel-size", type=float, default=VOXEL_SIZE)
    args = parser.parse_args(argv)
    odometry = StreamOdometry(args.max_range, args.min_range, args.voxel_size)
    connection = Connection(args.fd)
    try:
        _serve(connection, odometry)
    finally:
        connection.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
