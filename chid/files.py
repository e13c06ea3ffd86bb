"""Writing output files so that a reader never sees half of one, and the tables they hold.

Every tool of the toolkit writes through :func:`atomic_path`: the content goes to a temporary
file beside the target (``NAME.PID.tmp``), which is renamed onto the target only once it is
complete, and removed if writing fails. An interrupted job therefore leaves either the old file
or the new one, never a truncated one; a write that fails (a full disk) raises an OSError that
names the file. :func:`run_lock` keeps a second writer out of a run's output. Standard library
only.
"""
from __future__ import annotations

import contextlib
import csv
import errno
import fcntl
import json
import os
import shutil
from pathlib import Path
from typing import Iterable, Iterator, Sequence


def temporary_path(path: str | os.PathLike) -> Path:
    """The temporary name :func:`atomic_path` writes ``path`` under (ends in ``.tmp``)."""
    path = Path(path)
    return path.with_name(f"{path.name}.{os.getpid()}.tmp")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it onto ``path`` when the block succeeds,
    remove it when the block raises. A writer that infers a format from the file name (matplotlib)
    must be told the format."""
    path = Path(path)
    tmp = temporary_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if e.filename is None:        # e.g. a write() that met a full disk: name the file
            raise OSError(e.errno, e.strerror, os.fspath(path)) from e
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def os_error_line(e: OSError) -> str:
    """An OSError in one line for a command's error message: ``cannot write FILE: no space left
    on device`` for a full disk, ``FILE: REASON`` otherwise."""
    name = e.filename if e.filename is not None else "a file"
    reason = (e.strerror or str(e)).splitlines()[0]
    if e.errno == errno.ENOSPC:
        return f"cannot write {name}: no space left on device"
    return f"{name}: {reason[:1].lower() + reason[1:]}"


class LockedError(RuntimeError):
    """Another live process is writing the same run (one line, naming it)."""


@contextlib.contextmanager
def run_lock(out: str | os.PathLike, prog: str) -> Iterator[Path]:
    """Hold the advisory lock (``fcntl.flock``) of the run that writes ``out``: the file
    ``OUT.lock`` beside it, holding the writer's pid. A second writer of the same ``out`` gets a
    :class:`LockedError` ("another PROG is writing OUT, pid N") before it touches anything. The
    kernel drops the lock of a process that dies, so a lock left behind never blocks; the lock
    file is removed when the block ends."""
    out = Path(out)
    lock = out.with_name(out.name + ".lock")
    fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise LockedError(f"another {prog} is writing {out}, pid {holder}") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        try:
            yield lock
        finally:
            lock.unlink(missing_ok=True)
    finally:
        os.close(fd)


def first_difference(started, now, at: str = "") -> str | None:
    """Where two JSON documents differ, as ``SETTING: STARTED (started) != NOW (now)``, for a
    refusal that names the setting; None when they are equal."""
    if isinstance(started, dict) and isinstance(now, dict):
        for key in sorted(set(started) | set(now), key=str):
            where = f"{at}.{key}" if at else str(key)
            if key not in started or key not in now:
                return (f"{where}: {'absent' if key not in started else json.dumps(started[key])} "
                        f"(started) != {'absent' if key not in now else json.dumps(now[key])} (now)")
            found = first_difference(started[key], now[key], where)
            if found:
                return found
        return None
    if started != now:
        return f"{at or 'settings'}: {json.dumps(started)} (started) != {json.dumps(now)} (now)"
    return None


def parts_dir(out: str | os.PathLike) -> Path:
    """``OUT.parts``, the folder beside ``out`` where an interrupted job keeps its finished
    parts until ``out`` is complete (``chid-generate``'s shards, ``policy-eval``'s and
    ``policy-record``'s episodes)."""
    out = Path(out)
    return out.with_name(out.name + ".parts")


class PartsError(ValueError):
    """An ``OUT.parts`` folder that this job cannot use (one line)."""


def resume_parts(out: str | os.PathLike, plan: dict, resume: bool) -> Path:
    """``OUT.parts`` (:func:`parts_dir`) ready for the job whose settings are ``plan`` (a JSON
    document): made, with ``plan.json``, where it does not exist; where it does, kept for the same
    job resumed (``resume`` and an equal plan), with what a killed job left half-written
    (``*.tmp``) removed, and a :class:`PartsError` otherwise."""
    parts = parts_dir(out)
    plan = json.loads(json.dumps(plan))          # as it reads back (tuples are lists)
    if not parts.exists():
        parts.mkdir(parents=True)
        write_json(parts / "plan.json", plan)
        return parts
    if not resume:
        raise PartsError(f"{parts} holds an unfinished run; pass --resume to continue it, or "
                         f"remove it")
    try:
        started = json.loads((parts / "plan.json").read_text())
    except (OSError, ValueError):
        started = None
    if started != plan:
        differs = first_difference(started, plan) or "its plan.json cannot be read"
        raise PartsError(f"{parts} was started with other settings ({differs}); rerun with the "
                         f"same arguments or remove it")
    for stale in parts.glob("*.tmp"):
        stale.unlink()
    return parts


def part_path(parts: str | os.PathLike, i: int, suffix: str) -> Path:
    """The file in which a resumable job keeps its finished episode ``i``: ``episode-I`` +
    ``suffix`` in ``parts``."""
    return Path(parts) / f"episode-{i:05d}{suffix}"


def read_parts(parts: str | os.PathLike, suffix: str, count: int, read) -> dict:
    """Every episode kept in ``parts`` (:func:`part_path` files with ``suffix``), by index, as
    ``read(path, i)`` returns it; a :class:`PartsError` for a file that is not an episode
    0 .. ``count`` - 1 of this job, or that ``read`` refuses (ValueError, KeyError, TypeError,
    OSError)."""
    kept = {}
    for path in sorted(Path(parts).glob(f"episode-*{suffix}")):
        try:
            i = int(path.name[len("episode-"):-len(suffix)])
            if not 0 <= i < count:
                raise ValueError(f"the run has episodes 0..{count - 1}")
            kept[i] = read(path, i)
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise PartsError(f"{path}: not an episode of this run ({e})") from None
    return kept


def remove_if_empty(parts: Path, pattern: str | tuple[str, ...]) -> bool:
    """Remove the folder ``parts`` if it holds no finished part (no file matching ``pattern``,
    or any of several): there is nothing to resume. Whether it was removed."""
    if any(any(parts.glob(g)) for g in ((pattern,) if isinstance(pattern, str) else pattern)):
        return False
    shutil.rmtree(parts, ignore_errors=True)
    return True


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a new temporary folder beside ``path`` (``.NAME.PID.tmp``); rename it onto ``path``
    when the block succeeds, remove it with its contents when the block raises. ``path`` must
    not exist, or be an empty directory (the caller checks)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        if path.exists():
            path.rmdir()
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_bytes(path: str | os.PathLike, data) -> None:
    """Write ``data`` (bytes or a buffer, e.g. ``io.BytesIO.getbuffer()``) to ``path`` atomically
    with one plain write. A file built in memory first (an HDF5 file, a torch checkpoint) and
    written so meets a full disk as an ordinary OSError naming ``path``: HDF5 crashes at exit on
    a file whose close failed, and torch's zip writer reports a short write as a RuntimeError."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json(path: str | os.PathLike, data) -> None:
    """Write ``data`` as indented JSON with sorted keys, atomically."""
    write_text(path, json.dumps(data, indent=2, sort_keys=True) + "\n")


def read_json_keys(path: str | os.PathLike, keys: Sequence[str], what: str) -> dict:
    """The JSON object in ``path`` that :func:`write_json` wrote; OSError when it cannot be read,
    ValueError when it is not JSON or lacks one of ``keys`` (the message: ``what``, then the
    missing keys)."""
    with open(path) as f:
        data = json.load(f)
    missing = [k for k in keys if not isinstance(data, dict) or k not in data]
    if missing:
        raise ValueError(f"{what} (missing {', '.join(missing)})")
    return data


def write_csv(path: str | os.PathLike, rows: Iterable[dict], fields: Sequence[str] | None = None) -> None:
    """Write dict rows as CSV with a header (``fields``, default the first row's keys), atomically."""
    rows = list(rows)
    if fields is None:
        if not rows:
            raise ValueError("write_csv needs fields when there are no rows")
        fields = list(rows[0])
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(fields))
        writer.writeheader()
        writer.writerows(rows)


def markdown_table(header: Sequence, rows: Iterable[Sequence]) -> list[str]:
    """Lines of a Markdown table: ``header`` cells, then one line per row (cells as ``str``)."""
    out = ["| " + " | ".join(str(c) for c in header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return out
