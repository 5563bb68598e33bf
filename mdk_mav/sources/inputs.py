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
from pathlib import Path

from mdk_mav.errors import InputError

LOG_SUFFIXES = (".tlog", ".bin", ".log", ".ulg")


def _is_hidden(name: str) -> bool:
    return name.startswith(".")


def walk_logs(root: Path) -> list[Path]:
    """Log files under directory ``root``, recursively, sorted; hidden entries skipped."""
    found: list[Path] = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        dirnames[:] = sorted(d for d in dirnames if not _is_hidden(d))
        for name in sorted(filenames):
            if not _is_hidden(name) and Path(name).suffix.lower() in LOG_SUFFIXES:
                found.append(Path(dirpath) / name)
    return found


def read_list(path: Path) -> list[str]:
    """Entries of a list file (one path per line, ``#`` comments), relative ones resolved next to it."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise InputError(f"@{path}: cannot read the list file: {e.strerror or e}") from None
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            at = "@" if line.startswith("@") else ""
            p = Path(line[len(at):]).expanduser()
            out.append(at + str(p if p.is_absolute() else path.parent / p))
    return out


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
        try:
            key = str(p.resolve())
        except OSError:
            key = str(p)
        if key not in seen:
            seen.add(key)
            out.append(p)

    for a in args:
        a = str(a)
        if a.startswith("@") and len(a) > 1:
            for p in expand(read_list(Path(a[1:]).expanduser()), _depth + 1):
                add(p)
            continue
        p = Path(a).expanduser()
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
