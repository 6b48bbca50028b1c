"""Files and the terminal, for every layer: atomic writes, write probes, reading a
settings file, JSON cleaning (no NaN is ever written) and the progress bar on
stderr.  Nothing here imports the command line."""
from __future__ import annotations

import math
import os
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import click

from .config.params import BadInput


# --------------------------------------------------------------------------- output
def clean_json(value: Any) -> Any:
    """JSON-safe copy: non-finite floats become null (no NaN is ever written)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): clean_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [clean_json(v) for v in value]
    if hasattr(value, "tolist") and getattr(value, "ndim", 0) > 0:  # numpy arrays
        return clean_json(value.tolist())
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return clean_json(value.item())
    return value


class Progress:
    """A progress bar on stderr, only when stderr is a terminal and not quiet."""

    def __init__(self, total: int, label: str, quiet: bool = False):
        self.enabled = (not quiet) and sys.stderr.isatty() and total > 0
        self._bar = None
        if self.enabled:
            self._bar = click.progressbar(length=total, label=label, file=sys.stderr)
            self._bar.__enter__()

    def update(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.__exit__(None, None, None)
            self._bar = None


def probe_writable(path: str | os.PathLike, option: str) -> Path:
    """Check before any work that ``path`` can be written, by creating and removing a file
    next to it: permission bits say nothing when running as root, and /proc or /sys look
    writable until a write fails."""
    final = Path(path)
    directory = final.parent if str(final.parent) else Path(".")
    if final.is_dir():
        raise BadInput(f"{option} {str(path)!r} is a folder, not a file")
    _probe_folder(directory, f"{option} {str(path)!r}")
    return final


def probe_folder(path: str | os.PathLike, option: str) -> Path:
    """Check before any work that the folder ``path`` (made later if missing) can take files."""
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise BadInput(f"{option} {str(path)!r} exists and is not a folder")
    existing = folder
    while not existing.exists():  # the nearest existing folder above: where mkdir will write
        if existing.parent == existing:
            break
        existing = existing.parent
    _probe_folder(existing if existing.is_dir() else existing.parent, f"{option} {str(path)!r}")
    return folder


def _probe_folder(directory: Path, what: str) -> None:
    if not directory.exists():
        above = directory
        while not above.exists() and above.parent != above:
            above = above.parent
        if above.exists() and not above.is_dir():
            raise BadInput(f"cannot write {what}: {above} is a file, not a folder")
        raise BadInput(f"cannot write {what}: folder {directory} does not exist")
    if not directory.is_dir():
        raise BadInput(f"cannot write {what}: {directory} is not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".flamecli-probe-", dir=directory)
        try:
            os.write(fd, b"probe")
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as exc:
        raise BadInput(f"cannot write {what}: folder {directory} refuses writes "
                       f"({exc.strerror or exc})") from None


#: The largest preset or calibration read (the shipped calibration is under 1 MB).
MAX_TEXT_BYTES = 64 * 2 ** 20


def read_text(path: str | os.PathLike, what: str) -> str:
    """A text file's contents, or :class:`BadInput` naming the file and what was wrong: a
    folder, missing, unreadable, not UTF-8 text (binary, UTF-16) or empty."""
    p = Path(path)
    if p.is_dir():
        raise BadInput(f"{what} {str(path)!r} is a folder, not a file")
    if p.exists() and not p.is_file():  # /dev/zero or a pipe would be read forever
        raise BadInput(f"{what} {str(path)!r} is not a regular file")
    try:
        if p.exists() and p.stat().st_size > MAX_TEXT_BYTES:
            raise BadInput(f"{what} {str(path)!r} is {p.stat().st_size / 2 ** 20:.0f} MB: too large for a "
                           f"text file of settings (at most {MAX_TEXT_BYTES // 2 ** 20} MB)")
        data = p.read_bytes()
    except FileNotFoundError:
        raise BadInput(f"{what} {str(path)!r} does not exist") from None
    except OSError as exc:
        raise BadInput(f"{what} {str(path)!r} cannot be read: {exc.strerror or exc}") from None
    if not data.strip():
        raise BadInput(f"{what} {str(path)!r} is empty")
    if data[:2] in (b"\xff\xfe", b"\xfe\xff"):
        raise BadInput(f"{what} {str(path)!r} is UTF-16 text; save it as UTF-8")
    if b"\0" in data[:4096]:
        raise BadInput(f"{what} {str(path)!r} is not text (it holds binary data)")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise BadInput(f"{what} {str(path)!r} is not UTF-8 text (byte {exc.start}: "
                       f"{exc.reason})") from None


@contextmanager
def atomic_path(final: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path next to ``final``; rename it over ``final`` only if the block
    succeeds, so an interrupted write never leaves a partial file under the final name.
    An ``OSError`` while writing (a full disk) carries the final path for the message."""
    final = Path(final)
    directory = final.parent if str(final.parent) else Path(".")
    _probe_folder(directory, str(final))
    fd, tmp = tempfile.mkstemp(prefix=f".{final.name}.", suffix=".part" + final.suffix, dir=directory)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        try:
            yield tmp_path
            os.replace(tmp_path, final)
        except OSError as exc:
            exc.filename = str(final)
            raise
    finally:
        if tmp_path.exists():
            try:
                tmp_path.unlink()
            except OSError:
                pass
