"""Where an asset's files go on disk, and how a new version takes the place of the old.

An asset is the folder ``NAME/`` holding its root layer ``NAME/NAME.usd`` and every file
(:mod:`lightstage.asset.write` lists them), replaced as a whole: written into a hidden
sibling, then swapped into place in one step.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import shutil
import tempfile
from pathlib import Path

from lightstage.core.errors import AssetError
from lightstage.core.log import get_logger

log = get_logger(__name__)


def asset_root(path) -> Path:
    """The root layer of an asset given as its folder or its ``.usd`` (also as the
    ``NAME.usd`` beside the folder that ``lightstage publish --out NAME.usd`` made)."""
    path = Path(path)
    if path.is_dir():
        return path / f"{path.name}.usd"
    inside = path.with_suffix("") / path.name
    if not path.exists() and path.suffix and inside.is_file():
        return inside
    return path


RENAME_EXCHANGE = 2
_AT_FDCWD = -100


def exchange(a: Path, b: Path) -> bool:
    """Swap two paths atomically (Linux renameat2 RENAME_EXCHANGE); False if unsupported."""
    libc_name = ctypes.util.find_library("c")
    if not libc_name:
        return False
    libc = ctypes.CDLL(libc_name, use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.ENOTSUP, errno.EXDEV):
        return False
    raise OSError(err, os.strerror(err), os.fspath(b))


def swap_into_place(tmp: Path, out: Path) -> None:
    """Make ``tmp`` the asset ``out``; afterwards ``tmp`` holds the previous version (or is
    gone)."""
    if not out.exists():
        os.rename(tmp, out)
        return
    if exchange(tmp, out):
        return
    # no atomic exchange on this system: out is missing between these two renames
    aside = Path(tempfile.mkdtemp(prefix=f".{out.name}.publish-{os.getpid()}-", dir=out.parent))
    os.rmdir(aside)
    os.rename(out, aside)
    os.rename(tmp, out)
    os.rename(aside, tmp)


def share(folder: Path) -> None:
    """Give the asset the permissions of files made normally (the umask's), not the private
    ones of the temporary folder and files it was written through (mkdtemp, mkstemp)."""
    umask = os.umask(0)
    os.umask(umask)
    for p in [folder, *folder.rglob("*")]:
        if not p.is_symlink():
            os.chmod(p, (0o777 if p.is_dir() else 0o666) & ~umask)


def discard(tmp: Path) -> None:
    shutil.rmtree(tmp, ignore_errors=True)


def check_replaceable(out: Path) -> None:
    """Refuse to replace anything but an earlier version of the asset (or an empty folder)."""
    if not out.is_dir():
        raise AssetError(out, "exists and is not an asset folder; refusing to replace it")
    if any(out.iterdir()) and not (out / f"{out.name}.usd").is_file():
        raise AssetError(out, f"exists and is not a lightstage asset (no {out.name}.usd); "
                              "refusing to replace it")


def remove_stale_temporaries(out: Path) -> list[Path]:
    """Remove the hidden ``.<name>.publish-<pid>-*`` siblings of ``out`` left by publishes
    that were killed (their process is gone); returns what was removed."""
    removed = []
    for p in Path(out).parent.glob(f".{Path(out).name}.publish-*"):
        try:
            pid = int(p.name[len(f".{Path(out).name}.publish-"):].split("-", 1)[0])
        except ValueError:
            continue
        if pid == os.getpid() or _alive(pid):
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
        log.info("removed %s, left by an interrupted publish", p)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
