"""The Fast DDS profile shipped for large clouds, and how processes get it.

Fast DDS reads its default profile file from an environment variable when the first participant
is created, so the variable must be set before `rclpy.init` (in-process) or in the environment of
a child process. A profile the user chose already is never overridden.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, MutableMapping
from importlib import resources
from pathlib import Path

__all__ = [
    "PROFILE_VARIABLES",
    "large_data_profile",
    "profile_environment",
    "use_large_data_profile",
    "write_defaults_profile",
]

_NAMESPACE = "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"

PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
"""Fast DDS 2.x (Jazzy) reads the first, 3.x the second; both are set together."""


def large_data_profile() -> Path:
    """The installed fastdds_large_data.xml (32 MB shared-memory segment + UDPv4)."""
    return Path(str(resources.files("pcpnet_ros.ros") / "fastdds_large_data.xml"))


def _uses_fast_dds(environ: Mapping[str, str]) -> bool:
    return environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp").startswith("rmw_fastrtps")


def use_large_data_profile(environ: MutableMapping[str, str] | None = None) -> Path | None:
    """Point Fast DDS at the shipped profile unless a profile is set already or another RMW runs;
    returns the profile in force (None: not Fast DDS). Call before rclpy.init."""
    environ = os.environ if environ is None else environ
    if not _uses_fast_dds(environ):
        return None
    chosen = next((environ[v] for v in PROFILE_VARIABLES if environ.get(v)), None)
    if chosen is not None:
        return Path(chosen)
    profile = large_data_profile()
    for variable in PROFILE_VARIABLES:
        environ[variable] = str(profile)
    return profile


def profile_environment(profile: Path, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """A child process environment (from `base`, default this one) that loads `profile`."""
    environ = dict(os.environ if base is None else base)
    for variable in PROFILE_VARIABLES:
        environ[variable] = str(profile)
    return environ


def write_defaults_profile(path: Path) -> Path:
    """An XML file without profiles: loading it leaves Fast DDS at its built-in defaults, the
    baseline to compare the shipped profile against."""
    path.write_text(f'<?xml version="1.0"?>\n<profiles xmlns="{_NAMESPACE}"/>\n')
    return path
