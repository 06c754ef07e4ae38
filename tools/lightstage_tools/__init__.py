"""Command-line and interactive tools on top of the ``lightstage`` library (kept thin)."""
