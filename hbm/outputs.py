"""Outputs that appear whole or not at all, and never replace what someone else wrote.

* :func:`claim_file` moves a finished temporary file to its name: with ``force`` it replaces
  the old file in one rename; without, it claims the name atomically (a hard link, which fails
  if the name exists -- also when another process created it after this one started).
* :class:`StagedDir` is a directory output: the name is claimed at the start (an exclusive
  ``mkdir``), the work is written into a temporary sibling, and the sibling is renamed onto the
  claimed, still empty directory when complete. ``force`` replaces an existing output as a
  whole (old and new files are never mixed). On any error the staging folder is removed and a
  name this run claimed is released.

Staging files and folders are named ``.NAME.partial-PID-*``; one whose process is gone (a run
killed with SIGKILL or a power cut) is removed, with a message, the next time a run writes to
the same name. Every other exit path removes its own (``grasp-hbm`` turns SIGTERM into a
normal exit so that it does too).
"""

from __future__ import annotations

import os
import re
import shutil
import sys
import tempfile
from pathlib import Path


class OutputExists(FileExistsError):
    """The output exists (or appeared while the work ran)."""


#: staging files and folders in use, and folder names claimed, by this process: what
#: :func:`abandon_all` removes when a signal ends the process without unwinding
_ACTIVE: dict = {}


#: the claims of a :func:`write_files` set not yet complete: path -> (identity after the claim,
#: the backup of the file it replaced or None); what :func:`abandon_all` takes back
_UNFINISHED: dict = {}


def _take_back(unfinished: dict) -> None:
    """Undo claims of an unfinished set, newest first: a file this process claimed -- and that
    nobody changed since -- is removed again, or the file it replaced is put back."""
    for path, (ident, bak) in reversed(list(unfinished.items())):
        p = Path(path)
        if _identity(p) == ident:
            if bak is not None and Path(bak).exists():
                os.replace(bak, p)
            elif bak is None:
                p.unlink(missing_ok=True)
        unfinished.pop(path, None)


def abandon_all() -> None:
    """Remove every staging file and folder of this process and release the names it claimed
    (for a signal handler that ends the process at once); a set of files half claimed is taken
    back first (:func:`write_files`)."""
    try:
        _take_back(_UNFINISHED)
    except OSError:
        pass
    for path, claimed in list(_ACTIVE.items()):
        p = Path(path)
        if claimed:
            try:
                p.rmdir()  # only if still the empty folder this process made
            except OSError:
                pass
        elif p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        _ACTIVE.pop(path, None)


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
    """A new, empty temporary file next to ``path`` (so a rename onto it is atomic); its name
    carries this process's id, so a leftover of a killed run is recognised as stale."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.partial-{os.getpid()}-", suffix=suffix, dir=path.parent)
    os.close(fd)
    return Path(tmp)


def _check_output(path: Path, force: bool) -> None:
    if path.exists() and not force:
        raise OutputExists(f"{path} exists (use --force to replace it)")
    if path.is_dir():
        raise IsADirectoryError(f"output {path} is a directory, not a file")


def write_file(path: str | os.PathLike, write, force: bool = False, say=None) -> Path:
    """Write one output file whole or not at all: ``write(tmp)`` fills a temporary sibling,
    which then claims ``path`` (:func:`claim_file`). On any error, the temporary file is
    removed and ``path`` is untouched.

    Raises:
        OutputExists: ``path`` exists (without ``force``), also if it appeared while writing.
    """
    path = Path(path)
    _check_output(path, force)
    _clean_stale(path, say or _say)
    before = _identity(path)
    tmp = temp_sibling(path, path.suffix)
    _ACTIVE[str(tmp)] = False
    try:
        write(tmp)
        if force and before is not None and _identity(path) != before:
            raise OutputExists(f"{path} was replaced by another process while this one ran; this run's "
                               f"result is not kept")
        return claim_file(tmp, path, force and before is not None)
    except OSError as e:
        raise _as_output(e, tmp, path) from None
    finally:
        tmp.unlink(missing_ok=True)
        _ACTIVE.pop(str(tmp), None)


def write_files(items, force: bool = False, say=None) -> list[Path]:
    """Output files that belong together (a posterior and the discretiser it was coded with),
    all or none: every ``write(tmp)`` of ``items`` (``(path, write)`` pairs) fills its temporary
    sibling first, and only when all are written are they claimed, in order. If a claim fails
    (a file appeared, or one to be replaced was changed by another process meanwhile) or the
    process is stopped between claims (an exception, SIGTERM through :func:`abandon_all`), every
    file this call claimed and nobody changed since is taken back -- a new name removed, a
    replaced file (``force``) restored from the hard link kept until the end -- so neither a half
    set nor a new file beside an old partner is left. (A SIGKILL between the claims cannot be
    undone.)

    Raises:
        OutputExists: a path exists (without ``force``), also if it appeared while writing.
    """
    paths = [Path(p) for p, _ in items]
    if len(set(paths)) != len(paths):
        raise ValueError(f"write_files: a path is named twice: {[str(p) for p in paths]}")
    for path in paths:
        _check_output(path, force)
    befores = [_identity(path) for path in paths]  # before any work: what --force may replace
    tmps: list[Path] = []
    backups: list[Path] = []
    path = tmp = None
    try:
        for path, (_, write) in zip(paths, items):
            _clean_stale(path, say or _say)
            tmp = temp_sibling(path, path.suffix)
            _ACTIVE[str(tmp)] = False
            tmps.append(tmp)
            write(tmp)
        for path, before in zip(paths, befores):  # every check before the first claim
            if _identity(path) != before:
                raise OutputExists(f"{path} was created or replaced by another process while this one ran; "
                                   f"this run's result is not kept")
        try:
            for path, tmp, before in zip(paths, tmps, befores):
                replacing = force and before is not None
                bak = None
                if replacing:  # keep the old file until every claim is made
                    bak = temp_sibling(path, ".old")
                    _ACTIVE[str(bak)] = False
                    backups.append(bak)
                    bak.unlink()
                    try:
                        os.link(path, bak)
                    except OSError:
                        shutil.copy2(path, bak)
                claim_file(tmp, path, replacing)
                _UNFINISHED[str(path)] = (_identity(path), None if bak is None else str(bak))
        except BaseException:
            _take_back({k: _UNFINISHED.pop(k) for k in [str(p) for p in paths] if k in _UNFINISHED})
            raise
        for p in paths:
            _UNFINISHED.pop(str(p), None)
        return paths
    except OSError as e:
        if tmp is None:
            raise
        raise _as_output(e, tmp, path) from None
    finally:
        for t in tmps + backups:
            t.unlink(missing_ok=True)
            _ACTIVE.pop(str(t), None)


def _identity(path: Path):
    """What the output is now (None: absent), to tell whether someone replaced it meanwhile."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    return (st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size)


def _as_output(e: OSError, tmp: Path, out: Path) -> OSError:
    """The same error, naming the output the user asked for instead of its temporary file."""
    if isinstance(e, OutputExists):
        return e
    if e.filename is None:  # a failed write() names no file: name the output
        return type(e)(e.errno, e.strerror or str(e), str(out))
    name = str(e.filename)
    if not name.startswith(str(tmp)):
        return e
    return type(e)(e.errno, e.strerror, str(out) + name[len(str(tmp)):])


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _clean_stale(out: Path, say) -> None:
    """Remove the staging files and folders of runs that were killed (their process is gone),
    saying so; those of live runs are left alone."""
    for p in out.parent.glob(f".{out.name}.partial-*"):
        pid = p.name[len(f".{out.name}.partial-"):].split("-", 1)[0]
        if not pid.isdigit() or _alive(int(pid)):
            continue
        say(f"removing {p}, left by an earlier run (process {pid}) that did not finish")
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


_SAFE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}")


def safe_name(name: str, what: str) -> str:
    """``name`` if it can be a file name inside a folder (letters, digits, ``_ . + -``, not
    starting with a dot, no path separator, no ``..``), else a ``ValueError`` naming ``what``.
    Names read from data (a prior, a trial id) never become paths outside their folder."""
    name = str(name)
    if not _SAFE.fullmatch(name) or ".." in name:
        raise ValueError(f"{what} {name!r} cannot name a file: use letters, digits and _ . + - only "
                         f"(at most 64, not starting with a dot)")
    return name


class StagedDir:
    """``with StagedDir(out, force) as tmp: ...write into tmp...`` -- see the module docstring.

    Raises:
        OutputExists: ``out`` exists and is not empty (without ``force``), or was created by
            someone else meanwhile.
        NotADirectoryError: ``out`` is a file.
    """

    def __init__(self, out: str | os.PathLike, force: bool = False, say=None, hint: str = " (use --force to replace it)"):
        self.out = Path(out)
        self.force = force
        self.hint = hint
        self.say = say or _say
        self.claimed = False
        self.tmp: Path | None = None
        self.check()
        self.before = _identity(self.out)

    def check(self) -> None:
        out = self.out
        if out.exists() and not out.is_dir():
            raise NotADirectoryError(f"output {out} exists and is not a directory")
        if out.exists() and any(out.iterdir()) and not self.force:
            raise OutputExists(f"output directory {out} is not empty{self.hint}")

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
            _ACTIVE[str(out)] = True
        try:
            self.tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-{os.getpid()}-", dir=out.parent))
            _ACTIVE[str(self.tmp)] = False
            os.chmod(self.tmp, 0o777 & ~_umask())  # the run folder gets the user's normal permissions
        except BaseException:
            self.__exit__(*sys.exc_info())
            raise
        return self.tmp

    def __exit__(self, exc_type, exc, tb):
        out, tmp = self.out, self.tmp
        if isinstance(exc, OSError) and tmp is not None:
            renamed = _as_output(exc, tmp, out)
            if renamed is not exc:
                self._cleanup()
                raise renamed from None
        self._cleanup(exc_type is None)
        return False

    def _cleanup(self, success: bool = False) -> None:
        out, tmp = self.out, self.tmp
        try:
            if success:
                try:
                    os.rename(tmp, out)  # replaces our claimed, empty directory in one step
                except OSError:
                    if not self.force or self.before is None or _identity(out) != self.before:
                        raise OutputExists(f"output {out} was written by another process meanwhile; this "
                                           f"run's results are not kept") from None
                    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
                    os.rename(out, old / "x")
                    os.rename(tmp, out)
                    shutil.rmtree(old, ignore_errors=True)
                self.claimed = False
        finally:
            if tmp is not None:
                _ACTIVE.pop(str(tmp), None)
                if tmp.exists():
                    shutil.rmtree(tmp, ignore_errors=True)
            _ACTIVE.pop(str(out), None)
            if self.claimed:
                try:
                    out.rmdir()  # release the name if it is still the empty directory we made
                except OSError:
                    pass
                self.claimed = False


__all__ = ["StagedDir", "claim_file", "temp_sibling", "write_file", "safe_name", "abandon_all", "OutputExists"]
