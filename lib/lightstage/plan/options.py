"""The plan's options: one object for every step, whichever executor runs them.

:class:`PlanOptions` holds the settings of ingest, analysis and publish. Each field says, in
its metadata, which commands take it (``stages``), its flag and its help, so that the command
line (``lightstage ingest``, ``analyze``, ``publish`` and ``pipeline``, through
``lightstage_tools.plan_args``) is generated from this one table and the in-process commands
and the Dask pipeline cannot take different options.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, fields
from pathlib import Path

from lightstage.analysis.field_analysis import SEPARATIONS
from lightstage.analysis.functions import AnalysisOptions
from lightstage.core import brdf, imageio
from lightstage.core.errors import LightstageError
from lightstage.field.store import DEFAULT_TILE
from lightstage.texture import compress

INGEST, ANALYZE, PUBLISH = "ingest", "analyze", "publish"
#: The plan's stages in data order: each is one command's slice of the plan.
STAGES = (INGEST, ANALYZE, PUBLISH)


def _option(default, stages, help, flag=None, **argparse):
    return field(default=default, metadata={"stages": stages, "help": help, "flag": flag,
                                            "argparse": argparse})


@dataclass
class PlanOptions:
    """Every setting of the plan's steps (see each field's help)."""

    # ingest
    tile: int = _option(DEFAULT_TILE, (INGEST,), "pixel tile size of the field",
                        type=int)
    detect_artifacts: bool = _option(True, (INGEST,), "do not look for lens flare and the phi "
                                     "bar (only the declared lights)", flag="--no-detect")
    lights_file: Path | None = _option(None, (INGEST,), "JSON of lights the operator marks "
                                       "unusable or usable per camera; their choice wins "
                                       "(see docs/artifacts.md)", type=Path)
    threads: int = _option(max(1, min(4, os.cpu_count() or 1)), (INGEST,),
                           "frame-decoding threads per task", type=int)
    batch: int = _option(64, (INGEST,), "lights decoded per task", type=int)
    # analysis
    eta: float = _option(brdf.SKIN_ETA, (ANALYZE,), "index of refraction of the specular "
                         "reflection (skin: 1.4); recorded in the field and the asset",
                         type=float)
    separation: str = _option("auto", (ANALYZE,), "specular/diffuse separation: the polarised "
                              "passes where the field has them (auto), required (polarized), "
                              "or the colour-space separation (color)", choices=SEPARATIONS)
    backend: str = _option("numba", (ANALYZE,), "compiled loops or the numpy reference",
                           choices=("numba", "numpy"))
    cameras: list | None = _option(None, (ANALYZE,), "only this camera (repeat for several)",
                                   flag="--camera", action="append")
    # publish
    mesh: Path | None = _option(None, (PUBLISH,), "mesh with UVs in the stage frame (default: "
                                "the field's geometry, the capture's mesh)", type=Path)
    compression: str = _option(compress.DEFAULT_METHOD, (PUBLISH,), "pca (per 64-texel tile) "
                               "or dct (needs the light grid)", choices=compress.METHODS)
    k: int = _option(compress.DEFAULT_K, (PUBLISH,), "coefficients per texel and component "
                     "(dct: per colour channel)", type=int)
    resolution: int | None = _option(None, (PUBLISH,), "texture edge in texels (default: "
                                     "about one texel per camera pixel on the face)", type=int)
    version: str = _option("1", (PUBLISH,), "the asset's version (assetInfo)")
    preview_env: list | None = _option(None, (PUBLISH,), "environment map to bake a relit "
                                       "preview look under (the asset's 'look' variant "
                                       "relit_<name>; repeat for several; 'none' for no "
                                       "previews; default: the shipped maps "
                                       "lightstage/data/envmaps)", flag="--preview-env",
                                       action="append")
    # how the work is cut into pieces and run
    workers: int = _option(2, (ANALYZE, PUBLISH), "worker processes running the tile steps "
                           "(1: this process)", type=int)
    tiles_per_task: int = _option(4, (INGEST, ANALYZE), "pixel tiles per task", type=int)
    texel_tiles_per_task: int = _option(4, (PUBLISH,), "texel tiles (64 x 64) per task",
                                        type=int)
    #: the analysis' finer settings (not on the command line)
    analysis: AnalysisOptions = field(default_factory=AnalysisOptions)

    def check(self) -> "PlanOptions":
        """Refuse settings no step can run with (a :class:`LightstageError`: exit 2)."""
        def bad(flag, value, problem):
            raise LightstageError(None, f"{flag} {value}: {problem}")

        if not 1.0 < self.eta < 3.0:
            bad("--eta", self.eta, "not an index of refraction in (1, 3)")
        if self.k < 1:
            bad("--k", self.k, "at least 1")
        if self.resolution is not None and self.resolution < 8:
            bad("--resolution", self.resolution, "at least 8 texels")
        if self.tile < 4:
            bad("--tile", self.tile, "at least 4 pixels")
        for flag, value in (("--batch", self.batch), ("--threads", self.threads),
                            ("--tiles-per-task", self.tiles_per_task),
                            ("--texel-tiles-per-task", self.texel_tiles_per_task)):
            if value < 1:
                bad(flag, value, "at least 1")
        if self.workers < 0:
            bad("--workers", self.workers, "not negative")
        if self.compression not in compress.METHODS:
            bad("--compression", self.compression, f"choose from {', '.join(compress.METHODS)}")
        if self.separation not in SEPARATIONS:
            bad("--separation", self.separation, f"choose from {', '.join(SEPARATIONS)}")
        for env in self.preview_envs():
            if not env.is_file():
                raise LightstageError(env, "--preview-env: not found" if not env.exists()
                                      else "--preview-env: not a file")
            imageio.image_info(env, LightstageError)       # unreadable: exit 2 naming it
        if self.lights_file is not None:
            from lightstage.field.ingest import read_lights_file
            self.lights_file = Path(self.lights_file).resolve()
            read_lights_file(self.lights_file)            # a bad file: exit 2 naming it
        self.analysis.backend = self.backend
        return self

    def preview_envs(self) -> list[Path]:
        """The environments the asset's relit previews are baked under (``--preview-env``;
        none for ``none``; default the shipped maps)."""
        from lightstage.asset.look import default_preview_envs
        if self.preview_env is None:
            return default_preview_envs()
        if [str(e).lower() for e in self.preview_env] == ["none"]:
            return []
        return [Path(e) for e in self.preview_env]


def command_line_options(stages) -> list:
    """The :class:`PlanOptions` fields the commands of ``stages`` take, with their metadata."""
    return [f for f in fields(PlanOptions)
            if f.metadata.get("stages") and set(f.metadata["stages"]) & set(stages)]
