"""Turn a capture's frames into a reflectance field (Zarr store).

Reads the capture (capture.json and frames, per ../shared/spec/capture-format.md), linearises,
subtracts the dark frame, divides by the flat field, merges exposure passes to HDR,
undistorts, divides by the per-light intensity and the light colour; finds lens flare and the
phi bar; writes FIELD atomically (nothing is left at FIELD if it fails).
"""

from __future__ import annotations

from pathlib import Path


def add_arguments(p):
    p.add_argument("capture", type=Path, help="capture directory (or its capture.json)")
    p.add_argument("--out", type=Path, required=True, help="reflectance field to write (FIELD)")
    p.add_argument("--tile", type=int, default=32, help="pixel tile size of the store (default 32)")
    p.add_argument("--no-detect", action="store_true",
                   help="do not look for lens flare and the phi bar (only declared lights)")
    p.add_argument("--threads", type=int, default=None, help="frame-decoding threads")


def run(args):
    from lightstage.field.ingest import IngestOptions, ingest
    opts = IngestOptions(tile=args.tile, detect_artifacts=not args.no_detect)
    if args.threads:
        opts.threads = args.threads
    ingest(args.capture, args.out, opts)
    return 0
