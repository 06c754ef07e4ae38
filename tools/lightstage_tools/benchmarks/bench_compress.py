"""Texture space and compression (docs/compression.md): the table of compression ratio
against relit PSNR for k = 4 ... 64 and both methods, publish times, and relighting the
published asset at 1024 x 1024 texels, compressed and uncompressed.

Data: a simulated capture, the paper's 64 x 32 grid, two cameras at 160 x 120, ingested and
analysed. The compression ratio is the raw half-float image-space field of all cameras
(H x W x lights x 3 x 2 bytes each) over the whole published asset folder; the PSNR compares
the relit texture of the published asset with the relit uncompressed texel field (the same
bake, never compressed), over the covered texels, under the two environments shipped in
lightstage/data/envmaps.

Run alone: ``python -m lightstage_tools.bench --only compress`` (about 10 minutes on 2 cores);
``python -m lightstage_tools.benchmarks.bench_compress --table`` prints only the table.
"""

from __future__ import annotations

import shutil
import sys
import time
from importlib import resources
from pathlib import Path

import numpy as np

from .common import capture

KS = (4, 8, 16, 32, 48, 64)          # 48: the default
METHODS = ("pca", "dct")
BIG = 1024


def prepared_field(work: Path) -> Path:
    """The analysed field of the benchmark capture (made once, reused)."""
    from lightstage.plan import PlanOptions, analyze_field, ingest
    cap = capture(work, "cap160", "--grid", "64x32", "--size", "160x120")
    field = work / "field160"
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


def environment_weights(basis):
    from lightstage.relight import environment
    from lightstage.relight.weighted_sum import eq4_weights
    paths = sorted(Path(str(resources.files("lightstage") / "data" / "envmaps")).glob("*.hdr"))
    maps = np.stack([environment.project(environment.load(p), basis) for p in paths])
    return [p.stem for p in paths], eq4_weights(basis, maps)


def table(work: Path, report=None) -> list[dict]:
    """Publish at every (method, k); returns the rows of the table."""
    from lightstage.asset import texel_field as texrelight
    from lightstage.texture.bake import Baker
    from lightstage.field.store import ReflectanceField
    from lightstage.core.metrics import psnr
    from lightstage.asset.layout import data_folder
    from lightstage.plan import PlanOptions, publish_field
    field_path = prepared_field(work)
    field = ReflectanceField.open(field_path)
    names, weights = environment_weights(field.basis)
    reference = texrelight.relight_baked(Baker(field), weights)
    raw = raw_bytes(field)
    rows = []
    for method in METHODS:
        for k in KS:
            out = work / "assets" / f"{method}{k}" / "head.usd"
            t0 = time.perf_counter()
            root = publish_field(field_path, out, PlanOptions(compression=method, k=k))
            seconds = time.perf_counter() - t0
            asset = texrelight.open_texel_asset(root)
            relit = asset.relight(weights)
            covered = asset.image("coverage")[..., 0] > 0
            values = [psnr(relit[i], reference[i], covered) for i in range(len(names))]
            size = root.stat().st_size + folder_bytes(data_folder(root))
            rows.append({"method": method, "k": k, "ratio": raw / size, "mb": size / 1e6,
                         "psnr": values, "seconds": seconds})
            if report is not None:
                report.add(f"{method} k={k}: compression ratio", raw / size, "x",
                           f"{size / 1e6:.1f} MB")
                for name, v in zip(names, values):
                    report.add(f"{method} k={k}: PSNR {name}", v, "dB")
                report.add(f"{method} k={k}: publish time", seconds, "s")
            shutil.rmtree(out.parent, ignore_errors=True)
    print(markdown(rows, names, raw), flush=True)
    return rows


def markdown(rows, names, raw) -> str:
    lines = [f"raw half-float image-space field: {raw / 1e6:.0f} MB", "",
             "| method | k | asset (MB) | ratio | " + " | ".join(f"PSNR {n} (dB)" for n in names)
             + " | publish (s) |",
             "| --- | ---: | ---: | ---: | " + " | ".join("---:" for _ in names) + " | ---: |"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['k']} | {r['mb']:.1f} | {r['ratio']:.0f}x | "
                     + " | ".join(f"{v:.1f}" for v in r["psnr"]) + f" | {r['seconds']:.0f} |")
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


if __name__ == "__main__":
    import argparse
    from lightstage.core import log
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/bench/compress"))
    parser.add_argument("--table", action="store_true", help="only the table")
    args = parser.parse_args()
    log.configure(-1)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.table:
        table(args.out)
    else:
        from lightstage_tools.bench import Report
        run(args.out, Report())
    sys.exit(0)
