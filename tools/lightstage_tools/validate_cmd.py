"""Check a published asset against USD's rules and the lightStage schema.

Runs USD's validators (what usdchecker checks: stage metadata, unresolvable asset paths,
material bindings, shader types, ...) and the schema's own checks (the field prim and the
mesh bound to it, the light basis, every texture's presence, size and channel count, k and n
consistent between attributes and files). Prints each finding as `ASSET: severity: problem`
and exits with status 2 on any error (a damaged or invalid asset is bad input, as for every
command), 1 on warnings with --strict, 0 otherwise.
"""

from __future__ import annotations

import sys
from pathlib import Path


def add_arguments(p):
    p.add_argument("assets", type=Path, nargs="+", metavar="ASSET",
                   help="asset root layer (NAME/NAME.usd) or asset folder")
    p.add_argument("--strict", action="store_true", help="fail on warnings too")
    p.add_argument("--no-usd-rules", action="store_true",
                   help="only the lightStage schema's checks, not USD's validators")


def run(args):
    from lightstage.asset.validate import validate
    failed = invalid = False
    for asset in args.assets:
        findings = validate(asset, usd_rules=not args.no_usd_rules)
        for f in findings:
            print(f"{asset}: {f}")
        errors = sum(f.severity == "error" for f in findings)
        warnings = len(findings) - errors
        invalid |= errors > 0
        failed |= args.strict and warnings > 0
        summary = "valid" if not errors else f"{errors} error(s)"
        print(f"{asset}: {summary}" + (f", {warnings} warning(s)" if warnings else ""),
              file=sys.stderr)
    return 2 if invalid else 1 if failed else 0
