"""An output folder belongs to one run: its lock, the resume / overwrite rule, its log.

`RunLock(out, prog)` holds `<out>/.lock` (an flock, with `pid host command` written in it)
while a command writes into `out`. A second command on the same folder is refused with the
holder's pid; the lock of a process that died is released by the kernel, and the next command
takes the file over with a warning naming the dead pid. The file is removed on release.

`claim_run_dir(out, markers, resume, overwrite, remove)`: a folder that holds a run (any of
`markers` exists) is used only with `--resume` (continue it) or `--overwrite` (the paths in
`remove` are deleted first; data caches such as `<out>/data` are kept).

`truncate_log(path, step)`: drops the JSONL rows of steps after `step` (the restored
checkpoint), written atomically, so that a resumed run logs no step twice.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import sys
from pathlib import Path

from pmcore.errors import RunDirError

__all__ = ["RunLock", "LOCK_NAME", "claim_run_dir", "truncate_log", "write_atomic"]

LOCK_NAME = ".lock"


def _warn(prog: str, text: str) -> None:
    print(f"{prog}: warning: {text}", file=sys.stderr)


def write_atomic(path: str | Path, text: str) -> None:
    """Writes `text` to a temporary file beside `path`, fsyncs it and renames it over `path`."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


class RunLock:
    """`with RunLock(out, "pmjax train"):` holds `<out>/.lock` (see the module doc)."""

    def __init__(self, out: str | Path, prog: str):
        self.out, self.prog = Path(out), prog
        self.path = self.out / LOCK_NAME
        self._fd: int | None = None
        self._made = False

    def acquire(self) -> "RunLock":
        import fcntl

        self._made = not self.out.exists()
        self.out.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 256, 0).decode(errors="replace").split()
                os.close(fd)
                self._made = False
                who = f"pid {holder[0]}" if holder else "another process"
                if len(holder) > 1 and holder[1] != socket.gethostname():
                    who += f" on {holder[1]}"
                raise RunDirError(
                    f"{self.out} is in use by {who} (lock {self.path}): wait for that run to "
                    f"end or choose another --out") from None
            try:  # the file may have been removed by its holder between open and flock
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        old = os.pread(fd, 256, 0).decode(errors="replace").split()
        if old and old[0] != str(os.getpid()):
            _warn(self.prog, f"{self.path}: taking over the stale lock of pid {old[0]} "
                             f"({' '.join(old[2:]) or 'a run'} that is no longer running)")
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {socket.gethostname()} {self.prog}\n".encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self._fd)  # closing the descriptor releases the flock
            self._fd = None
        if self._made:  # a command that failed before writing leaves no empty folder behind
            try:
                self.out.rmdir()
            except OSError:
                pass

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def claim_run_dir(out: str | Path, markers, resume: bool, overwrite: bool, remove,
                  prog: str) -> bool:
    """Checks that `out` may be written by a new run (module doc); returns whether it held one."""
    out = Path(out)
    found = [m for m in markers if (out / m).exists() and not _empty_dir(out / m)]
    if not found:
        return False
    if not (resume or overwrite):
        raise RunDirError(
            f"{out} already holds a run ({', '.join(found)}): pass --resume to continue it, "
            f"--overwrite to replace it, or choose another --out")
    if overwrite:
        for name in remove:
            p = out / name
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            elif p.exists() or p.is_symlink():
                p.unlink()
        _warn(prog, f"--overwrite: removed the previous run's outputs in {out} "
                    f"({', '.join(found)})")
    return True


def _empty_dir(p: Path) -> bool:
    return p.is_dir() and not any(p.iterdir())


def truncate_log(path: str | Path, step: int) -> int:
    """Drops the rows of `path` (JSONL) whose "step" is after `step`; returns how many.

    A line that is not JSON (a write cut short by a kill) is dropped too."""
    path = Path(path)
    if not path.exists():
        return 0
    keep, dropped = [], 0
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            dropped += 1
            continue
        if isinstance(row, dict) and isinstance(row.get("step"), (int, float)) \
                and row["step"] > step:
            dropped += 1
            continue
        keep.append(line)
    if dropped:
        write_atomic(path, "".join(line + "\n" for line in keep))
    return dropped
