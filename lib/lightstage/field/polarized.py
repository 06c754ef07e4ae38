"""Specular and diffuse reflection separated by polarisers (the paper's fig. 9 and section 5).

"Light which reflects specularly off the skin will maintain the polarization of the incident
light; however, light which emerges from below the surface will have been depolarized"
(section 4.1). With a linear polariser on every light and one on the camera:

- **cross-polarised** pass (camera polariser across the light's): the specular reflection is
  blocked, and half of the depolarised diffuse light passes: ``cross = D / 2``;
- **parallel-polarised** pass (polarisers aligned): the specular reflection passes whole and
  again half of the diffuse light: ``parallel = D / 2 + S`` ("half the diffusely reflected
  light is blocked relative to the specularly reflected light", fig. 9(c)).

So ``D = 2 cross`` and ``S = parallel - cross`` (fig. 9(d): "difference of (c) and (b)"), per
pixel, light and channel, with no colour-space analysis. The model is the ideal one: perfect
polarisers, and the light's polarisation kept perpendicular to each plane of incidence (the
paper's footnote; on a full sphere of lights "one of the polarizers would have to rotate in a
non-trivial pattern", section 4.2), so that the specular part in the parallel pass is the same
``S`` as in an unpolarised capture. Both passes are in the capture's radiometric units (each
light delivers unit irradiance through its polariser), so ``D + S`` is the unpolarised frame.

A capture declares the passes in its manifest, ``"polarized": {"cross": PATTERN, "parallel":
PATTERN}``. :func:`ingest_polarized` (the plan's ``polarized`` step of ``lightstage ingest``
and ``lightstage pipeline``) decodes them with the camera's calibration (linearise, dark
frame, flat field, undistort, light intensity and colour) and stores ``D`` and ``S`` as
per-camera maps ``polarized_diffuse`` and ``polarized_specular``,
``(H, W, n_lights, 3)`` like the reflectance, unusable lights filled the same way.
:func:`separation` hands them to the analysis per tile instead of the colour-space separation.
"""

from __future__ import annotations

import dataclasses
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from lightstage.field import artifacts
from lightstage.capture.manifest import Capture, CameraSpec, ExposurePass
from lightstage.field.decode import FrameDecoder
from lightstage.field.store import ReflectanceField, Tile
from lightstage.core.log import get_logger, progress

log = get_logger(__name__)

#: Map names of the separated parts in a field.
MAP_DIFFUSE = "polarized_diffuse"
MAP_SPECULAR = "polarized_specular"


def separate(cross: np.ndarray, parallel: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(D, S)`` from a cross- and a parallel-polarised value of the same pixel and light:
    ``D = 2 cross``, ``S = parallel - cross`` (fig. 9; see the module docstring)."""
    cross = np.asarray(cross)
    return 2 * cross, np.asarray(parallel) - cross


def has_polarized(field: ReflectanceField, camera: str) -> bool:
    """Whether the field holds polarisation-separated parts for ``camera``."""
    return field.has_map(camera, MAP_DIFFUSE) and field.has_map(camera, MAP_SPECULAR)


def separation(field: ReflectanceField, camera: str, tile: Tile
               ) -> tuple[np.ndarray, np.ndarray]:
    """The polarisation-separated diffuse and specular parts of a tile, ``(D, S)`` each
    float32 ``(h, w, n_lights, 3)``: what the analysis uses in place of the colour-space
    separation of section 4.2 when :func:`has_polarized` is true. ``S`` is RGB (white after
    ingest, up to noise); the analysis takes its coefficient along the light's chromaticity,
    ``S . s`` (:func:`lightstage.analysis.tile.analyze_polarized_tile`)."""
    return (field.read_map(camera, MAP_DIFFUSE, tile), field.read_map(camera, MAP_SPECULAR, tile))


# --- ingest ----------------------------------------------------------------------------------

def ingest_polarized(cap: Capture, spec: CameraSpec, field: ReflectanceField,
                     scratch_dir, threads: int = 1) -> None:
    """Decode one camera's cross- and parallel-polarised passes into the field's
    ``polarized_diffuse`` and ``polarized_specular`` maps (after the camera's reflectance is
    in the field: its valid lights say which to fill), through a scratch file in
    ``scratch_dir``."""
    if not cap.polarized:
        return
    name = spec.name
    cam = field.camera(name)
    n, T = cap.n_lights, field.tile
    decoders = {kind: FrameDecoder(dataclasses.replace(
        cap, exposures=[ExposurePass(0.0, cap.polarized[kind])]), spec)
        for kind in ("cross", "parallel")}
    n_ty, n_tx = -(-cam.height // T), -(-cam.width // T)
    scratch_path = Path(scratch_dir) / f".{name}.polarized.scratch.npy"
    scratch_path.parent.mkdir(parents=True, exist_ok=True)
    # light-major, tiled: part (D, S), light, tile row, tile column, T, T, RGB
    scratch = np.lib.format.open_memmap(scratch_path, mode="w+", dtype=np.float32,
                                        shape=(2, n, n_ty, n_tx, T, T, 3))
    try:
        def decode(i):
            D, S = separate(decoders["cross"].frame(i), decoders["parallel"].frame(i))
            for part, img in enumerate((D, S)):
                padded = np.zeros((n_ty * T, n_tx * T, 3), np.float32)
                padded[:cam.height, :cam.width] = img
                scratch[part, i] = padded.reshape(n_ty, T, n_tx, T, 3).transpose(0, 2, 1, 3, 4)

        with ThreadPoolExecutor(max(1, threads)) as pool:
            list(progress(pool.map(decode, range(n)), total=n, desc=f"polarized {name}",
                          unit="frame"))
        fill = artifacts.fill_matrix(field.basis, field.valid(name))
        for key in (MAP_DIFFUSE, MAP_SPECULAR):
            field.create_map(name, key, channels=(n, 3), compress=False)
        for tile in field.tiles(name):
            h, w = tile.shape
            for part, key in enumerate((MAP_DIFFUSE, MAP_SPECULAR)):
                block = np.ascontiguousarray(scratch[part, :, tile.ty, tile.tx, :h, :w]
                                             .transpose(1, 2, 0, 3))
                field.write_map(name, key, tile, artifacts.apply_fill(block, fill))
        log.info("camera %s: polarised passes separated into %s and %s", name, MAP_DIFFUSE,
                 MAP_SPECULAR)
    finally:
        del scratch
        os.unlink(scratch_path)
