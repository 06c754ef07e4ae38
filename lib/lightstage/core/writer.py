"""One safe writer for every output: written aside, swapped in whole, never over what is not ours.

Every command's output (a field, a capture, a matte, an image, a CSV, the asset's data folder)
goes through this module, so the rules below hold for all of them. They are stated once here:

Refusal.  Before any work starts, :func:`check_output` refuses (:class:`OutputRefused`, exit 2,
    naming the path and why) an ``out`` that is one of the command's inputs, lies inside an
    input, or contains an input (a parent folder of it); and an ``out`` that exists but is not
    this tool's earlier output of the same kind (a user's folder or file, an unrelated file).
    Paths are compared resolved (symlinks, ``..``, relative paths). An absent ``out`` is fine;
    our own earlier output is fine (it will be replaced). There is no override: the user moves
    things away by hand.

Markers: how an output is recognised as ours.
    - A folder output holds ``.lightstage-output.json``:
      ``{"tool": "lightstage", "kind": "field", "format": 1, "lightstage": "0.1.0"}``
      (``kind`` e.g. ``field``, ``capture``, ``matte``, ``clothing-field``, ``asset-data``;
      ``format`` the output's own format version). No dates and no paths, so that two runs of
      the same work write the same bytes.
    - A single file carries the stamp inside itself, where its format has room for it:
      images (EXR, PNG, TIFF, JPEG through OpenImageIO) the header attribute
      ``Software = "lightstage <version>"`` (``core.imageio``'s writers add it to every image);
      JSON a top-level key ``"lightstage_output": {"tool": "lightstage", "lightstage": ...}``
      (:func:`json_stamp`); CSV a leading comment line ``# lightstage <version>``
      (:func:`csv_stamp`; our CSV readers skip ``#`` lines). Other formats pass their own
      recogniser (``ours=``), e.g. the asset's USD root layer its ``customLayerData``.

Writing aside.  :func:`folder_output` and :func:`file_output` yield a temporary beside ``out``
    (same folder, so the final step is a rename on one file system), named
    ``.NAME.lightstage-tmp-<random>`` (a file keeps ``NAME``'s extension after it, so that
    writers pick the right format). On success the temporary is swapped in with ONE atomic
    step: a folder by ``renameat2(RENAME_EXCHANGE)`` with the old output (which then sits at
    the temporary's name and is removed), or ``RENAME_NOREPLACE`` when there is none; a file by
    ``rename`` over the old one. Readers see the old output or the new one, never a mix. On an
    error or exception the temporary is removed; after a kill it stays until the next write.
    Outputs get the ordinary permissions (``0o777 & ~umask`` for folders, ``0o666 & ~umask``
    for files), not the private ones of ``mkdtemp``.

Temporaries and their lock.  Beside each temporary lies ``.NAME.lightstage-tmp-<random>.lock``,
    created BEFORE the temporary and removed AFTER it, holding its writer's host, process id
    and process start time, and ``flock``-ed by the writer while it lives. :func:`clean_stale`
    (run at the start of every write, in ``out``'s folder) removes a temporary whose lock is
    free (its process is gone) or that has no lock file at all; it never touches one whose lock
    is held. A file written inside a temporary (a capture's frames) needs neither: it goes
    with the temporary around it.

Updating in place.  A command that updates what it owns (``analyze`` adding maps to a field,
    the pipeline's work store) writes each piece aside and swaps it in: :func:`replace_piece`;
    it removes a superseded piece with :func:`remove_aside` (renamed to a temporary's name
    first, so that a kill never leaves half of it under its own name).

The stages each keep their format version beside their data (the field store's ``VERSION``,
the asset's); this module only records it in the folder marker.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import hashlib
import json
import os
import secrets
import shutil
import socket
from pathlib import Path
from typing import Callable, Iterable

import OpenImageIO as oiio

from lightstage import __version__
from lightstage.core.errors import LightstageError

TOOL = "lightstage"
MARKER = ".lightstage-output.json"
TMP_TAG = ".lightstage-tmp-"
LOCK_SUFFIX = ".lock"


class OutputRefused(LightstageError):
    """An output path this command may not write: an input, around an input, or not ours."""


# -- markers ----------------------------------------------------------------------------------
def folder_marker(kind: str, format_version: int) -> dict:
    """The contents of a folder output's ``.lightstage-output.json``."""
    return {"tool": TOOL, "kind": kind, "format": int(format_version), "lightstage": __version__}


def read_folder_marker(folder) -> dict | None:
    """A folder's marker, or None when it has none (or an unreadable one: then it is not ours)."""
    try:
        marker = json.loads((Path(folder) / MARKER).read_text())
    except (OSError, ValueError):
        return None
    return marker if isinstance(marker, dict) and marker.get("tool") == TOOL else None


def image_stamp() -> dict:
    """Header attributes that mark an image as written by this tool."""
    return {"Software": f"{TOOL} {__version__}"}


def json_stamp() -> dict:
    """The top-level JSON entry that marks a JSON file as written by this tool."""
    return {"lightstage_output": {"tool": TOOL, "lightstage": __version__}}


def csv_stamp() -> str:
    """The leading comment line (with its newline) that marks a CSV file as ours."""
    return f"# {TOOL} {__version__}\n"


_IMAGE_SUFFIXES = {".exr", ".png", ".tif", ".tiff", ".jpg", ".jpeg"}


def is_our_file(path) -> bool:
    """Whether a file carries this tool's stamp (by its format, from its extension)."""
    path = Path(path)
    suffix = path.suffix.lower()
    try:
        if suffix in _IMAGE_SUFFIXES:
            inp = oiio.ImageInput.open(os.fspath(path))
            if inp is None:
                oiio.geterror()
                return False
            try:
                return str(inp.spec().getattribute("Software") or "").startswith(TOOL + " ")
            finally:
                inp.close()
        if suffix == ".json":
            data = json.loads(path.read_text())
            return isinstance(data, dict) and \
                (data.get("lightstage_output") or {}).get("tool") == TOOL
        if suffix == ".csv":
            with open(path, encoding="utf-8", errors="replace") as f:
                return f.readline().startswith(f"# {TOOL} ")
    except (OSError, ValueError):
        return False
    return False


# -- refusal ----------------------------------------------------------------------------------
def _resolved(path) -> Path:
    return Path(os.path.abspath(Path(path).expanduser())).resolve()


def check_inputs(out, inputs: Iterable) -> Path:
    """Refuse an ``out`` that is an input, inside one, or contains one; returns ``out`` resolved."""
    target = _resolved(out)
    for given in inputs:
        if given is None:
            continue
        source = _resolved(given)
        if target == source:
            raise OutputRefused(out, f"is the command's input {given}; write the output "
                                "elsewhere")
        if source in target.parents:
            raise OutputRefused(out, f"lies inside the command's input {given}; write the "
                                "output elsewhere")
        if target in source.parents:
            raise OutputRefused(out, f"contains the command's input {given}; replacing it "
                                "would delete the input")
    return target


def check_output(out, *, inputs: Iterable = (), kind: str) -> Path:
    """Refuse a folder output ``out`` this command may not write (see the module's rules).

    Returns ``out`` resolved. Fine: absent, or a folder holding our marker of this ``kind``.
    """
    target = check_inputs(out, inputs)
    if not os.path.lexists(target):
        return target
    if not target.is_dir():
        raise OutputRefused(out, "exists and is a file, not a lightstage output folder; "
                            "move it away or choose another --out")
    marker = read_folder_marker(target)
    if marker is None:
        raise OutputRefused(out, f"exists and was not written by lightstage (no {MARKER}); "
                            "move it away or choose another --out")
    if marker.get("kind") != kind:
        raise OutputRefused(out, f"holds a lightstage {marker.get('kind')!r} output, not a "
                            f"{kind!r}; move it away or choose another --out")
    return target


def check_file_output(out, *, inputs: Iterable = (),
                      ours: Callable[[Path], bool] = is_our_file) -> Path:
    """Refuse a single-file output ``out`` that is an input (or around one), a folder, or an
    existing file without our stamp. Returns ``out`` resolved."""
    target = check_inputs(out, inputs)
    if not os.path.lexists(target):
        return target
    if target.is_dir():
        raise OutputRefused(out, "is a folder; name a file to write")
    if not ours(target):
        raise OutputRefused(out, "exists and was not written by lightstage (no lightstage "
                            "stamp in it); move it away or choose another --out")
    return target


# -- the atomic swap --------------------------------------------------------------------------
_AT_FDCWD = -100
_RENAME_NOREPLACE = 1
_RENAME_EXCHANGE = 2
_AT_SYMLINK_FOLLOW = 0x400
#: what renameat2 answers on a file system without its flags (e.g. NFS)
_UNSUPPORTED = (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP)
_libc = ctypes.CDLL(None, use_errno=True)


def _renameat2(src: Path, dst: Path, flags: int) -> None:
    if _libc.renameat2(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(dst), flags) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err), os.fspath(src), None, os.fspath(dst))


def _link_open_file(fd: int, path: Path) -> None:
    """Give an unnamed (``O_TMPFILE``) open file the name ``path`` (``linkat`` through /proc)."""
    if _libc.linkat(_AT_FDCWD, f"/proc/self/fd/{fd}".encode(), _AT_FDCWD, os.fsencode(path),
                    _AT_SYMLINK_FOLLOW) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err), os.fspath(path))


def exchange(a, b) -> None:
    """Swap two existing paths in one atomic step (Linux ``renameat2(RENAME_EXCHANGE)``)."""
    _renameat2(Path(a), Path(b), _RENAME_EXCHANGE)


def move_new(src, dst) -> None:
    """Rename ``src`` to ``dst``, failing (``FileExistsError``) if ``dst`` exists (atomically
    checked where the file system has ``RENAME_NOREPLACE``; NFS has not)."""
    try:
        _renameat2(Path(src), Path(dst), _RENAME_NOREPLACE)
    except OSError as e:
        if e.errno not in _UNSUPPORTED:
            raise
        if os.path.lexists(dst):
            raise FileExistsError(errno.EEXIST, "exists", os.fspath(dst)) from None
        os.rename(src, dst)


def _swap_in(tmp: Path, out: Path) -> bool:
    """Put ``tmp`` at ``out`` in one step; True when an old ``out`` now sits at ``tmp``.

    Where the file system cannot exchange (NFS), two renames: for a moment ``out`` is
    missing, the old output then sitting at ``tmp``'s name + ``.old`` (a temporary's name:
    removed by :func:`clean_stale` if the writer dies there)."""
    if not os.path.lexists(out):
        move_new(tmp, out)
        return False
    try:
        exchange(tmp, out)
    except OSError as e:
        if e.errno not in _UNSUPPORTED:
            raise
        aside = tmp.with_name(tmp.name + ".old")
        os.rename(out, aside)
        os.rename(tmp, out)
        os.rename(aside, tmp)
    return True


# -- temporaries and their locks --------------------------------------------------------------
def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _process_start(pid: int) -> str | None:
    """A process's start time (clock ticks after boot, from /proc), to tell reused pids apart."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]


def _unnamed_file(folder: Path) -> int | None:
    """An unnamed file in ``folder`` (``O_TMPFILE``), or None where the file system has none."""
    try:
        fd = os.open(folder, os.O_TMPFILE | os.O_RDWR, 0o666)
    except OSError as e:
        if e.errno in (errno.EOPNOTSUPP, errno.EISDIR, errno.EINVAL):
            return None
        raise
    os.fchmod(fd, 0o666 & ~_umask())
    return fd


def _own(fd: int) -> None:
    """Lock a temporary's lock file and write its writer into it: host, pid, start time."""
    fcntl.flock(fd, fcntl.LOCK_EX)
    pid = os.getpid()
    os.write(fd, json.dumps({"tool": TOOL, "host": socket.gethostname(), "pid": pid,
                             "start": _process_start(pid)}).encode())


class _Temporary:
    """A temporary path ``token[suffix]`` beside ``out`` and its lock file ``token.lock``.

    Inside another temporary (a frame of a capture being written) a file needs no lock of its
    own: if its writer dies, the enclosing temporary, and it with it, is stale."""

    def __init__(self, out: Path, suffix: str = ""):
        if TMP_TAG in os.fspath(out.parent):
            self.fd = self.lock_path = None
            self.path = out.parent / f".{out.name}{TMP_TAG}{secrets.token_hex(4)}{suffix}"
            return
        clean_stale(out.parent)
        # the lock is made unnamed (O_TMPFILE), locked, filled, and only then linked under its
        # name, so that no other writer's clean_stale ever finds it unlocked while we live;
        # where the file system has no O_TMPFILE (NFS) it is created under its name instead
        fd = _unnamed_file(out.parent)
        try:
            if fd is not None:
                _own(fd)
            while True:
                token = out.parent / f".{out.name}{TMP_TAG}{secrets.token_hex(4)}"
                lock_path = token.with_name(token.name + LOCK_SUFFIX)
                try:
                    if fd is None:
                        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o666)
                        _own(fd)
                    else:
                        _link_open_file(fd, lock_path)
                except FileExistsError:
                    continue
                break
        except BaseException:
            if fd is not None:
                os.close(fd)
            raise
        self.fd = fd
        self.lock_path = lock_path
        self.path = token.with_name(token.name + suffix)

    def remove(self) -> None:
        """Remove the temporary (file or folder), then its lock."""
        _remove(self.path)
        self.release()

    def release(self) -> None:
        """Remove the lock (the temporary is gone or has become the output)."""
        if self.fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.lock_path)
        os.close(self.fd)
        self.fd = None


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)


def _lock_is_free(lock_path: Path) -> tuple[bool, int | None]:
    """Try to take a temporary's lock: (free, fd holding it) — (False, None) while it is held."""
    try:
        fd = os.open(lock_path, os.O_RDWR)
    except FileNotFoundError:
        return True, None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        os.close(fd)
        if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
            return False, None
        raise
    return True, fd


def clean_stale(parent) -> list[Path]:
    """Remove the temporaries in ``parent`` left by writers that are gone; returns them.

    A temporary is stale when its lock file is free (the writer died: a kill releases its lock)
    or missing; one whose lock is held belongs to a live writer and is left alone.
    """
    parent = Path(parent)
    try:
        names = [e.name for e in os.scandir(parent) if TMP_TAG in e.name]
    except FileNotFoundError:
        return []
    tokens = {}
    for name in names:
        if not name.startswith("."):
            continue
        head, _, rest = name.partition(TMP_TAG)
        tokens.setdefault(head + TMP_TAG + rest[:8], []).append(name)
    removed = []
    for token, members in tokens.items():
        lock_path = parent / (token + LOCK_SUFFIX)
        free, fd = _lock_is_free(lock_path)
        if not free:
            continue
        try:
            for name in members:
                if name != lock_path.name:
                    _remove(parent / name)
                    removed.append(parent / name)
            with contextlib.suppress(FileNotFoundError):
                os.unlink(lock_path)
        finally:
            if fd is not None:
                os.close(fd)
    return removed


def remove_aside(path) -> None:
    """Remove a file or folder this command owns (e.g. an output's superseded part) so that a
    kill midway never leaves half of it under its own name: it is renamed to a temporary name
    first (with no lock, so the next :func:`clean_stale` there removes what a kill left)."""
    path = Path(path)
    while True:
        aside = path.with_name(f".{path.name}{TMP_TAG}{secrets.token_hex(4)}")
        try:
            move_new(path, aside)
        except FileExistsError:
            continue
        break
    _remove(aside)


# -- the writers ------------------------------------------------------------------------------
def _finish(temporary: _Temporary, out: Path, recheck: Callable[[], object]) -> None:
    """Swap a finished temporary in (after checking ``out`` once more), drop the old output."""
    recheck()                          # something may have appeared at ``out`` meanwhile
    if _swap_in(temporary.path, out):
        temporary.remove()             # the old output, now at the temporary's name
    else:
        temporary.release()


class FolderOutput:
    """A folder output being written aside (see the module's rules); make one with
    :func:`folder_output`.

    ``path`` is the temporary folder to fill. :meth:`commit` writes the marker and swaps the
    folder in at ``out`` (returns ``out``); :meth:`discard` removes it. As a context manager it
    yields ``path``, commits on success and discards on an exception.
    """

    def __init__(self, out, *, inputs: Iterable = (), kind: str, format_version: int):
        self._given = out
        self._inputs = list(inputs)
        self.kind = kind
        self.format_version = int(format_version)
        self.out = check_output(out, inputs=self._inputs, kind=kind)
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self._temporary = _Temporary(self.out)
        try:
            os.mkdir(self._temporary.path, 0o777)    # the umask applies, as to any folder
        except BaseException:
            self._temporary.release()
            raise
        self.path = self._temporary.path

    def commit(self) -> Path:
        try:
            (self.path / MARKER).write_text(json.dumps(folder_marker(self.kind,
                                                                     self.format_version)))
            _finish(self._temporary, self.out,
                    lambda: check_output(self._given, inputs=self._inputs, kind=self.kind))
        except BaseException:
            self.discard()
            raise
        return self.out

    def discard(self) -> None:
        self._temporary.remove()

    def __enter__(self) -> Path:
        return self.path

    def __exit__(self, kind, value, traceback) -> None:
        if kind is None:
            self.commit()
        else:
            self.discard()


def folder_output(out, *, inputs: Iterable = (), kind: str, format_version: int) -> FolderOutput:
    """Start writing a folder output ``out`` aside: ``with folder_output(...) as tmp:`` fill
    ``tmp``; on success it gets its marker and is swapped in at ``out`` atomically (the old one
    removed), on an exception removed. ``out`` is checked (:func:`check_output`) before
    anything is written, and once more just before the swap.
    """
    return FolderOutput(out, inputs=inputs, kind=kind, format_version=format_version)


@contextlib.contextmanager
def file_output(out, *, inputs: Iterable = (), ours: Callable[[Path], bool] = is_our_file):
    """Write one file aside; yields the temporary path (``out``'s extension kept) to write.

    ``out`` may replace an existing file only if ``ours(out)`` (our stamp inside it) and never
    an input. The writer must stamp the file (images get it from ``core.imageio``; JSON and
    CSV from :func:`json_stamp`, :func:`csv_stamp`). The file gets the umask's permissions.
    """
    inputs = list(inputs)
    out_resolved = check_file_output(out, inputs=inputs, ours=ours)
    out_resolved.parent.mkdir(parents=True, exist_ok=True)
    temporary = _Temporary(out_resolved, out_resolved.suffix)
    try:
        yield temporary.path
        os.chmod(temporary.path, 0o666 & ~_umask())
        check_file_output(out, inputs=inputs, ours=ours)
        os.replace(temporary.path, out_resolved)
    except BaseException:
        temporary.remove()
        raise
    temporary.release()


@contextlib.contextmanager
def replace_piece(piece):
    """Replace one piece (a file or a sub-folder) of an output this command owns and updates
    in place (e.g. a field's ``<camera>/maps/<name>``): yields a temporary path beside
    ``piece``, not yet created, for the caller to write (a file or a folder); on success it is
    swapped in atomically and the old piece removed, on failure removed.

    The caller owns the folder around ``piece`` (it checked it when it opened it); no marker
    is written or needed inside it.
    """
    piece = Path(os.path.abspath(piece))
    piece.parent.mkdir(parents=True, exist_ok=True)
    temporary = _Temporary(piece, piece.suffix)
    try:
        yield temporary.path
        if temporary.path.is_file():
            os.chmod(temporary.path, 0o666 & ~_umask())
        _finish(temporary, piece, lambda: None)
    except BaseException:
        temporary.remove()
        raise


def file_sha256(path) -> str:
    """The sha256 of a file's bytes, read in 4 MiB blocks (the checksum the field's and the
    asset's integrity records keep)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()
