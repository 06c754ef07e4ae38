"""Benchmarks run by ``make bench``: every ``bench_<topic>.py`` here defines
``run(work: Path, report: Report)`` and records figures with ``report.add(...)``."""
