"""Environment maps of real size: a 16384 x 8192 lat-long through ``relight``, ``render`` and
the viewer, seconds and peak memory of each (its own child process, ``VmHWM``).

Maps (written once into this benchmark's folder, by bands, never whole in memory):

- ``noise16k.exr``: noise at full HDR range (log-uniform, 1e-3 to 6e4 per channel), half float,
  ZIP (incompressible: the worst case for decoding);
- ``noise16k.hdr``: the same noise as Radiance RGBE;
- ``photo16k.exr``: the shipped ``venice_sunset_1k.hdr`` upsampled 16 x (pixel replication),
  half float, ZIP: a photographed HDRI's content at 16k.

Data: the compression benchmark's field (a simulated capture on the paper's 64 x 32 grid, two
cameras at 160 x 120) and its published asset, made once under that benchmark's folder.

- **relight**: ``lightstage relight FIELD --env MAP --rotate 30,60`` (two lightings of one map:
  the file is read once, the second rotation reuses its band-folded map).
- **render**: ``lightstage render STAGE --res 320x240``, the stage a dome light with the map as
  its texture over the asset.
- **viewer**: a :class:`ViewSession` started on the first shipped map, then one render with
  the 16k map chosen (check, load, projection, frame): seconds of that step, the process's
  peak memory, the memory the session keeps for it (resident after minus before, each after
  ``malloc_trim`` so that memory freed but cached by the allocator is not counted) and the
  bytes of the dome textures' pixels and caches.

Each command is also run with the shipped 1k map (the baseline: what the command costs with a
small map).

The light map equals the whole-image projection to float rounding: tested on small maps by
``tests/relight/test_environment.py``, and measured here on each 16k map (the streamed light
map against the projection of the whole image read at once). Run alone: ``python -m lightstage_tools.bench --only
envmap``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from importlib import resources
from pathlib import Path

import numpy as np

from .common import run_measured

W, H = 16384, 8192
BAND = 256


def _write_bands(path: Path, fmt: str, compression: str | None, bands) -> None:
    import OpenImageIO as oiio
    spec = oiio.ImageSpec(W, H, 3, fmt)
    if compression:
        spec.attribute("compression", compression)
    tmp = path.with_name(path.stem + ".part" + path.suffix)
    out = oiio.ImageOutput.create(str(tmp))
    if out is None or not out.open(str(tmp), spec):
        raise RuntimeError(f"cannot write {tmp}: {oiio.geterror()}")
    for y, px in bands:
        if not out.write_scanlines(y, y + len(px), 0, np.ascontiguousarray(px, np.float32)):
            raise RuntimeError(f"cannot write {tmp}: {out.geterror()}")
    out.close()
    tmp.replace(path)


def _noise():
    rng = np.random.default_rng(16384)
    lo, hi = np.log(1e-3), np.log(6e4)
    for y in range(0, H, BAND):
        yield y, np.exp(rng.uniform(lo, hi, size=(BAND, W, 3))).astype(np.float32)


def _photo():
    from lightstage.core import imageio
    src = Path(str(resources.files("lightstage") / "data" / "envmaps" / "venice_sunset_1k.hdr"))
    img, _ = imageio.read_image(src)
    k = W // img.shape[1]
    for y in range(0, H, BAND):
        rows = img[y // k:(y + BAND) // k]
        yield y, np.repeat(np.repeat(rows, k, axis=0), k, axis=1)


def prepared_maps(work: Path) -> dict[str, Path]:
    maps = {"noise16k.exr": ("half", "zip", _noise), "noise16k.hdr": ("float", None, _noise),
            "photo16k.exr": ("half", "zip", _photo)}
    out = {}
    for name, (fmt, compression, bands) in maps.items():
        path = work / name
        if not path.is_file():
            _write_bands(path, fmt, compression, bands())
        out[name] = path
    return out


def _stage(work: Path, asset: Path, env: Path) -> Path:
    from lightstage.asset import plugin_path
    plugin_path.register()
    from pxr import Sdf, Usd, UsdGeom, UsdLux
    from lightstage.render.usdcamera import define_camera
    from lightstage.simulate.stage import CameraPlacement, SimulationOptions, make_camera
    path = work / f"stage_{env.stem}_{env.suffix[1:]}.usda"
    path.unlink(missing_ok=True)
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.DefinePrim("/face").GetReferences().AddReference(str(asset.resolve()))
    define_camera(stage, "/cam", make_camera(CameraPlacement("c", 0.0, 0.0),
                                             SimulationOptions(out=None, size=(320, 240))))
    dome = UsdLux.DomeLight.Define(stage, "/dome")
    dome.CreateTextureFileAttr(Sdf.AssetPath(str(env.resolve())))
    UsdGeom.Xformable(dome).AddRotateYOp().Set(30.0)
    stage.GetRootLayer().Save()
    return path


_VIEWER = r"""
import ctypes, gc, json, sys, time
from lightstage_tools.benchmarks.common import peak_rss_mib
from lightstage.core import colour
from lightstage_tools.viewer.session import ViewSession, ViewState

def rss():
    gc.collect()
    ctypes.CDLL("libc.so.6").malloc_trim(0)   # freed memory back to the system: what is held
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0

asset, env = sys.argv[1], sys.argv[2]
session = ViewSession(asset, (720, 480))
info = session.info()
cam = next(iter(session.cameras))
display = colour.default_display(session.config)
view = session.config.getDefaultView(display)
session.render(ViewState(env=info["env"], camera=cam, display=display, view=view))
before = rss()
t0 = time.perf_counter()
session.render(ViewState(env=env, camera=cam, display=display, view=view))
seconds = time.perf_counter() - t0
after = rss()
from lightstage.render import usdlights
cached = sum(v.nbytes for env in usdlights._textures.values() for v in
             [env.pixels, *env._cache.values()] if hasattr(v, "nbytes"))
session.close()
print(json.dumps({"seconds": seconds, "kept": after - before, "peak": peak_rss_mib(),
                  "cached": cached / 2 ** 20}))
"""


def _viewer(asset: Path, env: Path) -> dict:
    proc = subprocess.run([sys.executable, "-c", _VIEWER, str(asset), str(env)],
                          capture_output=True, text=True)
    if proc.returncode:
        raise RuntimeError(f"viewer on {env} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def streamed_vs_whole(path: Path) -> float:
    """The light map of ``path`` as every command makes it (streamed by bands) against the
    projection of the whole image read at once (``environment.from_array``, this process holds
    the 1.6 GB of float pixels for it): the largest difference over the largest light."""
    from lightstage.core import imageio
    from lightstage.core.basis import LightBasis
    from lightstage.relight import environment
    basis = LightBasis.from_grid(64, 32)
    streamed = environment.project(environment.load(path), basis)
    pixels = imageio.read_image(path, channels=3)[0]
    whole = environment.project(environment.from_array(pixels), basis)
    del pixels
    return float(np.abs(streamed - whole).max() / np.abs(whole).max())


def run(work: Path, report) -> None:
    from .bench_compress import prepared_field
    from .bench_view import prepared_asset
    t0 = time.perf_counter()
    maps = prepared_maps(work)
    report.add("16384 x 8192 maps ready", time.perf_counter() - t0, "s",
               ", ".join(f"{n} {p.stat().st_size / 2 ** 20:.0f} MiB" for n, p in maps.items()))
    field = prepared_field(work.parent / "compress")
    asset = prepared_asset(work.parent / "compress")
    load = os.getloadavg()[0]
    shipped = Path(str(resources.files("lightstage") / "data" / "envmaps" /
                       "royal_esplanade_1k.hdr"))
    maps = {"baseline: shipped 1k .hdr": shipped, **maps}
    for name, env in maps.items():
        out = work / f"relit_{env.stem}_{env.suffix[1:]}.exr"
        for old in work.glob(f"relit_{env.stem}_{env.suffix[1:]}*.exr"):
            old.unlink()
        seconds, peak = run_measured(["relight", field, "--env", env, "--rotate", "30,60",
                                      "--out", out])
        report.add(f"relight {name} (2 rotations)", seconds, "s", f"peak {peak:.0f} MiB")
    for name, env in maps.items():
        stage = _stage(work, asset, env)
        out = work / f"render_{env.stem}_{env.suffix[1:]}.exr"
        out.unlink(missing_ok=True)
        seconds, peak = run_measured(["render", stage, "--res", "320x240", "--out", out])
        report.add(f"render {name} (320 x 240)", seconds, "s", f"peak {peak:.0f} MiB")
    for name, env in maps.items():
        v = _viewer(asset, env)
        report.add(f"viewer: choose {name}, first frame", v["seconds"], "s",
                   f"peak {v['peak']:.0f} MiB, kept {v['kept']:.0f} MiB resident "
                   f"({v['cached']:.0f} MiB of textures and their caches)")
    for name, env in maps.items():
        if env != shipped:
            report.add(f"light map of {name}: streamed vs whole-image projection",
                       streamed_vs_whole(env), "", "max |difference| / max light, 64 x 32 grid")
    report.add("load average (1 min) before / after", f"{load:.1f} / {os.getloadavg()[0]:.1f}",
               "", f"{os.cpu_count()} cores shared with other work: it slows every figure")
