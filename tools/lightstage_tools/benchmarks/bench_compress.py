"""Texture space and compression (docs/compression.md): the rate-distortion table (asset
size against relit PSNR for each method and setting, :data:`SETTINGS`), publish times, and
relighting the published asset at 1024 x 1024 texels, compressed and uncompressed.

Data: a simulated capture, the paper's 64 x 32 grid, two cameras at 160 x 120 (and at the
paper's 720 x 480, :data:`PAPER_SIZE`), ingested and analysed, cached under ``--out``. The
compression ratio is the raw half-float image-space field of all cameras (H x W x lights x
3 x 2 bytes each) over every file of the published asset (root layer, payload, maps, layer
files and the previews a default publish bakes); the PSNR compares the relit texture of the
published asset with the relit uncompressed texel field (the same bake, never compressed),
over the covered texels, under the two environments shipped in lightstage/data/envmaps and a
generated sharp sun (:func:`sun_environment`).

Run alone: ``python -m lightstage_tools.bench --only compress``;
``python -m lightstage_tools.benchmarks.bench_compress --table [--size 720x480]`` prints only
the table.
"""

from __future__ import annotations

import shutil
import sys
import time
from importlib import resources
from pathlib import Path

import numpy as np

from lightstage.texture.compress import DEFAULT_K

from .common import capture

BIG = 1024


def prepared_field(work: Path, size: tuple[int, int] = (160, 120)) -> Path:
    """The analysed field of the benchmark capture at ``size`` (made once, reused)."""
    from lightstage.plan import PlanOptions, analyze_field, ingest
    w = int(size[0])
    cap = capture(work, f"cap{w}", "--grid", "64x32", "--size", f"{size[0]}x{size[1]}")
    field = work / f"field{w}"
    stamp = field / ".bench-analysed"
    if not stamp.is_file() or stamp.stat().st_mtime < (cap / "capture.json").stat().st_mtime:
        shutil.rmtree(field, ignore_errors=True)
        ingest(cap, field)
        analyze_field(field, PlanOptions(workers=2))
        stamp.touch()
    return field


def folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def raw_bytes(field) -> int:
    n = len(field.basis)
    return sum(field.camera(c).width * field.camera(c).height * n * 3 * 2 for c in field.cameras)


#: the generated sharp sun: a disc of this radius (degrees) and radiance over a dim sky
SUN_RADIUS_DEG = 1.5
SUN_RADIANCE = 20000.0
SUN_DIRECTION = (0.4, 0.5, 1.0)          # stage frame: up +Y, the face toward +Z


def sun_environment(height: int = 256):
    """A lat-long ``height x 2 height`` environment with one small very bright disc (a sharp
    sun, smaller than a light cell of the 64 x 32 grid) over a sky of radiance 0.02: it
    relights each texel by essentially one light, where every light sample's error shows."""
    from lightstage.core import sphere
    from lightstage.relight.environment import Environment
    d = sphere.latlong_directions(2 * height, height)
    pixels = np.full((height, 2 * height, 3), 0.02, np.float32)
    sun = sphere.normalize(np.asarray(SUN_DIRECTION, np.float64))
    pixels[d @ sun > np.cos(np.radians(SUN_RADIUS_DEG))] = SUN_RADIANCE
    return Environment(pixels, source="generated sun")


def environment_weights(basis):
    """The eq. 4 weights of the two shipped environments and the generated sun."""
    from lightstage.relight import environment
    from lightstage.relight.weighted_sum import eq4_weights
    paths = sorted(Path(str(resources.files("lightstage") / "data" / "envmaps")).glob("*.hdr"))
    envs = [environment.load(p) for p in paths] + [sun_environment()]
    maps = np.stack([environment.project(e, basis) for e in envs])
    return [p.stem for p in paths] + ["sun"], eq4_weights(basis, maps)


#: the rate-distortion table's settings: (label, method, k, specular rank or None, PCA options);
#: the variations change one thing from pca k = 48
SETTINGS = (
    ("pca k=48, half coefficients and bases, specular 48 (before)", "pca", 48, 48,
     {"coefficient_bits": None, "basis_bits": None}),
    *((f"pca k={k}" + (" (default)" if k == DEFAULT_K else ""), "pca", k, None, {})
      for k in (16, 32, 48, 64, 96)),
    ("pca k=48, specular 48", "pca", 48, 48, {}),
    ("pca k=48, 6-bit coefficients", "pca", 48, None, {"coefficient_bits": 6}),
    ("pca k=48, 10-bit bases", "pca", 48, None, {"basis_bits": 10}),
    ("pca k=48, 6-bit bases", "pca", 48, None, {"basis_bits": 6}),
    *((f"dct k={k}", "dct", k, None, {}) for k in (16, 48, 64)),
)
#: the paper's capture size (2 cameras x 720 x 480 x 2048 lights), and the settings of
#: SETTINGS measured there (before; pca k = 48, 64, 96): each publish bakes 2 x ~134 000 texels
PAPER_SIZE = (720, 480)
PAPER_SETTINGS = (0, 3, 4, 5)


def asset_bytes(root: Path) -> dict[str, int]:
    """Bytes of every file of the published asset (root layer and its data folder, previews
    included), by kind: coefficients, bases, shadow maps, the rest."""
    from lightstage.asset.layout import data_folder
    out = {"coefficients": 0, "bases": 0, "shadows": 0, "other": root.stat().st_size}
    for p in data_folder(root).rglob("*"):
        if not p.is_file():
            continue
        kind = ("coefficients" if "_coefficients" in p.name else "bases" if "_bases" in p.name
                else "shadows" if p.name.startswith("shadow_maps") else "other")
        out[kind] += p.stat().st_size
    return out


def table(work: Path, report=None, size=(160, 120), settings=SETTINGS) -> list[dict]:
    """Publish at every setting; returns the rows of the table."""
    from lightstage.asset import texel_field as texrelight
    from lightstage.asset.publish import make_baker, publish_layers
    from lightstage.texture.compress import compress_layer
    from lightstage.field.store import ReflectanceField
    from lightstage.core.metrics import psnr
    from lightstage.plan import PlanOptions
    previews = PlanOptions().preview_envs()         # what a default publish bakes, counted
    field_path = prepared_field(work, size)
    field = ReflectanceField.open(field_path)
    names, weights = environment_weights(field.basis)
    baker = make_baker(field)
    reference = texrelight.relight_baked(baker, weights)
    raw = raw_bytes(field)
    rows = []
    for label, method, k, ks, options in settings:
        out = work / "assets" / f"rd{len(rows)}" / "head.usd"
        shutil.rmtree(out.parent, ignore_errors=True)
        t0 = time.perf_counter()
        layers = [compress_layer(baker, c, method, k, specular_rank=ks, **options)
                  for c in field.cameras]
        root = publish_layers(field, baker, layers, out, compression=method, k=k,
                              version="1", executor="bench", previews=previews)
        seconds = time.perf_counter() - t0
        asset = texrelight.open_texel_asset(root)
        relit = asset.relight(weights)
        covered = asset.image("coverage")[..., 0] > 0
        values = [psnr(relit[i], reference[i], covered) for i in range(len(names))]
        parts = asset_bytes(root)
        total = sum(parts.values())
        rows.append({"label": label, "method": method, "k": k, "ratio": raw / total,
                     "mb": total / 1e6, "parts": {p: b / 1e6 for p, b in parts.items()},
                     "psnr": values, "seconds": seconds})
        print(markdown(rows[-1:], names, raw, header=not len(rows) - 1), flush=True)
        if report is not None:
            report.add(f"{label}: compression ratio", raw / total, "x", f"{total / 1e6:.2f} MB")
            for name, v in zip(names, values):
                report.add(f"{label}: PSNR {name}", v, "dB")
            report.add(f"{label}: publish time", seconds, "s")
        shutil.rmtree(out.parent, ignore_errors=True)
    print(markdown(rows, names, raw), flush=True)
    return rows


def markdown(rows, names, raw, header=True) -> str:
    lines = ([f"raw half-float image-space field: {raw / 1e6:.0f} MB", "",
              "| setting | asset (MB) | coefficients | bases | shadows | other | ratio | "
              + " | ".join(f"{n} (dB)" for n in names) + " |",
              "| --- | ---: | ---: | ---: | ---: | ---: | ---: | "
              + " | ".join("---:" for _ in names) + " |"] if header else [])
    for r in rows:
        p = r["parts"]
        lines.append(f"| {r['label']} | {r['mb']:.2f} | {p['coefficients']:.2f} | "
                     f"{p['bases']:.2f} | {p['shadows']:.2f} | {p['other']:.2f} | "
                     f"{r['ratio']:.0f}x | " + " | ".join(f"{v:.1f}" for v in r["psnr"]) + " |")
    return "\n".join(lines)


def big_texture(work: Path, report) -> None:
    """Publish at 1024 x 1024 texels; relight the asset (compressed) and the uncompressed
    texel field per frame."""
    from lightstage.asset import texel_field as texrelight
    from lightstage.texture.bake import Baker
    from lightstage.texture.compress import DEFAULT_K, DEFAULT_METHOD
    from lightstage.plan import PlanOptions, publish_field
    from lightstage.relight.weighted_sum import relight_functions
    field_path = prepared_field(work)
    out = work / "assets" / "big" / "head.usd"
    t0 = time.perf_counter()
    root = publish_field(field_path, out, PlanOptions(resolution=BIG))
    report.add(f"publish {BIG}x{BIG} texels ({DEFAULT_METHOD} k={DEFAULT_K}, 2 cameras)",
               time.perf_counter() - t0, "s")
    asset = texrelight.open_texel_asset(root)
    _, weights = environment_weights(asset.basis)
    w1 = weights[:1]
    asset.relight(w1)                                              # read the files once
    times = []
    for _ in range(5):
        t = time.perf_counter()
        asset.relight(w1)
        times.append(time.perf_counter() - t)
    compressed = min(times)
    texels = int(sum((layer.weight > 0).sum() for layer in asset.layers))
    report.add(f"compressed relight per frame, {BIG}x{BIG} texels", compressed, "s",
               f"{texels} layer texels")
    # the uncompressed texel field: float32 functions streamed through eq. 4 as a matrix
    # product (lightstage.relight.weighted_sum), timed on a block of real baked texels held in memory and
    # scaled to the layers' texel count (the whole field would not fit in memory)
    baker = Baker(field_path, resolution=BIG)
    block = []
    count = 0
    for lt in baker.layer_tiles(baker.cameras[0]):
        block.append(lt.reflectance())
        count += len(lt)
        if count >= 65536:
            break
    block = np.concatenate(block)[:65536]
    relight_functions(block, w1)
    t_block = min(_timed(lambda: relight_functions(block, w1)) for _ in range(3))
    uncompressed = t_block * texels / len(block)
    report.add(f"uncompressed relight per frame, {BIG}x{BIG} texels", uncompressed, "s",
               f"scaled from {len(block)} texels ({block.nbytes / 2 ** 30:.2f} GiB) in memory")
    report.add("uncompressed / compressed relight time", uncompressed / compressed, "ratio")
    report.add(f"asset size at {BIG}x{BIG}", folder_bytes(out) / 1e6, "MB")
    shutil.rmtree(out.parent, ignore_errors=True)


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def run(work: Path, report):
    from lightstage.plan import publish_field
    field = prepared_field(work)
    t0 = time.perf_counter()
    publish_field(field, work / "assets" / "default" / "head.usd")
    report.add("publish at the defaults (160x120 capture, 2 cameras)",
               time.perf_counter() - t0, "s")
    big_texture(work, report)
    table(work, report)
    table(work, report, size=PAPER_SIZE, settings=[SETTINGS[i] for i in PAPER_SETTINGS])


if __name__ == "__main__":
    import argparse
    from lightstage.core import log
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/bench/compress"))
    parser.add_argument("--table", action="store_true", help="only the table")
    parser.add_argument("--size", default="160x120", help="the capture's size (WxH) of "
                        "--table; 720x480 is the paper's")
    parser.add_argument("--settings", default=None, help="comma-separated indices into "
                        "SETTINGS (default: all)")
    args = parser.parse_args()
    log.configure(-1)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.table:
        chosen = (SETTINGS if args.settings is None
                  else tuple(SETTINGS[int(i)] for i in args.settings.split(",")))
        table(args.out, size=tuple(int(x) for x in args.size.split("x")), settings=chosen)
    else:
        from lightstage_tools.bench import Report
        run(args.out, Report())
    sys.exit(0)
