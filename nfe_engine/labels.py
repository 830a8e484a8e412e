"""The 15 semantic labels of the official code, their palette, and the CelebAMask-HQ/BiSeNet mapping.

Dependency-free (plain Python) so the Blender add-on can use the very same palette.
"""

from __future__ import annotations

LABEL_NAMES = (
    "background",
    "skin",
    "brow",
    "eye",
    "glasses",
    "ear",
    "earring",
    "nose",
    "mouth",
    "lip",
    "neck",
    "necklace",
    "cloth",
    "hair",
    "hat",
)
NUM_LABELS = len(LABEL_NAMES)

# label -> sRGB colour (0..255); distinct hues, the usual face-parsing look.
PALETTE = (
    (0, 0, 0),  # background
    (204, 102, 51),  # skin
    (102, 51, 0),  # brow
    (0, 153, 255),  # eye
    (255, 255, 0),  # glasses
    (255, 153, 204),  # ear
    (255, 0, 255),  # earring
    (255, 204, 0),  # nose
    (102, 0, 153),  # mouth
    (255, 0, 51),  # lip
    (255, 204, 153),  # neck
    (0, 255, 204),  # necklace
    (0, 102, 204),  # cloth
    (51, 204, 51),  # hair
    (153, 153, 153),  # hat
)

CELEBAMASK_NAMES = (
    "background",
    "skin",
    "l_brow",
    "r_brow",
    "l_eye",
    "r_eye",
    "eye_g",
    "l_ear",
    "r_ear",
    "ear_r",
    "nose",
    "mouth",
    "u_lip",
    "l_lip",
    "neck",
    "neck_l",
    "cloth",
    "hair",
    "hat",
)
# CelebAMask-HQ / BiSeNet label (19 classes) -> our label (15 classes).
CELEBAMASK_TO_LABEL = (0, 1, 2, 2, 3, 3, 4, 5, 5, 6, 7, 8, 9, 9, 10, 11, 12, 13, 14)


def label_index(name: str) -> int:
    """Index of a label by name; raises ValueError listing the names."""
    try:
        return LABEL_NAMES.index(name)
    except ValueError:
        raise ValueError(f"unknown label {name!r}; labels are: {', '.join(LABEL_NAMES)}") from None
