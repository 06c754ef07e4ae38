"""The analysis maps of a field as images: EXR maps and pictures like the paper's fig. 14.

Per camera, into ``DIR/<camera>/``:

- ``normal.exr`` (unit world-space normals, 3 channels), ``albedo.exr`` (diffuse albedo,
  scene-linear in the camera's colour space), ``specular.exr`` (the specular energy: the
  specular part under a uniform environment of radiance 1), ``roughness.exr`` (approximate
  Beckmann ``m``), ``alpha0.exr``, ``alpha1.exr`` (eq. 7), ``shadow_fraction.exr`` (the fraction
  of the valid lights in shadow), ``confidence.exr``; 0 outside the subject mask;
- ``normal.png`` (RGB = 0.5 + 0.5 n, fig. 14(b)), ``albedo.png`` (sRGB-encoded, fig. 14(c)),
  ``specular.png`` (specular energy scaled so its 99.5th percentile is 0.9, fig. 14(d)).

``DIR`` is one output (:func:`lightstage.core.writer.folder_output`, kind
:data:`OUTPUT_KIND`): written aside and swapped in whole, it may replace only maps this tool
wrote there before, never the field or a folder of the user's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lightstage.core import imageio, pictures, writer
from lightstage.field.store import ReflectanceField
from lightstage.core.log import get_logger

log = get_logger(__name__)

#: core.writer's marker kind of a folder of exported maps, and its layout's version.
OUTPUT_KIND = "analysis-maps"
OUTPUT_VERSION = 1

#: EXR maps written, and the field map each comes from.
EXR_MAPS = {"normal": "normal", "albedo": "albedo", "specular": "specular_energy",
            "roughness": "roughness", "alpha0": "alpha0", "alpha1": "alpha1",
            "confidence": "confidence"}


def shadow_fraction(field: ReflectanceField, camera: str) -> np.ndarray:
    """Fraction ``(H, W)`` of the camera's valid lights that the shadow map has in shadow
    (0 outside the subject mask)."""
    valid = field.valid(camera)
    cam = field.camera(camera)
    out = np.zeros((cam.height, cam.width), np.float32)
    n_valid = max(int(valid.sum()), 1)
    for tile in field.tiles(camera):
        lit = field.read_map(camera, "shadow", tile)
        frac = 1.0 - np.count_nonzero(lit[..., valid], axis=-1) / n_valid
        out[tile.y0:tile.y1, tile.x0:tile.x1] = frac
    return out * field.mask(camera)


def write_maps(field: ReflectanceField, out_dir, cameras=None) -> list[Path]:
    """Write the EXR maps and pictures of every analysed camera (or ``cameras``) under
    ``out_dir/<camera>/`` (replacing an earlier ``out_dir`` of ours whole). Returns the
    files written."""
    out_dir = Path(out_dir)
    with writer.folder_output(out_dir, inputs=[field.path], kind=OUTPUT_KIND,
                              format_version=OUTPUT_VERSION) as tmp:
        written = [out_dir / p.relative_to(tmp) for p in _write_cameras(field, tmp, cameras)]
    return written


def _write_cameras(field: ReflectanceField, out_dir: Path, cameras) -> list[Path]:
    written = []
    for name in (cameras or field.cameras):
        d = out_dir / name
        d.mkdir(parents=True)
        mask = field.mask(name)
        space = field.color_space(name)
        colour = {"oiio:ColorSpace": space, "colorSpace": space}
        maps = {}
        for file_key, key in EXR_MAPS.items():
            img = field.read_map(name, key).astype(np.float32)
            maps[file_key] = img
            attrs = colour if file_key in ("albedo", "specular") else None
            imageio.write_image(d / f"{file_key}.exr", img, attributes=attrs)
            written.append(d / f"{file_key}.exr")
        imageio.write_image(d / "shadow_fraction.exr", shadow_fraction(field, name))
        written.append(d / "shadow_fraction.exr")
        m = mask[..., None]
        normal_rgb = np.where(m, 0.5 + 0.5 * maps["normal"], 0.0)                 # fig. 14(b)
        imageio.write_png(d / "normal.png", normal_rgb)
        imageio.write_png(d / "albedo.png", pictures.srgb(maps["albedo"]) * m)      # fig. 14(c)
        energy = maps["specular"]
        scale = pictures.auto_scale([energy[mask]]) if mask.any() else 1.0
        imageio.write_png(d / "specular.png",
                          np.repeat((pictures.srgb(energy * scale) * mask)[..., None], 3, -1))
        written += [d / "normal.png", d / "albedo.png", d / "specular.png"]
        log.info("wrote %d maps of camera %s", 11, name)
    return written
