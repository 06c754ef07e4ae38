"""The plan: the steps from a capture to a published asset, described once, and its two
executors' common parts.

- :mod:`.options`: :class:`PlanOptions`, every step's settings (the command lines are made
  from it);
- :mod:`.steps`: :class:`Step`, :data:`PLAN` (decode -> unusable lights -> assemble ->
  polarised passes -> analyse -> bake and compress -> publish), what each reads, writes and
  decides, and :func:`run_piece`, the one way a piece of a step is run;
- :mod:`.local`: the in-process executor and the commands' functions :func:`ingest`,
  :func:`analyze_field`, :func:`publish_field` (each a stage's slice of the plan). The Dask
  executor is ``lightstage_pipeline`` (``lightstage pipeline``: the whole plan).

Downstream of every stage package up to ``asset``; ``render`` does not import it.
"""

from lightstage.plan.local import analyze_field, ingest, publish_field, run_local
from lightstage.plan.options import PlanOptions
from lightstage.plan.steps import PLAN, Step

__all__ = ["PLAN", "PlanOptions", "Step", "analyze_field", "ingest", "publish_field", "run_local"]
