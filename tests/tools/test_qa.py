"""The capture QA report (issue 17 item 6): ``lightstage qa CAPTURE --report DIR`` from the
frames' thumbnails, and the same report from ``ingest --report``. The page must name every
flagged light with its reason, as the ingest decided them."""

from __future__ import annotations

import json
from html.parser import HTMLParser

import numpy as np
import pytest

from conftest import assert_refused, run_cli, tree_hash
from lightstage.core import imageio
from lightstage.core.writer import MARKER, read_folder_marker
from lightstage.field import qa
from lightstage.field.store import ReflectanceField
from lightstage.simulate.stage import SimulationOptions, simulate


@pytest.fixture(scope="module")
def art_capture(tmp_path_factory):
    """A small capture with the simulator's artifacts (16-bit sRGB PNG frames, a dark frame,
    declared dead lights, flare and the phi bar), one extra light declared by hand."""
    out = tmp_path_factory.mktemp("qa") / "cap"
    simulate(SimulationOptions(out=out, grid=(16, 8), size=(64, 48), artifacts=True, seed=7))
    manifest = json.loads((out / "capture.json").read_text())
    manifest["cameras"][0]["invalid_lights"] = sorted(
        set(manifest["cameras"][0].get("invalid_lights", [])) | {5})
    (out / "capture.json").write_text(json.dumps(manifest))
    return out


class Rows(HTMLParser):
    """The rows of the page's tables of flagged lights: ``(camera, light, reasons)``."""

    def __init__(self):
        super().__init__()
        self.rows, self._row, self._cell, self._in = [], None, None, False

    def handle_starttag(self, tag, attrs):
        if tag == "tr" and ("class", "flagged") in attrs:
            self._row = []
        elif tag == "td" and self._row is not None:
            self._cell = ""

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data

    def handle_endtag(self, tag):
        if tag == "td" and self._row is not None and self._cell is not None:
            self._row.append(self._cell)
            self._cell = None
        elif tag == "tr" and self._row is not None:
            self.rows.append(self._row)
            self._row = None


def named(page: str) -> set[tuple[str, int, str]]:
    parser = Rows()
    parser.feed(page)
    out = set()
    for camera, light, reasons, *_ in parser.rows:
        for reason in reasons.split(", "):
            out.add((camera, int(light), reason))
    return out


def decided(flagged_by_camera: dict) -> set[tuple[str, int, str]]:
    return {(cam, int(light), reason) for cam, flagged in flagged_by_camera.items()
            for reason, lights in flagged.items() for light in lights}


@pytest.mark.slow
def test_qa_report_names_every_flagged_light_with_its_reason(art_capture, tmp_path, capfd):
    report = tmp_path / "qa"
    code, text = run_cli(["qa", art_capture, "--report", report, "--threads", "2"], capfd)
    assert code == 0, text
    assert read_folder_marker(report)["kind"] == qa.KIND
    page = (report / "index.html").read_text()
    data = json.loads((report / "report.json").read_text())
    # what the ingest decides, independently: the field's record of its flagged lights
    field_path = tmp_path / "cap.field"
    report2 = tmp_path / "qa-ingest"
    code, text = run_cli(["ingest", art_capture, "--out", field_path, "--report", report2],
                         capfd)
    assert code == 0, text
    field = ReflectanceField.open(field_path)
    truth = decided({c: field.camera_attrs(c)["flagged"] for c in field.cameras})
    assert truth, "the capture has flagged lights"
    assert ("left", 5, "declared") in truth
    print(sorted(truth))
    assert named(page) == truth                      # every flagged light, with every reason
    assert named((report2 / "index.html").read_text()) == truth
    assert decided({c["camera"]: c["flagged"] for c in data["cameras"]}) == truth
    for cam in field.cameras:
        n_flagged = len({light for c, light, _ in truth if c == cam})
        assert f"{len(field.basis) - n_flagged} of {len(field.basis)} lights usable" in page
        # the light map: each flagged light in its reason's colour, usable ones grey
        img, _ = imageio.read_image(report / f"lights_{cam}.png")
        assert img.shape[2] >= 3
        got = data["cameras"][[c["camera"] for c in data["cameras"]].index(cam)]
        # every flagged light is filled but the flare and glare ones, which keep their own
        # frames less the added light
        own = {l for c, l, why in truth if c == cam and why in ("flare", "glare")}
        assert set(got["added_light_removed"]) == own
        assert {f["light"] for f in got["filled"]} == {l for c, l, _ in truth if c == cam} - own
        assert len(got["filled"]) == n_flagged - len(own)
        noise = got["noise_floor"]
        assert noise["source"].startswith("dark frame") and all(s > 0 for s in noise["sigma"])
        assert got["passes"] and got["passes"][0]["lights_measured"] == len(field.basis)
        # the LEDs' spread left after the declared calibration: small, as declared exactly
        led = got["led_residual_spread"]
        assert led["lights"] > 20 and all(led[c] < 0.02 for c in ("B/G", "R/G"))
    assert (report / "contact_sheet.png").is_file()
    assert "LED intensity spread" in page and "What was filled" in page
    # the spread shown is the manifest's
    manifest = json.loads((art_capture / "capture.json").read_text())
    lum = np.asarray(manifest["lights"]["intensity"]) @ [0.2126, 0.7152, 0.0722]
    assert abs(data["intensity_spread"]["luminance"]["max"] - lum.max()) < 1e-9


def test_qa_report_is_written_aside_and_never_over_a_user_folder(art_capture, tmp_path, capfd):
    mine = tmp_path / "notes"
    mine.mkdir()
    (mine / "todo.txt").write_text("keep me")
    before = tree_hash(mine)
    code, text = run_cli(["qa", art_capture, "--report", mine], capfd)
    assert_refused(code, text, mine)
    assert tree_hash(mine) == before
    inside = art_capture / "qa"
    code, text = run_cli(["qa", art_capture, "--report", inside], capfd)
    assert_refused(code, text)
    assert not inside.exists()
    assert not list(tmp_path.glob(".*lightstage-tmp*"))
