"""Make a clothing field: a black-clothing capture plus the clothing's indirect light.

The paper's section 3.4 (fig. 7): the subject captured twice, in white and in black clothing
(two fields from 'lightstage ingest'). FIELD holds the black capture's reflectance functions and
the indirect light per unit of cloth albedo, (white - black) / (white albedo - black albedo);
'lightstage relight FIELD --env ENV --clothing-color R,G,B' then renders any clothing colour.
"""

from __future__ import annotations

from pathlib import Path

from lightstage.core.errors import LightstageError


def _albedo(text, what):
    try:
        vals = [float(x) for x in str(text).split(",")]
    except ValueError:
        raise LightstageError(None, f"{what} {text!r} is not a number or R,G,B") from None
    if len(vals) not in (1, 3):
        raise LightstageError(None, f"{what} {text!r} is not a number or R,G,B")
    return vals * 3 if len(vals) == 1 else vals


def add_arguments(p):
    from lightstage.relight.clothing import BLACK_ALBEDO, WHITE_ALBEDO
    p.add_argument("white", type=Path, help="field of the capture in white clothing")
    p.add_argument("black", type=Path, help="field of the capture in black clothing")
    p.add_argument("--out", type=Path, required=True, help="clothing field to write (FIELD)")
    p.add_argument("--white-albedo", default=",".join(map(str, WHITE_ALBEDO)),
                   help="diffuse albedo of the white clothing, V or R,G,B (default %(default)s)")
    p.add_argument("--black-albedo", default=",".join(map(str, BLACK_ALBEDO)),
                   help="diffuse albedo of the black clothing, V or R,G,B (default %(default)s)")


def run(args):
    from lightstage.relight.clothing import make_clothing_field
    make_clothing_field(args.white, args.black, args.out,
                        _albedo(args.white_albedo, "--white-albedo"),
                        _albedo(args.black_albedo, "--black-albedo"))
    return 0
