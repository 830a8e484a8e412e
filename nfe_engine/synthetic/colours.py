"""Albedo colours of the synthetic world's parts, from the appearance parameters.

Skin tones run from light to deep along a ramp of typical tones with a small hue shift; hair from
black through browns and auburn to blond, with greying; iris from brown to blue-grey; cloth, hat,
glasses and background colours are free hues with bounded saturation and value.
"""

from __future__ import annotations

import colorsys

import torch


def _lerp_palette(stops: list[tuple[float, float, float]], t: float) -> torch.Tensor:
    x = min(max(t, 0.0), 1.0) * (len(stops) - 1)
    i = min(int(x), len(stops) - 2)
    f = x - i
    return torch.tensor([(1 - f) * a + f * b for a, b in zip(stops[i], stops[i + 1])])


def _hsv(h, s, v) -> torch.Tensor:
    return torch.tensor(colorsys.hsv_to_rgb(h % 1.0, s, v))


SKIN = [(0.97, 0.84, 0.74), (0.90, 0.71, 0.58), (0.76, 0.55, 0.41), (0.55, 0.37, 0.25), (0.33, 0.21, 0.14)]
HAIR = [
    (0.05, 0.04, 0.035),
    (0.17, 0.10, 0.06),
    (0.36, 0.22, 0.12),
    (0.55, 0.26, 0.12),
    (0.72, 0.55, 0.32),
    (0.88, 0.76, 0.52),
]
IRIS = [(0.22, 0.12, 0.06), (0.42, 0.30, 0.13), (0.30, 0.42, 0.22), (0.28, 0.44, 0.66), (0.50, 0.55, 0.58)]


def colours(app: dict) -> dict[str, torch.Tensor]:
    """Albedo of every part from the appearance parameters."""
    skin = _lerp_palette(SKIN, app["skin_tone"]) * torch.tensor(
        [1.0 + 0.06 * (app["skin_hue"] - 0.5), 1.0, 1.0 - 0.08 * (app["skin_hue"] - 0.5)]
    )
    hair = torch.lerp(_lerp_palette(HAIR, app["hair_colour"]), torch.tensor([0.78, 0.77, 0.75]), app["hair_grey"])
    return {
        "skin": skin.clamp(0, 1),
        "lip": (skin * torch.tensor([0.86, 0.55 + 0.1 * app["lip_tint"], 0.56 + 0.1 * app["lip_tint"]])).clamp(0, 1),
        "brow": hair * (0.75 - 0.35 * app["brow_darkness"]),
        "hair": hair,
        "mouth": torch.tensor([0.42, 0.14, 0.14]),
        "cavity": skin * 0.6,
        "iris": _lerp_palette(IRIS, app["iris"]),
        "cloth": _hsv(app["cloth_hue"], 0.15 + 0.7 * app["cloth_saturation"], 0.15 + 0.8 * app["cloth_value"]),
        "glasses": _hsv(app["glasses_hue"], 0.35, 0.05 + 0.5 * app["glasses_value"]),
        "metal": torch.tensor([0.86, 0.68, 0.32]) if app["metal"] < 0.5 else torch.tensor([0.80, 0.80, 0.83]),
        "hat": _hsv(app["hat_hue"], 0.55, 0.2 + 0.7 * app["hat_value"]),
        "background": _hsv(
            app["background_hue"], 0.45 * app["background_saturation"], 0.3 + 0.65 * app["background_value"]
        ),
    }
