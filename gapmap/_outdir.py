"""Output folders: what may be written where, one run at a time, nothing of the user's touched.

A folder gapmap writes holds a manifest, ``gapmap-run.json`` (``{"gapmap": 1, "kind": "run" | "baseline:iti" ...,
"settings": {...}, "files": [...]}``), written before any other file. It is the only proof that a folder is
gapmap's:

- a fresh run needs an absent or empty folder;
- ``resume`` needs the manifest of a ``run`` with the same settings (input, config, seed, frame selection);
  an absent or empty folder simply starts the run;
- ``force`` needs the manifest (of any kind) and removes only the files the manifest names; a folder without
  one holds files gapmap did not write, and gapmap never overwrites those.

Every refusal happens before anything in the folder changes. A live run holds ``.gapmap.lock`` (pid, host, a
token); a second run into the folder is refused; a lock whose process is dead (``kill -9``, a power cut) is
taken over with a note on stderr. A run that fails before its first checkpoint (no frame could be mapped, a
write error) puts the folder back as it found it (`OutputFolder.restore`). Commands that add to their folder on
every run (``sweep``, ``tune``) open it with `command_folder`: absent, empty or their own kind, locked.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import sys
import time
import uuid
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Iterable, Iterator

from ._errors import GapmapError, InputError

MANIFEST = "gapmap-run.json"
LOCK = ".gapmap.lock"
_MANIFEST_VERSION = 1
_HELD: set[str] = set()  # tokens of the locks this process holds (an in-process crash leaves ours behind)


def note(msg: str) -> None:
    """A warning on stderr (never silenced by ``--quiet``: a warning is not progress)."""
    print(f"gapmap: warning: {msg}", file=sys.stderr, flush=True)


def read_manifest(out: Path) -> dict | None:
    """The manifest of ``out``, or None when it has none (or an unreadable one: then it is not provably ours)."""
    try:
        m = json.loads((out / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return m if isinstance(m, dict) and m.get("gapmap") == _MANIFEST_VERSION else None


def _kind_words(kind) -> str:
    """``"run"`` -> "an online-mapping run", ``"baseline:iti"`` -> "a baseline iti run"."""
    if kind == "run":
        return "an online-mapping run"
    if isinstance(kind, str) and kind.startswith("baseline:"):
        return f"a baseline {kind.split(':', 1)[1]} run"
    return f"gapmap output ({kind})"


def _legacy_manifest(out: Path, files: list[str]) -> dict | None:
    """A folder a gapmap from before manifests wrote: a run's checkpoint, or a report.json with gapmap's keys."""
    if (out / "checkpoint" / "mapper.pkl").is_file():
        return {"gapmap": _MANIFEST_VERSION, "kind": None, "settings": None, "files": files, "legacy": True}
    try:
        rep = json.loads((out / "report.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if isinstance(rep, dict) and {"method", "skipped_frames", "successfully_matched_pairs"} <= set(rep):
        return {"gapmap": _MANIFEST_VERSION, "kind": None, "settings": None, "files": files, "legacy": True}
    return None


_TILE = re.compile(r"\d+_\d+\.(jpe?g|png|webp)")


def _only_tiles(folder: Path) -> bool:
    """Whether ``folder`` holds only what a tiled mosaic writes: level folders (``0``, ``1``, ...) of
    ``<col>_<row>.<ext>`` tiles. Anything else in it (a user's file) keeps the whole folder."""
    try:
        for level in folder.iterdir():
            if level.is_symlink() or not level.is_dir() or not level.name.isdigit():
                return False
            if not all(t.is_file() and not t.is_symlink() and _TILE.fullmatch(t.name) for t in level.iterdir()):
                return False
    except OSError:
        return False
    return True


def _pid_alive(pid: int) -> bool:
    if pid <= 0:  # an empty lock (a run killed between creating and writing it)
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


@contextmanager
def writing(what: str = "") -> Iterator[None]:
    """Turn a write failure (disk full, permission, read-only) into one line: ``cannot write PATH: reason``
    (``what``: the output folder; a failing file outside it reads ``cannot read or write PATH``)."""
    import sqlite3

    try:
        yield
    except OSError as e:
        where = e.filename or what or "the output"
        outside = bool(e.filename and what) and Path(what).resolve() not in Path(str(e.filename)).resolve().parents
        verb = "cannot read or write" if outside else "cannot write"  # an input file on a failing drive
        raise GapmapError(f"{verb} {where}: {e.strerror or e}") from None
    except sqlite3.Error as e:  # the match cache (a full disk shows up here first)
        raise GapmapError(f"cannot write the match cache{' in ' + what if what else ''}: {e}") from None


class OutputFolder:
    """An output folder opened for one run: checked, locked, its manifest written (see the module docstring).

    ``files``: the names (relative paths) this kind of run writes, what ``force`` may remove. ``checked``: the
    caller has vetted the folder's contents (`command_folder`); only the lock and the manifest remain.
    ``fresh``: the folder was absent or empty, so `restore` may empty it again.
    """

    def __init__(self, path: str | os.PathLike, kind: str, settings: dict, files: Iterable[str], *,
                 resume: bool = False, force: bool = False, checked: bool = False) -> None:
        self.path = out = Path(path)
        self.kind, self.settings, self.files = kind, settings, list(files)
        self._token: str | None = None
        if out.exists() and not out.is_dir():
            raise InputError(f"output path exists and is not a folder: {out}")
        existed = out.is_dir()
        try:
            entries = list(out.iterdir()) if existed else []
        except OSError as e:
            raise InputError(f"cannot read the output folder {out}: {e.strerror}") from None
        if any(p.name == LOCK for p in entries):
            self._refuse_if_held(out / LOCK)  # a live run owns the folder: say that, whatever else is in it
            entries = [p for p in entries if p.name != LOCK]  # a stale lock alone leaves the folder empty
        self.fresh = not entries
        self.created = not existed
        manifest = (read_manifest(out) or _legacy_manifest(out, self.files)) if entries else None
        if entries and not checked:  # checked: the caller vouched for the contents (`command_folder`)
            if resume:
                if manifest is None:
                    raise InputError(f"--resume: {out} holds no gapmap run (no {MANIFEST}); nothing in it was "
                                     "changed")
                if manifest.get("legacy"):  # written before manifests: its checkpoint's settings decide
                    if not (out / "checkpoint" / "mapper.pkl").is_file():
                        raise InputError(f"--resume: {out} holds no checkpoint of a gapmap run; nothing in it "
                                         "was changed")
                elif manifest.get("kind") != kind:
                    raise InputError(f"--resume: {out} holds {_kind_words(manifest.get('kind'))}, not "
                                     f"{_kind_words(kind)}; nothing in it was changed")
                elif manifest.get("settings") != settings:
                    raise InputError(f"--resume: the run in {out} used another input or other settings; use "
                                     "--force to start over, or the same options")
            elif force:
                if manifest is None:
                    raise InputError(f"--force: {out} holds files gapmap did not write (no {MANIFEST}); choose "
                                     "another --out, gapmap never overwrites them")
            else:
                raise InputError(f"output folder {out} is not empty: use --resume to continue the run in it or "
                                 "--force to overwrite it")
        self.manifest = manifest
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            try:
                out.mkdir()
            except FileExistsError:
                if not out.is_dir():
                    raise
                self.created = False  # another run made it meanwhile: the lock decides
        except OSError as e:
            blocker = next((q for q in out.parents if q.exists() and not q.is_dir()), None)
            why = f"{blocker} is a file" if blocker is not None else e.strerror
            raise InputError(f"cannot create the output folder {out}: {why}") from None
        try:
            self._lock()
        except BaseException:
            if self.created:
                with suppress(OSError):
                    out.rmdir()  # only if still empty: never another run's files
            raise
        try:
            with writing(str(out)):
                if force and manifest is not None:
                    self._remove_outputs(manifest)
                self._write_manifest()
        except BaseException:
            self.release()
            raise

    # ----------------------------------------------------------------------------------------------- lock
    def _lock(self) -> None:
        lock = self.path / LOCK
        token = uuid.uuid4().hex
        record = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "token": token})
        for _ in range(3):
            try:
                fd = os.open(lock, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                self._take_over_if_stale(lock)
                continue
            except OSError as e:
                raise GapmapError(f"cannot write {lock}: {e.strerror}") from None
            with os.fdopen(fd, "w") as f:
                f.write(record)
            self._token = token
            _HELD.add(token)
            return
        raise InputError(f"output folder {self.path} is in use by another gapmap run (lock {lock})")

    def _take_over_if_stale(self, lock: Path) -> None:
        """Remove ``lock`` when its process is dead; otherwise refuse (a live run owns the folder)."""
        if self._refuse_if_held(lock):
            note(f"took over the stale lock of gapmap pid {self._stale_pid} in {self.path} (that run is gone)")
            lock.unlink(missing_ok=True)

    def _refuse_if_held(self, lock: Path) -> bool:
        """Refuse when ``lock`` is held by a live run; True when it is stale (False: gone meanwhile)."""
        try:
            text = lock.read_text(encoding="utf-8")
            if not text and time.time() - lock.stat().st_mtime < 60:  # created, not yet written: a run starting
                raise InputError(f"output folder {self.path} is in use by another gapmap run (lock {lock})")
            held = json.loads(text or '{"pid": 0, "host": "", "token": ""}')
            pid, host, token = int(held["pid"]), str(held["host"] or socket.gethostname()), str(held.get("token", ""))
        except FileNotFoundError:
            return False  # released meanwhile
        except (OSError, ValueError, KeyError, TypeError):
            raise InputError(f"output folder {self.path} has an unreadable lock {lock}; if no gapmap run uses "
                             "the folder, delete that file") from None
        if host != socket.gethostname():
            raise InputError(f"output folder {self.path} is locked by gapmap pid {pid} on {host}; if that run "
                             f"is gone, delete {lock}")
        ours_but_dropped = pid == os.getpid() and token not in _HELD
        if _pid_alive(pid) and not ours_but_dropped:
            raise InputError(f"output folder {self.path} is in use by gapmap run pid {pid} (lock {lock})")
        self._stale_pid = pid
        return True

    def release(self) -> None:
        """Drop the lock (only ours: a lock taken over by another run stays)."""
        if self._token is None:
            return
        lock = self.path / LOCK
        try:
            if json.loads(lock.read_text(encoding="utf-8")).get("token") == self._token:
                lock.unlink()
        except (OSError, ValueError):
            pass
        _HELD.discard(self._token)
        self._token = None

    # ------------------------------------------------------------------------------------------- contents
    def _remove_outputs(self, manifest: dict) -> None:
        """``--force``: remove the files the manifest says gapmap wrote (never anything else)."""
        for name in manifest.get("files", []):
            p = self.path / name
            if p.resolve().parent != self.path.resolve() and self.path.resolve() not in p.resolve().parents:
                continue  # a manifest naming a path outside the folder is not followed
            if p.is_file() or p.is_symlink():
                p.unlink()
            elif p.is_dir() and _only_tiles(p):
                shutil.rmtree(p)  # a Deep Zoom pyramid (mosaic_files/): a folder of tile folders, nothing else

    def _write_manifest(self) -> None:
        m = {"gapmap": _MANIFEST_VERSION, "kind": self.kind, "settings": self.settings, "files": self.files}
        tmp = self.path / f".{MANIFEST}.tmp{os.getpid()}"
        tmp.write_text(json.dumps(m, indent=1, sort_keys=True), encoding="utf-8")
        os.replace(tmp, self.path / MANIFEST)

    def restore(self) -> None:
        """Put a ``fresh`` folder back as it was (absent or empty) after a run that produced nothing."""
        if not self.fresh:
            return
        self.release()
        if self.created:
            shutil.rmtree(self.path, ignore_errors=True)
        else:
            for p in list(self.path.iterdir()):
                shutil.rmtree(p, ignore_errors=True) if p.is_dir() and not p.is_symlink() else p.unlink(missing_ok=True)

    def __enter__(self) -> "OutputFolder":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def command_folder(path, kind: str, legacy: tuple[str, ...] = ()) -> OutputFolder:
    """The locked folder of a command that adds to it on every run (``sweep``, ``tune``): absent, empty, or
    holding a manifest of ``kind`` (or every file of ``legacy``, what that command wrote before manifests);
    a folder of the user's is refused, so gapmap never writes over files it did not write."""
    out = Path(path)
    if out.is_dir() and any(p.name != LOCK for p in out.iterdir()):
        m = read_manifest(out)
        old = bool(legacy) and all((out / name).exists() for name in legacy)
        if not old and (m is None or m.get("kind") != kind):
            raise InputError(f"{out} is not empty and holds no gapmap {kind}: choose another --out (gapmap never "
                             "writes over files it did not write)")
    return OutputFolder(out, kind, {}, [], checked=True)
