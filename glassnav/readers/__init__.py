"""Readers of recordings: every reader yields the same :class:`glassnav.session.Frame`, so replay and
everything downstream do not depend on where the frames came from.

A reader is opened from a path and offers:

* ``kind``: its name ("session", "rosbag");
* ``path``: what was opened;
* ``apply_to(config)``: the config with the recording's camera intrinsics, radar configuration and
  extrinsics;
* ``__len__()``: how many frames it will yield (known once opened);
* ``frames()``: an iterator of :class:`glassnav.session.Frame`, or of :class:`FrameFailure` for a
  frame that could not be read (replay counts and skips it, or re-raises with ``--strict``);
* ``stats()``: reader-specific counts for the replay summary (unmatched messages and the like).

:func:`open_recording` picks the reader from the path, or takes ``reader=`` to force one.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Protocol

from glassnav.config import GlassnavConfig
from glassnav.errors import GlassnavError, SessionError


@dataclass(frozen=True)
class FrameFailure:
    """A frame a reader could not produce: where it was and why."""

    index: int
    error: GlassnavError
    where: dict[str, Any] = field(default_factory=dict)  # e.g. {"line": 7} or {"stamp_ns": ...}


class Recording(Protocol):
    kind: str
    path: Path

    def apply_to(self, config: GlassnavConfig) -> GlassnavConfig: ...

    def __len__(self) -> int: ...

    def frames(self) -> Iterator[Any]: ...

    def stats(self) -> dict[str, Any]: ...


def _open_session(path: Path, **options) -> Recording:
    from glassnav.session import Session

    if options:
        raise SessionError(f"the session reader takes no options, got {', '.join(sorted(options))}", path=str(path))
    return Session.open(path)


def _open_rosbag(path: Path, **options) -> Recording:
    from glassnav.readers.rosbag import open_rosbag

    return open_rosbag(path, **options)


READERS: dict[str, Callable[..., Recording]] = {"session": _open_session, "rosbag": _open_rosbag}


def guess_reader(path: str | os.PathLike) -> str:
    """The reader for ``path``: a session folder (session.json), a ROS 2 bag directory (metadata.yaml),
    a ``.db3`` or an ``.mcap`` file. Raises SessionError saying what was looked for."""
    p = Path(path)
    if p.is_dir():
        if (p / "session.json").is_file():
            return "session"
        if (p / "metadata.yaml").is_file():
            return "rosbag"
    elif p.name == "session.json" and p.is_file():
        return "session"
    elif p.suffix in (".db3", ".mcap") and p.is_file():
        return "rosbag"
    if not p.exists():
        raise SessionError("no such file or folder", path=str(p))
    raise SessionError("not a recording: expected a session folder (session.json), a ROS 2 bag folder "
                       "(metadata.yaml), a .db3 or an .mcap file; --reader forces one", path=str(p))


def open_recording(path: str | os.PathLike, reader: str | None = None, **options) -> Recording:
    """Open ``path`` with ``reader`` (one of READERS) or the one :func:`guess_reader` picks."""
    kind = reader or guess_reader(path)
    if kind not in READERS:
        raise SessionError(f"unknown reader {kind!r}; known: {', '.join(READERS)}", path=str(path))
    return READERS[kind](Path(path), **options)
