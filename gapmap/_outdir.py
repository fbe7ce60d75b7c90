"""Output folders: what may be written where, one run at a time, nothing of the user's touched.

A folder gapmap writes holds a manifest, ``gapmap-run.json`` (``{"gapmap": 1, "kind": "run" | "baseline:iti" ...,
"settings": {...}, "files": [...]}``), written before any other file. It is the only proof that a folder is
gapmap's:

- a fresh run needs an absent or empty folder;
- ``resume`` needs the manifest of a ``run`` with the same settings (input, config, seed, frame selection);
  an absent or empty folder simply starts the run;
- ``force`` needs the manifest (of any kind) and replaces only the files the manifest names; a folder without
  one holds files gapmap did not write, and gapmap never overwrites those.

The manifest's ``files`` are what a gapmap run wrote: a run claims each name before it writes it
(`OutputFolder.claim`; a name that exists and is not already gapmap's, a user's folder of tiles say, is not
claimed) and `OutputFolder.settle` drops the names it did not write in the end. Nothing is written or removed through a
symbolic link: a link on the way to any name a run owns is refused with one line before anything changes.
``force`` does not delete: it moves the previous run's files into ``.gapmap-previous/``, removed once the new
run has a checkpoint (`OutputFolder.release`) and put back when it fails before one (`OutputFolder.restore`),
so a run that fails anywhere (a bad ``--cache-dir``, JAX that cannot start, a full disk) loses nothing; a run
killed in between finds them there the next time the folder is opened and puts them back.

Every refusal happens before anything in the folder changes. A live run holds ``.gapmap.lock`` (pid, host, a
token); a second run into the folder is refused; a lock whose process is dead (``kill -9``, a power cut) is
taken over with a note on stderr. A run that fails before its first checkpoint (no frame could be mapped, a
write error) puts the folder back as it found it (`OutputFolder.restore`: it removes only what this run
wrote, so a note the user put in the folder meanwhile stays). Commands that add to their folder on
every run (``sweep``, ``tune``) open it with `command_folder`: absent, empty or their own kind, locked.
"""

from __future__ import annotations

import errno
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
ASIDE = ".gapmap-previous"  # a --force run's predecessor, until the new run has a checkpoint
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


def _relative(name) -> bool:
    """Whether ``name`` is a plain relative path (a doctored manifest naming ``../x`` or ``/x`` is not followed)."""
    p = Path(str(name))
    return bool(p.parts) and not p.is_absolute() and ".." not in p.parts


def symlink_on_the_way(out: Path, name) -> Path | None:
    """The first symbolic link from ``out`` (exclusive) down to ``out/name``, or None."""
    q = Path(out)
    for part in Path(str(name)).parts:
        q = q / part
        if q.is_symlink():
            return q
    return None


def refuse_symlinks(out: Path, names: Iterable[str]) -> None:
    """One line when any of ``names`` (paths gapmap owns in ``out``) lies behind or is a symbolic link: gapmap
    never writes or deletes through one, whatever it points to."""
    for name in names:
        link = symlink_on_the_way(Path(out), name) if _relative(name) else None
        if link is not None:
            raise InputError(f"{link} is a symbolic link: gapmap never writes or deletes through one; remove it or "
                             "choose another output folder (nothing was changed)")


def _why_unwritable(folder: str) -> str | None:
    """The likely reason a writer that gives none (``cv2.imwrite`` returns False) failed in ``folder``."""
    try:
        if shutil.disk_usage(folder).free < (1 << 20):
            return os.strerror(errno.ENOSPC)
        if not os.access(folder, os.W_OK):
            return os.strerror(errno.EACCES)
    except OSError:
        pass
    return None


def temporaries(path: Path) -> list[Path]:
    """The temporary files gapmap's atomic writes of ``path`` leave beside it when killed (``.NAME.tmpPID``,
    ``.STEM.tmp.SUFFIX``)."""
    return [*path.parent.glob(f".{path.name}.tmp*"), path.with_name(f".{path.stem}.tmp{path.suffix}")]


def _write_json(path: Path, obj: dict) -> None:
    """``obj`` to ``path`` by a temporary file and a rename (a manifest is never half written)."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True), encoding="utf-8")
    os.replace(tmp, path)


_TILE = re.compile(r"\d+_\d+\.(jpe?g|png|webp)")
_RECORDED = re.compile(r"frame_\d+\.png")  # a live input's mapped frames (``OUT/frames``, `gapmap.io._sources`)


def _only_tiles(folder: Path) -> bool:
    """Whether ``folder`` holds only what a tiled mosaic writes: level folders (``0``, ``1``, ...) of
    ``<col>_<row>.<ext>`` tiles, or only what a live run records (``frame_000123.png``). Anything else in it (a
    user's file) keeps the whole folder."""
    try:
        if folder.name == "frames":
            return all(f.is_file() and not f.is_symlink() and _RECORDED.fullmatch(f.name) for f in folder.iterdir())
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
        own = e.filename is None and e.errno is None and str(e).startswith("cannot ")  # a writer's own line
        line = str(e) if own else f"{verb} {where}"
        why = e.strerror or (_why_unwritable(what) if what else None) or (None if own else str(e))
        raise GapmapError(f"{line}: {why}" if why else line) from None
    except sqlite3.Error as e:  # the match cache (a full disk shows up here first)
        raise GapmapError(f"cannot write the match cache{' in ' + what if what else ''}: {e}") from None


class OutputFolder:
    """An output folder opened for one run: checked, locked, its manifest written (see the module docstring).

    ``files``: the names (relative paths) this kind of run may write, what ``force`` may replace. ``keep``: names
    it also writes that ``force`` keeps (the match cache ``cache``): checked for links, removed by `restore` only
    from a folder the run found empty. ``claims``: the run claims each name before writing it (`claim`); without,
    every name of ``files`` is recorded at once. ``checked``: the caller has vetted the folder's contents
    (`command_folder`); only the lock and the manifest remain. ``fresh``: the folder was absent or empty.
    """

    def __init__(self, path: str | os.PathLike, kind: str, settings: dict, files: Iterable[str], *,
                 resume: bool = False, force: bool = False, checked: bool = False, keep: Iterable[str] = (),
                 claims: bool = False) -> None:
        self.path = out = Path(path)
        self.kind, self.settings, self.files, self.keep = kind, settings, list(files), list(keep)
        self._token: str | None = None
        self._aside = False  # the previous run's files are in ASIDE (force)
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
        if existed:
            refuse_symlinks(out, [MANIFEST, LOCK, ASIDE, *self.files, *self.keep])
        if any(p.name == ASIDE for p in entries):  # a --force run killed before its first checkpoint
            self._put_back(note_it=True)
            entries = [p for p in out.iterdir() if p.name != LOCK]
        self.fresh = not entries
        self.created = not existed
        manifest = (read_manifest(out) or _legacy_manifest(out, self.files)) if entries else None
        if manifest is not None:
            refuse_symlinks(out, manifest.get("files", []))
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
        # what gapmap wrote here: a resumed run's so far, nothing yet after force (or in a fresh folder)
        previous = [n for n in (manifest or {}).get("files", []) if _relative(n)] if resume else []
        self.written: list[str] = previous if claims else list(dict.fromkeys([*previous, *self.files]))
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
                    self._move_aside(manifest)
                self._write_manifest()
        except BaseException:
            self.restore()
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
            if not 0 <= pid < 2 ** 31:  # no process has such an id (os.kill would overflow)
                raise ValueError(pid)
        except FileNotFoundError:
            return False  # released meanwhile
        except (OSError, ValueError, KeyError, TypeError, OverflowError, AttributeError):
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
        """Drop the lock (only ours: a lock taken over by another run stays) and the previous run's files moved
        aside by ``force`` (this run's replace them)."""
        if self._aside:
            shutil.rmtree(self.path / ASIDE, ignore_errors=True)
            self._aside = False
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
    def _inside(self, name: str) -> Path | None:
        """``path/name`` when it is a plain relative name with no symbolic link on the way (else None)."""
        return self.path / name if _relative(name) and symlink_on_the_way(self.path, name) is None else None

    def claim(self, *names: str) -> None:
        """Record ``names`` in the manifest before this run writes them (`refuse_symlinks` first). A name that
        already exists and is not gapmap's (a user's folder named like a tile pyramid) is not claimed: `force`
        and `restore` leave it alone."""
        refuse_symlinks(self.path, names)
        new = [n for n in names if n not in self.written and not (self.path / n).exists()]
        if new:
            self.written += new
            self._write_manifest()

    def settle(self) -> None:
        """Drop from the manifest the claimed names this run did not write after all (no tiles, say)."""
        gone = [n for n in self.written if not (self.path / n).exists()]
        if gone:
            self.written = [n for n in self.written if n not in gone]
            self._write_manifest()

    def _move_aside(self, manifest: dict) -> None:
        """``force``: move the files the manifest says gapmap wrote (never anything else) into ASIDE, the manifest
        last (a run killed meanwhile still has it)."""
        aside = self.path / ASIDE
        aside.mkdir(exist_ok=True)
        self._aside = True
        for name in manifest.get("files", []):
            p = self._inside(name)
            if p is None or not (p.is_file() or (p.is_dir() and _only_tiles(p))):
                continue  # outside the folder, absent, or a folder holding a user's file
            (aside / name).parent.mkdir(parents=True, exist_ok=True)
            os.replace(p, aside / name)
        if (self.path / MANIFEST).is_file():
            os.replace(self.path / MANIFEST, aside / MANIFEST)

    def _put_back(self, note_it: bool = False) -> None:
        """Move ASIDE's files back where a name is free (this run's win: a run killed after its checkpoint), the
        manifest too when this run wrote nothing yet; then remove ASIDE."""
        aside, out = self.path / ASIDE, self.path
        current = read_manifest(out)
        wrote = [n for n in (current or {}).get("files", []) if _relative(n) and (out / n).exists()]
        old = read_manifest(aside) if (aside / MANIFEST).is_file() else None
        for f in sorted(aside.rglob("*")):
            rel = f.relative_to(aside)
            dst = out / rel
            if rel.as_posix() == MANIFEST or f.is_dir() or dst.exists() or symlink_on_the_way(out, rel) is not None:
                continue
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.replace(f, dst)
        if old is not None and (current is None or not wrote):
            os.replace(aside / MANIFEST, out / MANIFEST)
        elif old is not None and current is not None:  # both runs' files are gapmap's now
            current["files"] = list(dict.fromkeys([*current.get("files", []), *old.get("files", [])]))
            _write_json(out / MANIFEST, current)
        shutil.rmtree(aside, ignore_errors=True)
        self._aside = False
        if note_it:
            note(f"put back in {out} the files of the run a killed --force run had moved aside")

    def _write_manifest(self) -> None:
        _write_json(self.path / MANIFEST, {"gapmap": _MANIFEST_VERSION, "kind": self.kind,
                                           "settings": self.settings, "files": self.written})

    def _remove_written(self, names: list[str]) -> None:
        """Remove ``names`` (this run's), their temporary files and the folders they leave empty."""
        for name in names:
            p = self._inside(name)
            if p is None:
                continue
            for q in [p, *temporaries(p)]:
                if q.is_symlink() or q.is_file():
                    q.unlink()
                elif q.is_dir() and (_only_tiles(q) or name in self.keep):
                    shutil.rmtree(q, ignore_errors=True)
            for parent in p.relative_to(self.path).parents[:-1]:
                with suppress(OSError):
                    (self.path / parent).rmdir()  # only when empty

    def restore(self) -> None:
        """After a run that produced nothing: remove only what this run wrote (a note the user put in the folder
        meanwhile stays), put a ``force`` run's predecessor back, and remove a folder this run created when it
        is empty again. A resumed run's folder is left as it is."""
        if self.fresh or self._aside:
            with suppress(OSError):
                self._remove_written([*self.written, *(self.keep if self.fresh else [])])
                if self._aside:
                    self._put_back()
                else:
                    (self.path / MANIFEST).unlink(missing_ok=True)
                for tmp in self.path.glob(f".{MANIFEST}.tmp*"):
                    tmp.unlink()
        self.release()
        if self.created:
            with suppress(OSError):
                self.path.rmdir()  # only when empty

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
