"""The plan's options on the command line: one helper for ``ingest``, ``analyze``,
``publish`` and ``pipeline``, made from :class:`lightstage.plan.options.PlanOptions`' own
table (each field's stages, flag and help), so the commands cannot take different options."""

from __future__ import annotations

from dataclasses import MISSING

from lightstage.plan.options import PlanOptions, command_line_options


def add_plan_arguments(parser, stages) -> None:
    """Add the options of the plan's ``stages`` to ``parser``."""
    for f in command_line_options(stages):
        meta = f.metadata
        flag = meta["flag"] or "--" + f.name.replace("_", "-")
        default = f.default if f.default is not MISSING else None
        kwargs = dict(meta["argparse"])
        if f.type in (bool, "bool") and flag.startswith("--no-"):
            parser.add_argument(flag, dest=f.name, action="store_false", help=meta["help"])
            continue
        shown = "" if default is None or kwargs.get("action") else f" (default {default})"
        parser.add_argument(flag, dest=f.name, default=default, help=meta["help"] + shown,
                            **kwargs)


def plan_options(args, stages) -> PlanOptions:
    """The :class:`PlanOptions` of parsed ``args`` (checked: bad values exit 2)."""
    values = {f.name: getattr(args, f.name) for f in command_line_options(stages)}
    return PlanOptions(**values).check()
