"""Starting ``lightstage view`` as a TD would (its own process) and the headless Chromium that
drives it, for the tests (tests/tools/test_view.py) and the benchmark (benchmarks/bench_view.py)."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
from pathlib import Path

#: Debian's Chromium (``make browser`` installs it) and the flags it runs headless with.
CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


@contextlib.contextmanager
def viewer_process(asset: Path, work: Path, resolution: tuple[int, int], extra=()):
    """Run ``lightstage view ASSET --port 0 --res WxH [EXTRA...]`` in ``work`` (its log in
    ``work/view.log``) and yield the URL it prints (``http://HOST:PORT/?token=TOKEN``: open
    it to get the session's cookie); SIGTERM it on the way out. Raises RuntimeError, with the
    log, when it does not start."""
    log = open(work / "view.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "lightstage_tools.cli", "view",
                             str(Path(asset).resolve()), "--port", "0", "--res",
                             f"{resolution[0]}x{resolution[1]}", *map(str, extra)], cwd=work,
                            stdout=subprocess.PIPE, stderr=log, text=True)
    try:
        line = proc.stdout.readline()
        if "http://" not in line:
            log.flush()
            raise RuntimeError(f"lightstage view did not start: {line}"
                               f"{(work / 'view.log').read_text()}")
        yield line.split()[2]
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
