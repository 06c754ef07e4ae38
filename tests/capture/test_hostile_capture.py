"""Hostile captures (issue 14, items 2 and 3): each case is one small simulated capture with its
manifest, frames or geometry edited. ``lightstage ingest`` must refuse it with exit status 2, a
message naming the culprit file and the problem, no traceback, and leave the previous output
at ``--out`` exactly as it was (and nothing aside). Run in-process through the CLI's ``main``."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import tree_hash

from lightstage_tools.cli import main

pytestmark = pytest.mark.hostile

GRID, SIZE = (8, 4), (48, 32)
N_LIGHTS = GRID[0] * GRID[1]


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> tuple[Path, Path]:
    """``(capture, previous field)``: one tiny clean capture and a field ingested from it."""
    from lightstage.simulate.stage import SimulationOptions, simulate
    root = tmp_path_factory.mktemp("hostile")
    cap = root / "cap"
    simulate(SimulationOptions(out=cap, grid=GRID, size=SIZE))
    shutil.rmtree(cap / "truth", ignore_errors=True)
    field = root / "out" / "field"
    field.parent.mkdir()
    assert main(["ingest", str(cap), "--out", str(field), "-q"]) == 0
    return cap, field


# --- the edits: each takes (manifest dict, capture folder) and may return new manifest text ----

def nested_arrays(m, d):
    return "[" * 200_000 + "]" * 200_000


def nested_objects(m, d):
    return '{"a":' * 200_000 + "1" + "}" * 200_000


def huge_integer(m, d):
    return json.dumps(m).replace('"width": 48', '"width": ' + "9" * 5000, 1)


def camera_size(w, h):
    def edit(m, d):
        m["cameras"][0]["width"], m["cameras"][0]["height"] = w, h
    return edit


def long_camera_name(m, d):
    m["cameras"][0]["name"] = "a" * 300


def long_frame_name(m, d):
    m["frames"] = "{camera}/" + "f" * 300 + "{light:04d}.exr"


def long_geometry_name(m, d):
    m["geometry"] = "g" * 300 + ".obj"


def nul_camera_name(m, d):
    m["cameras"][0]["name"] = "le\x00ft"


def nul_frames(m, d):
    m["frames"] = "{camera}/\x00{light:04d}.exr"


def all_lights_invalid(m, d):
    for cam in m["cameras"]:
        cam["invalid_lights"] = list(range(N_LIGHTS))


def one_camera_all_invalid(m, d):
    m["cameras"][1]["invalid_lights"] = list(range(N_LIGHTS))


def overflow_after_calibration(m, d):
    from lightstage.core import imageio
    m["lights"]["intensity"] = [[0.25, 0.25, 0.25]] * N_LIGHTS
    frame = np.full((SIZE[1], SIZE[0], 3), 3e38, np.float32)
    imageio.write_image(d / "left" / "0003.exr", frame)


def truncated_frame(m, d):
    p = d / "left" / "0005.exr"
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def empty_frame(m, d):
    (d / "left" / "0005.exr").write_bytes(b"")


def flat_field_wrong_size(m, d):
    from lightstage.core import imageio
    imageio.write_image(d / "flat.exr", np.ones((16, 16, 3), np.float32))
    m["cameras"][0]["flat_field"] = "flat.exr"


MESH = """#usda 1.0
def Mesh "face" {
    point3f[] points = [(0, 0, 0), (0.1, 0, 0), (0, 0.1, 0)]
    int[] faceVertexCounts = [3]
    int[] faceVertexIndices = [0, 1, 2]
}
"""


def usd_geometry(face_text):
    def edit(m, d):
        (d.parent / "outside.usda").write_text(MESH)
        (d / "face.usda").write_text(face_text.replace("OUTSIDE", str(d.parent / "outside.usda")))
        m["geometry"] = "face.usda"
    return edit


OBJ = "v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nf 1 2 3\n"


def obj_geometry(mtllib: str, mtl: str | None = None):
    def edit(m, d):
        (d.parent / "outside.mtl").write_text("newmtl skin\nKd 1 1 1\n")
        if mtl is not None:
            (d / "face.mtl").write_text("newmtl skin\n" + mtl + "\n")
        (d / "face.obj").write_text(f"mtllib {mtllib}\nusemtl skin\n" + OBJ)
        m["geometry"] = "face.obj"
    return edit


def gltf_geometry(uri: str):
    def edit(m, d):
        doc = {"asset": {"version": "2.0"}, "buffers": [{"uri": uri, "byteLength": 36}]}
        (d / "face.gltf").write_text(json.dumps(doc))
        m["geometry"] = "face.gltf"
    return edit


def disk_full(m, d):
    pass   # the fault is injected at the scratch writer (the `env` column)


# id, edit, substrings the message must hold, environment
CASES = [
    ("nested-200k-arrays", nested_arrays, ["capture.json", "nested too deeply"], {}),
    ("nested-200k-objects", nested_objects, ["capture.json", "nested too deeply"], {}),
    ("integer-5000-digits", huge_integer, ["capture.json"], {}),
    ("size-1e6", camera_size(10**6, 10**6), ["capture.json", "1000000x1000000"], {}),
    ("size-1e12", camera_size(10**12, 10**12), ["capture.json", "1000000000000x"], {}),
    ("size-not-the-frames", camera_size(4096, 2048), ["0000.exr", "48x32", "4096x2048"], {}),
    ("flat-field-size", flat_field_wrong_size, ["flat.exr", "16x16"], {}),
    ("camera-name-300", long_camera_name, ["capture.json", "300 characters"], {}),
    ("frame-name-300", long_frame_name, ["capture.json", "characters", "at most 255"], {}),
    ("geometry-name-300", long_geometry_name, ["capture.json", "304 characters"], {}),
    ("camera-name-nul", nul_camera_name, ["capture.json", "NUL"], {}),
    ("frames-nul", nul_frames, ["capture.json", "NUL"], {}),
    ("all-lights-invalid", all_lights_invalid, ["capture.json", "invalid_lights", "every light"],
     {}),
    ("one-camera-all-invalid", one_camera_all_invalid, ["capture.json", "'right'", "every light"],
     {}),
    ("overflow-after-calibration", overflow_after_calibration,
     ["0003.exr", "overflow after calibration"], {}),
    ("truncated-frame", truncated_frame, ["0005.exr"], {}),
    ("empty-frame", empty_frame, ["0005.exr", "cannot open image"], {}),
    ("disk-full", disk_full, ["scratch", "disk full"], {"LIGHTSTAGE_FAULT": "ENOSPC@scratch"}),
    ("file-too-large", disk_full, ["scratch", "file too large"],
     {"LIGHTSTAGE_FAULT": "EFBIG@scratch"}),
    ("usd-sublayer-outside", usd_geometry('#usda 1.0\n(\n    subLayers = [@../outside.usda@]\n)\n'),
     ["face.usda", "../outside.usda", "outside the capture"], {}),
    ("usd-reference-absolute", usd_geometry('#usda 1.0\ndef "face" (references = @OUTSIDE@) {}\n'),
     ["face.usda", "outside.usda", "outside the capture"], {}),
    ("usd-payload-outside", usd_geometry('#usda 1.0\ndef "face" (payload = @../outside.usda@) {}\n'),
     ["face.usda", "../outside.usda", "outside the capture"], {}),
    ("obj-mtllib-outside", obj_geometry("../outside.mtl"),
     ["face.obj", "../outside.mtl", "outside the capture"], {}),
    ("obj-mtllib-absolute", obj_geometry("/etc/hostname"),
     ["face.obj", "/etc/hostname", "outside the capture"], {}),
    ("obj-texture-outside", obj_geometry("face.mtl", "map_Kd ../../../etc/hostname"),
     ["face.mtl", "hostname", "outside the capture"], {}),
    ("gltf-buffer-outside", gltf_geometry("../../etc/hostname"),
     ["face.gltf", "hostname", "outside the capture"], {}),
    ("gltf-buffer-url", gltf_geometry("http://example.com/face.bin"),
     ["face.gltf", "http://example.com", "outside the capture"], {}),
    ("usd-asset-path-outside", usd_geometry(
        MESH + 'def Shader "tex" {\n    asset inputs:file = @../../../etc/hostname@\n}\n'),
     ["face.usda", "hostname", "outside the capture"], {}),
]


@pytest.mark.parametrize("name,edit,expected,env", CASES, ids=[c[0] for c in CASES])
def test_hostile_capture_refused(base, tmp_path, capfd, monkeypatch, name, edit, expected, env):
    cap0, previous = base
    cap = tmp_path / "cap"
    shutil.copytree(cap0, cap, ignore=shutil.ignore_patterns("*.png"))
    manifest = json.loads((cap / "capture.json").read_text())
    text = edit(manifest, cap)
    (cap / "capture.json").write_text(text if text is not None else json.dumps(manifest))
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    before = tree_hash(previous)
    capfd.readouterr()

    rc = main(["ingest", str(cap), "--out", str(previous), "-q"])

    out, err = capfd.readouterr()
    assert rc == 2, err
    assert "Traceback" not in out + err
    message = [line for line in err.splitlines() if line.startswith("lightstage ingest: error:")]
    assert len(message) == 1, err
    for part in expected:
        assert part in message[0], message[0]
    assert not err.strip().splitlines()[-1].startswith(("PNG", "EXR", "OpenImageIO")), err
    assert tree_hash(previous) == before
    assert sorted(p.name for p in previous.parent.iterdir()) == [previous.name]


def test_self_contained_usd_geometry_accepted(base, tmp_path):
    from lightstage.capture import manifest as capmod
    cap = tmp_path / "cap"
    shutil.copytree(base[0], cap, ignore=shutil.ignore_patterns("*.png", "left", "right"))
    (cap / "geo").mkdir()
    (cap / "geo" / "mesh.usda").write_text(MESH)
    (cap / "face.usda").write_text('#usda 1.0\n(\n    subLayers = [@./geo/mesh.usda@]\n)\n'
                                   'def "more" (references = @geo/mesh.usda@) {}\n')
    m = json.loads((cap / "capture.json").read_text())
    m["geometry"] = "face.usda"
    (cap / "capture.json").write_text(json.dumps(m))
    assert capmod.load(cap).geometry == cap / "face.usda"


def test_unexpected_error_one_line_and_verbose_traceback(base, tmp_path, capfd, monkeypatch):
    import lightstage.plan as plan

    def broken(*args, **kwargs):
        raise RuntimeError("something nobody foresaw")
    monkeypatch.setattr(plan, "ingest", broken)
    out = str(tmp_path / "field")
    assert main(["ingest", str(base[0]), "--out", out]) == 1
    err = capfd.readouterr().err
    assert "Traceback" not in err
    assert "internal error: RuntimeError: something nobody foresaw" in err
    assert "-v" in err
    assert main(["ingest", str(base[0]), "--out", out, "-v"]) == 1
    assert "Traceback" in capfd.readouterr().err


def test_self_contained_obj_geometry_accepted(base, tmp_path):
    from lightstage.capture import manifest as capmod
    cap = tmp_path / "cap"
    shutil.copytree(base[0], cap, ignore=shutil.ignore_patterns("*.png", "left", "right"))
    m = json.loads((cap / "capture.json").read_text())
    obj_geometry("face.mtl", "map_Kd textures/skin.png")(m, cap)
    (cap / "capture.json").write_text(json.dumps(m))
    assert capmod.load(cap).geometry == cap / "face.obj"
