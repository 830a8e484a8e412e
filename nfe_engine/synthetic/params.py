"""Parameters of a synthetic head, and the fixed map from a Gaussian latent to them.

`params_from_latent(z)` is the generative definition of the world: coordinate k of z becomes
u_k = Phi(z_k) (the standard normal CDF, so each u_k is uniform on [0, 1]); continuous parameters are
affine in u_k, discrete choices are thresholds on u_k. Coordinates 0..95 drive geometry (shapes,
sizes, positions, styles, which optional parts exist), 96..127 drive appearance (colours, texture
noise); unused coordinates in those ranges are reserved, and the rest of a longer latent is unused.
So `combine(geometry_of=a, appearance_of=b)` is the head of the latent (z_a[:96], z_b[96:]).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import NFEError

LATENT_DIM = 128
GEOMETRY_DIMS = range(0, 96)
APPEARANCE_DIMS = range(96, 128)

HAIR_STYLES = ("none", "buzz", "short", "bob", "long", "bun", "ponytail")
# cumulative thresholds on u for the hair style (probabilities 4, 8, 30, 20, 24, 7, 7 %)
_HAIR_CDF = (0.04, 0.12, 0.42, 0.62, 0.86, 0.93, 1.0)

# Anny local changes that shape the head, face and neck, one latent coordinate each (value = 0.7 * (2u - 1)).
SHAPE_CHANGES = (
    "head-scale-vert-incr",
    "head-scale-horiz-incr",
    "head-scale-depth-incr",
    "head-back-scale-depth-incr",
    "head-fat-incr",
    "forehead-scale-vert-incr",
    "forehead-trans-forward",
    "forehead-temple-incr",
    "nose-trans-forward",
    "nose-trans-up",
    "nose-scale-vert-incr",
    "nose-scale-horiz-incr",
    "nose-scale-depth-incr",
    "nose-point-width-incr",
    "nose-hump-incr",
    "nose-point-up",
    "nose-flaring-incr",
    "nose-nostrils-width-incr",
    "mouth-scale-horiz-incr",
    "mouth-scale-vert-incr",
    "mouth-upperlip-volume-incr",
    "mouth-lowerlip-volume-incr",
    "mouth-cupidsbow-incr",
    "mouth-trans-forward",
    "mouth-angles-up",
    "chin-prominent-incr",
    "chin-width-incr",
    "chin-height-incr",
    "chin-jaw-drop-incr",
    "chin-bones-incr",
    "l-cheek-bones-incr",
    "r-cheek-bones-incr",
    "l-cheek-volume-incr",
    "r-cheek-volume-incr",
    "l-eye-scale-incr",
    "r-eye-scale-incr",
    "l-eye-trans-up",
    "r-eye-trans-up",
    "eyebrows-trans-up",
    "eyebrows-angle-up",
    "l-ear-scale-incr",
    "r-ear-scale-incr",
    "l-ear-flap-incr",
    "r-ear-flap-incr",
    "neck-scale-horiz-incr",
    "measure-neck-circ-incr",
)
NOSE_SIZE_CHANGES = ("nose-scale-vert-incr", "nose-scale-horiz-incr", "nose-scale-depth-incr", "nose-volume-incr")


def _phi(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.vectorize(math.erf)(x / math.sqrt(2.0)))


@dataclass
class HeadParams:
    """geometry: shapes, sizes, styles and which optional parts exist; appearance: colours and texture."""

    geometry: dict = field(default_factory=dict)
    appearance: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        return {"geometry": self.geometry, "appearance": self.appearance}

    def copy(self) -> HeadParams:
        return copy.deepcopy(self)


def _pick(u: float, cdf, names):
    for threshold, name in zip(cdf, names):
        if u <= threshold:
            return name
    return names[-1]


def params_from_latent(z) -> HeadParams:
    """The head of latent z (at least 128 values; a (1, N) array as EG3D's seeds give is accepted)."""
    z = np.asarray(z, dtype=np.float64).reshape(-1)
    if z.size < LATENT_DIM:
        raise NFEError(f"a synthetic head needs a latent of at least {LATENT_DIM} values, got {z.size}")
    u = _phi(z[:LATENT_DIM])
    g = iter(u[list(GEOMETRY_DIMS)])
    a = iter(u[list(APPEARANCE_DIMS)])
    nxt = lambda it: float(next(it))  # noqa: E731
    geo: dict = {}
    geo["phenotype"] = {
        "gender": nxt(g),
        "age": 0.55 + 0.45 * nxt(g),
        "muscle": nxt(g),
        "weight": 0.2 + 0.6 * nxt(g),
        "height": nxt(g),
        "proportions": nxt(g),
    }
    geo["local_changes"] = {name: 0.7 * (2 * nxt(g) - 1) for name in SHAPE_CHANGES}
    jaw, smile, brow_raise, which = nxt(g), nxt(g), nxt(g), nxt(g)
    geo["facial_actions"] = {
        "jawOpen": 0.15 + 0.5 * (jaw - 0.7) / 0.3 if jaw > 0.7 else 0.0,
        "mouthSmileLeft": 0.2 + 0.6 * (smile - 0.6) / 0.4 if smile > 0.6 else 0.0,
        "mouthSmileRight": 0.2 + 0.6 * (smile - 0.6) / 0.4 if smile > 0.6 else 0.0,
        "browInnerUp": 0.6 * (brow_raise - 0.75) / 0.25 if brow_raise > 0.75 else 0.0,
        "browOuterUpLeft": 0.6 * (brow_raise - 0.75) / 0.25 if brow_raise > 0.75 and which > 0.3 else 0.0,
        "browOuterUpRight": 0.6 * (brow_raise - 0.75) / 0.25 if brow_raise > 0.75 and which > 0.3 else 0.0,
    }
    geo["brow_threshold"] = 0.5 + 0.3 * nxt(g)  # lower = thicker brows
    geo["hair"] = {
        "style": _pick(nxt(g), _HAIR_CDF, HAIR_STYLES),
        "volume": 0.6 + 0.9 * nxt(g),
        "length": nxt(g),
        "fringe": max(0.0, (nxt(g) - 0.6) / 0.4),
        "hairline": nxt(g),
    }
    geo["glasses"] = {"present": nxt(g) < 0.2, "width": nxt(g), "height": nxt(g)}
    geo["earrings"] = {"present": nxt(g) < 0.2, "size": nxt(g)}
    geo["necklace"] = {"present": nxt(g) < 0.15}
    geo["hat"] = {"present": nxt(g) < 0.1, "depth": nxt(g)}
    geo["cloth"] = {"collar": nxt(g), "shoulders": nxt(g)}
    app: dict = {
        "skin_tone": nxt(a),
        "skin_hue": nxt(a),
        "lip_tint": nxt(a),
        "hair_colour": nxt(a),
        "hair_grey": max(0.0, (nxt(a) - 0.85) / 0.15),
        "brow_darkness": nxt(a),
        "iris": nxt(a),
        "cloth_hue": nxt(a),
        "cloth_saturation": nxt(a),
        "cloth_value": nxt(a),
        "glasses_hue": nxt(a),
        "glasses_value": nxt(a),
        "metal": nxt(a),
        "hat_hue": nxt(a),
        "hat_value": nxt(a),
        "background_hue": nxt(a),
        "background_saturation": nxt(a),
        "background_value": nxt(a),
        "texture": 0.06 * nxt(a),
        "texture_phase": [nxt(a), nxt(a), nxt(a)],
    }
    return HeadParams(geo, app)


def combine(geometry_of: HeadParams, appearance_of: HeadParams) -> HeadParams:
    """The head with a's geometry and b's appearance (the oracle of a style transfer)."""
    return HeadParams(copy.deepcopy(geometry_of.geometry), copy.deepcopy(appearance_of.appearance))


# ---------------------------------------------------------------------------------------------------
# Oracle edits: semantic changes of geometry parameters whose true result the world then renders.

_LENGTH_ORDER = ("none", "buzz", "short", "bob", "long")


def _hair_longer(p: HeadParams) -> None:
    hair = p.geometry["hair"]
    style = hair["style"] if hair["style"] in _LENGTH_ORDER else "bob"
    hair["style"] = _LENGTH_ORDER[min(_LENGTH_ORDER.index(style) + 1, len(_LENGTH_ORDER) - 1)]
    hair["length"] = max(hair["length"], 0.7) if hair["style"] == "long" else hair["length"]


def _hair_shorter(p: HeadParams) -> None:
    hair = p.geometry["hair"]
    style = hair["style"] if hair["style"] in _LENGTH_ORDER else "long"
    hair["style"] = _LENGTH_ORDER[max(_LENGTH_ORDER.index(style) - 1, 0)]


def _set(path: tuple, value):
    def edit(p: HeadParams) -> None:
        d = p.geometry
        for key in path[:-1]:
            d = d[key]
        d[path[-1]] = value

    return edit


def _nose(scale: float):
    def edit(p: HeadParams) -> None:
        for name in NOSE_SIZE_CHANGES:
            p.geometry["local_changes"][name] = scale

    return edit


def _actions(**values):
    def edit(p: HeadParams) -> None:
        p.geometry["facial_actions"].update(values)

    return edit


def _brows(delta: float):
    def edit(p: HeadParams) -> None:
        p.geometry["brow_threshold"] = float(np.clip(p.geometry["brow_threshold"] + delta, 0.25, 0.85))

    return edit


EDITS = {
    "hair_longer": _hair_longer,
    "hair_shorter": _hair_shorter,
    "bald": _set(("hair", "style"), "none"),
    "add_glasses": _set(("glasses", "present"), True),
    "remove_glasses": _set(("glasses", "present"), False),
    "add_hat": _set(("hat", "present"), True),
    "remove_hat": _set(("hat", "present"), False),
    "add_earrings": _set(("earrings", "present"), True),
    "remove_earrings": _set(("earrings", "present"), False),
    "add_necklace": _set(("necklace", "present"), True),
    "remove_necklace": _set(("necklace", "present"), False),
    "bigger_nose": _nose(0.9),
    "smaller_nose": _nose(-0.9),
    "open_mouth": _actions(jawOpen=0.6),
    "close_mouth": _actions(jawOpen=0.0),
    "smile": _actions(mouthSmileLeft=0.8, mouthSmileRight=0.8),
    "raise_brows": _actions(browInnerUp=0.8, browOuterUpLeft=0.8, browOuterUpRight=0.8),
    "thicker_brows": _brows(-0.15),
    "thinner_brows": _brows(0.15),
}


def apply_edit(params: HeadParams, name: str) -> HeadParams:
    """A copy of `params` after the named oracle edit; NFEError lists the edits for an unknown name."""
    if name not in EDITS:
        raise NFEError(f"unknown edit {name!r}; edits: {', '.join(EDITS)}")
    edited = params.copy()
    EDITS[name](edited)
    return edited
