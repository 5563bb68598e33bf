"""What the user named on the command line -> the log files to read.

A fleet's logs arrive as directories and lists, not as one file. Each argument is one of:

* a log file (any supported format; the format itself is decided later, by content);
* a directory: every file under it, recursively, whose extension is a log's (.tlog .bin .log .ulg, any
  case), in sorted path order so two runs see the same order; hidden files and directories are skipped;
* ``@LIST``: a text file with one path per line (blank lines and ``#`` comments ignored; relative paths
  are relative to the list file's directory), each of which may itself be a file or a directory.

The same file named twice (also through a symlink) is read once. Nothing here opens a log: a file that
turns out not to be a log is the reader's one-line error, so a fleet run can report it as a row.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from mdk_mav.errors import InputError

LOG_SUFFIXES = (".tlog", ".bin", ".log", ".ulg")


# Bounds on what a command line can make us read: far above a real fleet, far below what hurts.
MAX_LIST_BYTES = 16 << 20  # an @LIST file (a million 16-byte paths)
MAX_FILES = 1_000_000  # log files from one argument (directory or list)
MAX_DIR_ENTRIES = 5_000_000  # directory entries looked at under one directory argument
MAX_DEPTH = 64  # directory levels under one directory argument


def _is_hidden(name: str) -> bool:
    return name.startswith(".")


def walk_logs(root: Path) -> list[Path]:
    """Log files under directory ``root``, recursively, sorted; hidden entries skipped. Directory symlinks
    are not followed (no loop can form); a file symlink that loops stays in the list, so the reader gives
    it its one-line error (a fleet row), instead of the walk ending the run."""
    found: list[Path] = []
    seen = 0
    base = len(root.parts)
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        seen += len(dirnames) + len(filenames)
        if seen > MAX_DIR_ENTRIES:
            raise InputError(f"{root}: more than {MAX_DIR_ENTRIES} entries under this directory; name the "
                             "logs' own directories (or an @LIST) instead")
        if len(Path(dirpath).parts) - base >= MAX_DEPTH:
            dirnames[:] = []
            raise InputError(f"{root}: directories nest more than {MAX_DEPTH} levels deep under it")
        dirnames[:] = sorted(d for d in dirnames if not _is_hidden(d))
        for name in sorted(filenames):
            if not _is_hidden(name) and Path(name).suffix.lower() in LOG_SUFFIXES:
                found.append(Path(dirpath) / name)
                if len(found) > MAX_FILES:
                    raise InputError(f"{root}: more than {MAX_FILES} log files under this directory")
    return found


def _read_list_text(path: Path) -> str:
    """The list file's text: a regular file of at most MAX_LIST_BYTES (@/dev/zero never ends, a FIFO
    blocks), read with that bound even if it grows meanwhile."""
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            what = "a directory" if stat.S_ISDIR(st.st_mode) else "not a regular file (a device, a FIFO?)"
            raise InputError(f"@{path}: the list file is {what}; expected a text file of paths")
        if st.st_size > MAX_LIST_BYTES:
            raise InputError(f"@{path}: the list file is larger than {MAX_LIST_BYTES >> 20} MB")
        with open(path, "rb") as f:
            raw = f.read(MAX_LIST_BYTES + 1)
    except FileNotFoundError:
        raise InputError(f"@{path}: cannot read the list file: no such file") from None
    except OSError as e:
        raise InputError(f"@{path}: cannot read the list file: {e.strerror or e}") from None
    if len(raw) > MAX_LIST_BYTES:
        raise InputError(f"@{path}: the list file is larger than {MAX_LIST_BYTES >> 20} MB")
    if b"\0" in raw:
        raise InputError(f"@{path}: the list file holds NUL bytes; expected a text file of paths")
    return raw.decode("utf-8", errors="replace")


def read_list(path: Path) -> list[str]:
    """Entries of a list file (one path per line, ``#`` comments), relative ones resolved next to it."""
    text = _read_list_text(path)
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            at = "@" if line.startswith("@") else ""
            p = _user_path(line[len(at):])
            out.append(at + str(p if p.is_absolute() else path.parent / p))
            if len(out) > MAX_FILES:
                raise InputError(f"@{path}: more than {MAX_FILES} entries")
    return out


def _user_path(text: str) -> Path:
    try:
        return Path(text).expanduser()
    except RuntimeError:  # ~nosuchuser/...
        raise InputError(f"{text}: cannot expand the ~ in this path (no such user)") from None


def resolved(p: Path) -> str:
    """``str(p.resolve())``, or the path as given where it cannot be resolved (a symlink loop raises
    RuntimeError in Python 3.11, OSError elsewhere)."""
    try:
        return str(p.resolve())
    except (OSError, RuntimeError):
        return str(os.path.abspath(p))


def expand(args: list[str] | tuple[str, ...], _depth: int = 0) -> list[Path]:
    """The log files named by ``args`` (files, directories, @lists), in order, each once.

    A name that does not exist is a one-line InputError (a typo should not silently shrink a fleet);
    a directory with no log in it too.
    """
    if _depth > 8:
        raise InputError("@list files nest more than 8 deep (a list that includes itself?)")
    out: list[Path] = []
    seen: set[str] = set()

    def add(p: Path) -> None:
        key = resolved(p)
        if key not in seen:
            seen.add(key)
            out.append(p)

    for a in args:
        a = str(a)
        if a.startswith("@") and len(a) > 1:
            for p in expand(read_list(_user_path(a[1:])), _depth + 1):
                add(p)
            continue
        p = _user_path(a)
        if p.is_dir():
            logs = walk_logs(p)
            if not logs:
                raise InputError(f"{p}: a directory with no log file in it "
                                 f"(looked for {' '.join(LOG_SUFFIXES)}, recursively)")
            for f in logs:
                add(f)
        elif p.exists() or p.is_symlink():
            add(p)
        else:
            raise InputError(f"{p}: no such file or directory")
    return out


def check_file(path: str | Path) -> Path:
    """One-line InputError for the file problems a user can fix: missing, not a regular file (a directory,
    a FIFO - whose open() would block until a writer comes -, a device such as /dev/zero, which never
    ends), empty, unreadable. Checked with stat() before anything opens the path."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise InputError(f"{p}: no such file") from None
    except OSError as e:
        raise InputError(f"{p}: cannot read: {e.strerror or e}") from None
    if stat.S_ISDIR(st.st_mode):
        raise InputError(f"{p}: is a directory, expected a log file (.tlog, .bin, .log, .ulg)")
    if not stat.S_ISREG(st.st_mode):
        what = ("a FIFO (named pipe)" if stat.S_ISFIFO(st.st_mode) else
                "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else
                "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file")
        raise InputError(f"{p}: is {what}, expected a log file (.tlog, .bin, .log, .ulg)")
    try:
        with open(p, "rb"):
            pass
    except OSError as e:
        raise InputError(f"{p}: cannot read: {e.strerror or e}") from None
    if st.st_size == 0:
        raise InputError(f"{p}: empty file")
    return p
