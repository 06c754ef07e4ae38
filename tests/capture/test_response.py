"""Response-curve recovery against a known simulated camera."""

import subprocess
import sys

import numpy as np

from lightstage.capture import manifest as capture
from lightstage.core import imageio


def crf(x):
    """A camera's response: exposure -> code in [0, 1] (gamma with a soft shoulder)."""
    return np.clip(1.02 * (x ** (1 / 2.2)) / (1 + 0.02 * x ** (1 / 2.2)), 0, 1)


def test_calibrate_response_recovers_known_curve(tmp_path):
    rng = np.random.default_rng(0)
    H, W = 64, 96
    yy, xx = np.mgrid[0:H, 0:W]
    radiance = np.exp(rng.normal(0, 0.8, (H, W, 1))) * np.array([1.0, 0.8, 0.6]) \
        * (0.2 + xx[..., None] / W)
    times = [0.05, 0.2, 0.8, 3.2]
    paths = []
    for k, t in enumerate(times):
        code = np.round(crf(radiance * t) * 255) / 255
        path = tmp_path / f"ev{k}.png"
        imageio.write_image(path, code, dtype="uint8")
        paths.append(path)
    out = tmp_path / "response.csv"
    r = subprocess.run([sys.executable, "-m", "lightstage_tools.cli", "calibrate-response",
                        *map(str, paths), "--exposures", ",".join(map(str, times)),
                        "--out", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    table = capture.read_response_csv(out)          # the capture reader accepts it
    codes = table[:, 0]
    # the known inverse response, normalised at the top code like the tool's output
    fine = np.linspace(0, 1, 200001)  # crf(1) = 1: the top code
    inverse = np.interp(codes, crf(fine), fine)
    inverse /= inverse[-1]
    mid = (codes > 20 / 255) & (codes < 235 / 255)
    err = np.abs(table[mid, 1:] - inverse[mid, None]) / inverse[mid, None]
    print(f"response: median relative error {np.median(err):.4f}, max {err.max():.4f}")
    assert np.median(err) < 0.03 and err.max() < 0.1
    enc = capture.Encoding("response", response=table)
    lin = enc.to_linear(np.full((1, 1, 3), 128 / 255))
    np.testing.assert_allclose(lin[0, 0], np.interp(128 / 255, codes, inverse), rtol=0.05)


def test_calibrate_response_rejects_bad_input(tmp_path):
    a = tmp_path / "a.png"
    imageio.write_image(a, np.zeros((4, 4, 3)), dtype="uint16")
    r = subprocess.run([sys.executable, "-m", "lightstage_tools.cli", "calibrate-response",
                        str(a), str(a), "--exposures", "1,2", "--out", str(tmp_path / "r.csv")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "a.png" in r.stderr and "8-bit" in r.stderr
