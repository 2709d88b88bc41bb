"""Colour naming: sRGB -> CIELAB, CIEDE2000, the survey's terms and the rule that selected them, the
CIELAB namer (terms, shading, achromatic colours, modifiers, head terms) and the palette namer."""

from __future__ import annotations

import re
import subprocess
import sys
from importlib import resources

import numpy as np
import pytest

from trackref3d.errors import ConfigError
from trackref3d.language.cielab import delta_e_2000, linear_to_lab, srgb_to_lab, srgb_to_linear
from trackref3d.language.colors import (
    ACHROMATIC,
    BASIC_PALETTE,
    BASIC_TERMS,
    MODIFIERS,
    SURVEY_FILE,
    TERMS,
    ColorNamer,
    PaletteColorNamer,
    basic_term,
    color_name,
    default_terms,
    survey_colours,
)

# -- colour space --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("rgb", "lab"),
    [
        ((1.0, 1.0, 1.0), (100.0, 0.0, 0.0)),
        ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        ((1.0, 0.0, 0.0), (53.24, 80.09, 67.20)),
        ((0.0, 1.0, 0.0), (87.73, -86.18, 83.18)),
        ((0.0, 0.0, 1.0), (32.30, 79.19, -107.86)),
        ((0.5, 0.5, 0.5), (53.39, 0.0, 0.0)),
    ],
)
def test_srgb_to_lab_known_values(rgb, lab):
    np.testing.assert_allclose(srgb_to_lab(np.asarray(rgb)), lab, atol=0.01)


def test_srgb_linear_and_lab_shapes():
    assert srgb_to_linear(np.array([0.04045]))[0] == pytest.approx(0.04045 / 12.92)  # the linear segment's end
    assert srgb_to_linear(np.array([0.5]))[0] == pytest.approx(0.21404, abs=1e-5)
    batch = np.random.default_rng(0).uniform(0, 1, (4, 5, 3))
    assert srgb_to_lab(batch).shape == (4, 5, 3)
    np.testing.assert_allclose(srgb_to_lab(batch)[2, 3], srgb_to_lab(batch[2, 3]))
    np.testing.assert_allclose(linear_to_lab(srgb_to_linear(batch)), srgb_to_lab(batch))


# Sharma, Wu and Dalal (2005), Table 1: pairs 1, 7, 17 and 25.
SHARMA = [
    ((50.0, 2.6772, -79.7751), (50.0, 0.0, -82.7485), 2.0425),
    ((50.0, 0.0, 0.0), (50.0, -1.0, 2.0), 2.3669),
    ((50.0, 2.5, 0.0), (73.0, 25.0, -18.0), 27.1492),
    ((60.2574, -34.0099, 36.2677), (60.4626, -34.1751, 39.4387), 1.2644),
]


def test_ciede2000_matches_the_published_test_pairs():
    a = np.array([p for p, _, _ in SHARMA])
    b = np.array([q for _, q, _ in SHARMA])
    np.testing.assert_allclose(delta_e_2000(a, b), [e for *_, e in SHARMA], atol=1e-4)
    np.testing.assert_allclose(delta_e_2000(b, a), delta_e_2000(a, b))  # symmetric
    assert delta_e_2000(a, a) == pytest.approx(np.zeros(len(a)))


# -- the survey's terms --------------------------------------------------------------------------


def test_survey_subset_is_exactly_what_its_rule_selects():
    text = resources.files("trackref3d.language").joinpath("data", SURVEY_FILE).read_text(encoding="utf-8")
    header = [line for line in text.splitlines() if line.startswith("#")]
    assert any("xkcd.com/color/rgb.txt" in line for line in header) and any("CC0" in line for line in header)
    rows = [line.split("\t") for line in text.splitlines() if line and not line.startswith("#")]
    names = [n for n, _ in rows]
    assert len(names) == len(set(names)) == 32
    assert all(re.fullmatch(r"#[0-9a-f]{6}", h) for _, h in rows)
    survey_terms = [("grey" if t == "gray" else t) for t in TERMS]  # the survey spells "grey"
    allowed = {f"{m} {t}".strip() for t in survey_terms for m in ("", *MODIFIERS)}
    assert set(names) <= allowed  # nothing outside the rule
    assert set(survey_terms) <= set(names)  # every head term is there
    # The rule's only names absent from the survey: light / dark black and white.
    assert allowed - set(names) == {f"{m} {t}" for m in MODIFIERS for t in ("black", "white")}
    assert dict(rows)["teal"] == "#029386" and dict(rows)["grey"] == "#929591"  # the survey's own values


def test_survey_colours_and_the_default_vocabulary():
    survey = survey_colours()
    assert "gray" in survey and "grey" not in survey and "light gray" in survey
    assert survey["red"] == pytest.approx((229 / 255, 0.0, 0.0))
    terms = default_terms()
    assert set(survey) - set(terms) == {"light gray", "dark gray"}
    assert {basic_term(n) for n in terms} == set(TERMS) and len(BASIC_TERMS) == 11 and set(ACHROMATIC) <= set(BASIC_TERMS)


@pytest.mark.parametrize(
    ("name", "head"),
    [
        ("blue", "blue"),
        ("light blue", "blue"),
        ("Dark  Green", "green"),
        ("grey", "gray"),
        ("light grey", "gray"),
        ("gray", "gray"),
        ("teal", "teal"),
        ("dark teal", "teal"),
        ("light", "light"),
    ],
)
def test_basic_term(name, head):
    assert basic_term(name) == head


# -- the CIELAB namer ----------------------------------------------------------------------------


@pytest.mark.parametrize("term", sorted(default_terms()))
def test_survey_colours_name_themselves_lit_and_shaded(term):
    namer = ColorNamer()
    rgb = np.asarray(default_terms()[term])
    assert namer.name(rgb) == term
    assert namer.name(rgb * 0.7) == term  # a shaded surface (x0.7 of the encoded colour) keeps its name
    d = namer.distances(rgb)
    assert d[term] == (pytest.approx(0.0, abs=1e-9) if basic_term(term) not in ACHROMATIC else min(d.values()))


def test_achromatic_colours_and_modifiers():
    namer = ColorNamer()
    assert namer.name((0.5, 0.5, 0.5)) == "gray" and namer.name((0.55, 0.55, 0.57)) == "gray"
    assert namer.name((0.04, 0.04, 0.05)) == "black" and namer.name((0.1, 0.1, 0.11)) == "black"
    assert namer.name((0.95, 0.95, 0.95)) == "white" and namer.name((0.7, 0.7, 0.7)) == "white"  # white in shade
    assert namer.name((0.6, 0.8, 1.0)) == "light blue" and namer.name((0.1, 0.3, 0.1)) == "dark green"
    assert namer.name((1.0, 0.8, 0.85)) == "light pink" and namer.name((0.2, 0.1, 0.02)) == "dark brown"
    assert namer.name((0.0, 0.2, 0.7)) == "blue"  # a saturated blue in shade is blue, not dark blue
    with_grays = ColorNamer(palette=survey_colours())  # the survey's light and dark grey as well
    assert with_grays.name((0.85, 0.86, 0.84)) == "light gray" and with_grays.name((0.2, 0.2, 0.2)) == "dark gray"


@pytest.mark.parametrize("name", sorted(BASIC_PALETTE))
def test_synthref_palette_colours_keep_their_head_term_in_shade(name):
    namer = ColorNamer()
    for shade in (0.7, 0.85, 1.0):
        assert basic_term(namer.name(np.asarray(BASIC_PALETTE[name]) * shade)) == name, shade
    rng = np.random.default_rng(0)  # an object: shading varies over its pixels, plus the generator's 4% noise
    shades = rng.uniform(0.62, 1.0, (300, 1)) * (1 + rng.normal(0, 0.04, (300, 1)))
    pixels = np.clip(np.asarray(BASIC_PALETTE[name]) * shades, 0, 1)
    assert basic_term(namer.of_pixels((pixels * 255).round().astype(np.uint8))) == name


def test_colour_of_mask_ignores_background_rim_and_small_masks():
    image = np.zeros((20, 20, 3), np.uint8)
    image[:] = (150, 100, 60)  # a wooden table
    mask = np.zeros((20, 20), bool)
    mask[4:14, 4:14] = True
    image[5:13, 5:13] = (np.asarray(BASIC_PALETTE["blue"]) * 0.9 * 255).astype(np.uint8)  # the mask's rim is table
    for namer in (ColorNamer(), PaletteColorNamer()):
        assert namer.of_mask(image, mask) == "blue"
        assert color_name(image, mask, namer) == "blue"
        tiny = np.zeros((20, 20), bool)
        tiny[0, :3] = True
        assert namer.of_mask(image, tiny) is None
        with pytest.raises(ValueError, match="do not match"):
            namer.of_mask(image, mask[:10])


# -- the palette namer ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(BASIC_PALETTE))
def test_palette_namer_names_shaded_palette_colours(name):
    namer = PaletteColorNamer()
    for shade in (0.62, 0.8, 1.0):  # SynthRef's shading range
        assert namer.name(np.asarray(BASIC_PALETTE[name]) * shade) == name, shade
    rng = np.random.default_rng(0)
    shades = rng.uniform(0.62, 1.0, (300, 1)) * (1 + rng.normal(0, 0.04, (300, 1)))
    pixels = np.clip(np.asarray(BASIC_PALETTE[name]) * shades, 0, 1)
    assert namer.of_pixels((pixels * 255).round().astype(np.uint8)) == name


def test_namer_options_are_checked():
    for cls in (ColorNamer, PaletteColorNamer):
        with pytest.raises(ConfigError, match="shade_min"):
            cls(shade_min=0.0)
        with pytest.raises(ConfigError, match="palette is empty"):
            cls(palette={})
        with pytest.raises(ConfigError, match="3 numbers"):
            cls(palette={"red": (1.5, 0.0, 0.0)})
    with pytest.raises(ConfigError, match="shade_steps"):
        ColorNamer(shade_steps=0)
    with pytest.raises(ConfigError, match="hue_scale"):
        PaletteColorNamer(hue_scale=0.0)
    assert ColorNamer(shade_min=1.0).name((0.7, 0.7, 0.7)) == "gray"  # no shading allowed: nearer gray than white


def test_language_depends_on_no_stage_package():
    code = (
        "import sys, trackref3d.language; "
        "print(sorted(m for m in sys.modules if m.startswith(('trackref3d.synth', 'trackref3d.consensus', "
        "'trackref3d.perception', 'trackref3d.tracking', 'trackref3d.field', 'torch'))))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
