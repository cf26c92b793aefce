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
    check_registrable,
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
    `point_stride`-th point of a scan (`register`, or `submit` then `collect` to work while the
    child registers); `guess`, the next scan's pose once the track has a velocity;
    `close` at the end. OdometryError as StreamOdometry raises it, or when the child is gone."""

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
        self.min_range, self.max_range = min_range, max_range
        self._submitted = False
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
        self._guess: npt.NDArray[np.float64] | None = None  # the child's, after its last answer

    @property
    def can_coast(self) -> bool:
        """Whether `coast` can extrapolate: two scans registered since the last reset."""
        return self.scans >= 2

    def guess(self) -> npt.NDArray[np.float64] | None:
        """StreamOdometry.guess of the child after the last scan: the next scan's pose once
        the track has a velocity, else None."""
        return self._guess

    def register(self, points: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """The pose [4, 4] of the scan `points` [N, >=3] after the ones before."""
        try:
            self.submit(points)
        except OdometryError:
            self.reset()
            raise
        return self.collect()

    def submit(self, points: npt.ArrayLike) -> None:
        """Start registering the scan `points` [N, >=3] and return at once: the caller works
        while the child registers, then takes the pose with `collect` (one per submit).
        OdometryError, nothing sent and the track as it was, for a scan that cannot be
        registered (a shape other than (N, >=3), too few points in range); `register` resets
        the track then, as StreamOdometry does."""
        if self._submitted:
            raise RuntimeError("collect the pose of the scan submitted before submitting another")
        xyz = np.ascontiguousarray(scan_xyz(points)[:: self.point_stride], dtype=np.float32)
        check_registrable(xyz, self.min_range, self.max_range)
        self._send("register", xyz)
        self._submitted = True

    def collect(self) -> npt.NDArray[np.float64]:
        """The pose [4, 4] of the scan `submit` sent, waiting for the child's answer."""
        if not self._submitted:
            raise RuntimeError("no scan submitted")
        self._submitted = False
        return self._pose(self._receive())

    def coast(self) -> npt.NDArray[np.float64]:
        """The pose of a scan not registered, extrapolated at the last step's motion."""
        return self._pose(self._call("coast"))

    def reset(self) -> None:
        """Forget the map: the next scan registered is the identity."""
        self._call("reset")
        self._forget()

    def _forget(self) -> None:
        self.scans, self._guess = 0, None

    def _pose(self, answer: tuple[int, npt.NDArray[np.float64], Any]) -> npt.NDArray[np.float64]:
        self.scans, pose, self._guess = answer
        return pose

    def _call(self, request: str) -> Any:
        """Send one request without points and return the child's answer."""
        if self._submitted:
            raise RuntimeError("collect the pose of the scan submitted first")
        self._send(request)
        return self._receive()

    def _send(self, request: str, points: npt.NDArray[np.float32] | None = None) -> None:
        """Send one request, with a scan's points as raw bytes."""
        try:
            self._connection.send((request, 0 if points is None else len(points)))
            if points is not None:
                self._connection.send_bytes(points.data)
        except OSError:
            raise self._ended() from None

    def _ended(self) -> OdometryError:
        return OdometryError(f"the odometry process ended (exit code {self._process.poll()})")

    def _receive(self) -> Any:
        """The child's answer to the request sent last (OdometryError as it raised it)."""
        try:
            failed, value = self._connection.recv()
        except (EOFError, OSError):
            raise self._ended() from None
        if failed:
            self._forget()  # StreamOdometry resets on every error it raises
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
                answer: Any = (odometry.scans, pose, odometry.guess())
            elif request == "coast":
                pose = odometry.coast()
                answer = (odometry.scans, pose, odometry.guess())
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
