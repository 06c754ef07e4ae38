"""The pictures and figures of docs/techniques.md and docs/polarized.md (the paper's section
3.4, fig. 9 and appendix): clothing colour, HDR backdrop, environment matting, local light and
polarised separation, each on captures this script simulates; and the capture QA report's
page (``qa``: a capture drawn with ghosts, an occluder and dead LEDs, the page shot in Debian's
Chromium).

    python -m lightstage_tools.techniques_figures --out out/techniques --images docs/images

Prints every figure it measures; writes the PNGs into --images. A few minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from importlib import resources
from pathlib import Path

import numpy as np

from lightstage.capture import manifest as capture
from lightstage.relight import environment
from lightstage.core import imageio, log, pictures, sphere

def env_file(name: str) -> Path:
    return Path(str(resources.files("lightstage") / "data" / "envmaps" / name))


def shown(img, scale):
    return pictures.srgb(np.asarray(img) * scale)


def row(cells, labels, path):
    tiles = [pictures.label(c, t) for c, t in zip(cells, labels)]
    imageio.write_png(path, pictures.tile(tiles, len(tiles)))
    print(f"wrote {path}")


def clothing(work: Path, images: Path, grid, size):
    from lightstage.relight.clothing import (
        BLACK_ALBEDO, WHITE_ALBEDO, ClothingRelightable, make_clothing_field, relight_map,
    )
    from lightstage.plan import ingest
    from lightstage.core.metrics import psnr
    from lightstage.relight.weighted_sum import eq4_weights
    from lightstage.relight.lighting import FieldRelightable
    from lightstage.simulate.stage import CameraPlacement, SimulationOptions, simulate
    tint = (0.15, 0.35, 0.75)     # a blue costume
    fields = {}
    t0 = time.perf_counter()
    for name, albedo in (("white", WHITE_ALBEDO), ("black", BLACK_ALBEDO), ("blue", tint)):
        cap = simulate(SimulationOptions(out=work / f"cloth_{name}", grid=grid, size=size,
                                         clothing=albedo, field_height=0.5,
                                         target=(0.0, -0.12, 0.02),
                                         cameras=[CameraPlacement("left", -30, -10)]))
        fields[name] = ingest(cap, work / f"cloth_{name}.field")
    print(f"clothing: 3 captures ({grid[0]}x{grid[1]} lights, {size[0]}x{size[1]}, one cloth "
          f"bounce of 64 rays) simulated and ingested in {time.perf_counter() - t0:.0f} s")
    field = make_clothing_field(fields["white"], fields["black"], work / "clothing.field")
    env = environment.load(env_file("royal_esplanade_1k.hdr"))
    black = FieldRelightable(fields["black"])
    w = eq4_weights(black.basis, environment.project(env, black.basis))
    cr = ClothingRelightable(field, clothing_color=tint)
    base = black.relight("left", w)[0]
    indirect = relight_map(cr.field, "left", "clothing_indirect", w)[0]
    tinted = cr.relight("left", w)[0]
    truth = FieldRelightable(fields["blue"]).relight("left", w)[0]
    cap = work / "cloth_blue"
    head = imageio.read_image(cap / "truth" / "left" / "mask.exr")[0][..., 0] > 0
    print(f"clothing: tinted (blue) vs a capture in blue clothing: {psnr(tinted, truth, head):.1f}"
          f" dB over the face; the black capture alone: {psnr(base, truth, head):.1f} dB")
    k = pictures.auto_scale([truth])
    row([shown(base, k), shown(indirect * head[..., None], 4 * k), shown(tinted, k),
         shown(truth, k)], ["black clothing", "indirect x4 (face)", "tinted blue",
                            "captured in blue"], images / "clothing.png")


def backdrop(work: Path, images: Path, grid, size):
    from lightstage.plan import PlanOptions, ingest
    from lightstage.field.store import ReflectanceField
    from lightstage.relight.weighted_sum import eq4_weights, relight_field, relight_functions
    from lightstage.simulate.stage import CameraPlacement, SimulationOptions, simulate
    stops = [-10.0, -5.0, 0.0]
    cap = simulate(SimulationOptions(out=work / "backdrop", grid=grid, size=size, backdrop=True,
                                     exposures=stops, cameras=[CameraPlacement("left", -30)]))
    field = ReflectanceField.open(ingest(cap, work / "backdrop.field",
                                         PlanOptions(detect_artifacts=False)))
    env = environment.load(env_file("venice_sunset_1k.hdr")).rotated(150)
    Lbar = environment.project(env, field.basis)
    relit = relight_field(field, "left", eq4_weights(field.basis, Lbar))[0]
    # what a single base pass would have recorded: every value clipped at the sensor's level
    clip = 1.0 / 6.0
    clipped = np.zeros_like(relit)
    for tile in field.tiles("left"):
        clipped[tile.slices] = relight_functions(np.minimum(field.read_tile("left", tile), clip),
                                                 eq4_weights(field.basis, Lbar))[0]
    lm = environment.light_map_image(field.basis, Lbar)
    import cv2
    h = relit.shape[0]
    lm = cv2.resize(lm, (2 * h, h), interpolation=cv2.INTER_NEAREST)
    k = pictures.auto_scale([relit], 95)
    sheet = np.concatenate([pictures.label(shown(relit, k), f"HDR, {len(stops)} passes"),
                            np.zeros((h, 2, 3), np.float32),
                            pictures.label(shown(clipped, k), "base pass only"),
                            np.zeros((h, 2, 3), np.float32),
                            pictures.label(shown(lm, k), "light map")], axis=1)
    imageio.write_png(images / "backdrop.png", sheet)
    print(f"wrote {images / 'backdrop.png'}")


def matting(work: Path, images: Path, grid, size):
    from lightstage.relight import matte
    from lightstage.field.store import ReflectanceField
    from lightstage.plan import PlanOptions, ingest
    from lightstage.core.metrics import psnr
    from lightstage.simulate import optics, truth
    from lightstage.simulate.scene import Scene, SceneDescription
    from lightstage.simulate.stage import CameraPlacement, SimulationOptions, simulate
    centre = (0.26, 0.0, 0.1)
    t0 = time.perf_counter()
    cap = simulate(SimulationOptions(out=work / "glass", grid=grid, size=size, object="glass",
                                     object_center=centre, object_radius=0.055, matte=True,
                                     cameras=[CameraPlacement("front", 0)], target=centre,
                                     field_height=0.16))
    field = ReflectanceField.open(ingest(cap, work / "glass.field",
                                         PlanOptions(detect_artifacts=False)))
    t1 = time.perf_counter()
    m = matte.extract(cap)
    t2 = time.perf_counter()
    print(f"matting: capture and ingest {t1 - t0:.0f} s; matte of {int(m.covered.sum())} "
          f"pixels ({m.bits[0]}+{m.bits[1]} bits) in {t2 - t1:.1f} s")
    env = environment.load(env_file("venice_sunset_1k.hdr")).rotated(180)
    result = matte.composite(m, field, env)
    scene = Scene(SceneDescription.from_json(cap / "truth" / "scene.json"), base_dir=cap / "truth")
    cam = capture.load(cap).cameras[0].camera
    expected = truth.render_optics(scene, cam, env.radiance_at)
    seen = optics.trace_escapes(scene, cam).mask()
    low = result.foreground + result.region_lights
    print(f"matting: composite vs direct render {psnr(result.image, expected, seen):.1f} dB; "
          f"relighting alone (low-resolution background) {psnr(low, expected, seen):.1f} dB "
          "(over the pixels that see the object or the backdrop)")
    k = pictures.auto_scale([expected], 99)
    row([shown(low, k), shown(result.foreground, k), shown(result.matte, k),
         shown(result.image, k), shown(np.where(seen[..., None], expected, result.image), k)],
        ["relit (light stage)", "lights outside region", "through the matte", "composite",
         "direct render"], images / "matte.png")


def local(work: Path, images: Path):
    from lightstage.field.store import ReflectanceField
    from lightstage.relight.local_light import relight_local
    from lightstage.relight.weighted_sum import eq4_weights, relight_field
    field = ReflectanceField.open(work / "cloth_black.field")
    cam = field.camera("left")
    sky = environment.load(env_file("royal_esplanade_1k.hdr"))
    d = sphere.latlong_directions(256, 128)
    sun = np.zeros((128, 256, 3), np.float32)
    sun[d @ sphere.normalize(np.array([-0.5, 0.45, 0.75])) > np.cos(np.radians(3))] = 400.0
    w = np.stack([eq4_weights(field.basis, environment.project(e, field.basis))
                  for e in (sky.scaled(0.3), environment.from_array(sun))])
    H, W = cam.height, cam.width
    yy, xx = np.mgrid[:H, :W] / max(H, W)
    rng = np.random.default_rng(1)
    leaves = np.ones((H, W))
    for _ in range(40):   # dappled light: the shadows of leaves, soft-edged blobs
        cx, cy, r = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.03, 0.09)
        leaves *= 1 - 0.9 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * r * r))
    shaft = (np.abs((xx - 0.55) + 0.6 * (yy - 0.4)) < 0.06).astype(np.float64)
    plain = relight_field(field, "left", w).sum(axis=0)
    dappled = relight_local(field, "left", w, np.stack([np.ones((H, W)), leaves], -1))
    beam = relight_local(field, "left", w, np.stack([np.ones((H, W)), shaft], -1))
    k = pictures.auto_scale([plain], 99)
    row([shown(plain, k), shown(dappled, k), shown(beam, k)],
        ["sun and sky", "dappled (leaves)", "shaft of light"], images / "local_light.png")


def qa_report(work: Path, images: Path, grid, size):
    """``lightstage qa`` on a capture with seeded ghost, occluder and LED families; the
    report's page as ``qa_report.png``."""
    from playwright.sync_api import sync_playwright

    from lightstage.field import qa
    from lightstage.simulate.stage import CameraPlacement, SimulationOptions, simulate
    from lightstage_tools.viewer.launch import CHROMIUM, CHROMIUM_ARGS
    cap = work / "qa_capture"
    if not (cap / "capture.json").exists():
        simulate(SimulationOptions(out=cap, grid=grid, size=size, seed=1701, artifacts=True,
                                   artifact_families=["ghost", "occluder", "led"],
                                   cameras=[CameraPlacement("left", -30.0)]))
    report = work / "qa_report"
    result = qa.from_capture(cap, threads=2)
    qa.write_report(result, report, inputs=[cap])
    for cam in result.cameras:
        print(f"qa: camera {cam.camera}: " + ", ".join(
            f"{k} {len(v)}" for k, v in cam.flagged.items() if v))
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1100, "height": 1400})
        page.goto((report / "index.html").resolve().as_uri())
        page.screenshot(path=str(images / "qa_report.png"))
        browser.close()


def polarisation(work: Path, images: Path, grid, size):
    from lightstage import analysis
    from lightstage.field import polarized
    from lightstage.field.store import ReflectanceField
    from lightstage.plan import ingest
    from lightstage.simulate.render import sample_camera, shade
    from lightstage.simulate.scene import HEAD, Scene, SceneDescription
    from lightstage.simulate.stage import CameraPlacement, SimulationOptions, simulate
    for label, artifacts in (("clean", False), ("with --artifacts", True)):
        cap = simulate(SimulationOptions(out=work / f"pol_{artifacts}", grid=grid, size=size,
                                         polarized=True, artifacts=artifacts,
                                         cameras=[CameraPlacement("left", -30)]))
        field = ReflectanceField.open(ingest(cap, work / f"pol_{artifacts}.field"))
        scene = Scene(SceneDescription.from_json(cap / "truth" / "scene.json"),
                      base_dir=cap / "truth")
        cam = field.camera("left")
        s = sample_camera(scene, cam)
        s = s.subset(np.flatnonzero(s.part == HEAD)[::2])
        D_true, S_true = shade(scene, s, field.basis.directions)
        y, x = np.divmod(s.pixel, cam.width)
        n = len(field.basis)
        R = np.zeros((len(s), n, 3), np.float32)
        D = np.zeros_like(R)
        S = np.zeros_like(R)
        where = {}
        for p, (yy, xx) in enumerate(zip(y, x)):
            where.setdefault((yy // field.tile, xx // field.tile), []).append(p)
        for tile in field.tiles("left"):
            idx = where.get((tile.ty, tile.tx))
            if not idx:
                continue
            idx = np.asarray(idx)
            ly, lx = y[idx] - tile.y0, x[idx] - tile.x0
            R[idx] = field.read_tile("left", tile)[ly, lx]
            d, sp = polarized.separation(field, "left", tile)
            D[idx], S[idx] = d[ly, lx], sp[ly, lx]
        valid = field.valid("left")
        res = analysis.analyze_functions(R, field.basis, s.views, valid)
        S_cs = res.specular_rgb()
        w = valid[None, :, None].astype(np.float64)
        sa = field.basis.solid_angles * valid
        E_true = (S_true.mean(axis=-1) * sa).sum(axis=1)
        for name, (DD, SS) in (("colour space", (R - S_cs, S_cs)), ("polarised", (D, S))):
            dd = np.sqrt(np.sum(((DD - D_true) * w) ** 2) / np.sum((D_true * w) ** 2))
            ss = np.sqrt(np.sum(((SS - S_true) * w) ** 2) / np.sum((S_true * w) ** 2))
            E = (SS.mean(axis=-1) * sa).sum(axis=1)
            ee = np.median(np.abs(E - E_true) / np.maximum(E_true, 1e-9))
            print(f"polarised vs colour space ({label}, {grid[0]}x{grid[1]}, {len(s)} face "
                  f"pixels): {name:>12}: diffuse {100 * dd:5.2f}%, specular {100 * ss:6.2f}% "
                  f"(relative RMS), specular energy {100 * ee:5.2f}% (median)")
        if not artifacts:
            c = capture.load(cap)
            light = int(np.argmax(field.basis.directions @ sphere.normalize(
                np.array([-0.35, 0.35, 0.87]))))
            frames = [c.read_frame("left", light, p)[0] for p in
                      (None, c.polarized["cross"], c.polarized["parallel"])]
            spec = frames[2] - frames[1]
            k = pictures.auto_scale([frames[0]], 99)
            row([shown(frames[0], k), shown(2 * frames[1], k), shown(frames[2], k),
                 shown(spec, 2 * k)], ["unpolarised", "cross (x2): diffuse",
                                        "parallel: D/2 + S", "parallel - cross (x2)"],
                images / "polarized.png")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("out/techniques"))
    p.add_argument("--images", type=Path, default=Path("out/techniques/images"))
    p.add_argument("--only", action="append",
                   choices=["clothing", "backdrop", "matte", "local", "polarized", "qa"])
    args = p.parse_args(argv)
    os.environ.setdefault("LIGHTSTAGE_PROGRESS", "0")
    log.configure(-1)
    args.out.mkdir(parents=True, exist_ok=True)
    args.images.mkdir(parents=True, exist_ok=True)
    todo = args.only or ["clothing", "backdrop", "matte", "local", "polarized", "qa"]
    if "local" in todo and "clothing" not in todo and not (args.out / "cloth_black.field").exists():
        todo = ["clothing"] + todo
    for name in todo:
        t0 = time.perf_counter()
        if name == "clothing":
            clothing(args.out, args.images, (32, 16), (160, 160))
        elif name == "backdrop":
            backdrop(args.out, args.images, (32, 16), (240, 160))
        elif name == "matte":
            matting(args.out, args.images, (32, 16), (160, 120))
        elif name == "local":
            local(args.out, args.images)
        elif name == "qa":
            qa_report(args.out, args.images, (64, 32), (160, 120))
        else:
            polarisation(args.out, args.images, (32, 16), (180, 120))
        print(f"({name}: {time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
