"""Colour management: OCIO configs, conversions, display transforms, what files declare.

The reference for conversions is colorimetry computed here from the standard primaries and
white points (normalised primary matrices, Bradford adaptation), not OCIO itself.
"""

from __future__ import annotations

import numpy as np
import OpenImageIO as oiio
import PyOpenColorIO as ocio
import pytest

from lightstage.core import colour, imageio
from lightstage.relight import environment
from lightstage.core.errors import EnvironmentMapError, LightstageError

REC709 = (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290)
AP1 = (0.713, 0.293, 0.165, 0.830, 0.128, 0.044, 0.32168, 0.33767)
BRADFORD = np.array([[0.8951, 0.2664, -0.1614], [-0.7502, 1.7135, 0.0367],
                     [0.0389, -0.0685, 1.0296]])


def xyz(x, y):
    return np.array([x / y, 1.0, (1 - x - y) / y])


def rgb_to_xyz(chromaticities):
    """Normalised primary matrix (SMPTE RP 177) of ``(rx, ry, gx, gy, bx, by, wx, wy)``."""
    rx, ry, gx, gy, bx, by, wx, wy = chromaticities
    primaries = np.stack([xyz(rx, ry), xyz(gx, gy), xyz(bx, by)], axis=1)
    return primaries * np.linalg.solve(primaries, xyz(wx, wy))


def bradford(white_src, white_dst):
    s, d = BRADFORD @ xyz(*white_src), BRADFORD @ xyz(*white_dst)
    return np.linalg.inv(BRADFORD) @ np.diag(d / s) @ BRADFORD


def rec709_to_acescg():
    return (np.linalg.inv(rgb_to_xyz(AP1)) @ bradford(REC709[6:], AP1[6:])
            @ rgb_to_xyz(REC709))


# --- conversion ------------------------------------------------------------------------------

def test_rec709_to_acescg_matches_the_standard_matrix():
    colours = np.array([[0.18, 0.18, 0.18], [1.0, 0.0, 0.0], [0.2, 0.5, 0.9], [4.0, 2.0, 0.1]],
                       np.float32)
    got = colour.convert(colours, "Linear Rec.709 (sRGB)", "ACEScg")
    want = colours.astype(np.float64) @ rec709_to_acescg().T
    assert got.dtype == np.float32 and got.shape == colours.shape
    assert np.allclose(got, want, rtol=1e-5, atol=1e-6)
    # aliases resolve to the same spaces; the way back inverts
    assert np.allclose(colour.convert(colours, "lin_rec709", "lin_ap1"), got, atol=1e-7)
    back = colour.convert(got, "ACEScg", "Linear Rec.709 (sRGB)")
    assert np.allclose(back, colours, rtol=1e-5, atol=1e-6)


def test_convert_keeps_shape_and_identity_copies():
    img = np.random.default_rng(0).random((5, 7, 3)).astype(np.float32)
    same = colour.convert(img, "ACEScg", "ACEScg")
    assert np.array_equal(same, img) and same is not img
    assert colour.convert(img, "Linear Rec.709 (sRGB)", "ACES2065-1").shape == (5, 7, 3)


def test_srgb_encoded_decodes_with_the_standard_curve():
    code = np.array([[0.0, 0.04, 0.5], [0.2, 0.8, 1.0]], np.float32)
    got = colour.convert(code, "sRGB Encoded Rec.709 (sRGB)", "Linear Rec.709 (sRGB)")
    want = np.where(code <= 0.04045, code / 12.92, ((code + 0.055) / 1.055) ** 2.4)
    # OCIO's curve is the C1-continuous form of IEC 61966-2-1 (break at 0.03929, not 0.04045):
    # the two differ by up to 2e-4 relative just above the break, and agree elsewhere
    assert np.allclose(got, want, rtol=2.5e-4, atol=1e-7)
    assert np.allclose(got[code > 0.05], want[code > 0.05], rtol=1e-6)


def test_unknown_colour_space_lists_known_ones():
    with pytest.raises(LightstageError, match="unknown colour space 'Nope'") as e:
        colour.convert(np.zeros((1, 3), np.float32), "Nope", "ACEScg")
    assert "ACEScg" in str(e.value)


# --- configs ---------------------------------------------------------------------------------

def test_default_config_is_the_builtin_one(monkeypatch):
    monkeypatch.delenv("OCIO", raising=False)
    cfg = colour.config()
    assert cfg is colour.config("ocio://default")       # cached per path
    assert "ACEScg" in colour.colorspace_names(cfg)


def test_ocio_environment_variable_is_honoured(tmp_path, monkeypatch):
    edited = ocio.Config.CreateFromFile("ocio://default")   # a fresh, editable object
    marker = ocio.ColorSpace(name="lightstage test space")
    edited.addColorSpace(marker)
    path = tmp_path / "studio.ocio"
    path.write_text(edited.serialize())
    monkeypatch.setenv("OCIO", str(path))
    cfg = colour.config()
    assert "lightstage test space" in colour.colorspace_names(cfg)
    assert "lightstage test space" not in colour.colorspace_names("ocio://default")
    # and conversions without an explicit config go through it
    assert colour.colorspace("lightstage test space") == "lightstage test space"


def test_bad_ocio_variable_or_path_names_it(tmp_path, monkeypatch):
    bad = tmp_path / "broken.ocio"
    bad.write_text("this: is: not: a config\n")
    monkeypatch.setenv("OCIO", str(bad))
    with pytest.raises(LightstageError, match=r"\$OCIO") as e:
        colour.config()
    assert str(bad) in str(e.value)
    with pytest.raises(LightstageError) as e:
        colour.config(tmp_path / "missing.ocio")
    assert "missing.ocio" in str(e.value)


# --- what files declare ----------------------------------------------------------------------

def test_exr_with_acescg_chromaticities_is_detected_and_converted(tmp_path):
    acescg = np.array([0.3, 0.6, 0.1], np.float32)
    img = np.broadcast_to(acescg, (16, 32, 3)).copy()
    path = tmp_path / "acescg.exr"
    spec = oiio.ImageSpec(32, 16, 3, oiio.FLOAT)
    spec.attribute("chromaticities", oiio.TypeDesc("float[8]"), AP1)
    out = oiio.ImageOutput.create(str(path))
    assert out.open(str(path), spec)
    out.write_image(img)
    out.close()
    info = imageio.image_info(path)
    assert colour.file_colorspace(info) == "ACEScg"
    env = environment.load(path)
    assert env.color_space == "Linear Rec.709 (sRGB)"
    assert env.metadata["file_colorspace"] == "ACEScg"
    want = np.linalg.solve(rec709_to_acescg(), acescg.astype(np.float64))
    assert np.allclose(env.radiance[3, 5], want, rtol=1e-5, atol=1e-6)
    # into an ACEScg working space it stays as it was
    same = environment.load(path, working_space="ACEScg")
    assert np.allclose(same.radiance, img, atol=1e-7)


def test_colour_space_attribute_round_trip(tmp_path):
    img = np.full((16, 32, 3), 0.5, np.float32)
    path = tmp_path / "tagged.exr"
    imageio.write_image(path, img, attributes={"oiio:ColorSpace": "ACEScg"})
    assert colour.file_colorspace(imageio.image_info(path)) == "ACEScg"
    env = environment.from_array(img, color_space="ACEScg")
    env.write(tmp_path / "written.exr")
    again = environment.load(tmp_path / "written.exr", working_space="ACEScg")
    assert again.metadata["file_colorspace"] == "ACEScg"
    assert np.allclose(again.radiance, img)


def test_untagged_files_read_as_linear_rec709(tmp_path):
    img = np.random.default_rng(2).random((16, 32, 3)).astype(np.float32) * 3
    for name in ("plain.exr", "plain.hdr", "plain.pfm", "plain.tif"):
        path = tmp_path / name
        imageio.write_image(path, img)
        declared = colour.file_colorspace(imageio.image_info(path))
        assert declared in (None, "Linear Rec.709 (sRGB)"), (name, declared)
        env = environment.load(path)
        assert env.color_space == "Linear Rec.709 (sRGB)"
        assert env.metadata["file_colorspace"] == "Linear Rec.709 (sRGB)"
        # .hdr is RGBE: 8-bit mantissas sharing the largest channel's exponent
        assert np.all(np.abs(env.radiance - img) <= img.max(axis=2, keepdims=True) / 128)
    assert colour.file_colorspace(imageio.image_info(tmp_path / "plain.exr")) is None


def test_png_environment_is_decoded_from_srgb(tmp_path):
    code = np.linspace(0, 1, 32 * 16 * 3).reshape(16, 32, 3).astype(np.float32)
    path = tmp_path / "ldr.png"
    imageio.write_image(path, code, dtype="uint16")
    env = environment.load(path)
    assert env.metadata["file_colorspace"] == "sRGB Encoded Rec.709 (sRGB)"
    c = np.round(code * 65535) / 65535
    want = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    assert np.allclose(env.radiance, want, rtol=2.5e-4, atol=1e-7)


def test_unmatched_chromaticities_and_unknown_tags_are_errors(tmp_path):
    info = imageio.ImageInfo(4, 2, 3, "float", ["R", "G", "B"],
                             {"chromaticities": (0.5, 0.3, 0.3, 0.5, 0.2, 0.1, 0.33, 0.33)})
    with pytest.raises(LightstageError, match="match none"):
        colour.file_colorspace(info)
    info = imageio.ImageInfo(4, 2, 3, "float", ["R", "G", "B"], {"colorSpace": "Martian RGB"})
    with pytest.raises(LightstageError, match="Martian RGB"):
        colour.file_colorspace(info)
    path = tmp_path / "martian.exr"
    imageio.write_image(path, np.ones((16, 32, 3), np.float32),
                        attributes={"colorSpace": "Martian RGB"})
    with pytest.raises(EnvironmentMapError, match="Martian RGB") as e:
        environment.load(path)
    assert str(path) in str(e.value)
    # an explicit colour space overrides what the file says
    env = environment.load(path, colorspace="Linear Rec.709 (sRGB)")
    assert np.allclose(env.radiance, 1.0)


# --- display ---------------------------------------------------------------------------------

def test_display_of_mid_grey():
    grey = np.full((2, 3, 3), 0.18, np.float32)
    default = colour.display(grey, "Linear Rec.709 (sRGB)")
    assert default.shape == grey.shape and default.dtype == np.float32
    assert np.all((default > 0) & (default < 1))
    plain = colour.display(grey, "Linear Rec.709 (sRGB)", "sRGB - Display", "Un-tone-mapped")
    # un-tone-mapped sRGB display: the sRGB inverse EOTF, 1.055 x^(1/2.4) - 0.055
    assert np.allclose(plain, 1.055 * 0.18 ** (1 / 2.4) - 0.055, atol=1e-4)
    assert np.abs(default - plain).max() > 0.02
    bright = colour.display(np.full((1, 3), 50.0, np.float32), "Linear Rec.709 (sRGB)",
                            view="Un-tone-mapped")
    assert np.all(bright == 1.0)                       # clipped to [0, 1]


def test_display_with_a_look_and_menus():
    cfg = colour.config("ocio://default")
    assert "sRGB - Display" in colour.displays(cfg)
    assert cfg.getDefaultView("sRGB - Display") in colour.views(cfg, "sRGB - Display")
    look = colour.looks(cfg)[0]
    # a saturated ACEScg colour outside Rec.709: the gamut-compression look changes it
    vivid = np.array([[0.02, 0.6, 0.01]], np.float32)
    with_look = colour.display(vivid, "ACEScg", looks=look, config=cfg)
    without = colour.display(vivid, "ACEScg", config=cfg)
    assert np.all((with_look >= 0) & (with_look <= 1))
    assert np.abs(with_look - without).max() > 1e-3


def test_unknown_display_view_look_are_named():
    grey = np.full((1, 3), 0.18, np.float32)
    with pytest.raises(LightstageError, match="unknown display 'Cinema'") as e:
        colour.display(grey, "ACEScg", display="Cinema")
    assert "sRGB - Display" in str(e.value)
    with pytest.raises(LightstageError, match="unknown view 'Filmic'") as e:
        colour.display(grey, "ACEScg", view="Filmic")
    assert "Un-tone-mapped" in str(e.value)
    with pytest.raises(LightstageError, match="unknown look 'Bleach'") as e:
        colour.display(grey, "ACEScg", looks="+Bleach")
    assert "Gamut Compression" in str(e.value)
    with pytest.raises(LightstageError, match="unknown colour space"):
        colour.display(grey, "Nope")


def test_standard_names_resolve_in_a_config_that_spells_them_differently(tmp_path):
    """A studio config with older names: the spec's default space still resolves."""
    studio = ocio.Config.CreateRaw()
    studio.addColorSpace(ocio.ColorSpace(name="Utility - Linear - sRGB"))
    assert colour.colorspace("Linear Rec.709 (sRGB)", studio) == "Utility - Linear - sRGB"
    path = tmp_path / "plain.exr"
    imageio.write_image(path, np.full((8, 16, 3), 0.25, np.float32))
    env = environment.load(path, config=studio)
    assert env.color_space == "Utility - Linear - sRGB"
    assert np.all(env.radiance == 0.25)
