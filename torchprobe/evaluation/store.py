"""Append-only JSON-lines store of episode results, safe against being killed.

One episode per line: the ``EpisodeResult.to_dict()`` dict, JSON, ``\\n``
terminated. The file is only ever appended to (one ``write`` per batch of rows,
then ``os.fsync``), so a process killed at any moment leaves every earlier line
intact and at most one torn line at the very end. A write that fails (disk
full, file size limit, I/O error) raises ``OSError`` naming the file, after
truncating the file back to its size before that append: the earlier lines stay
loadable and the failed batch is simply not stored.

:meth:`ResultStore.load` repairs that case: a last line without its trailing
newline, or one that is not valid JSON, is dropped with a :class:`StoreWarning`
and the file is truncated back to the end of the last good line. A bad line
anywhere else cannot come from a torn append; it means the file was edited or
damaged, and :class:`StoreError` names its line number rather than guess.

Episodes are identified by :func:`episode_key` = (planner, scene, seed). When a
key occurs twice (e.g. two evaluations were pointed at the same file), the first
line wins and a warning says how many were ignored.
"""
from __future__ import annotations

import contextlib
import json
import os
import warnings
from pathlib import Path
from typing import Callable, Iterable, Optional

EpisodeKey = tuple  # (planner: str, scene: str, seed: int)

#: Row fields every stored line must have (they make up the episode key).
KEY_FIELDS = ("planner", "scene", "seed")


class StoreError(RuntimeError):
    """The result file is damaged somewhere other than its last line."""


class StoreWarning(UserWarning):
    """A torn last line was dropped, or duplicate episodes were ignored."""


def episode_key(row: dict) -> EpisodeKey:
    """(planner, scene, seed) of a result row."""
    return (str(row["planner"]), str(row["scene"]), int(row["seed"]))


class ResultStore:
    """Results of one evaluation, one JSON object per line in ``path``.

    Example:
        store = ResultStore("runs/x/results.jsonl")
        store.append([r.to_dict() for r in results])   # durable once it returns
        rows = store.load()                            # list[dict], file order
        todo = [k for k in work if k not in store.done_keys()]

    Only one process should append at a time (the evaluation's main process does
    all writes; workers just return dicts). Readers in other processes see every
    line appended before the last ``append`` returned.
    """

    def __init__(self, path: str | Path, key: Optional[Callable[[dict], tuple]] = None):
        """``key``: what tells two episodes apart (default :func:`episode_key`:
        planner, scene, seed); a row whose key is stored already is a duplicate."""
        self.path = Path(path)
        self.key = key or episode_key

    # ------------------------------------------------------------------ writing

    def append(self, rows: Iterable[dict]) -> int:
        """Append ``rows`` (JSON-able dicts with planner, scene, seed), one line each,
        in a single write, then flush and fsync. Returns the number written."""
        lines = []
        for r in rows:
            missing = [k for k in KEY_FIELDS if k not in r]
            if missing:
                raise ValueError(f"result row lacks {missing}: {sorted(r)[:8]}...")
            # allow_nan=False: NaN is not JSON; EpisodeResult.to_dict writes None instead
            lines.append(json.dumps(r, allow_nan=False) + "\n")
        if not lines:
            return 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # A torn line left by a killed writer must go before we append, else our
        # first line would be glued to it and become a corrupt middle line.
        self._drop_torn_tail()
        self._write(b"".join(line.encode("utf-8") for line in lines))
        return len(lines)

    def _write(self, data: bytes) -> None:
        """Append ``data`` and fsync, or raise ``OSError`` (naming the file) with the
        file as it was: on a failed write (disk full, file size limit, I/O error)
        the bytes of this call that did get written are truncated away, so the file
        never keeps part of a batch. Should even that fail, what is left is a torn
        last line, which :meth:`load` drops."""
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | getattr(os, "O_BINARY", 0), 0o666)
        except OSError as e:
            raise _named(e, self.path)
        try:
            start = os.lseek(fd, 0, os.SEEK_END)
            try:
                view = memoryview(data)
                while view:  # unbuffered: a short write (the disk filling up) is followed by an error
                    view = view[os.write(fd, view):]
                os.fsync(fd)
            except OSError as e:
                with contextlib.suppress(OSError):
                    os.ftruncate(fd, start)
                    os.fsync(fd)
                raise _named(e, self.path)
        finally:
            os.close(fd)

    def _drop_torn_tail(self) -> None:
        try:
            size = self.path.stat().st_size
        except FileNotFoundError:
            return
        if size == 0:
            return
        with open(self.path, "rb") as fh:
            fh.seek(size - 1)
            if fh.read(1) == b"\n":
                return
        self.load()  # truncates to the last good line, with a warning

    # ------------------------------------------------------------------ reading

    def load(self, repair: bool = True) -> list[dict]:
        """All stored rows in file order (a missing file: []), duplicates removed.

        Drops a torn or corrupt last line with a warning and, with ``repair``,
        truncates the file to the last good line; raises :class:`StoreError` for a
        corrupt line elsewhere, naming its number. Pass ``repair=False`` when
        reading a file that another process may be appending to: its line in
        progress would look torn, and truncating it would damage the file.
        """
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return []
        parts = data.split(b"\n")
        # parts[-1] is what follows the last newline: b"" for a clean file, else a torn line
        complete, tail = parts[:-1], parts[-1]
        rows: list[dict] = []
        good_end = 0  # byte offset just after the last good line
        offset = 0
        bad_last: str | None = None
        for i, raw in enumerate(complete):
            lineno = i + 1
            end = offset + len(raw) + 1
            row, err = _parse(raw)
            if err is not None:
                if i == len(complete) - 1 and not tail.strip():
                    # the last line: most likely a write that was cut off, with
                    # garbage (e.g. NUL bytes) where the rest should be
                    bad_last = f"line {lineno} ({err})"
                    break
                raise StoreError(f"{self.path}: line {lineno} is corrupt ({err}); only a damaged last line "
                                 f"is repaired automatically. Fix or delete that line and run again.")
            rows.append(row)
            good_end = offset = end
        if tail and bad_last is None:
            bad_last = f"line {len(complete) + 1} (no trailing newline: {len(tail)} bytes of a cut-off write)"
        if bad_last is not None:
            if repair:
                warnings.warn(f"{self.path}: dropped a truncated/corrupt last line, {bad_last}; the episode "
                              f"it held will be run again", StoreWarning, stacklevel=2)
                self._truncate(good_end)
        return _dedupe(rows, self.path, self.key)

    def done_keys(self) -> set:
        """The keys (``key``; default planner, scene, seed) of the stored episodes."""
        return {self.key(r) for r in self.load()}

    def _truncate(self, size: int) -> None:
        # truncating to the end of the last good line is a single metadata update:
        # a crash leaves either the old file or the repaired one
        with open(self.path, "r+b") as fh:
            fh.truncate(size)
            fh.flush()
            os.fsync(fh.fileno())


def _named(e: OSError, path: Path) -> OSError:
    """``e`` naming ``path`` (``os.write`` / ``os.fsync`` errors name no file)."""
    if e.filename is None:
        e.filename = str(path)
    return e


def _parse(raw: bytes) -> tuple[dict | None, str | None]:
    try:
        row = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        return None, f"invalid JSON: {e}"
    if not isinstance(row, dict):
        return None, f"expected a JSON object, got {type(row).__name__}"
    missing = [k for k in KEY_FIELDS if k not in row]
    if missing:
        return None, f"missing {', '.join(missing)}"
    try:
        episode_key(row)
    except (TypeError, ValueError) as e:
        return None, f"bad key fields: {e}"
    return row, None


def _dedupe(rows: list[dict], path: Path, key: Callable[[dict], tuple]) -> list[dict]:
    seen: set = set()
    out, dupes = [], []
    for r in rows:
        k = key(r)
        if k in seen:
            dupes.append(k)
            continue
        seen.add(k)
        out.append(r)
    if dupes:
        warnings.warn(f"{path}: {len(dupes)} duplicate episode(s) ignored (the first line of each is kept), "
                      f"e.g. {dupes[0]}", StoreWarning, stacklevel=3)
    return out
