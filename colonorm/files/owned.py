"""Owned output folders (:class:`OwnedFolder`): locked for a command's lifetime, every file recorded in
``manifest.jsonl`` before it is written, and only what is recorded there replaced or removed.
"""

from __future__ import annotations

import datetime
import errno
import hashlib
import json
import os
import platform
import stat
import threading
from pathlib import Path

from colonorm.layout.codecs import loads_json
from colonorm.files.atomic import TEMP_TOKEN, _TMP, _os_error, atomic_write_bytes, file_mode


MANIFEST = "manifest.jsonl"
LOCK = ".colonorm.lock"
MANIFEST_FORMAT = "colonorm-lab manifest"
MANIFEST_VERSION = 1


class FolderError(ValueError):
    """An output folder cannot be used as asked (in use, holds files the command did not write, is an input)."""


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


class OwnedFolder:
    """An output folder written by one command at a time, which replaces or removes only what it wrote.

    ``with OwnedFolder(path, "simlab render") as folder:`` creates the folder if needed, takes its lock
    (:class:`FolderError` naming the holder's PID when another run has it), reads ``manifest.jsonl``
    and removes the temporaries of interrupted atomic writes of files it lists. Writes go through
    :meth:`write_bytes` / :meth:`write_many` / :meth:`append_text` / :meth:`claim`, which record the
    file in the manifest *before* writing it, so a crash between the two leaves a listed file, never an
    unlisted one; a failed write restores the previous record. Files written whole are recorded with
    their size and SHA-256; an appended log and a claimed file (written by a helper) get theirs when the
    folder is closed. :meth:`remove_owned` removes only files whose size and hash match the record.
    Files given to :meth:`protect` are not replaced when their bytes are none that were recorded for them.
    Nested paths (``a/b.png``) are allowed; a sub-folder that another command owns is recorded with
    :meth:`own_subfolder`.

    Folders this command created and in which it wrote nothing are removed again on exit (a failed run
    leaves no empty folders).
    """

    def __init__(self, path: str | Path, tool: str, keep_temporaries: bool = False):
        self.path = Path(path).absolute()
        self._keep_temporaries = keep_temporaries
        self.replace_changed = False
        """Whether :meth:`write_many` may replace a :meth:`protect` ed file whose bytes are none that were recorded
        for it (a user's edit; a command's ``--overwrite``)."""
        self._protected: dict[str, str] = {}
        self._written: dict[str, set[tuple]] = {}
        self._stale: list[Path] = []
        self.tool = tool
        self.entries: dict[str, dict] = {}
        self._fd: int | None = None
        self._created: list[Path] = []
        self._wrote = False
        self._unsealed: set[str] = set()
        self._mutex = threading.Lock()
        self._manifest_tool: str | None = None
        self._tokens: set[str] = set()
        self.interrupted_writes: set[str] = set()
        """Files whose write a kill interrupted (their temporaries were removed when the folder was opened, or by
        :meth:`remove_temporaries` when the folder was made with ``keep_temporaries``: the caller keeps the proof of
        the interrupted write until it has acted on it)."""

    # -- opening and closing -------------------------------------------------------------------------

    def __enter__(self) -> "OwnedFolder":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> "OwnedFolder":
        """Create (if needed) and lock the folder, read its manifest; a no-op when already open."""
        if self._fd is not None:
            return self
        if self.path.exists() and not self.path.is_dir():
            raise FolderError(f"out: {self.path} exists and is not a folder")
        if not self.path.exists():
            missing = [self.path] + [p for p in self.path.parents if not p.exists()]
            parent = self.path.parents[len(missing) - 1]
            if not os.access(parent, os.W_OK | os.X_OK):
                raise FolderError(f"out: cannot create {self.path} ({parent} is not writable)")
            for d in reversed(missing):
                try:
                    d.mkdir()
                    self._created.append(d)
                except FileExistsError:
                    pass
                except OSError as e:
                    self._remove_created()
                    raise FolderError(f"out: cannot create {self.path} ({e.strerror or e})") from None
        if not os.access(self.path, os.W_OK | os.X_OK):
            raise FolderError(f"out: {self.path} is not writable")
        try:
            self._lock()
        except BaseException:
            self._remove_created()
            raise
        try:
            self._read_manifest()
            self._remove_stale_temporaries()
        except BaseException:
            self.close()
            raise
        return self

    def _lock(self) -> None:
        import fcntl

        lock_path = self.path / LOCK
        for _ in range(10):
            self.refuse_link(LOCK)
            try:  # O_NOFOLLOW: a symbolic link planted at the lock's name is never followed (nor created through)
                fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, file_mode())
                writable = True
            except PermissionError:  # a lock file another user left: locking needs only read access
                fd, writable = self._open_nofollow(lock_path, os.O_RDONLY | os.O_NONBLOCK), False
            except OSError as e:
                self._refuse_open_error(lock_path, e)
            try:
                self._refuse_not_plain(fd, lock_path)
            except BaseException:
                os.close(fd)
                raise
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                holder = ""
                try:
                    holder = os.pread(fd, 512, 0).decode(errors="replace").strip()
                except OSError:
                    pass
                os.close(fd)
                if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise FolderError(f"out: {self.path} is in use by another run ({holder or 'a process holding ' + LOCK}); "
                                      "wait for it to finish or choose another folder") from None
                raise FolderError(f"out: cannot lock {self.path} ({e.strerror or e}: the file system may not support "
                                  "flock); choose a folder on a local disk") from None
            try:  # the lock file may have been removed (and made anew) by its last holder meanwhile
                same = os.fstat(fd).st_ino == os.lstat(lock_path).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        else:
            raise FolderError(f"out: cannot lock {self.path} (its lock file keeps changing)")
        if writable:
            stamp = (f"pid {os.getpid()} on {platform.node()}, {self.tool}, since "
                     f"{datetime.datetime.now().isoformat(timespec='seconds')}")
            os.ftruncate(fd, 0)
            os.pwrite(fd, stamp.encode(), 0)
        self._fd = fd

    # -- symbolic links -------------------------------------------------------------------------------

    def refuse_link(self, name: str) -> None:
        """:class:`FolderError` when ``name`` (relative to the folder) or a folder on its way is a symbolic
        link: nothing is opened, written or removed through one."""
        p = self.path
        for part in Path(name).parts:
            p = p / part
            if p.is_symlink():
                what = "bookkeeping file" if name in (LOCK, MANIFEST) else "file" if p == self.path / name else "folder"
                raise FolderError(f"out: {p} is a symbolic link; refusing to follow it (this {what} must be a plain "
                                  f"{'folder' if what == 'folder' else 'file'} inside {self.path}: remove the link by hand)")

    def _open_nofollow(self, path: Path, flags: int, mode: int = 0o666) -> int:
        try:
            return os.open(path, flags | os.O_NOFOLLOW, mode)
        except OSError as e:
            self._refuse_open_error(path, e)

    def _refuse_open_error(self, path: Path, e: OSError):
        if e.errno == errno.ELOOP or path.is_symlink():
            raise FolderError(f"out: {path} is a symbolic link; refusing to follow it (remove the link by hand)") from None
        raise _os_error(path, e) from None

    @staticmethod
    def _refuse_not_plain(fd: int, path: Path) -> None:
        """A bookkeeping file must be a plain file with one name (a hard link would let a write reach a file
        outside the folder)."""
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise FolderError(f"out: {path} is not a plain file; remove it by hand")
        if st.st_nlink > 1:
            raise FolderError(f"out: {path} has {st.st_nlink} names (a hard link to a file elsewhere); refusing to "
                              "write it: remove it by hand")

    def close(self) -> None:
        if self._fd is None:
            return
        try:
            if self._unsealed:
                self._seal()
        finally:
            try:
                if self._created and not self._wrote:
                    for name in (MANIFEST, LOCK):
                        try:
                            (self.path / name).unlink()
                        except FileNotFoundError:
                            pass
                else:
                    try:
                        (self.path / LOCK).unlink()
                    except OSError:
                        pass
            finally:
                os.close(self._fd)  # releases the lock
                self._fd = None
                if not self._wrote:
                    self._remove_created()

    def _remove_created(self) -> None:
        """Remove the folders this command created (deepest first) that are empty."""
        for d in reversed(self._created):
            try:
                d.rmdir()
            except OSError:
                break
        self._created = []

    def _require_open(self) -> None:
        if self._fd is None:
            raise RuntimeError(f"{self.path}: OwnedFolder used outside its 'with' block")

    # -- the manifest --------------------------------------------------------------------------------

    @staticmethod
    def _bad_name(name) -> bool:
        if not isinstance(name, str) or not name or "\\" in name:
            return True
        p = Path(name)
        return p.is_absolute() or ".." in p.parts or name in (MANIFEST, LOCK) or p.as_posix() != name or name.startswith("./")

    def _read_manifest(self) -> None:
        path = self.path / MANIFEST
        self.entries = {}
        self._written = {}
        self._tokens = set()
        self.refuse_link(MANIFEST)
        if not path.exists():
            return
        fd = self._open_nofollow(path, os.O_RDONLY | os.O_NONBLOCK)
        try:
            self._refuse_not_plain(fd, path)
            with os.fdopen(fd, "rb") as f:
                fd = None
                raw = f.read()
        finally:
            if fd is not None:
                os.close(fd)
        try:
            raw = raw.decode()
            lines = raw.splitlines()
            if len(lines) == 1 and not raw.endswith("\n") and raw.startswith('{"format": "' + MANIFEST_FORMAT):
                return  # the very first record was cut short: nothing was written after it
            head = loads_json(lines[0]) if lines else None
        except (OSError, ValueError) as e:  # UnicodeDecodeError, not JSON, nested too deeply
            why = e.reason if isinstance(e, UnicodeDecodeError) else e.strerror if isinstance(e, OSError) else str(e)
            raise FolderError(f"out: {path} is not a readable manifest ({why}); this folder's files cannot be "
                              "told apart from a user's: choose another folder") from None
        if not isinstance(head, dict) or head.get("format") != MANIFEST_FORMAT:
            raise FolderError(f"out: {path} is not a colonorm-lab manifest; choose another folder")
        if head.get("version") != MANIFEST_VERSION:
            raise FolderError(f"out: {path} has manifest version {head.get('version')!r}, this colonorm-lab reads "
                              f"{MANIFEST_VERSION}; choose another folder")
        self._manifest_tool = head.get("tool")
        for k, line in enumerate(lines[1:]):
            try:
                rec = loads_json(line)
            except ValueError:
                if k == len(lines) - 2:
                    break  # the last record was cut short by a crash: its file was never written
                raise FolderError(f"out: {path}: line {k + 2} is not JSON; choose another folder") from None
            if isinstance(rec, dict) and set(rec) == {"temporaries"} and isinstance(rec["temporaries"], str):
                self._tokens.add(rec["temporaries"])  # a run that wrote here: its temporaries may be removed
                continue
            if not isinstance(rec, dict) or self._bad_name(rec.get("path")):
                raise FolderError(f"out: {path}: line {k + 2} is not a manifest record of a file inside the folder; "
                                  "choose another folder")
            if rec.get("removed"):
                self.entries.pop(rec["path"], None)
                self._written.pop(rec["path"], None)
            else:
                self.entries[rec["path"]] = {k2: v for k2, v in rec.items() if k2 != "path"}
                self._remember(rec["path"], rec)

    @property
    def manifest_tool(self) -> str | None:
        """The command that started this folder's manifest (None: no manifest yet)."""
        return self._manifest_tool

    def _append_records(self, records: list[dict]) -> None:
        path = self.path / MANIFEST
        head = {"format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "tool": self._manifest_tool or self.tool,
                "note": "files written by colonorm-lab commands into this folder; only these are ever replaced or removed"}
        if TEMP_TOKEN not in self._tokens:  # recorded before the first temporary of this process exists
            records = [{"temporaries": TEMP_TOKEN}] + records
        self.refuse_link(MANIFEST)
        fd = self._open_nofollow(path, os.O_RDWR | os.O_CREAT | os.O_NONBLOCK, file_mode())
        try:
            self._refuse_not_plain(fd, path)
        except BaseException:
            os.close(fd)
            raise
        try:
            with os.fdopen(fd, "r+b") as f:
                end = f.seek(0, os.SEEK_END)
                if end:  # drop a record cut short by a crash (or a full disk) before appending
                    f.seek(end - 1)
                    if f.read(1) != b"\n":
                        start = max(0, end - 65536)
                        f.seek(start)
                        cut = f.read().rfind(b"\n")
                        end = start + cut + 1 if cut >= 0 else 0
                        f.truncate(end)
                    f.seek(end)
                if end == 0:  # a new manifest (or one whose first line was cut short)
                    self._manifest_tool = head["tool"]
                    records = [head] + records
                f.write("".join(json.dumps(r) + "\n" for r in records).encode())
                f.flush()
                os.fsync(f.fileno())
        except OSError as e:
            raise _os_error(path, e) from None
        self._tokens.add(TEMP_TOKEN)
        self._wrote = True

    def _register(self, items: dict[str, dict]) -> None:
        for name in items:
            if self._bad_name(name):
                raise ValueError(f"{self.path}: cannot record {name!r} (expected a relative path inside the folder)")
        self._append_records([{"path": n, **e} for n, e in items.items()])
        self.entries.update(items)
        for n, e in items.items():
            self._remember(n, e)

    def _remember(self, name: str, rec: dict) -> None:
        """Keep every (size, SHA-256) recorded for ``name`` since it was last removed: a write killed after its
        record and before its rename leaves the bytes of an earlier record, which are this tool's all the same."""
        if "sha256" in rec and "size" in rec:
            self._written.setdefault(name, set()).add((rec["size"], rec["sha256"]))

    def changed(self, name: str) -> bool:
        """True when ``name`` is a file written whole by a recorded run (not an appended log, a claimed file or a
        sub-folder) and its bytes are none that were recorded for it: someone else edited it."""
        e = self.entries.get(name)
        p = self.path / name
        if not e or "sha256" not in e or e.get("log") or e.get("claimed") or p.is_symlink() or not p.is_file():
            return False
        known = self._written.get(name, set())
        try:
            size = p.stat().st_size
            return not any(size == n for n, _ in known) or (size, file_sha256(p)) not in known
        except OSError:
            return False

    def refuse_changed(self, names, hint: str = "move it away first") -> None:
        """:class:`FolderError` naming the first of ``names`` that :meth:`changed` (``hint``: what the user can do)."""
        for name in names:
            if self.changed(name):
                raise FolderError(f"out: {self.path / name} changed since {self.manifest_tool or self.tool} wrote it; "
                                  f"refusing to replace it ({hint})")

    def _seal(self) -> None:
        """Record size and SHA-256 of the appended logs and claimed files as they are now."""
        recs = {}
        for name in sorted(self._unsealed):
            p = self.path / name
            if name in self.entries and p.is_file():
                recs[name] = {**{k: v for k, v in self.entries[name].items() if k not in ("size", "sha256")},
                              "size": p.stat().st_size, "sha256": file_sha256(p)}
        self._unsealed.clear()
        if recs:
            with self._mutex:
                self._register(recs)

    # -- writing -------------------------------------------------------------------------------------

    def _check_writable(self, name: str) -> Path:
        target = self.path / name
        self.refuse_link(name)
        if target.exists() and name not in self.entries:
            raise FolderError(f"out: {target} exists and was not written by {self.tool}; refusing to replace it")
        return target

    def protect(self, names, hint: str) -> None:
        """Keep the user's edits of ``names`` (files a rerun writes anew, such as a config or an index): each that
        :meth:`changed` is refused now and at every later write (``hint``: what the user can do), unless
        ``replace_changed``. Other files (frames a resume renders again when they no longer verify) are not checked."""
        self._protected.update({n: hint for n in names})
        for n in names:
            self._check_replaceable(n)

    def _check_replaceable(self, name: str) -> None:
        if name in self._protected and not self.replace_changed:
            self.refuse_changed([name], self._protected[name])

    def write_many(self, files: dict[str, bytes]) -> None:
        """Record, then atomically write, each ``name -> bytes`` (names relative to the folder)."""
        self._require_open()
        with self._mutex:
            targets = {n: self._check_writable(n) for n in files}
            for n in files:
                self._check_replaceable(n)
            before = {n: self.entries.get(n) for n in files}
            self._register({n: {"size": len(d), "sha256": sha256(d)} for n, d in files.items()})
        done = set()
        try:
            for n, d in files.items():
                targets[n].parent.mkdir(parents=True, exist_ok=True)
                atomic_write_bytes(targets[n], d)
                done.add(n)
        except BaseException:
            restore = [{"path": n, **before[n]} if before[n] is not None else {"path": n, "removed": True}
                       for n in files if n not in done]
            with self._mutex:
                try:
                    self._append_records(restore)  # the files not written keep their earlier record
                except OSError:
                    pass
                for r in restore:
                    if r.get("removed"):
                        self.entries.pop(r["path"], None)
                    else:
                        self.entries[r["path"]] = {k: v for k, v in r.items() if k != "path"}
            raise

    def write_bytes(self, name: str, data: bytes) -> None:
        self.write_many({name: data})

    def write_text(self, name: str, text: str) -> None:
        self.write_many({name: text.encode()})

    def append_text(self, name: str, text: str) -> None:
        """Append to a log file (its size and hash are recorded when the folder is closed)."""
        self._require_open()
        with self._mutex:
            target = self._check_writable(name)
            if not self.entries.get(name, {}).get("log"):
                self._register({name: {**self.entries.get(name, {}), "log": True}})
            self._unsealed.add(name)
        fd = self._open_nofollow(target, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NONBLOCK, file_mode())
        try:
            self._refuse_not_plain(fd, target)
            with os.fdopen(fd, "a") as f:
                fd = None
                f.write(text)
        except OSError as e:
            raise _os_error(target, e) from None
        finally:
            if fd is not None:
                os.close(fd)

    def claim(self, path: str | Path) -> Path:
        """Record a file that a helper will write itself (by its own atomic write) at ``path``: absolute
        inside the folder, or relative to the folder. Returns the absolute path; its size and hash are
        recorded when the folder is closed."""
        self._require_open()
        p = Path(path)
        try:
            name = (p.relative_to(self.path) if p.is_absolute() else p).as_posix()
        except ValueError:
            raise ValueError(f"{p}: not inside the output folder {self.path}") from None
        with self._mutex:
            target = self._check_writable(name)
            if name not in self.entries:
                self._register({name: {"claimed": True}})
            self._unsealed.add(name)
        target.parent.mkdir(parents=True, exist_ok=True)
        return target

    def own_subfolder(self, name: str, tool: str) -> Path:
        """Record ``name`` as a sub-folder written by ``tool`` (which keeps its own manifest there)."""
        self._require_open()
        with self._mutex:
            self.refuse_link(name)
            if (self.path / name).exists() and self.entries.get(name) != {"folder": tool}:
                raise FolderError(f"out: {self.path / name} exists and is not {tool}'s folder recorded by {self.tool}; "
                                  "refusing to use it")
            if self.entries.get(name) != {"folder": tool}:
                self._register({name: {"folder": tool}})
        return self.path / name

    # -- checking and removing -----------------------------------------------------------------------

    def owns(self, name: str) -> bool:
        return name in self.entries

    def verified(self, name: str) -> bool:
        """True when ``name`` exists with the size and SHA-256 the manifest recorded for it."""
        e = self.entries.get(name)
        p = self.path / name
        if not e or "sha256" not in e or not p.is_file():
            return False
        try:
            self.refuse_link(name)
        except FolderError:
            return False
        try:
            return p.stat().st_size == e["size"] and file_sha256(p) == e["sha256"]
        except OSError:
            return False

    def foreign(self) -> list[str]:
        """Paths in the folder (recursively) that the manifest does not list, sorted."""
        owned_dirs = {n for n, e in self.entries.items() if "folder" in e}
        stale = set(self._stale)  # temporaries of this tool's interrupted writes, kept until removed
        out = []
        for root, dirs, files in os.walk(self.path):
            rel_root = Path(root).relative_to(self.path)
            keep = []
            for d in sorted(dirs):
                rel = (rel_root / d).as_posix()
                if rel in owned_dirs and not (Path(root) / d).is_symlink():
                    continue
                if not any(n.startswith(rel + "/") for n in self.entries) or (Path(root) / d).is_symlink():
                    out.append(rel + "/")
                    continue
                keep.append(d)
            dirs[:] = keep
            for f in files:
                rel = (rel_root / f).as_posix()
                if rel in (MANIFEST, LOCK) and rel_root == Path("."):
                    continue
                if (rel not in self.entries or (Path(root) / f).is_symlink()) and Path(root) / f not in stale:
                    out.append(rel)
        return sorted(out)

    def refuse_foreign(self, hint: str = "choose an empty folder") -> None:
        """:class:`FolderError` when the folder holds anything this command's manifest does not list."""
        foreign = self.foreign()
        if foreign:
            shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
            why = "" if (self.path / MANIFEST).exists() else (f" (no {MANIFEST}: written by hand, by another program, "
                                                                "or by a colonorm-lab version before manifests)")
            raise FolderError(f"out: {self.path} holds files {self.tool} did not write{why}: {shown}; {hint}")

    def remove_owned(self, unsealed: bool = False) -> int:
        """Remove every file the manifest lists whose size and SHA-256 still match the record (and owned
        sub-folders' files, by their own manifests); returns how many were removed. When any listed file
        was changed since it was written, nothing is removed (:class:`FolderError` lists them).

        ``unsealed``: a file recorded as an appended log or a claimed file but never given its size and hash (the
        run that wrote it was killed before it closed the folder) counts as that run's interrupted output and is
        removed too; without it, such a file counts as changed."""
        self._require_open()
        if self._unsealed:
            self._seal()
        with self._mutex:
            def kept(n, e):
                return unsealed and "sha256" not in e and (e.get("log") or e.get("claimed"))

            changed = [n for n, e in self.entries.items() if "folder" not in e and (self.path / n).exists()
                       and not self.verified(n) and not kept(n, e)]
            if changed:
                shown = ", ".join(sorted(changed)[:3]) + (f" and {len(changed) - 3} more" if len(changed) > 3 else "")
                raise FolderError(f"out: {self.path}: {shown} changed since {self.manifest_tool or self.tool} wrote "
                                  f"{'them' if len(changed) > 1 else 'it'}; nothing was removed (move or delete "
                                  f"{'them' if len(changed) > 1 else 'it'} by hand first)")
            removed = 0
            for name, e in sorted(self.entries.items(), key=lambda kv: -len(kv[0])):
                p = self.path / name
                if "folder" in e:
                    if p.is_dir() and not p.is_symlink():
                        with OwnedFolder(p, e["folder"]) as sub:
                            removed += sub.remove_owned()
                            sub._wrote = False
                            sub._created = [sub.path]  # emptied of its files: removed when nothing else is left
                elif p.is_file():
                    p.unlink()
                    removed += 1
            gone = list(self.entries)
            if gone:
                self._append_records([{"path": n, "removed": True} for n in gone])
            self.entries.clear()
            self._written.clear()
            for d in sorted({str(Path(n).parent) for n in gone if "/" in n}, key=len, reverse=True):
                try:
                    (self.path / d).rmdir()
                except OSError:
                    pass
        return removed

    def _remove_stale_temporaries(self) -> None:
        """Find the ``.NAME.<token>XXXXXXXX.tmp`` files left by killed atomic writes of files the manifest lists,
        made by a run whose token (:data:`TEMP_TOKEN`) the manifest recorded, and remove them (unless
        ``keep_temporaries``: then :meth:`remove_temporaries` does)."""
        for root, _, files in os.walk(self.path):
            rel_root = Path(root).relative_to(self.path)
            for f in files:
                m = _TMP.match(f)
                if not m:
                    continue
                target = (rel_root / m["target"]).as_posix()
                if m["token"] not in self._tokens or (Path(root) / f).is_symlink():
                    continue  # not made by a run recorded here: a user's file that looks like a temporary
                if target in self.entries or (rel_root == Path(".") and m["target"] == MANIFEST):
                    self._stale.append(Path(root) / f)
                    self.interrupted_writes.add(target)
        if not self._keep_temporaries:
            self.remove_temporaries()

    def remove_temporaries(self) -> None:
        """Remove the temporaries of interrupted writes found when the folder was opened."""
        for p in self._stale:
            try:
                os.unlink(p)
            except FileNotFoundError:
                pass
        self._stale = []
