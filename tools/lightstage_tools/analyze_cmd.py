"""Analyse a reflectance field's skin reflectance: normals, albedo, specular, shadow maps.

For every camera of FIELD and every pixel of its subject mask (paper sections 4.2-4.4): the
shadow map by brightness thresholding, the specular/diffuse colour-space separation with the
fitted chromaticity ramp (alpha0, alpha1 of eq. 7), the surface normal and diffuse albedo of a
Lambertian lobe, the specular energy, specular normal and an approximate roughness. The
results are written into FIELD as maps (FIELD/<camera>/maps/...); with --maps DIR also as EXR
images and fig. 14-style pictures in DIR/<camera>/.
"""

from __future__ import annotations

from pathlib import Path

from lightstage.core.errors import LightstageError


def add_arguments(p):
    p.add_argument("field", type=Path, help="reflectance field (made by 'lightstage ingest')")
    p.add_argument("--maps", type=Path, metavar="DIR",
                   help="also write EXR maps and PNG pictures to DIR/<camera>/")
    p.add_argument("--camera", action="append", help="only this camera (repeat for several)")
    p.add_argument("--workers", type=int, help="worker processes (default 2)")
    p.add_argument("--eta", type=float, default=1.4,
                   help="index of refraction of the specular reflection (default 1.4, skin)")
    p.add_argument("--backend", choices=["numba", "numpy"], default="numba",
                   help="compiled loops (default) or the numpy reference implementation")


def run(args):
    from lightstage.analysis import AnalysisOptions
    from lightstage.analysis.export import write_maps
    from lightstage.analysis.field_analysis import analyze_field, worker_count
    from lightstage.field.store import ReflectanceField
    if not 1.0 < args.eta < 3.0:
        raise LightstageError(None, f"--eta {args.eta} is not an index of refraction in (1, 3)")
    analyze_field(args.field, cameras=args.camera, workers=worker_count(args.workers),
                  eta=args.eta, options=AnalysisOptions(backend=args.backend))
    if args.maps:
        write_maps(ReflectanceField.open(args.field), args.maps, args.camera)
    return 0
