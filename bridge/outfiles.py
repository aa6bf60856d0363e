"""Output files of a command: never one of its inputs, created where they can be, put in place only
when there is something to put there.

Every output (`.rrd`, CAN log) is written as `FILE.part` and renamed onto FILE by its writer. This
module holds what the commands check before they start writing, and what they do with a `.part`
that is not renamed: an output that is the same file as an input (or as another output, through
symlinks and hard links) is refused; so is one whose folder cannot take a new file; and a
`.part` that holds nothing of the run is removed, one that holds something is kept and named.
"""
from __future__ import annotations

import errno
import fcntl
import os
import shutil
import stat
import tempfile
from collections.abc import Sequence
from pathlib import Path

from bridge.errors import UserError

Named = tuple[str, Path | None]   # (what the user called it, e.g. "--rrd" or "LOG"; the path)


def part_of(path: Path) -> Path:
    """The temporary file an output is written to until it is complete."""
    return path.with_name(path.name + ".part")


def same_file(a: Path, b: Path) -> bool:
    """True when a and b name one file: the same resolved path, or one inode (links of any kind)."""
    try:
        return os.path.samefile(a, b) or a.resolve() == b.resolve()
    except FileNotFoundError:   # one of them does not exist yet: the same only if the names resolve alike
        return a.resolve() == b.resolve()
    except (OSError, RuntimeError):   # unreadable, or a symlink loop: not a file we could overwrite
        return False


def refuse_clashes(outputs: Sequence[Named], inputs: Sequence[Named]) -> None:
    """UserError (exit 2) naming both when an output, or its `.part`, is an input or another output."""
    outs = [(name, p) for name, p in outputs if p is not None]
    ins = [(name, p) for name, p in inputs if p is not None]
    for k, (oname, out) in enumerate(outs):
        for iname, src in ins:
            for target in (out, part_of(out)):
                if same_file(target, src):
                    raise UserError(f"{oname} {target} is the same file as the input {iname} {src}: "
                                    f"refusing to overwrite it", 2)
        for oname2, out2 in outs[k + 1:]:
            if same_file(out, out2):
                raise UserError(f"{oname} {out} and {oname2} {out2} are the same file", 2)


def check_creatable(what: str, name: str | Path) -> Path:
    """`name` as a Path; UserError (exit 2) unless it is a file name in an existing folder that can take
    a new file (the check creates and removes a small file there, so a read-only disk says so now)."""
    if not str(name).strip():
        raise UserError(f"{what} {str(name)!r}: expected a file name", 2)
    path = Path(name)
    if path.is_dir():
        raise UserError(f"{what} {path}: is a directory, expected a file name", 2)
    folder = path.parent
    if not folder.is_dir():
        raise UserError(f"{what} {path}: directory {folder} does not exist", 2)
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=f".{path.name}.", suffix=".probe"):
            pass
    except OSError as exc:
        raise UserError(f"{what} {path}: cannot create a file in {folder}: {exc.strerror or exc}", 2) from None
    return path


def remove_stale(part: Path) -> None:
    """Remove a `.part` left by an earlier run before writing a new one (so a `.part` that is a
    symlink cannot lead the new writing onto another file)."""
    try:
        part.unlink()
    except FileNotFoundError:
        pass


def claim_part(part: Path, what: str) -> int:
    """Open `part` empty for writing, under an exclusive lock held until the returned fd is closed.

    A `.part` an earlier run left is taken over (its lock died with that run); one that is a symlink,
    a FIFO or anything but a file is removed, not followed. One that a live process holds locked is
    refused (UserError, exit 2): two runs writing one output would each truncate or remove the
    other's, and both would be lost. Only the lock's holder truncates, so the refused run leaves the
    other's file as it was.
    """
    flags = os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
    try:
        fd = _open_regular(part, flags)
    except OSError as exc:
        raise UserError(f"{part}: cannot write {what}: {exc.strerror or exc}", 2) from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise UserError(f"{part}: another process is writing {what} there (a second run into the same "
                        f"output?): not started, that file left as it is", 2) from None
    os.ftruncate(fd, 0)
    os.set_blocking(fd, True)
    return fd


def _open_regular(part: Path, flags: int) -> int:
    """`os.open` of `part` as a regular file; anything else at that name (a symlink: ELOOP under
    O_NOFOLLOW; a FIFO nobody reads: ENXIO; a FIFO, a socket) is removed and a new file made in its place."""
    try:
        fd = os.open(part, flags, 0o644)
        if stat.S_ISREG(os.fstat(fd).st_mode):
            return fd
        os.close(fd)
    except OSError as exc:
        if exc.errno not in (errno.ELOOP, errno.ENXIO):
            raise
    part.unlink()
    return os.open(part, flags | os.O_EXCL, 0o644)


def settle_unused(path: Path, part: Path, holds_data: bool) -> str | None:
    """A `.part` not renamed onto `path` (the run ended before it moved): removed when it holds
    nothing of the run; kept otherwise. Returns a line saying what was kept, or None."""
    if not part.exists():
        return None
    if not holds_data:
        part.unlink()
        return None
    return f"kept {part} ({path} not replaced: the run stopped before it moved)"


def free_space(folder: Path) -> str:
    """Free space on the disk that holds `folder`, for a message ('' if it cannot be read)."""
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return ""
    if free >= 1 << 30:
        return f"{free / (1 << 30):.1f} GB free there"
    return f"{free / (1 << 20):.1f} MB free there" if free >= 1 << 20 else f"{free / 1024:.0f} kB free there"
