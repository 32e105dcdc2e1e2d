"""Outputs that appear whole or not at all, and never replace what someone else wrote.

* :func:`claim_file` moves a finished temporary file to its name: with ``force`` it replaces
  the old file in one rename; without, it claims the name atomically (a hard link, which fails
  if the name exists -- also when another process created it after this one started).
* :class:`StagedDir` is a directory output: the name is claimed at the start (an exclusive
  ``mkdir``), the work is written into a temporary sibling, and the sibling is renamed onto the
  claimed, still empty directory when complete. ``force`` replaces an existing output as a
  whole (old and new files are never mixed). On any error the staging folder is removed and a
  name this run claimed is released.

Stale staging folders of killed runs (``.NAME.partial-*``) are removed, with a message, the next
time a run writes to the same name.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path


class OutputExists(FileExistsError):
    """The output exists (or appeared while the work ran)."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def claim_file(tmp: str | os.PathLike, path: str | os.PathLike, force: bool = False) -> Path:
    """Move the finished file ``tmp`` to ``path`` (same directory); see the module docstring.
    The file gets the user's normal permissions (``0o666`` less the umask), not the private
    ones of a temporary file."""
    tmp, path = Path(tmp), Path(path)
    os.chmod(tmp, 0o666 & ~_umask())
    if force:
        os.replace(tmp, path)
        return path
    try:
        os.link(tmp, path)
    except FileExistsError:
        tmp.unlink(missing_ok=True)
        raise OutputExists(f"{path} exists (another run may have written it meanwhile); use --force to "
                           f"replace it") from None
    except OSError:  # no hard links on this file system: exclusive create, then replace
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            tmp.unlink(missing_ok=True)
            raise OutputExists(f"{path} exists; use --force to replace it") from None
        os.close(fd)
        os.replace(tmp, path)
        return path
    tmp.unlink()
    return path


def temp_sibling(path: str | os.PathLike, suffix: str = "") -> Path:
    """A new, empty temporary file next to ``path`` (so a rename onto it is atomic)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.partial-", suffix=suffix, dir=path.parent)
    os.close(fd)
    return Path(tmp)


def _clean_stale(out: Path, say) -> None:
    for p in out.parent.glob(f".{out.name}.partial-*"):
        try:
            age = os.stat(p).st_mtime
        except OSError:
            continue
        import time

        if time.time() - age > 60:  # a live run touches its folder as it writes
            say(f"removing the staging folder {p} of an earlier run that did not finish")
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


class StagedDir:
    """``with StagedDir(out, force) as tmp: ...write into tmp...`` -- see the module docstring.

    Raises:
        OutputExists: ``out`` exists and is not empty (without ``force``), or was created by
            someone else meanwhile.
        NotADirectoryError: ``out`` is a file.
    """

    def __init__(self, out: str | os.PathLike, force: bool = False, say=None):
        self.out = Path(out)
        self.force = force
        self.say = say or (lambda m: print(m, file=sys.stderr, flush=True))
        self.claimed = False
        self.tmp: Path | None = None
        self.check()

    def check(self) -> None:
        out = self.out
        if out.exists() and not out.is_dir():
            raise NotADirectoryError(f"output {out} exists and is not a directory")
        if out.exists() and any(out.iterdir()) and not self.force:
            raise OutputExists(f"output directory {out} is not empty (use --force to replace it)")

    def __enter__(self) -> Path:
        out = self.out
        out.parent.mkdir(parents=True, exist_ok=True)
        _clean_stale(out, self.say)
        if not out.exists():
            try:
                out.mkdir()
            except FileExistsError:
                raise OutputExists(f"output {out} was created by another process meanwhile") from None
            self.claimed = True
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
        os.chmod(self.tmp, 0o777 & ~_umask())  # the run folder gets the user's normal permissions
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        out, tmp = self.out, self.tmp
        try:
            if exc_type is None:
                try:
                    os.rename(tmp, out)  # replaces our claimed, empty directory in one step
                except OSError:
                    if not self.force:
                        raise OutputExists(f"output {out} was written by another process meanwhile; this "
                                           f"run's results are not kept (use --force to replace)") from None
                    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
                    os.rename(out, old / "x")
                    os.rename(tmp, out)
                    shutil.rmtree(old, ignore_errors=True)
                self.claimed = False
        finally:
            if tmp is not None and tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
            if self.claimed:
                try:
                    out.rmdir()  # release the name if it is still the empty directory we made
                except OSError:
                    pass
        return False


__all__ = ["StagedDir", "claim_file", "temp_sibling", "OutputExists"]
