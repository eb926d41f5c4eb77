"""Whether the fast bag paths that reach into rosbags' internals may run.

:mod:`npts_roll.io.mcap_read` (the mcap chunk scanner), :mod:`npts_roll.io.mcap_write` (the
batch mcap writer) and the raw stream of :class:`npts_roll.io.bag_source.BagSource` (per-file
streams of a rosbag2 directory, merged) use attributes and classes of rosbags that are not its
public API (``McapReader.bio``/``chunks``, ``McapWriter.chunk``/``close_chunk``,
``Sqlite3Writer.cursor``, ``DirectoryReader.storages``).
They were written against, and are tested on, one rosbags release; on any other release the
bag code takes rosbags' public ``Reader.messages()`` / ``Writer.write`` instead, which gives the
same messages and the same files, only slower.

``NPTS_ROLL_BAG_FAST_PATHS=0`` in the environment turns the fast paths off on the tested
release too (read at every call, so a test can compare both paths in one process). On 0.11.9
that also gives up the workaround for bags whose metadata.yaml QoS differs from their storage
file's (:mod:`npts_roll.io.bag_source`): rosbags' public iteration yields none of their
messages, which :func:`npts_roll.io.bags.read_imu` reports as a damaged bag.
"""

from __future__ import annotations

import os
from functools import lru_cache
from typing import Final

#: The rosbags release whose internals the fast paths use (constraints.txt pins it).
ROSBAGS_FAST_PATH_VERSION: Final = "0.11.9"
#: Environment variable that turns the fast paths off when set to ``0``.
FAST_PATHS_ENV: Final = "NPTS_ROLL_BAG_FAST_PATHS"


@lru_cache(maxsize=1)
def rosbags_version() -> str:
    """The installed rosbags release, from its distribution metadata (rosbags has no ``__version__``)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("rosbags")
    except PackageNotFoundError:  # a vendored or source checkout: treat as untested
        return "unknown"


def fast_paths_allowed(installed_version: str, env_value: str | None) -> bool:
    """The rule: the exact tested rosbags release, and ``NPTS_ROLL_BAG_FAST_PATHS`` not ``0``."""
    if env_value is not None and env_value.strip() == "0":
        return False
    return installed_version == ROSBAGS_FAST_PATH_VERSION


def fast_paths_enabled() -> bool:
    """True when the installed rosbags is the tested release and the environment does not forbid it."""
    return fast_paths_allowed(rosbags_version(), os.environ.get(FAST_PATHS_ENV))
