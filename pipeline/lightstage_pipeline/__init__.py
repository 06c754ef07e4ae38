"""The publishing pipeline at scale: capture to published asset as a Dask graph over tiles,
reusing the library's own steps (see :mod:`.run`)."""

from .run import PipelineOptions, PipelineReport, run_pipeline, work_dir_for

__all__ = ["PipelineOptions", "PipelineReport", "run_pipeline", "work_dir_for"]
