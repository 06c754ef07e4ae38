"""The hostile-input suite as one thing (issue 14): every test marked ``hostile`` (``make
hostile`` runs them), counted per kind of input, equal to README's table in "Reliability and
security", at least 150 refusals, and every case the issue listed present by its test id."""

from __future__ import annotations

import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: kind of input -> the file of its cases (README's table, in this order)
SUITE = {
    "captures": "tests/capture/test_hostile_capture.py",
    "fields": "tests/field/test_integrity.py",
    "assets": "tests/asset/test_asset_integrity.py",
    "environments": "tests/relight/test_hostile_environment.py",
    "stages": "tests/render/test_hostile_stage.py",
    "HTTP requests": "tests/tools/test_view_security.py",
}

#: tests of the suite that check that good input still works (not refusals)
CONTROLS = {
    "test_self_contained_usd_geometry_accepted", "test_self_contained_obj_geometry_accepted",
    "test_undamaged_copy_works", "test_tile_never_written_reads_as_zeros",
    "test_old_field_without_record_opens_with_warning",
    "test_old_asset_without_record_opens_with_warning",
    "test_an_export_under_the_export_dir_is_written",
    "test_the_printed_url_trades_the_token_for_a_cookie",
    "test_keep_alive_survives_refusals_of_read_bodies",
}

C, F, A, E, S, H = (SUITE[k] for k in SUITE)
#: each failure the issue listed under "Why" -> the test id that tries it
ISSUE_CASES = {
    "deleted reflectance chunk in relight": f"{F}::test_damaged_reflectance_chunk[delete-_relight]",
    "deleted reflectance chunk in analyze": f"{F}::test_damaged_reflectance_chunk[delete-_analyze]",
    "deleted reflectance chunk in publish": f"{F}::test_damaged_reflectance_chunk[delete-_publish]",
    "deleted mask chunk": f"{F}::test_damaged_pieces[piece0-delete-_analyze]",
    "validate on a truncated diffuse_coefficients.exr":
        f"{A}::test_damaged_file[_validate-piece0-truncate]",
    "validate on a truncated shadow map": f"{A}::test_damaged_file[_validate-piece2-truncate]",
    "render with the referenced asset missing":
        f"{A}::test_render_missing_asset_names_prim_and_file",
    "render with face_payload.usd deleted": f"{A}::test_damaged_file[_render-piece5-delete]",
    "render with face_payload.usd truncated": f"{A}::test_damaged_file[_render-piece6-truncate]",
    "render with a garbage root layer": f"{A}::test_garbage_root_layer[_render]",
    "manifest nested 200k deep": f"{C}::test_hostile_capture_refused[nested-200k-arrays]",
    "width/height 10^6": f"{C}::test_hostile_capture_refused[size-1e6]",
    "width/height 10^12": f"{C}::test_hostile_capture_refused[size-1e12]",
    "300-character names": f"{C}::test_hostile_capture_refused[camera-name-300]",
    "a NUL in a camera name": f"{C}::test_hostile_capture_refused[camera-name-nul]",
    "every light listed invalid": f"{C}::test_hostile_capture_refused[all-lights-invalid]",
    "disk full during ingest": f"{C}::test_hostile_capture_refused[disk-full]",
    "truncated chunk in relight": f"{F}::test_damaged_reflectance_chunk[truncate-_relight]",
    "empty chunk in relight": f"{F}::test_damaged_reflectance_chunk[empty-_relight]",
    "extended chunk in analyze": f"{F}::test_damaged_reflectance_chunk[extend-_analyze]",
    "truncated chunk in publish": f"{F}::test_damaged_reflectance_chunk[truncate-_publish]",
    "garbage array zarr.json": f"{F}::test_damaged_pieces[piece6-garbage-_relight]",
    "truncated map chunk in publish": f"{F}::test_damaged_pieces[piece4-truncate-_publish]",
    "missing coefficient EXR in relight": f"{A}::test_damaged_file[_relight-piece1-delete]",
    "missing coefficient EXR in render": f"{A}::test_damaged_file[_render-piece1-delete]",
    "missing coefficient EXR in an asset without records":
        f"{A}::test_render_names_the_face_prim_for_a_missing_file",
    "truncated .npz in validate": f"{A}::test_damaged_file[_validate-piece3-truncate]",
    "truncated .npz in relight": f"{A}::test_damaged_file[_relight-piece3-truncate]",
    "truncated .npz in render": f"{A}::test_damaged_file[_render-piece3-truncate]",
    "deleted view directions in render": f"{A}::test_damaged_file[_render-piece9-delete]",
    "a wrong-size coverage map": f"{A}::test_wrong_size_coverage_map[_render]",
    "stray library lines after a truncated file's error":
        f"{E}::test_relight_refuses_map[truncated_png-field]",
    "a finite 3e38 frame with intensity 0.25": (
        f"{C}::test_hostile_capture_refused[overflow-after-calibration]"),
    "face.usda with a sublayer outside the capture":
        f"{C}::test_hostile_capture_refused[usd-sublayer-outside]",
    "absolute-form request target without a token":
        f"{H}::test_hostile_request_is_refused_with_a_json_error[absolute-form info, no token]",
    "GET / without the token": f"{H}::test_hostile_request_is_refused_with_a_json_error"
                               "[page without the token]",
    "Origin not checked": f"{H}::test_hostile_request_is_refused_with_a_json_error"
                          "[POST from another origin]",
    "Content-Length -1": f"{H}::test_hostile_request_is_refused_with_a_json_error"
                         "[Content-Length -1]",
    "a 200 MB upload held in memory": f"{H}::test_an_upload_is_streamed_to_disk_not_held_in_memory",
    "uploads unbounded in total":
        f"{H}::test_uploads_are_streamed_under_their_caps_and_kept_for_the_session",
    "40 half-open connections": f"{H}::test_half_open_and_idle_connections_time_out",
    "USD composition errors on a shot are errors": (
        f"{S}::test_render_refuses_stage[payload-missing]"),
    **{f"malformed request: {case}": f"{H}::test_hostile_request_is_refused_with_a_json_error"
                                     f"[{case}]"
       for case in ["body []", "body null", 'body "str"', "seq x", "state str", "impulse abc",
                    "impulse Infinity", "orbit target of 2", "env 5000 characters",
                    "export path NUL", "export path 300 characters", "export path under /proc",
                    "orbit azimuth NaN", "export path a list", "env a non-image named .hdr",
                    "export path absolute outside"]},
}


@pytest.fixture(scope="module")
def collected() -> list[str]:
    """The ids of every test marked ``hostile``, as pytest collects them."""
    proc = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-m",
                           "hostile", "-p", "no:cacheprovider", "tests"], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return [line for line in proc.stdout.splitlines() if "::" in line]


def counts(ids: list[str]) -> dict[str, tuple[int, int]]:
    """kind of input -> (refusals, controls)."""
    files = {v: k for k, v in SUITE.items()}
    refusals, controls = Counter(), Counter()
    for test in ids:
        path, name = test.split("::", 1)
        kind = files[path]
        (controls if name.split("[")[0] in CONTROLS else refusals)[kind] += 1
    return {k: (refusals[k], controls[k]) for k in SUITE}


def readme_table() -> dict[str, tuple[int, int]]:
    """README's table of hostile cases: kind -> (refusals, controls), and its total row."""
    text = (ROOT / "README.md").read_text()
    section = text.split("## Reliability and security", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        m = re.match(r"\|\s*\**([^|*]+?)\**\s*\|\s*\**(\d+)\**\s*\|\s*\**(\d+)\**\s*\|", line)
        if m:
            rows[m.group(1)] = (int(m.group(2)), int(m.group(3)))
    return rows


def test_every_hostile_test_is_in_a_file_of_the_suite(collected):
    assert {t.split("::")[0] for t in collected} == set(SUITE.values())


def test_the_readme_table_counts_the_suite(collected):
    found = counts(collected)
    table = readme_table()
    expected = dict(found)
    expected["all"] = (sum(r for r, _ in found.values()), sum(c for _, c in found.values()))
    assert table == expected, f"README's table of hostile cases should read {expected}"


def test_at_least_150_refusals_over_every_kind_of_input(collected):
    found = counts(collected)
    assert sum(r for r, _ in found.values()) >= 150
    assert all(r > 0 for r, _ in found.values()), found


def test_every_case_the_issue_listed_is_in_the_suite(collected):
    missing = {why: test for why, test in ISSUE_CASES.items() if test not in collected}
    assert not missing, missing
