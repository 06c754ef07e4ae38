"""What a command may replace: every command that writes, run through the real CLI on one tiny
capture. ``--out`` at the input, around it, at a user's folder or file is refused (exit 2, the
path named, nothing changed); a rerun replaces the command's own earlier output; a writer killed
at several points leaves the previous output whole and the next run no temporary."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import OpenImageIO as oiio
import pytest

from lightstage.core import writer
from lightstage.field.store import VERSION, ReflectanceField
from lightstage.core.errors import FieldError
from lightstage_tools import cli

DATA = Path(__file__).resolve().parents[2] / "lib" / "lightstage" / "data"
ENV = DATA / "envmaps" / "venice_sunset_1k.hdr"
SEITZ = DATA / "multilight" / "seitz"
TINY = ["--grid", "8x4", "--size", "32x24", "--cameras", "left:0"]


def digest(root: Path) -> str:
    """A hash of a whole tree: every path (hidden ones too), its type, mode and bytes."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        h.update(str(p.relative_to(root)).encode())
        h.update(oct(p.lstat().st_mode).encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def temporaries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob(f"*{writer.TMP_TAG}*"))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A tiny capture and its field, in a folder the tests copy from."""
    root = tmp_path_factory.mktemp("outputs")
    assert cli.main(["simulate", str(root / "cap"), *TINY]) == 0
    assert cli.main(["ingest", str(root / "cap"), "--out", str(root / "field")]) == 0
    return root


@pytest.fixture
def work(tiny, tmp_path):
    """A fresh copy of the tiny capture and field, beside a user's folder and a user's files."""
    for name in ("cap", "field"):
        shutil.copytree(tiny / name, tmp_path / name, symlinks=True)
    (tmp_path / "user").mkdir()
    (tmp_path / "user" / "notes.txt").write_text("the user's notes")
    (tmp_path / "notes.txt").write_text("a user's file")
    spec = oiio.ImageSpec(2, 2, 3, oiio.FLOAT)                 # a user's image, no stamp
    out = oiio.ImageOutput.create(str(tmp_path / "photo.exr"))
    out.open(str(tmp_path / "photo.exr"), spec)
    out.write_image(np.ones((2, 2, 3), np.float32))
    out.close()
    return tmp_path


#: command -> (argv with {out} and the inputs, the input for the "input" and "parent" cases,
#: whether it writes one file (else a folder))
COMMANDS = {
    "simulate": (["simulate", "{out}", *TINY], None, False),
    "ingest": (["ingest", "{cap}", "--out", "{out}"], "cap", False),
    "clothing": (["clothing", "{field}", "{field}", "--out", "{out}"], "field", False),
    "analyze --maps": (["analyze", "{field}", "--maps", "{out}"], "field", False),
    "relight": (["relight", "{field}", "--env", str(ENV), "--out", "{out}"], "field", True),
    "matte": (["matte", "{cap}", "--out", "{out}"], "cap", True),
    "matte-composite": (["matte-composite", "{cap}/matte.exr", "--field", "{field}", "--env",
                         str(ENV), "--out", "{out}"], "field", True),
    "import-ps": (["import-ps", "{seitz}", "--out", "{out}"], "seitz/buddha", False),
    "calibrate-response": (["calibrate-response", "{frame}0.exr", "{frame}1.exr", "--exposures",
                            "1,2", "--out", "{out}"], "cap/left/0000.exr", True),
    "calibrate-lights": (["calibrate-lights", "{frame}0.exr", "{frame}1.exr", "--out", "{out}"],
                         "cap/left/0000.exr", True),
}

#: where --out points: name -> path relative to the work folder ({input} is the command's input)
REFUSED = {
    "the input": "{input}",
    "inside the input": "{input}/zarr.json",
    "the input's parent": ".",
    "a user's folder": "user",
    "a user's file": "notes.txt",
    "a user's image": "photo.exr",
}


def _argv(command: str, work: Path, out: Path) -> list[str]:
    argv, _, _ = COMMANDS[command]
    if command == "import-ps" and not (work / "seitz").exists():
        shutil.copytree(SEITZ, work / "seitz")
    return [a.format(out=out, cap=work / "cap", field=work / "field", seitz=work / "seitz" /
                     "buddha", frame=work / "cap" / "left" / "000") for a in argv]


CASES = [(c, r) for c in COMMANDS for r in REFUSED
         if COMMANDS[c][1] is not None or "input" not in r
         if r != "inside the input" or COMMANDS[c][1] == "field"]


@pytest.mark.parametrize("command, where", CASES)
def test_out_over_inputs_or_what_is_not_ours_is_refused(work, capsys, command, where):
    _, given, _ = COMMANDS[command]
    out = work / REFUSED[where].format(input=given)
    argv = _argv(command, work, out)
    before = digest(work)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert f"lightstage {command.split()[0]}: error: " in err and str(out) in err, err
    assert digest(work) == before


RERUN = ["simulate", "ingest", "clothing", "relight"]


@pytest.mark.parametrize("command", RERUN)
def test_a_rerun_replaces_the_commands_own_output_with_normal_permissions(work, command,
                                                                          monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")      # images without today's date
    _, _, single = COMMANDS[command]
    out = work / ("out.exr" if single else "out")
    assert cli.main(_argv(command, work, out)) == 0
    first = digest(out.parent) if single else digest(out)
    if not single:
        (out / "stale.txt").write_text("from the first run")  # what only the old one has
    assert cli.main(_argv(command, work, out)) == 0
    assert temporaries(work) == []
    if single:
        assert digest(out.parent) == first                     # same input, same bytes
    else:
        assert not (out / "stale.txt").exists()
        assert json.loads((out / writer.MARKER).read_text())["tool"] == "lightstage"
    mask = os.umask(0)
    os.umask(mask)
    for p in [out, *out.rglob("*")] if not single else sorted(work.glob("out*")):
        expected = (0o777 if p.is_dir() else 0o666) & ~mask
        assert p.stat().st_mode & 0o777 == expected, p


def test_a_field_of_another_format_version_is_refused_naming_both(work):
    import zarr
    group = zarr.open_group(str(work / "field"), mode="r+", zarr_format=3)
    group.attrs["version"] = VERSION + 1
    with pytest.raises(FieldError) as e:
        ReflectanceField.open(work / "field")
    assert f"version {VERSION + 1}" in str(e.value) and f"version {VERSION}" in str(e.value)


# -- kills ------------------------------------------------------------------------------------
KILL_SCRIPT = """
    import sys, time
    from lightstage.core import writer
    from lightstage.field.store import ReflectanceField
    from lightstage_tools import cli
    point = sys.argv[3]
    def pause(where):
        print(where, flush=True)
        time.sleep(60)
    if point == "writing":                # the field half written, in its temporary
        commit = ReflectanceField.commit
        ReflectanceField.commit = lambda self: (pause(point), commit(self))[1]
    elif point == "swap":                 # finished, just before the exchange
        swap = writer._swap_in
        writer._swap_in = lambda tmp, out: (pause(point), swap(tmp, out))[1]
    elif point == "swapped":              # exchanged, the old field not yet removed
        exchange = writer.exchange
        writer.exchange = lambda a, b: (exchange(a, b), pause(point))
    cli.main(["ingest", sys.argv[1], "--out", sys.argv[2]])
"""


@pytest.mark.parametrize("point, survivor", [("writing", "old"), ("swap", "old"),
                                             ("swapped", "new")])
def test_a_killed_ingest_leaves_a_whole_field_and_the_next_run_no_temporary(work, point,
                                                                            survivor):
    out = work / "out"
    assert cli.main(["ingest", str(work / "cap"), "--out", str(out)]) == 0
    ReflectanceField.open(out, mode="r+").set_attrs(generation="old")
    old = digest(out)
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(KILL_SCRIPT),
                             str(work / "cap"), str(out), point],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout.readline().strip() == point
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    field = ReflectanceField.open(out)                  # whole: complete, either one
    assert (field.attrs.get("generation") == "old") == (survivor == "old")
    if survivor == "old":
        assert digest(out) == old
    assert temporaries(work)                            # the killed run's, until ...
    assert cli.main(["ingest", str(work / "cap"), "--out", str(out)]) == 0
    assert temporaries(work) == []                      # ... the next run removes them
    assert "generation" not in ReflectanceField.open(out).attrs


FOLDER_KILL_SCRIPT = """
    import sys, time
    from lightstage.core import writer
    from lightstage_tools import cli
    point = sys.argv[1]
    def pause(path):
        if path.name == "out":            # the output's own swap, not a piece's inside it
            print(point, flush=True)
            time.sleep(60)
    if point == "swap":                   # finished, just before the exchange
        swap = writer._swap_in
        writer._swap_in = lambda tmp, out: (pause(out), swap(tmp, out))[1]
    else:                                 # exchanged, the old output not yet removed
        exchange = writer.exchange
        writer.exchange = lambda a, b: (exchange(a, b), pause(b))
    cli.main(sys.argv[2:])
"""


@pytest.mark.parametrize("command", ["simulate", "clothing"])
@pytest.mark.parametrize("point", ["swap", "swapped"])
def test_a_killed_folder_writer_leaves_a_whole_output_and_the_next_run_no_temporary(
        work, command, point):
    out = work / "out"
    argv = _argv(command, work, out)
    assert cli.main(argv) == 0
    (out / "generation.txt").write_text("old")
    old = digest(out)
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(FOLDER_KILL_SCRIPT), point,
                             *argv], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == point
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    if point == "swap":
        assert digest(out) == old
    else:                                               # the new one, whole
        assert not (out / "generation.txt").exists() and (out / writer.MARKER).is_file()
    assert temporaries(work)
    assert cli.main(argv) == 0
    assert temporaries(work) == [] and not (out / "generation.txt").exists()


FILE_KILL_SCRIPT = """
    import sys, time
    from pathlib import Path
    from lightstage.core import writer
    from lightstage_tools import cli
    check = writer.check_file_output
    def check_then_pause(out, **kw):
        locked = list(Path(out).parent.glob(f".{Path(out).name}*.lock"))
        if locked and Path(out).name == "out.exr":  # its check just before the rename
            print("rename", flush=True)
            time.sleep(60)
        return check(out, **kw)
    writer.check_file_output = check_then_pause
    cli.main(sys.argv[1:])
"""


def test_a_killed_relight_leaves_the_old_image_and_the_next_run_no_temporary(work,
                                                                            monkeypatch):
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")      # the same bytes from each run
    out = work / "out.exr"
    argv = _argv("relight", work, out)
    assert cli.main(argv) == 0
    old = out.read_bytes()
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(FILE_KILL_SCRIPT), *argv],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout.readline().strip() == "rename"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=60)
    assert out.read_bytes() == old
    assert temporaries(work)
    assert cli.main(argv) == 0
    assert temporaries(work) == [] and out.read_bytes() == old


def test_a_command_imports_only_its_own_module():
    """`lightstage render ...` builds only the render subcommand's parser: the other
    commands' modules (publish, pipeline, ...) are not imported; with no command named, every
    subcommand is listed."""
    code = textwrap.dedent("""
        import sys
        from lightstage_tools import cli
        parser = cli.build_parser(cli._command_named(["-q", "render", "x.usda"]))
        loaded = sorted(m for m in sys.modules if m.startswith("lightstage_tools.")
                        and m.endswith("_cmd"))
        print(" ".join(loaded))
        """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["lightstage_tools.render_cmd"]
    assert cli._command_named(["-v", "nosuch"]) is None
    full = cli.build_parser()
    commands = full._subparsers._group_actions[0].choices
    assert set(commands) == set(cli.COMMANDS)
