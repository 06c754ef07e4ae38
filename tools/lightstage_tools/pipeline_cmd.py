"""Capture to published asset in one command, on Dask (embedded cluster or --scheduler).

Runs ingest, analysis, baking, compression and publishing as a Dask graph over tiles (the
library's own steps). Work goes to --work (default ASSET.work/ beside the output): completed
tiles are kept, so a rerun after a crash resumes; remove the work directory when done. The
result is identical bit for bit whatever the worker count.
"""

from __future__ import annotations

from pathlib import Path


def add_arguments(p):
    p.add_argument("capture", type=Path, help="capture directory")
    p.add_argument("--out", type=Path, required=True, help="ASSET.usd (or its folder)")
    p.add_argument("--work", type=Path, help="work directory (default ASSET.work/ beside it)")
    p.add_argument("--scheduler", help="address of a dask.distributed scheduler "
                                       "(e.g. tcp://10.0.0.5:8786); default: an embedded cluster")
    p.add_argument("--workers", type=int, help="embedded cluster's worker processes "
                                               "(default: one per core; 0: run in this process)")
    p.add_argument("--memory-limit", help="embedded cluster's memory per worker, e.g. 2GiB")
    p.add_argument("--compression", choices=["pca", "dct"], help="asset compression")
    p.add_argument("--k", type=int, help="coefficients per texel")
    p.add_argument("--resolution", type=int, help="texture size in texels")
    p.add_argument("--no-detect", action="store_true", help="do not look for flare and bar")
    p.add_argument("--keep-work", action="store_true", help="keep the scratch frames")


def run(args):
    from lightstage_pipeline import PipelineOptions, run_pipeline
    publish = {k: v for k, v in (("compression", args.compression), ("k", args.k),
                                 ("resolution", args.resolution)) if v is not None}
    opts = PipelineOptions(work=args.work, scheduler=args.scheduler, workers=args.workers,
                           memory_limit=args.memory_limit, detect_artifacts=not args.no_detect,
                           publish=publish, keep_work=args.keep_work)
    report = run_pipeline(args.capture, args.out, opts)
    print(f"published {report.asset} in {report.seconds:.1f} s; work in {report.work}")
    return 0
