"""Arc tangent in float64 from IEEE basic operations only: the same bits on every CPU and device.

numpy's and torch's atan2 / asin pick their SIMD code by CPU (SVML on AVX-512, libm elsewhere,
Sleef or CUDA's on other devices) and differ in the last bit between them. Where a projection
floors an angle to a pixel, such a bit moves a point on a pixel edge to the other pixel. Adds,
multiplies, divides and comparisons are correctly rounded everywhere (no fused multiply-add is
formed across separate array operations), so an arc tangent built from them alone is a
function of its inputs only. Accuracy: within 2 ulps of the correctly rounded value.

The kernel is Cephes' atan (S. L. Moshier): reduction to |s| <= tan(pi/8) (via pi/4 + atan((t - 1)
/ (t + 1)) above 0.66), then s + s^3 P(s^2) / Q(s^2) with P of degree 4 and Q of degree 5.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, TypeVar

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    import torch

__all__ = ["PI_4", "PI_4_LOW", "atan2", "atan_small"]

_P = (
    -8.750608600031904122785e-1,
    -1.615753718733365076637e1,
    -7.500855792314704667340e1,
    -1.228866684490136173410e2,
    -6.485021904942025371773e1,
)
_Q = (
    2.485846490142306297962e1,
    1.650270098316988542046e2,
    4.328810604912902668951e2,
    4.853903996359136964868e2,
    1.945506571482613964425e2,
)
PI_4 = math.pi / 4
PI_4_LOW = 0.5 * 6.123233995736765886130e-17
"""Half the low part of pi/2 (pi/2 - float64(pi/2)): pi/4 to more than float64 precision."""

_Array = TypeVar("_Array", "npt.NDArray[np.float64]", "torch.Tensor")


def atan_small(s: _Array) -> _Array:
    """atan(s) for |s| <= tan(pi/8) (a little beyond is fine), Horner's scheme: the kernel both
    `atan2` and batch_projection's torch version reduce to."""
    z = s * s
    p = (((_P[0] * z + _P[1]) * z + _P[2]) * z + _P[3]) * z + _P[4]
    q = ((((z + _Q[0]) * z + _Q[1]) * z + _Q[2]) * z + _Q[3]) * z + _Q[4]
    return s * (z * p / q) + s


def atan2(y: npt.ArrayLike, x: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """atan2(y, x) in float64 of finite arrays (any float dtype), signed zeros as np.arctan2
    takes them: atan2(+-0, -0) = +-pi, atan2(+-0, +0) = +-0."""
    y = np.asarray(y, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    ax, ay = np.abs(x), np.abs(y)
    high, low = np.maximum(ax, ay), np.minimum(ax, ay)
    ratio = low / np.where(high > 0, high, 1.0)  # in [0, 1]; 0 at the origin
    above = ratio > 0.66
    angle = atan_small(np.where(above, (ratio - 1.0) / (ratio + 1.0), ratio))
    angle = np.where(above, (angle + PI_4_LOW) + PI_4, angle)
    angle = np.where(ay > ax, math.pi / 2 - angle, angle)
    angle = np.where(np.signbit(x), math.pi - angle, angle)
    result: npt.NDArray[np.float64] = np.where(np.signbit(y), -angle, angle)
    return result
