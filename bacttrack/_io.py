"""Safe writes: staged outputs, bacttrack's own markers, one lock per output.

The rules every command follows (docs/contract.md, "Output folders"):

- An output is built under a staging name beside its target
  (``.NAME.bt-PID-XXXX.part``) and renamed onto the final name only when complete, so a
  failed or killed command never leaves a half-written file under a final name.
- An existing output folder is replaced only when bacttrack wrote it: it carries
  bacttrack's marker (:data:`MARKER_NAME`, listing every file written) and holds nothing
  else. An existing output *file* is replaced only when the folder's registry
  (:data:`REGISTRY_NAME`) records that bacttrack wrote it and it is unchanged since.
- An output that is an input, holds one, or lies inside an input folder is refused.
- One writer per output: a lock file beside the target (``.NAME.bacttrack.lock``, held
  with ``flock`` and naming the holder's PID); a lock whose process died is free again.
- Staging left by a killed command is removed by the next command writing there, and only
  staging that carries bacttrack's own name pattern (and, for folders, its marker).

Every refusal is an :class:`~bacttrack.errors.InputError`: one line, exit code 2, raised
before any analysis starts.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import math
import os
import re
import secrets
import shutil
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ._csv import csv_chunks
from .errors import InputError

#: File inside every folder bacttrack writes; lists the files it wrote there.
MARKER_NAME = ".bacttrack.json"
#: File in a folder where bacttrack wrote single files (drift.json, XML, movies, ...).
REGISTRY_NAME = ".bacttrack-written.json"
_LOCK_SUFFIX = ".bacttrack.lock"
_STAGING_RE = re.compile(r"^\.(?P<name>.+)\.bt-(?P<pid>\d+)-[0-9a-z]+\.part$")
_OWN_NAMES = (MARKER_NAME, REGISTRY_NAME)
#: Called just before an output is renamed into place (a batch worker registers one that
#: exits once its batch is gone, so an orphan never commits a result).
COMMIT_CHECKS: list[Callable[[], None]] = []
#: Final paths held by :func:`claimed_files` in this process: :func:`atomic_path` registers
#: each as bacttrack's the moment it is renamed in, so a command failing (or killed) after
#: some of its files leaves none that a rerun would call foreign.
_CLAIMED: set[Path] = set()


def _before_commit() -> None:
    for check in COMMIT_CHECKS:
        check()


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _staging_name(name: str, tag: str | None = None) -> str:
    return f".{name}.bt-{os.getpid()}-{tag or secrets.token_hex(4)}.part"


def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, someone else's
        return True
    return True


# ----------------------------------------------------------------------------- checks


def _resolved(path: str | os.PathLike) -> Path:
    return Path(os.path.abspath(os.path.expanduser(os.fspath(path)))).resolve()


def _is_within(child: Path, parent: Path) -> bool:
    return child == parent or parent in child.parents


def check_not_input(
    out: str | os.PathLike, inputs: Iterable[str | os.PathLike | None], *, what: str = "--out"
) -> None:
    """Refuse an output that is an input, holds one, or lies inside an input folder.

    Parameters
    ----------
    out : path
        The output file or folder.
    inputs : iterable of path or None
        Every file or folder the command reads (None entries are ignored).
    what : str
        How the output was named, for the message.

    Raises
    ------
    InputError
        Naming the output and the input it collides with.
    """
    target = _resolved(out)
    for raw in inputs:
        if raw is None:
            continue
        inp = _resolved(raw)
        if target == inp:
            problem = f"{what} is an input ({raw}); give another output"
        elif _is_within(inp, target):
            problem = f"{what} holds the input {raw}; give a folder that holds no input"
        elif inp.is_dir() and _is_within(target, inp):
            problem = f"{what} lies inside the input folder {raw}; give a folder outside it"
        else:
            continue
        raise InputError(problem, out)


def _marker(folder: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads((folder / MARKER_NAME).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("tool") != "bacttrack":
        return None
    return doc


def _owned_by_ancestor(folder: Path) -> tuple[Path, set[str]] | None:
    """The nearest marked folder above ``folder`` and the files its marker lists."""
    for parent in list(folder.parents)[:8]:
        doc = _marker(parent)
        if doc is not None:
            return parent, {str(f) for f in doc.get("files", [])}
    return None


def _foreign_entries(folder: Path) -> list[str]:
    """Files under ``folder`` that bacttrack did not write (all of them, if it wrote none).

    A file is bacttrack's when the marker of ``folder`` (or of the nearest marked folder
    above it) lists it, or when its folder's registry records it unchanged. A subfolder
    with a marker of its own is judged by that marker.
    """
    doc = _marker(folder)
    if doc is not None:
        root, listed = folder, {str(f) for f in doc.get("files", [])}
    else:
        root, listed = _owned_by_ancestor(folder) or (folder, set())
    foreign: list[str] = []
    for dirpath, dirnames, filenames in os.walk(folder):
        here = Path(dirpath)
        kept = []
        for d in dirnames:
            sub = here / d
            if sub.is_symlink():  # bacttrack writes no links: the user's (rmtree drops it)
                foreign.append(str(sub))
            elif _marker(sub) is not None:
                foreign.extend(_foreign_entries(sub))
            else:
                kept.append(d)
        dirnames[:] = kept
        registry = _registry(here)
        for f in filenames:
            if f in _OWN_NAMES and (here == root or f == REGISTRY_NAME):
                continue
            if _stale_staging_file(f):  # bacttrack's own leftover of a killed write
                continue
            rel = (here / f).relative_to(root).as_posix()
            if rel in listed:
                continue
            entry = registry.get(f)
            if entry is not None and entry == _stamp(here / f):
                continue
            foreign.append(str(here / f))
    return foreign


def _check_not_own_name(target: Path, out: Path) -> None:
    """Refuse the names of bacttrack's bookkeeping (its marker, registry, locks, staging)."""
    name = target.name
    if name in _OWN_NAMES or name.endswith(_LOCK_SUFFIX) or _STAGING_RE.match(name):
        raise InputError(f"{name!r} is a name bacttrack uses for its own files; give another", out)


def check_output_dir(path: str | os.PathLike) -> Path:
    """Refuse a folder bacttrack may not replace; return it as given.

    A missing or empty folder is fine, and so is one whose every file is listed by its
    bacttrack marker (its own, or that of the output folder holding it). The current
    folder (or one holding it) is refused, since replacing it would pull the folder out
    from under the shell.
    """
    out = Path(path)
    target = _resolved(out)
    _check_not_own_name(target, out)
    if _is_within(_resolved(Path.cwd()), target):
        raise InputError("is the current folder or holds it; give a new folder", out)
    if not target.exists():
        # the link itself, not its resolved target (which is never a link)
        if Path(os.path.abspath(os.path.expanduser(os.fspath(out)))).is_symlink():
            raise InputError("is a dangling link; give a new folder", out)
        return out
    if not target.is_dir():
        raise InputError("exists and is not a folder; give a new or empty folder", out)
    if not any(target.iterdir()):
        return out
    foreign = _foreign_entries(target)
    if foreign:
        raise InputError(
            f"holds files bacttrack did not write (e.g. {foreign[0]}); give a new or empty folder",
            out,
        )
    if _marker(target) is None and _owned_by_ancestor(target) is None:
        # only a folder bacttrack wrote as a whole is replaced, not one that merely holds
        # its single-file outputs (drift.json, a synth recording) or whole run folders
        kept = next(
            (p for p in sorted(target.rglob("*")) if p.is_file() and p.name not in _OWN_NAMES),
            None,
        )
        if kept is not None:
            raise InputError(
                f"is not a folder bacttrack wrote (no {MARKER_NAME}) and holds {kept}; "
                "give a new or empty folder",
                out,
            )
    return out


def _registry(folder: Path) -> dict[str, Any]:
    try:
        doc = json.loads((folder / REGISTRY_NAME).read_text())
    except (OSError, ValueError):
        return {}
    return doc.get("files", {}) if isinstance(doc, dict) else {}


def _stamp(path: Path) -> dict[str, int]:
    st = path.stat()
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}


def _listed_by_marker(target: Path) -> bool:
    """Whether the marker of ``target``'s folder, or of a marked folder above, lists it."""
    doc = _marker(target.parent)
    if doc is not None:
        root, listed = target.parent, {str(f) for f in doc.get("files", [])}
    else:
        found = _owned_by_ancestor(target.parent)
        if found is None:
            return False
        root, listed = found
    return target.relative_to(root).as_posix() in listed


def check_output_file(path: str | os.PathLike) -> Path:
    """Refuse a file bacttrack may not overwrite; return it as given.

    A missing file is fine; an existing one only when the folder's registry says
    bacttrack wrote it and its size and modification time are unchanged since, or when
    it is a file of an output folder bacttrack wrote (its marker lists it).
    """
    out = Path(path)
    target = _resolved(out)
    _check_not_own_name(target, out)
    if target.is_dir():
        raise InputError("is a folder; give a file name", out)
    if not target.exists():
        # the link itself, not its resolved target: writing through it would create a
        # file somewhere the user did not name
        if Path(os.path.abspath(os.path.expanduser(os.fspath(out)))).is_symlink():
            raise InputError("is a dangling link; give a new file name", out)
        return out
    entry = _registry(target.parent).get(target.name)
    if entry is None and _listed_by_marker(target):
        return out  # a file of an output folder bacttrack wrote (e.g. a run's report.html)
    if entry is None:
        raise InputError(
            "exists and was not written by bacttrack; give a new file name (bacttrack "
            "never overwrites a file it did not write)",
            out,
        )
    if entry != _stamp(target):
        raise InputError(
            "was changed since bacttrack wrote it; give a new file name or move it away", out
        )
    return out


# ----------------------------------------------------------------------------- staging


def _is_marker_file(p: Path) -> bool:
    """The marker, or the staging of one (``_write_marker`` renames it into place)."""
    m = _STAGING_RE.match(p.name)
    return (p.name == MARKER_NAME or (m is not None and m["name"] == MARKER_NAME)) and p.is_file()


def _holds_only_marker(folder: Path) -> bool:
    try:
        return all(_is_marker_file(p) for p in folder.iterdir())
    except OSError:
        return False


def _stale_staging_file(name: str) -> bool:
    """A file named like bacttrack's staging whose writer is gone (left by a kill)."""
    m = _STAGING_RE.match(name)
    return m is not None and not _pid_alive(int(m["pid"]))


def clean_stale_staging(folder: str | os.PathLike, name: str | None = None) -> list[Path]:
    """Remove bacttrack staging that a killed command left in ``folder``.

    Only entries named like bacttrack's staging (``.NAME.bt-PID-XXXX.part``) whose process
    is gone are removed, and a staging folder only if it also carries bacttrack's marker
    (or holds nothing but that marker's name: killed before the marker was complete).

    Parameters
    ----------
    folder : path
        Where to look.
    name : str, optional
        Only staging for this output name.

    Returns
    -------
    list of Path
        What was removed.
    """
    folder = Path(folder)
    removed: list[Path] = []
    try:
        entries = list(folder.iterdir())
    except OSError:
        return removed
    for entry in entries:
        m = _STAGING_RE.match(entry.name)
        if m is None or (name is not None and m["name"] != name):
            continue
        if _pid_alive(int(m["pid"])):
            continue
        if entry.is_dir() and not entry.is_symlink():
            # a kill between mkdir and the marker write leaves it empty or with a torn
            # marker: nothing but bacttrack's own name in it, so it is ours too
            if _marker(entry) is None and not _holds_only_marker(entry):
                continue
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
        removed.append(entry)
    return removed


def _write_marker(folder: Path, *, command: str, staging: bool) -> None:
    files = sorted(
        p.relative_to(folder).as_posix()
        for p in folder.rglob("*")
        if p.is_file() and p.relative_to(folder).as_posix() not in _OWN_NAMES
    )
    from . import __version__

    doc = {
        "tool": "bacttrack",
        "version": __version__,
        "command": command,
        "pid": os.getpid(),
        "staging": staging,
        "files": files,
    }
    staged = folder / _staging_name(MARKER_NAME)  # a kill mid-write leaves the old marker
    staged.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(staged, folder / MARKER_NAME)


def mark_folder(folder: str | os.PathLike, *, command: str = "") -> None:
    """Write (or rewrite) bacttrack's marker in a folder it wrote, listing its files."""
    _write_marker(Path(folder), command=command, staging=False)


def _probe_writable(folder: Path, out: Path) -> list[Path]:
    """Create ``folder`` if needed; return the folders it created, deepest first."""
    created = []
    p = folder
    while not p.exists() and p != p.parent:
        created.append(p)
        p = p.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create its folder: {exc.strerror}", out) from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise InputError(f"cannot write in {folder}: permission denied", out)
    return created


# ----------------------------------------------------------------------------- locks


@contextlib.contextmanager
def output_lock(path: str | os.PathLike) -> Iterator[Path]:
    """Hold the one lock of an output (file or folder) for the duration of the block.

    The lock file ``.NAME.bacttrack.lock`` lies beside the target and names the holder's
    PID. ``flock`` is released by the kernel when the holder dies, so a stale lock is
    simply taken over.

    Raises
    ------
    InputError
        When another live process holds the lock, naming its PID.
    """
    target = _resolved(path)
    created = _probe_writable(target.parent, Path(path))
    try:
        with _flock(target, path) as lock:
            yield lock
    except BaseException:
        # a failed command leaves no folder behind that it created for its output
        for folder in created:
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise


@contextlib.contextmanager
def _flock(target: Path, path: str | os.PathLike) -> Iterator[Path]:
    lock = target.parent / f".{target.name}{_LOCK_SUFFIX}"
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666 & ~_umask())
        except OSError as exc:
            raise InputError(f"cannot write in {target.parent}: {exc.strerror}", path) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                os.close(fd)
                raise
            holder = os.pread(fd, 64, 0).decode(errors="replace").split()
            os.close(fd)
            pid = holder[0] if holder else "unknown"
            raise InputError(
                f"another bacttrack process (PID {pid}) is writing it; wait for that one "
                "to finish or give another output",
                path,
            ) from None
        # the previous holder may have removed the file between our open and flock
        try:
            same = os.fstat(fd).st_ino == os.stat(lock).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield lock
    finally:
        with contextlib.suppress(OSError):
            lock.unlink()
        os.close(fd)


# ----------------------------------------------------------------------------- outputs


@contextlib.contextmanager
def output_dir(
    path: str | os.PathLike,
    *,
    inputs: Sequence[str | os.PathLike | None] = (),
    command: str = "",
) -> Iterator[Path]:
    """Check, lock and stage an output folder; swap it in when the block succeeds.

    Everything that can refuse the output happens on entry, before the caller's work:
    collisions with ``inputs``, a non-empty folder bacttrack did not write, another writer,
    an unwritable location. The block writes into the yielded staging folder; on success
    bacttrack's marker is written there and the folder replaces ``path`` (an old output
    bacttrack wrote is removed only after the new one is in place). On failure the
    staging folder is removed and ``path`` is untouched.

    Parameters
    ----------
    path : path
        The output folder.
    inputs : sequence of path
        Files or folders the command reads.
    command : str
        Recorded in the marker.

    Yields
    ------
    Path
        The staging folder to write into.
    """
    out = Path(path)
    check_not_input(out, inputs)
    check_output_dir(out)
    target = _resolved(out)
    with output_lock(out):
        clean_stale_staging(target.parent, target.name)
        check_output_dir(out)  # again, under the lock
        tmp = target.parent / _staging_name(target.name)
        try:
            tmp.mkdir(mode=0o777 & ~_umask())
        except OSError as exc:
            raise InputError(f"cannot write in {target.parent}: {exc.strerror}", out) from None
        try:
            _write_marker(tmp, command=command, staging=True)
            yield tmp
            _write_marker(tmp, command=command, staging=False)
            _before_commit()
            old = None
            if target.exists():
                check_output_dir(out)  # checked under our lock just before the swap
                old = target.parent / _staging_name(target.name, "old")
                os.replace(target, old)
            os.replace(tmp, target)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)


def _register(target: Path) -> None:
    folder = target.parent
    reg = folder / REGISTRY_NAME
    while True:  # the registry's own lock: writers to one folder queue
        fh = open(reg, "a+")  # noqa: SIM115 - closed below or by the with
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:  # a writer before us replaced the file we locked: lock the new one
            if os.fstat(fh.fileno()).st_ino == os.stat(reg).st_ino:
                break
        except FileNotFoundError:
            pass
        fh.close()
    with fh:
        clean_stale_staging(folder, REGISTRY_NAME)
        files = _registry(folder)
        files[target.name] = _stamp(target)
        files = {k: v for k, v in files.items() if (folder / k).is_file()}
        body = json.dumps({"tool": "bacttrack", "files": files}, indent=1) + "\n"
        staged = folder / _staging_name(REGISTRY_NAME)
        staged.write_text(body)
        os.replace(staged, reg)


@contextlib.contextmanager
def output_files(
    paths: Sequence[str | os.PathLike],
    *,
    inputs: Sequence[str | os.PathLike | None] = (),
) -> Iterator[list[Path]]:
    """Check, lock and stage one or more output files; rename them in on success.

    The same rules as :func:`output_dir`, for files: an existing file is replaced only
    when bacttrack wrote it (the folder's registry) and it is unchanged since. The block
    writes each yielded staging path; paths it did not create are skipped.

    Yields
    ------
    list of Path
        One staging path per output, in the folder of that output.
    """
    with claimed_files(paths, inputs=inputs) as outs:  # checked, locked; registered after
        targets = [_resolved(o) for o in outs]
        staged = [t.parent / _staging_name(t.name) for t in targets]
        try:
            yield staged
            for tmp, target in zip(staged, targets, strict=True):
                if tmp.exists():
                    os.chmod(tmp, 0o666 & ~_umask())
                    _before_commit()
                    os.replace(tmp, target)
        finally:
            for tmp in staged:
                if tmp.is_dir():
                    shutil.rmtree(tmp, ignore_errors=True)
                elif tmp.exists():
                    tmp.unlink()


@contextlib.contextmanager
def claimed_files(
    paths: Sequence[str | os.PathLike],
    *,
    inputs: Sequence[str | os.PathLike | None] = (),
) -> Iterator[list[Path]]:
    """Check and lock output files that a writer then writes itself, atomically.

    For writers that derive several file names (``synth``'s PREFIX files, a simulation's
    table and sidecar): the same checks and lock as :func:`output_files`, but the block
    writes the final paths through :func:`atomic_path`; on success each file that exists
    is registered as bacttrack's.
    """
    outs = [Path(p) for p in paths]
    for out in outs:
        check_not_input(out, inputs)
        check_output_file(out)
    with contextlib.ExitStack() as stack:
        for out in outs:
            stack.enter_context(output_lock(out))
        for out in outs:
            target = _resolved(out)
            clean_stale_staging(target.parent, target.name)
            check_output_file(out)
        claimed = {_resolved(o) for o in outs} - _CLAIMED
        _CLAIMED.update(claimed)
        try:
            yield outs
        finally:
            _CLAIMED.difference_update(claimed)
        for out in outs:
            if out.is_file():
                _register(_resolved(out))


@contextlib.contextmanager
def output_file(
    path: str | os.PathLike, *, inputs: Sequence[str | os.PathLike | None] = ()
) -> Iterator[Path]:
    """:func:`output_files` for one file."""
    with output_files([path], inputs=inputs) as (tmp,):
        yield tmp


# ----------------------------------------------------------------------------- atomic files


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a staging path beside ``path``; rename it onto ``path`` on success.

    For files inside a folder this command is building (an :func:`output_dir` staging
    folder, or a batch folder it owns); user-facing single files go through
    :func:`output_file`, which also checks, locks and registers them.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = path.parent / _staging_name(path.name)
    try:
        yield tmp_path
        if tmp_path.exists():
            os.chmod(tmp_path, 0o666 & ~_umask())
        _before_commit()
        os.replace(tmp_path, path)
        if _CLAIMED and _resolved(path) in _CLAIMED:
            _register(_resolved(path))
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_csv(df: pd.DataFrame, path: str | os.PathLike) -> None:
    """Write a table atomically (no index column, empty cells for NaN)."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8", newline="") as fh:
            for part in csv_chunks(df):
                fh.write(part)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating):
        return None if not np.isfinite(obj) else float(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (set, tuple)):
        return list(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def _finite(obj: Any) -> Any:
    """NaN and infinities as null, all the way down (JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def json_text(obj: Any) -> str:
    """The JSON text bacttrack writes (numpy scalars and paths converted, NaN as null)."""
    return json.dumps(_finite(obj), indent=2, default=_json_default, allow_nan=False) + "\n"


def write_json(obj: Any, path: str | os.PathLike) -> None:
    """Write JSON atomically, converting numpy scalars and paths."""
    with atomic_path(path) as tmp:
        tmp.write_text(json_text(obj))


def sha256_file(path: str | os.PathLike, *, chunk_bytes: int = 1 << 22) -> str:
    """Hex sha256 of a file, read in chunks; of a folder (an OME-Zarr store): of every
    file's relative path and content, in sorted order."""
    h = hashlib.sha256()
    root = Path(path)
    files = sorted(p for p in root.rglob("*") if p.is_file()) if root.is_dir() else [root]
    for p in files:
        if p != root:
            h.update(p.relative_to(root).as_posix().encode() + b"\0")
        with open(p, "rb") as fh:
            while block := fh.read(chunk_bytes):
                h.update(block)
        if p != root:
            h.update(b"\0")
    return h.hexdigest()
