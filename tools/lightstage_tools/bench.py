"""``make bench``: speed and memory figures, printed as a table (and saved as JSON).

Runs every ``benchmarks/bench_<topic>.py`` in name order (``--only TOPIC`` for one). Figures
are measured on this machine by this run; ratios compare measurements of the same run.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pkgutil
import platform
import sys
import time
from pathlib import Path

import lightstage  # noqa: F401  (first: its thread settings, as the command has them)


class Report:
    """Collects ``(topic, name, value, unit)`` figures and prints them as they come."""

    def __init__(self):
        self.rows = []
        self.topic = ""

    def add(self, name: str, value, unit: str = "", note: str = "") -> None:
        self.rows.append({"topic": self.topic, "name": name, "value": value, "unit": unit,
                          "note": note})
        v = f"{value:.4g}" if isinstance(value, float) else str(value)
        print(f"  {name:<58} {v:>12} {unit:<10} {note}", flush=True)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", type=Path, default=Path("out/bench"))
    p.add_argument("--only", action="append", help="run only these topics")
    args = p.parse_args(argv)
    os.environ.setdefault("LIGHTSTAGE_PROGRESS", "0")
    from lightstage.core import log
    log.configure(-1)
    import lightstage_tools.benchmarks as pkg
    topics = sorted(m.name[len("bench_"):] for m in pkgutil.iter_modules(pkg.__path__)
                    if m.name.startswith("bench_"))
    if args.only:
        topics = [t for t in topics if t in args.only]
    report = Report()
    from lightstage_tools.benchmarks.common import first_touch_seconds_per_gib
    print(f"lightstage benchmarks on {platform.node()} ({os.cpu_count()} cores, "
          f"{platform.machine()}, Python {platform.python_version()})")
    touch = first_touch_seconds_per_gib()
    report.add("fresh memory, first touch in a new process (before the topics)", touch,
               "s/GiB", "every process that grows pays it: 0.1 to 0.3 on a workstation")
    for topic in topics:
        print(f"\n[{topic}]", flush=True)
        report.topic = topic
        work = args.out / topic
        work.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        importlib.import_module(f"lightstage_tools.benchmarks.bench_{topic}").run(work, report)
        print(f"  ({time.perf_counter() - t0:.0f} s)")
    report.topic = ""
    report.add("fresh memory, first touch in a new process (after the topics)",
               first_touch_seconds_per_gib(), "s/GiB", "")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench.json").write_text(json.dumps(report.rows, indent=1))
    print(f"\nfigures saved to {args.out / 'bench.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
