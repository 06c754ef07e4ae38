"""New viewpoints: seconds per 720 x 480 frame of `lightstage render`'s renderer, the first
frame (asset loaded, lighting projected, every visible texel resynthesised) and after a camera
move (the renderer's caches kept: only view-dependent work redone), and after turning the
dome or changing the exposure at a kept view (through the view's operators on the lighting:
:func:`lightstage.render.shading.sparse_specular`, the slopes' reduced ones), with the memory
those operators keep and
the process's peak resident size. The asset is published from the compression benchmark's
capture at the paper's size (64 x 32 grid, two cameras at 720 x 480;
``LIGHTSTAGE_BENCH_VIEW_SIZE=160x120`` for the small one, see ``bench_view``).

And the render at the capture cameras against relighting the field (:func:`capture_camera`),
of the asset published at the defaults from the benchmark capture at 160 x 120 and at the
paper's 720 x 480: ``python -m lightstage_tools.benchmarks.bench_render [--size 720x480]``
prints only that; ``--round-trip FIELD`` where its error comes from
(:func:`capture_round_trip`)."""

from __future__ import annotations

import statistics
import time
from importlib import resources
from pathlib import Path

RES = (720, 480)


def run(work: Path, report):
    from .bench_view import asset_size, prepared_asset
    size = asset_size()
    report.add("asset", f"published from 2 cameras x {size[0]}x{size[1]} x 2048 lights", "")
    asset = prepared_asset(work.parent / "compress", size)
    new_view_figures(asset, report)
    cold_render_figures(asset, work / "cold", report)
    from .bench_compress import PAPER_SIZE
    capture_camera(work.parent / "compress", report)
    capture_camera(work.parent / "compress", report, size=PAPER_SIZE)


def new_view_figures(asset: Path, report, azimuth: float = 0.0) -> None:
    """The new-view rows (the module doc) for ``asset``, the first view at ``azimuth``."""
    from lightstage.asset import plugin_path
    plugin_path.register()
    from pxr import Sdf, Usd, UsdGeom, UsdLux
    from lightstage.render.renderer import Renderer
    from lightstage.render.scene import SceneReader
    from lightstage.render.usdcamera import define_camera
    from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera
    env = str(resources.files("lightstage") / "data" / "envmaps" / "royal_esplanade_1k.hdr")
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.DefinePrim("/face").GetReferences().AddReference(str(asset))
    opts = SimulationOptions(out=None, size=RES)

    def camera(az):
        define_camera(stage, "/cam", make_camera(CameraPlacement("c", az, 0.0), opts))

    camera(azimuth)
    dome = UsdLux.DomeLight.Define(stage, "/dome")
    dome.CreateTextureFileAttr(Sdf.AssetPath(env))
    rot = UsdGeom.Xformable(dome).AddRotateYOp()
    rot.Set(0.0)
    reader = SceneReader(stage)
    renderer = Renderer()

    def frame():
        t0 = time.perf_counter()
        res = renderer.render(reader.items(), reader.camera("/cam", resolution=RES))
        return time.perf_counter() - t0, res

    first, res = frame()
    report.add(f"new view (azimuth {azimuth:g}), first frame 720x480", first, "s",
               f"{int(res.face.sum())} face pixels, {res.stats.get('texels', 0)} texels")
    def after(change, what: str, aim: str) -> None:
        """Median frame time over 5 steps, each ``change(k)`` then a frame."""
        times = []
        for k in range(1, 6):
            change(k)
            times.append(frame()[0])
        report.add(f"after {what}, median of 5", statistics.median(times), "s", aim)

    after(lambda k: camera(azimuth + 2.0 * k), "a camera move (2 degrees)", "aim <= 0.5 s")
    after(lambda k: rot.Set(15.0 * k), "turning the dome (15 degrees)", "aim <= 0.05 s")
    after(lambda k: dome.CreateExposureAttr(0.1 * k), "an exposure change (0.1 stop)",
          "aim <= 0.05 s")
    specular, slope = kept_operators(renderer)
    entries = sum(int(op.start[-1]) for op in specular)
    report.add("specular operators kept for the last views", sum(op.nbytes for op in specular)
               / 2**20, "MiB", f"{entries / max(sum(len(op) for op in specular), 1):.0f} "
               f"entries a texel of {specular[0].n if specular else 0} lights")
    report.add("slope operators kept (per tile)", sum(op.nbytes for op in slope) / 2**20, "MiB",
               f"largest stated group error {max([op.error for op in slope] + [0.0]):.3f} "
               "(relative Frobenius)")
    report.add("peak resident size of the process", peak_rss_mib(), "MiB", "aim <= 4096")


def cold_render_figures(asset: Path, work: Path, report, frames: int = 4) -> dict:
    """`lightstage render` as a farm runs it, one process a job, of a new view of ``asset`` at
    720 x 480 (azimuth 0, between the cameras) under the first shipped map: the seconds of a
    one-frame process (start, imports, asset read, first frame, EXR written) and of a
    ``frames``-frame sequence (the camera turning 2 degrees a frame), whose frames after the
    first cost ``(sequence - one frame) / (frames - 1)`` each; and the processes' peak resident
    size. Three ways: without the render cache (``--no-cache``), the first process on the
    asset (it fills an empty cache with what its view needs) and the processes after
    ``lightstage cache ASSET`` (every entry made once: :mod:`lightstage.render.cache`). The
    stages and the cache are written under ``work``."""
    import os
    import resource
    import shutil
    import subprocess
    import sys
    from lightstage.asset import plugin_path
    plugin_path.register()
    from pxr import Sdf, Usd, UsdGeom, UsdLux
    from lightstage.render.usdcamera import define_camera
    from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera
    work.mkdir(parents=True, exist_ok=True)
    env = str(resources.files("lightstage") / "data" / "envmaps" / "royal_esplanade_1k.hdr")
    opts = SimulationOptions(out=None, size=RES)

    def shot(name: str, n: int) -> Path:
        path = work / name
        stage = Usd.Stage.CreateNew(str(path)) if not path.exists() else Usd.Stage.Open(str(path))
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        stage.DefinePrim("/face").GetReferences().SetReferences([Sdf.Reference(str(asset))])
        for f in range(1, n + 1):
            define_camera(stage, "/cam", make_camera(CameraPlacement("c", 2.0 * (f - 1), 0.0),
                                                     opts), time=f if n > 1 else None)
        dome = UsdLux.DomeLight.Define(stage, "/dome")
        dome.CreateTextureFileAttr(Sdf.AssetPath(env))
        stage.GetRootLayer().Save()
        return path

    def command(*argv) -> float:
        """Seconds of a ``lightstage ARGV`` process."""
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "lightstage_tools.cli", "-q", *argv],
                           capture_output=True, text=True, env=os.environ.copy())
        if r.returncode:
            raise RuntimeError(r.stderr)
        return time.perf_counter() - t0

    def run(stage: Path, out: Path, *extra) -> float:
        return command("render", str(stage), "--camera", "/cam", "--res",
                       f"{RES[0]}x{RES[1]}", "--out", str(out), *extra)

    one_stage, seq_stage = shot("cold_one.usda", 1), shot("cold_sequence.usda", frames)
    sequence = ("--frames", f"1:{frames}")
    cache = work / "render_cache"
    shutil.rmtree(cache, ignore_errors=True)
    figures = {}

    def fill() -> None:
        figures["fill"] = command("cache", str(asset), "--cache", str(cache))
        report.add("`lightstage cache ASSET` (every tile's entries, once after publishing)",
                   figures["fill"], "s", "")

    for label, extra, before, with_sequence in (
            ("without the render cache", ("--no-cache",), None, True),
            ("the first process on the asset (fills the render cache)", ("--cache", str(cache)),
             None, False),
            ("after `lightstage cache` (every entry cached)", ("--cache", str(cache)), fill,
             True)):
        if before is not None:
            before()
        one = run(one_stage, work / "cold_one.exr", *extra)
        row = {"one": one}
        report.add(f"`lightstage render`, one new-view frame, cold process, {label}", one, "s",
                   "aim <= 3 s")
        if with_sequence:
            seq = run(seq_stage, work / "cold_seq.exr", *extra, *sequence)
            row["further"] = (seq - one) / (frames - 1)
            report.add(f"each further frame of a {frames}-frame sequence (2 degrees a frame), "
                       f"{label}", row["further"], "s", "aim <= 1 s")
        figures[label] = row
    size = sum(p.stat().st_size for p in cache.rglob("*") if p.is_file())
    report.add("render cache of the asset after those processes", size / 2**20, "MiB",
               f"{sum(1 for _ in cache.rglob('entry.json'))} entries")
    peak = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    report.add("peak resident size of the render processes", peak, "MiB", "")
    shutil.rmtree(cache, ignore_errors=True)
    return {"figures": figures, "peak": peak, "cache_bytes": size}


def kept_operators(renderer) -> tuple[list, list]:
    """What the renderer keeps on the lighting: the specular operators of its cached views
    (:class:`lightstage.render.shading.SparseOperator`) and the faces' reduced slope
    operators (:class:`lightstage.render.shading.ReducedOperator`)."""
    specular = [op for v in renderer._views.values() for c in v["items"].values()
                for e in c.get("texels", ([],))[0] for _, op in e.get("specular_op", ())]
    slope = [op for fa in renderer._faces.values() for _, _, ops in fa._slope_ops.values()
             for _, op in ops]
    return specular, slope


def peak_rss_mib() -> float:
    """This process's peak resident size (VmHWM), MiB."""
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def capture_camera(work: Path, report=None, size=(160, 120)) -> dict:
    """Publish the compression benchmark's capture at ``size`` with the defaults (texel
    density, compression) and render it at each capture camera against relighting the field
    (:func:`capture_camera_psnr`); prints and reports the figure per environment (the lower
    of the two cameras). ``work``: the compression benchmark's folder (its cached field)."""
    import shutil
    from lightstage.asset.publish import make_baker, publish_layers
    from lightstage.field.store import ReflectanceField
    from lightstage.texture.compress import DEFAULT_K, DEFAULT_METHOD, compress_layer
    from .bench_compress import prepared_field
    field_path = prepared_field(work, size)
    field = ReflectanceField.open(field_path)
    out = work / "assets" / f"capture{size[0]}" / "head.usd"
    shutil.rmtree(out.parent, ignore_errors=True)
    # what `lightstage publish FIELD` does at its defaults, in this process (no previews)
    baker = make_baker(field)
    layers = [compress_layer(baker, c, DEFAULT_METHOD, DEFAULT_K) for c in field.cameras]
    publish_layers(field, baker, layers, out, compression=DEFAULT_METHOD, k=DEFAULT_K,
                   version="1", executor="bench")
    values = capture_camera_psnr(field_path, out, out.parent / "work")
    W, H = baker.geometry.width, baker.geometry.height
    label = f"{size[0]}x{size[1]} capture, defaults: {W}x{H} texels"
    for name, v in values.items():
        text = ", ".join(f"{x:.1f}" for x in v)
        print(f"render at the capture cameras vs relight FIELD, {name} ({label}): {text} dB",
              flush=True)
        if report is not None:
            report.add(f"capture-camera render vs relight FIELD, {name} ({size[0]}x{size[1]})",
                       min(v), "dB", f"{label}; per camera {text}; aim >= 42")
    shutil.rmtree(out.parent, ignore_errors=True)
    return values


def _shot(asset, camera, env: str):
    """An in-memory stage (metres, +Y up) referencing ``asset`` at ``/face``, with ``camera``
    at ``/cam`` and a dome of the lat-long ``env`` at ``/dome``."""
    from lightstage.asset import plugin_path
    plugin_path.register()
    from pxr import Sdf, Usd, UsdGeom, UsdLux
    from lightstage.render.usdcamera import define_camera
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.DefinePrim("/face").GetReferences().AddReference(str(asset))
    define_camera(stage, "/cam", camera)
    dome = UsdLux.DomeLight.Define(stage, "/dome")
    dome.CreateTextureFileAttr(Sdf.AssetPath(env))
    dome.CreateTextureFormatAttr("latlong")
    return stage


def capture_camera_psnr(field_path, asset_path, work: Path, cameras=None) -> dict:
    """The render of ``asset_path`` at each capture camera of ``field_path`` against relighting
    the field itself (``lightstage relight FIELD``) under the same dome, in dB over the face
    (the field's subject mask without its 1-pixel rim), under the compression benchmark's
    three environments (:func:`.bench_compress.environment_weights`: the shipped maps and a
    generated sharp sun): ``{environment: [dB per camera]}``. Both sides take the light map
    from the same dome (:class:`lightstage.render.usdlights.LightRig`), so the figure is the
    bake, compression and the renderer's texel lookup alone."""
    import cv2
    import numpy as np
    from lightstage.core import imageio
    from lightstage.core.metrics import psnr
    from lightstage.field.store import ReflectanceField
    from lightstage.relight.weighted_sum import eq4_weights, relight_field
    from lightstage.render.renderer import Renderer
    from lightstage.render.scene import SceneReader
    from .bench_compress import sun_environment
    field = ReflectanceField.open(field_path)
    work.mkdir(parents=True, exist_ok=True)
    sun = work / "sun.exr"
    imageio.write_image(sun, sun_environment().pixels.astype(np.float32))
    maps = sorted(Path(str(resources.files("lightstage") / "data" / "envmaps")).glob("*.hdr"))
    envs = [(p.stem, str(p)) for p in maps] + [("sun", str(sun))]
    renderer = Renderer()
    out: dict = {}
    for name, env in envs:
        out[name] = []
        for cam_name in cameras or field.cameras:
            cam = field.camera(cam_name)
            reader = SceneReader(_shot(asset_path, cam, env))
            items = reader.items()
            res = renderer.render(items, reader.camera("/cam", resolution=(cam.width,
                                                                           cam.height)))
            weights = eq4_weights(field.basis, items.lights.light_map(field.basis))
            want = relight_field(field, cam_name, weights, desc="")[0]
            mask = cv2.erode(np.asarray(field.mask(cam_name), np.uint8),
                             np.ones((3, 3), np.uint8)) > 0
            out[name].append(psnr(res.rgb, want, mask))
    return out


def capture_round_trip(field_path, resolution: int | None = None) -> dict:
    """Where a capture-camera render's error comes from, uncompressed: each camera's relit
    image under the compression benchmark's environments baked into texels (the plain bake's
    taps, :meth:`lightstage.texture.bake.Baker`) and looked up again as the renderer does at
    that camera (:func:`lightstage.texture.backproject.texel_footprint` over the texels the
    layer holds), in the image domain (relighting commutes with both). Prints per camera and
    environment the dB over the face (the mask without its 1-pixel rim) and the share of the
    squared error in the worst 0.1% and 1% of its pixels; ``resolution``: the texels' edge
    (default the bake's). ``{(camera, environment): dB}``."""
    import cv2
    import numpy as np
    import scipy.sparse
    from lightstage.core.metrics import psnr
    from lightstage.field.store import ReflectanceField
    from lightstage.relight.weighted_sum import relight_field
    from lightstage.texture.backproject import texel_footprint
    from lightstage.texture.bake import Baker
    from .bench_compress import environment_weights
    field = ReflectanceField.open(field_path)
    names, weights = environment_weights(field.basis)
    baker = Baker(field, resolution=resolution)
    R = baker.resolution
    out = {}
    for cam in field.cameras:
        camera, view = field.camera(cam), baker.views[cam]
        rows, cols = np.nonzero(view.weight > 0)
        taps = view.taps(rows, cols, baker.masks[cam])
        A = scipy.sparse.csr_matrix(                                 # texels <- pixels
            (taps.weights.ravel(), (np.repeat(np.arange(len(rows)), 4),
                                    (taps.rows * camera.width + taps.cols).ravel())),
            shape=(len(rows), camera.width * camera.height))
        B = texel_footprint(baker.mesh, camera, (R, R), baker._tracer, baker.masks[cam])
        B = B[:, rows * R + cols].tocsr()                            # pixels <- held texels
        total = np.asarray(B.sum(1)).ravel()
        B = scipy.sparse.diags(np.where(total > 0, 1.0 / np.maximum(total, 1e-30), 0.0)) @ B
        face = cv2.erode(np.asarray(field.mask(cam), np.uint8), np.ones((3, 3), np.uint8)) > 0
        relit = relight_field(field, cam, weights, desc="")
        for name, image in zip(names, relit):
            back = (B @ (A @ image.reshape(-1, 3))).reshape(image.shape)
            err = np.sort(((back - image) ** 2).sum(-1)[face])[::-1]
            share = [err[:max(1, int(f * len(err)))].sum() / max(err.sum(), 1e-30)
                     for f in (0.001, 0.01)]
            out[(cam, name)] = value = psnr(back, image, face)
            print(f"round trip at camera {cam} ({R} x {R} texels), {name}: {value:.2f} dB; "
                  f"worst 0.1% / 1% of the pixels hold {share[0]:.2f} / {share[1]:.2f} of "
                  "the squared error", flush=True)
    return out


def new_view_truth_psnr(asset: Path, capture: Path, size=(160, 120), azimuths=(0.0, 50.0),
                        samples: int = 8192, report=None) -> dict:
    """New views of ``asset`` (published from the simulated ``capture``, whose ``truth/``
    holds the scene) against the simulator's direct integration of the environment at that
    view (:func:`lightstage.simulate.truth.render_environment`, ``samples`` directions a
    pixel), in dB over the head without its 1-pixel rim, under the two shipped maps, at
    each of ``azimuths`` (the simulator's cameras sit at -30 and 30: 0 is between them, 50
    outside): ``{(environment, azimuth): dB}``."""
    import cv2
    import numpy as np
    from lightstage.core.metrics import psnr
    from lightstage.relight import environment
    from lightstage.render.renderer import Renderer
    from lightstage.render.scene import SceneReader
    from lightstage.simulate.render import sample_camera
    from lightstage.simulate.scene import HEAD, Scene, SceneDescription
    from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera
    from lightstage.simulate.truth import render_environment
    scene = Scene(SceneDescription.from_json(capture / "truth" / "scene.json"),
                  base_dir=capture / "truth")
    maps = sorted(Path(str(resources.files("lightstage") / "data" / "envmaps")).glob("*.hdr"))
    renderer = Renderer()
    out = {}
    for path in maps:
        env = environment.load(str(path))
        for az in azimuths:
            cam = make_camera(CameraPlacement("new", az, 0.0), SimulationOptions(out=None,
                                                                                 size=size))
            reader = SceneReader(_shot(asset, cam, str(path)))
            got = renderer.render(reader.items(), reader.camera("/cam", resolution=size)).rgb
            s = sample_camera(scene, cam)
            truth = render_environment(scene, s, env.rotated_image(), samples=samples).total
            head = s.to_image((s.part == HEAD).astype(np.float32)) > 0
            head = cv2.erode(head.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            out[(path.stem, az)] = value = psnr(got, truth, head)
            print(f"new view at azimuth {az:g} under {path.stem} vs direct integration: "
                  f"{value:.2f} dB", flush=True)
            if report is not None:
                report.add(f"new view (azimuth {az:g}) vs direct integration, {path.stem}",
                           value, "dB", f"{size[0]}x{size[1]}, {samples} samples a pixel")
    return out


if __name__ == "__main__":
    import argparse
    import sys
    from lightstage.core import log
    parser = argparse.ArgumentParser(description="the render at the capture cameras")
    parser.add_argument("--out", type=Path, default=Path("out/bench/compress"))
    parser.add_argument("--size", default="160x120", help="the capture's size (WxH); "
                        "720x480 is the paper's")
    parser.add_argument("--new-views", type=Path, metavar="ASSET", help="print only the "
                        "new-view rows, of this asset")
    parser.add_argument("--azimuth", type=float, default=0.0, help="of the first new view")
    parser.add_argument("--round-trip", type=Path, metavar="FIELD", help="print only the "
                        "capture cameras' bake -> lookup round trip of this field, "
                        "uncompressed (capture_round_trip)")
    parser.add_argument("--resolution", type=int, help="with --round-trip: the texels' edge")
    parser.add_argument("--truth", type=Path, metavar="CAPTURE", help="with --new-views: "
                        "print the new views against the simulator's direct integration "
                        "instead (CAPTURE: the simulated capture the asset was published from)")
    args = parser.parse_args()
    log.configure(-1)
    if args.round_trip:
        capture_round_trip(args.round_trip, args.resolution)
        sys.exit(0)
    if args.new_views and args.truth:
        new_view_truth_psnr(args.new_views, args.truth,
                            tuple(int(x) for x in args.size.split("x")))
        sys.exit(0)
    if args.new_views:
        from lightstage_tools.bench import Report
        report = Report()
        new_view_figures(args.new_views, report, args.azimuth)
        cold_render_figures(args.new_views, args.out.parent / "render" / "cold", report)
        sys.exit(0)
    args.out.mkdir(parents=True, exist_ok=True)
    capture_camera(args.out, size=tuple(int(x) for x in args.size.split("x")))
    sys.exit(0)
