"""Capture to published asset in one command, on Dask (embedded cluster or --scheduler).

Runs the whole plan (ingest, analysis, baking, compression and publishing: the steps of
'lightstage ingest', 'analyze' and 'publish', with the same options) as a Dask graph over
tiles. Work goes to --work (default ASSET.work/ beside the output): completed pieces are
kept, so a rerun after a crash resumes; remove the work directory when done. The result is
identical bit for bit whatever the worker count, and equal to the three commands' asset.
"""

from __future__ import annotations

from pathlib import Path

from lightstage_tools.plan_args import add_plan_arguments, plan_options

STAGES = ("ingest", "analyze", "publish")


def add_arguments(p):
    p.add_argument("capture", type=Path, help="capture directory")
    p.add_argument("--out", type=Path, required=True, help="the asset's root layer ASSET.usd")
    p.add_argument("--work", type=Path, help="work directory (default ASSET.work/ beside it)")
    p.add_argument("--scheduler", help="address of a dask.distributed scheduler "
                                       "(e.g. tcp://10.0.0.5:8786); default: an embedded "
                                       "cluster of --workers processes (0: this process)")
    p.add_argument("--memory-limit", help="embedded cluster's memory per worker, e.g. 2GiB")
    p.add_argument("--keep-work", action="store_true",
                   help="keep the work's bake pieces and records (each camera's scratch "
                        "frames go once its tiles are assembled)")
    p.add_argument("--report", type=Path, help="also write the capture QA report folder "
                                               "(as 'lightstage qa')")
    add_plan_arguments(p, STAGES)


def run(args):
    from lightstage_pipeline import PipelineOptions, run_pipeline
    opts = PipelineOptions(plan=plan_options(args, STAGES), work=args.work,
                           scheduler=args.scheduler, memory_limit=args.memory_limit,
                           keep_work=args.keep_work)
    from lightstage.field import qa
    if args.report:
        qa.check_report_output(args.report, inputs=[args.capture, args.out])
    report = run_pipeline(args.capture, args.out, opts)
    if args.report:
        qa.write_report(qa.from_field(report.work / "field", args.capture), args.report,
                        inputs=[args.capture, report.work])
    print(f"published {report.asset} in {report.seconds:.1f} s; work in {report.work}")
    return 0
