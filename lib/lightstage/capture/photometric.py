"""Photometric-stereo image sets as captures: the Seitz course layout and DiLiGenT's.

A photometric-stereo set is one camera, one image per light, the light directions, and usually
a subject mask. Such sets are taken (or treated) as **orthographic**: their frame has x right,
y up and z toward the camera, with image row 0 at the top. :func:`import_set` makes that frame
the stage frame, so the camera sits on +Z looking toward -Z, image x is stage +X and image y
(down) is stage -Y, and normals computed from the capture come out in the set's own frame, at
the images' own size.

Two layouts are recognised (:func:`find_set`):

* **Seitz** (University of Washington course data, ``psmImages``): ``lights.txt`` (the count,
  then one direction per line), a listing ``<name>.txt`` (the count, then one image path per
  light, then optionally the mask), images such as ``<name>/<name>.0.tga`` and
  ``<name>/<name>.mask.tga``. Listing paths are relative to the listing's folder; leading
  folders that do not exist there (the original ``psmImages/``) are dropped.
* **DiLiGenT** (Shi et al. 2016): a folder with ``filenames.txt`` (one image name per line),
  ``light_directions.txt`` (one direction per line), optionally ``light_intensities.txt``
  (per-light RGB), ``mask.png`` and ground-truth normals (``Normal_gt.mat``, ``normal.txt`` or
  ``Normal_gt.png``), 16-bit PNG images.

Radiometry: a set cannot say what its pixel values mean in absolute units, so the import keeps
them as they are (integer codes normalised to [0, 1], times ``scale``); the images are taken to
be linear (DiLiGenT's 16-bit PNGs are; Seitz's 8-bit TGAs presumably close to it). DiLiGenT's
per-light intensities go to ``lights.intensity``, which ingest divides out.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lightstage.capture import manifest as capture
from lightstage.core import imageio, writer
from lightstage.core.camera import Camera
from lightstage.core.errors import LightstageError
from lightstage.core.log import get_logger, progress
from lightstage.core.sphere import normalize

log = get_logger(__name__)

#: Width of the images in metres in the stage frame: it fixes K's pixels per metre. A
#: photometric-stereo set has no scale; 0.1 m is about the size of the objects in such sets.
DEFAULT_IMAGE_WIDTH_M = 0.1
#: Where an orthographic camera stands on +Z (metres); only the depth of points changes with it.
CAMERA_DISTANCE_M = 1.0
DEFAULT_CAMERA = "front"
#: A mask pixel at or above this share of full scale is subject.
MASK_LEVEL = 0.5
LAYOUTS = ("seitz", "diligent")


class PhotometricSetError(LightstageError):
    """A photometric-stereo set that cannot be read: a missing listing, a count mismatch, an
    unreadable image or one of the wrong size."""


@dataclass
class PhotometricSet:
    """A photometric-stereo set as found on disk, before import.

    name:        the set's name (``buddha``, the DiLiGenT folder's name).
    layout:      ``seitz`` or ``diligent``.
    images:      one image per light, in light order.
    directions:  ``(n, 3)`` unit light directions in the set's frame (x right, y up, z toward the
                 camera), which becomes the stage frame.
    intensity:   ``(n, 3)`` per-light RGB output (DiLiGenT), or None.
    mask:        the subject mask image, or None.
    normals:     a ground-truth normal file (``Normal_gt.mat``, ``normal.txt``, ``Normal_gt.png``),
                 or None.
    sources:     the text files that describe the set (listing, lights), for the log and errors.
    """

    name: str
    layout: str
    images: list[Path]
    directions: np.ndarray
    intensity: np.ndarray | None = None
    mask: Path | None = None
    normals: Path | None = None
    sources: dict[str, Path] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.images)


# --- finding and reading a set ---------------------------------------------------------------

def find_set(path, name: str | None = None) -> PhotometricSet:
    """Recognise the layout at ``path`` and read the set's description (no pixels yet).

    ``path`` may be:

    * a DiLiGenT object folder (it holds ``filenames.txt``);
    * a Seitz listing file (``.../buddha.txt``);
    * a Seitz set folder (``.../seitz/buddha``) whose parent holds ``lights.txt`` and
      ``buddha.txt``;
    * a folder holding ``lights.txt`` and listings (``.../seitz``): with one listing it is used,
      with several ``name`` picks one (``buddha``).
    """
    path = Path(path)
    if path.is_file():
        if path.suffix.lower() == ".txt" and path.name != "lights.txt":
            return read_seitz(path)
        raise PhotometricSetError(path, "not a photometric-stereo set: give its folder, or a "
                                  "Seitz listing such as buddha.txt")
    if not path.is_dir():
        raise PhotometricSetError(path, "photometric-stereo set not found")
    if (path / "filenames.txt").is_file():
        return read_diligent(path)
    if (path / "lights.txt").is_file():
        listings = _seitz_listings(path)
        if name is not None:
            wanted = path / f"{name}.txt"
            if not wanted.is_file():
                raise PhotometricSetError(wanted, f"listing of set {name!r} missing (sets here: "
                                          f"{', '.join(p.stem for p in listings) or 'none'})")
            return read_seitz(wanted)
        if len(listings) == 1:
            return read_seitz(listings[0])
        if not listings:
            raise PhotometricSetError(path, "has lights.txt but no listing (<name>.txt whose "
                                      "first line is the image count)")
        raise PhotometricSetError(path, f"holds several sets ({', '.join(p.stem for p in listings)}); "
                                  "pick one with --set NAME or give the set's folder")
    parent_listing = path.parent / f"{path.name}.txt"
    if (path.parent / "lights.txt").is_file():
        if parent_listing.is_file():
            return read_seitz(parent_listing)
        raise PhotometricSetError(parent_listing, f"listing of set folder {path.name!r} missing "
                                  "(expected beside lights.txt)")
    raise PhotometricSetError(path, "not a photometric-stereo set: expected filenames.txt "
                              "(DiLiGenT), or lights.txt and a listing such as buddha.txt here "
                              "or in the parent folder (Seitz)")


def _seitz_listings(folder: Path) -> list[Path]:
    """Text files beside ``lights.txt`` whose first line is a count: the sets' listings."""
    found = []
    for p in sorted(folder.glob("*.txt")):
        if p.name == "lights.txt":
            continue
        try:
            first = p.read_text(encoding="utf-8", errors="replace").split(None, 1)
        except OSError:
            continue
        if first and first[0].isdigit():
            found.append(p)
    return found


def read_seitz(listing) -> PhotometricSet:
    """A Seitz-layout set from its listing ``<name>.txt`` (with ``lights.txt`` beside it)."""
    listing = Path(listing)
    if not listing.is_file():
        raise PhotometricSetError(listing, "listing missing")
    lights_path = listing.parent / "lights.txt"
    directions = read_directions(lights_path)
    lines = _lines(listing)
    if not lines:
        raise PhotometricSetError(listing, "listing is empty")
    try:
        count = int(lines[0][1])
    except ValueError:
        raise PhotometricSetError(listing, f"line {lines[0][0]}: expected the image count, "
                                  f"found {lines[0][1]!r}") from None
    entries = lines[1:]
    if len(entries) not in (count, count + 1):
        raise PhotometricSetError(listing, f"says {count} images but lists {len(entries)} "
                                  f"entries; expected {count} images, then optionally the mask")
    images = [_resolve_listed(listing, n, e) for n, e in entries[:count]]
    mask = _resolve_listed(listing, *entries[count]) if len(entries) > count else None
    if mask is None:
        for ext in (".tga", ".png"):
            guess = images[0].parent / f"{listing.stem}.mask{ext}" if images else None
            if guess is not None and guess.is_file():
                mask = guess
                break
    if len(directions) != count:
        raise PhotometricSetError(lights_path, f"has {len(directions)} light directions but "
                                  f"{listing.name} lists {count} images")
    return PhotometricSet(listing.stem, "seitz", images, directions, None, mask, None,
                          {"listing": listing, "lights": lights_path})


def _resolve_listed(listing: Path, line_no: int, entry: str) -> Path:
    """A listing entry as a file: relative to the listing's folder, dropping leading folders
    that are not there (``psmImages/buddha/buddha.0.tga`` -> ``buddha/buddha.0.tga``)."""
    parts = Path(entry.replace("\\", "/")).parts
    if Path(entry).is_absolute():
        if Path(entry).is_file():
            return Path(entry)
        parts = parts[1:]
    for k in range(len(parts)):
        candidate = listing.parent.joinpath(*parts[k:])
        if candidate.is_file():
            return candidate
    raise PhotometricSetError(listing, f"line {line_no}: image {entry!r} not found under "
                              f"{listing.parent} (leading folders dropped in turn)")


def read_diligent(folder) -> PhotometricSet:
    """A DiLiGenT-layout set from its object folder (``.../ballPNG``)."""
    folder = Path(folder)
    names_path = folder / "filenames.txt"
    if not names_path.is_file():
        raise PhotometricSetError(names_path, "listing missing")
    names = [e for _, e in _lines(names_path)]
    if not names:
        raise PhotometricSetError(names_path, "lists no images")
    images = []
    for line_no, entry in _lines(names_path):
        p = folder / entry
        if not p.is_file():
            raise PhotometricSetError(names_path, f"line {line_no}: image {entry!r} not found "
                                      f"in {folder}")
        images.append(p)
    dir_path = folder / "light_directions.txt"
    directions = read_directions(dir_path)
    if len(directions) != len(images):
        raise PhotometricSetError(dir_path, f"has {len(directions)} light directions but "
                                  f"filenames.txt lists {len(images)} images")
    intensity = None
    int_path = folder / "light_intensities.txt"
    if int_path.is_file():
        intensity = _read_rows(int_path, 3)
        if len(intensity) != len(images):
            raise PhotometricSetError(int_path, f"has {len(intensity)} rows but filenames.txt "
                                      f"lists {len(images)} images")
        if not np.all(np.isfinite(intensity)) or np.any(intensity <= 0):
            raise PhotometricSetError(int_path, "light intensities must be finite and positive")
    mask = folder / "mask.png" if (folder / "mask.png").is_file() else None
    normals = None
    for gt in ("Normal_gt.mat", "normal.txt", "Normal_gt.png"):
        if (folder / gt).is_file():
            normals = folder / gt
            break
    sources = {"listing": names_path, "lights": dir_path}
    if intensity is not None:
        sources["intensity"] = int_path
    return PhotometricSet(folder.name, "diligent", images, directions, intensity, mask, normals,
                          sources)


def read_directions(path) -> np.ndarray:
    """Unit light directions ``(n, 3)`` from a lights file.

    Accepted: a Seitz ``lights.txt`` (the count, then one direction per line), a DiLiGenT
    ``light_directions.txt`` (one direction per line), or a JSON file with ``"directions"``
    (what ``lightstage calibrate-lights`` writes, or a capture manifest's ``lights``). Each
    direction is normalised; a zero, NaN or duplicate direction is an error.
    """
    path = Path(path)
    if not path.is_file():
        raise PhotometricSetError(path, "light directions missing")
    if path.suffix.lower() == ".json":
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise PhotometricSetError(path, f"not valid JSON: {e}") from None
        if isinstance(doc, dict) and isinstance(doc.get("lights"), dict):
            doc = doc["lights"]
        raw = doc.get("directions") if isinstance(doc, dict) else None
        try:
            d = np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError):
            d = np.zeros((0,))
        if d.ndim != 2 or d.shape[1] != 3 or len(d) == 0:
            raise PhotometricSetError(path, "needs 'directions': a list of [x, y, z]")
        rows = d
    else:
        lines = _lines(path)
        count = None
        if lines and len(lines[0][1].split()) == 1:
            try:
                count = int(lines[0][1])
            except ValueError:
                raise PhotometricSetError(path, f"line {lines[0][0]}: expected a count or "
                                          f"three numbers, found {lines[0][1]!r}") from None
            lines = lines[1:]
        rows = _parse_rows(path, lines, 3)
        if count is not None and count != len(rows):
            raise PhotometricSetError(path, f"says {count} lights but holds {len(rows)} directions")
    if len(rows) == 0:
        raise PhotometricSetError(path, "holds no light directions")
    norms = np.linalg.norm(rows, axis=1)
    bad = np.flatnonzero(~np.isfinite(norms) | (norms < 1e-6))
    if len(bad):
        raise PhotometricSetError(path, f"light direction {bad[0]} is degenerate "
                                  f"({rows[bad[0]].tolist()})")
    directions = rows / norms[:, None]
    if np.any(np.abs(norms - 1) > 1e-2):
        log.info("%s: light directions normalised (|d| from %.3f to %.3f)", path, norms.min(),
                 norms.max())
    from scipy.spatial import cKDTree
    pairs = cKDTree(directions).query_pairs(1e-6, output_type="ndarray")
    if len(pairs):
        i, j = sorted(int(k) for k in pairs[0])
        raise PhotometricSetError(path, f"light directions {i} and {j} are the same")
    return directions


def _lines(path: Path) -> list[tuple[int, str]]:
    """Non-empty, non-comment lines of a text file with their 1-based numbers."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise PhotometricSetError(path, f"cannot read: {e.strerror}") from None
    out = []
    for k, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if line and not line.startswith("#"):
            out.append((k, line))
    return out


def _parse_rows(path: Path, lines, cols: int) -> np.ndarray:
    rows = []
    for line_no, line in lines:
        parts = line.replace(",", " ").split()
        try:
            values = [float(p) for p in parts]
        except ValueError:
            raise PhotometricSetError(path, f"line {line_no}: not numbers: {line!r}") from None
        if len(values) != cols:
            raise PhotometricSetError(path, f"line {line_no}: {len(values)} values, expected {cols}")
        rows.append(values)
    return np.asarray(rows, dtype=np.float64).reshape(-1, cols)


def _read_rows(path: Path, cols: int) -> np.ndarray:
    return _parse_rows(path, _lines(path), cols)


# --- the camera ------------------------------------------------------------------------------

def orthographic_camera(width: int, height: int, name: str = DEFAULT_CAMERA,
                        image_width_m: float = DEFAULT_IMAGE_WIDTH_M) -> Camera:
    """The set's camera in the stage frame: orthographic, on +Z looking toward -Z.

    Camera x is stage +X, camera y (image down) is stage -Y, camera z (forward) is stage -Z, so
    ``world_to_camera``'s rotation is ``diag(1, -1, -1)``. ``K``'s fx = fy = ``width /
    image_width_m`` pixels per metre and the principal point is the image centre
    ``((W - 1) / 2, (H - 1) / 2)``: pixel ``(u, v)`` sees the stage point
    ``x = (u - cx) / fx``, ``y = -(v - cy) / fy``.
    """
    if image_width_m <= 0:
        raise ValueError("image_width_m must be positive")
    pixels_per_metre = width / image_width_m
    return Camera.look_at(name, (0.0, 0.0, CAMERA_DISTANCE_M), (0.0, 0.0, 0.0), width, height,
                          pixels_per_metre, up=(0.0, 1.0, 0.0), projection="orthographic")


# --- reading pixels --------------------------------------------------------------------------

def read_set_image(path: Path, size: tuple[int, int] | None, what: str = "image"
                   ) -> tuple[np.ndarray, bool]:
    """Pixels ``float32 (H, W, 3)`` of one image of a set (grey repeated to RGB, alpha dropped),
    checked for size ``(W, H)`` and finite values; and whether the file holds integer codes."""
    info = imageio.image_info(path, PhotometricSetError)
    if size is not None and (info.width, info.height) != tuple(size):
        raise PhotometricSetError(path, f"{what} is {info.width}x{info.height}; the set's images "
                                  f"are {size[0]}x{size[1]}")
    if info.channels not in (1, 2, 3, 4):
        raise PhotometricSetError(path, f"{what} has {info.channels} channels")
    pixels, info = imageio.read_image(path, PhotometricSetError)
    if pixels.shape[2] == 2:          # grey + alpha
        pixels = pixels[..., :1]
    pixels = np.repeat(pixels, 3, axis=2) if pixels.shape[2] == 1 else pixels[..., :3]
    if not np.all(np.isfinite(pixels)):
        raise PhotometricSetError(path, f"{what} has NaN or Inf pixels")
    return np.ascontiguousarray(pixels, dtype=np.float32), info.format.startswith(("uint", "int"))


def read_mask(path: Path, size: tuple[int, int]) -> np.ndarray:
    """The subject mask ``bool (H, W)``: pixels at or above half of full scale in any channel."""
    pixels, _ = read_set_image(path, size, "mask")
    return np.any(pixels >= MASK_LEVEL, axis=-1)


def read_normals(path: Path, size: tuple[int, int]) -> np.ndarray:
    """Ground-truth normals ``float32 (H, W, 3)`` in the set's frame (x right, y up, z toward
    the camera), unit length where known and zero elsewhere.

    ``Normal_gt.mat``: the MATLAB array ``Normal_gt`` (H, W, 3). ``normal.txt``: H * W rows of
    ``x y z`` in row-major pixel order. ``Normal_gt.png``: a picture of the normals, code
    ``c`` in [0, 1] per channel read as ``2 c - 1`` (quantised: about 0.5 degrees at 8 bits).
    """
    width, height = size
    suffix = path.suffix.lower()
    if suffix == ".mat":
        from scipy.io import loadmat
        try:
            data = loadmat(path)
        except Exception as e:  # scipy raises several types for bad files
            raise PhotometricSetError(path, f"cannot read MATLAB file: {e}") from None
        keys = [k for k in data if not k.startswith("__")]
        key = "Normal_gt" if "Normal_gt" in data else (keys[0] if len(keys) == 1 else None)
        if key is None:
            raise PhotometricSetError(path, f"no 'Normal_gt' array (has {', '.join(keys)})")
        n = np.asarray(data[key], dtype=np.float64)
    elif suffix == ".txt":
        rows = _read_rows(path, 3)
        if len(rows) != width * height:
            raise PhotometricSetError(path, f"has {len(rows)} normals; the images have "
                                      f"{width}x{height} = {width * height} pixels")
        n = rows.reshape(height, width, 3)
    else:
        codes, _ = read_set_image(path, size, "normal map")
        n = 2.0 * codes.astype(np.float64) - 1.0
        n[np.all(codes == 0, axis=-1)] = 0.0   # black = no normal
    if n.shape != (height, width, 3):
        raise PhotometricSetError(path, f"normal array is {'x'.join(map(str, n.shape))}; "
                                  f"expected {height}x{width}x3")
    n = np.where(np.isfinite(n), n, 0.0)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    known = norm > 0.5
    return np.where(known, n / np.maximum(norm, 1e-12), 0.0).astype(np.float32)


# --- import ----------------------------------------------------------------------------------

def import_set(pset: PhotometricSet, out, *, camera: str = DEFAULT_CAMERA,
               image_width_m: float = DEFAULT_IMAGE_WIDTH_M, scale: float = 1.0,
               directions: np.ndarray | None = None, copy_frames: bool = False,
               subject: str | None = None) -> Path:
    """Write ``pset`` as a capture at ``out`` (replaced atomically) and return ``out``.

    pset:           the set (:func:`find_set`).
    out:            the capture directory to write.
    camera:         the camera's name (its folder in the capture).
    image_width_m:  how wide the image is in the stage frame, metres; fixes K (pixels per metre).
    scale:          factor applied to every pixel value (EXR frames only): the set's values in
                    [0, 1] are kept as they are by default, since a set cannot say what
                    irradiance its lights delivered.
    directions:     light directions to use instead of the set's own, in the same frame: an
                    ``(n, 3)`` array or a lights file (:func:`read_directions`: what
                    ``lightstage calibrate-lights`` writes, a ``lights.txt``, ...).
    copy_frames:    copy the original image files in as frames (``encoding: linear``), keeping
                    their integer codes so that ingest can detect clipping, instead of writing
                    float EXR frames.
    subject:        the manifest's free-text subject (default: the set's name and layout).

    Frames are ``<camera>/<light:04d>.exr`` (float, linear), the mask ``<camera>/mask.png``,
    ground-truth normals (when the set has them) ``truth/<camera>/normal.exr`` with
    ``truth/<camera>/mask.exr``. The capture is validated with :func:`lightstage.capture.manifest.load`
    before it replaces ``out``.
    """
    out = Path(out)
    n = len(pset)
    inputs = [*pset.images, pset.mask, pset.normals, *pset.sources.values(),
              directions if isinstance(directions, (str, os.PathLike)) else None]
    writer.check_output(out, inputs=inputs, kind=capture.OUTPUT_KIND)     # before any work
    lights_file = None
    if directions is None:
        directions = pset.directions
    elif isinstance(directions, (str, os.PathLike)):
        lights_file = Path(directions)
        directions = read_directions(lights_file)
    directions = np.asarray(directions, dtype=np.float64)
    if directions.shape != (n, 3):
        raise PhotometricSetError(lights_file, f"{len(directions)} light directions given for "
                                  f"the {n} images of set {pset.name!r}")
    directions = normalize(directions)
    if scale <= 0 or not np.isfinite(scale):
        raise PhotometricSetError(None, f"scale {scale} must be positive")
    if copy_frames and scale != 1.0:
        raise PhotometricSetError(None, "scale needs EXR frames (copied frames keep their codes)")
    first = imageio.image_info(pset.images[0], PhotometricSetError)
    size = (first.width, first.height)
    cam = orthographic_camera(*size, name=camera, image_width_m=image_width_m)
    ext = None
    if copy_frames:
        exts = {p.suffix.lower() for p in pset.images}
        if len(exts) != 1:
            raise PhotometricSetError(pset.images[0], f"images mix formats ({', '.join(sorted(exts))}); "
                                      "copy_frames needs one")
        ext = exts.pop()
    mask = read_mask(pset.mask, size) if pset.mask is not None else None
    if mask is not None and not mask.any():
        raise PhotometricSetError(pset.mask, "mask is empty (no pixel at or above half scale)")

    with writer.folder_output(out, inputs=inputs, kind=capture.OUTPUT_KIND,
                              format_version=capture.VERSION) as tmp:
        (tmp / camera).mkdir()
        clipped = []
        for i, src in enumerate(progress(pset.images, desc=f"import {pset.name}", unit="frame")):
            pixels, is_integer = read_set_image(src, size)
            if is_integer:
                region = mask if mask is not None else np.ones(pixels.shape[:2], bool)
                share = float(np.any(pixels >= capture.SATURATION_LEVEL, axis=-1)[region].mean())
                if share > capture.SATURATION_WARN_FRACTION:
                    clipped.append((i, share))
            if copy_frames:
                shutil.copyfile(src, tmp / camera / f"{i:04d}{ext}")
            else:
                imageio.write_image(tmp / camera / f"{i:04d}.exr", pixels * np.float32(scale))
        for i, share in clipped:
            log.warning("%s: clipped over %.1f%% of the %s", pset.images[i], 100 * share,
                        "mask" if mask is not None else "image")
        if mask is not None:
            imageio.write_png(tmp / camera / "mask.png", mask.astype(np.float32))
        if pset.normals is not None:
            normals = read_normals(pset.normals, size)
            known = np.linalg.norm(normals, axis=-1) > 0
            if mask is not None:
                known &= mask
                normals = normals * known[..., None]
            (tmp / "truth" / camera).mkdir(parents=True)
            imageio.write_image(tmp / "truth" / camera / "normal.exr", normals)
            imageio.write_image(tmp / "truth" / camera / "mask.exr", known.astype(np.float32))
        entry = cam.to_dict()
        entry["encoding"] = "linear"
        manifest = {
            "format": capture.FORMAT, "version": capture.VERSION,
            "subject": subject or f"{pset.name} ({pset.layout} photometric-stereo set)",
            "projection": "orthographic",
            "lights": {"directions": directions.tolist()},
            "cameras": [entry],
            "frames": "{camera}/{light:04d}" + (ext or ".exr"),
            "x-photometric-stereo": {
                "layout": pset.layout, "name": pset.name,
                "images": [str(p) for p in pset.images],
                "mask": None if pset.mask is None else str(pset.mask),
                "normals": None if pset.normals is None else str(pset.normals),
                "lights": str(lights_file or pset.sources.get("lights", "")),
                "image_width_m": image_width_m, "scale": scale,
                "frame": "stage = set frame: x right, y up, z toward the camera; image row 0 at "
                         "the top; orthographic view along -Z",
            },
        }
        if pset.intensity is not None:
            manifest["lights"]["intensity"] = pset.intensity.tolist()
        (tmp / capture.MANIFEST).write_text(json.dumps(manifest, indent=1))
        capture.load(tmp).check_frames_exist()
    log.info("wrote capture %s: %s set %r, %d lights, %dx%d orthographic (%.4g px/m)", out,
             pset.layout, pset.name, n, size[0], size[1], cam.K[0, 0])
    return out
