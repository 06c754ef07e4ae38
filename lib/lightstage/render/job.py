"""``lightstage render`` as a library: a stage, a camera, frames -> EXR and display images.

The scene reader (:mod:`.scene`) and the renderer (:mod:`.renderer`) stay separate, as in
Hydra: the job reads items at each frame's time (re-reading only what changed), hands them to
one renderer (which keeps its caches), and writes the results. The scene-linear colour space is
the face asset's (else ``Linear Rec.709 (sRGB)``); the display goes through OCIO with the
stage's ``colorConfiguration`` if it names one, else ``$OCIO``, else ``ocio://default``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lightstage.core import colour, imageio, writer
from lightstage.core.log import get_logger, progress
from lightstage.relight.lighting import exr_attributes
from lightstage.render.renderer import Renderer
from lightstage.render.scene import SceneReader

log = get_logger(__name__)


def frame_path(path: Path, frame: int | None) -> Path:
    """``OUT.exr`` for a still; ``OUT.0012.exr`` (or ``OUT.####.exr`` filled in) per frame."""
    if frame is None:
        return path
    name = path.name
    if "#" in name:
        width = name.count("#")
        return path.with_name(name.replace("#" * width, f"{frame:0{width}d}", 1))
    return path.with_name(f"{path.stem}.{frame:04d}{path.suffix}")


def stage_config(stage, ocio=None):
    """The OCIO config: ``ocio`` if given, else the stage's ``colorConfiguration``, else
    ``$OCIO``, else the built-in default."""
    if ocio:
        return colour.config(ocio)
    cfg = stage.GetMetadata("colorConfiguration") if stage.HasAuthoredMetadata(
        "colorConfiguration") else None
    if cfg and (cfg.resolvedPath or cfg.path):
        return colour.config(cfg.resolvedPath or cfg.path)
    return colour.config()


class RenderJob:
    """One stage rendered frame after frame by one renderer.

    stage_path:  the USD stage
    camera:      the camera prim (None: the render settings', else the first)
    resolution:  ``(W, H)`` (None: the render settings', else the camera's)
    ocio:        the OCIO config (see :func:`stage_config`)
    cache:       the render cache's folder (:mod:`lightstage.render.cache`; None: none)
    """

    def __init__(self, stage_path, camera: str | None = None, resolution=None, ocio=None,
                 cache=None):
        self.inputs = [stage_path]
        self.reader = SceneReader(stage_path)
        self.config = stage_config(self.reader.stage, ocio)
        self.reader.config = self.config
        self.renderer = Renderer(cache)
        self.camera_path = camera
        self.resolution = resolution
        # the faces' colour space is the working space: lights are read into it
        items = self.reader.items()
        self.color_space = (self.renderer.face(items.faces[0]).asset.color_space if items.faces
                            else colour.LINEAR_REC709)
        self.reader.set_working_space(self.color_space)

    def render(self, time=None):
        items = self.reader.items(time)
        camera = self.reader.camera(self.camera_path, time, self.resolution)
        return self.renderer.render(items, camera)

    def run(self, out: Path, display: Path | None = None, frames: tuple[int, int] | None = None,
            display_name=None, view=None, looks=None) -> list[Path]:
        """Render each frame to ``out`` (and ``display``); every file is checked before the
        first frame renders (never the stage itself, nor a file this tool did not write)."""
        times = [None] if frames is None else list(range(frames[0], frames[1] + 1))
        for t in times:
            for path in (out, display):
                if path is not None:
                    writer.check_file_output(frame_path(path, t), inputs=self.inputs)
        written = []
        space = self.color_space
        for t in progress(times, desc="render", unit="frame") if len(times) > 1 else times:
            result = self.render(t)
            rgba = np.concatenate([result.rgb, result.alpha[..., None]], axis=-1)
            path = frame_path(out, t)
            imageio.write_image(path, rgba, attributes=exr_attributes(space),
                                channel_names=["R", "G", "B", "A"], inputs=self.inputs)
            written.append(path)
            log.info("wrote %s (%dx%d, %d face texels%s)", path, rgba.shape[1], rgba.shape[0],
                     result.stats.get("texels", 0), "" if t is None else f", time {t}")
            if display is not None:
                png = frame_path(display, t)
                shown = colour.display_8bit(result.rgb, space, display_name, view, looks,
                                            config=self.config)
                imageio.write_png(png, shown / np.float32(255), inputs=self.inputs)
                written.append(png)
        return written
