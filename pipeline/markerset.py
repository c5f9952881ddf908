"""The lab's 37-marker layout (Table 1 of the lab paper, ``000_*``): 4 head and 33 face markers.

Labels are the canonical names used everywhere in the pipeline (manifests, arrays, C3D files).
"""

from __future__ import annotations

__all__ = ["AREAS", "FACE", "HEAD", "LABELS", "LIPS", "MOUTH13"]

# Table 1 area -> labels, in the order of the table. Left/right are the actor's.
AREAS: dict[str, tuple[str, ...]] = {
    "head": ("HEAD_FL", "HEAD_FR", "HEAD_BL", "HEAD_BR"),
    "eyebrow": ("BROW_L_IN", "BROW_L_MID", "BROW_L_OUT", "BROW_R_IN", "BROW_R_MID", "BROW_R_OUT"),
    "orbital_upper": ("ORB_UP_L", "ORB_UP_R"),
    "eyelids": ("LID_UP_L", "LID_LO_L", "LID_UP_R", "LID_LO_R"),
    "ear": ("EAR_L", "EAR_R"),
    "orbital_lower": ("ORB_LO_L", "ORB_LO_R"),
    "nostril": ("NOSTRIL_L", "NOSTRIL_R"),
    "puffer": ("PUFF_L", "PUFF_R"),
    "lip_mouth": (
        "MOUTH_CORNER_L", "MOUTH_CORNER_R", "LIP_UP_L", "LIP_UP_R", "LIP_LO_L", "LIP_LO_R",
    ),
    "jaw_end": ("JAW_L", "JAW_R"),
    "nose_bridge": ("NOSE_BRIDGE",),
    "nose_tip": ("NOSE_TIP",),
    "upper_tip": ("LIP_UP_MID",),
    "lower_tip": ("LIP_LO_MID",),
    "chin": ("CHIN",),
}

LABELS: tuple[str, ...] = tuple(label for labels in AREAS.values() for label in labels)
HEAD: tuple[str, ...] = AREAS["head"]
FACE: tuple[str, ...] = tuple(label for label in LABELS if label not in HEAD)

# The lips and mouth group used for accuracy figures: the six lip/mouth markers and both tips.
LIPS: tuple[str, ...] = (*AREAS["lip_mouth"], "LIP_UP_MID", "LIP_LO_MID")

# The paper's 13 mouth feature points.
MOUTH13: tuple[str, ...] = (
    *LIPS, "CHIN", "JAW_L", "JAW_R", "PUFF_L", "PUFF_R",
)

assert len(LABELS) == 37 and len(FACE) == 33 and len(MOUTH13) == 13
