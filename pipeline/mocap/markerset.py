"""The lab's 37-marker layout (Table 1 of the lab paper, ``000_*``): 4 head and 33 face markers.

Labels are the canonical names used everywhere in the pipeline (manifests, arrays, C3D files);
a label from a file is compared in its :func:`normalise_label` form.
"""

from __future__ import annotations

import difflib
import re
from collections.abc import Mapping, Sequence

__all__ = [
    "AREAS", "FACE", "HEAD", "LABELS", "LIPS", "MOUTH13", "NEUTRAL_FACE_MM",
    "nearest_labels", "normalise_label", "role_names",
]


def normalise_label(label: str) -> str:
    """Canonical form of a marker label (as a C3D file or a manifest spells it).

    Drops a subject prefix (everything up to the last ``:``), strips whitespace, replaces inner
    whitespace runs by ``_`` and upper-cases.

    Examples
    --------
    >>> normalise_label("actor01:Lip Up Mid ")
    'LIP_UP_MID'
    """
    name = label.rsplit(":", 1)[-1]
    return re.sub(r"\s+", "_", name.strip()).upper()


def nearest_labels(label: str, choices: Sequence[str], n: int = 3) -> list[str]:
    """Up to ``n`` of ``choices`` spelt most like ``label`` (case-insensitive), for "did you mean".

    Examples
    --------
    >>> nearest_labels("Section10-2", ["section10-2", "section10-3", "root-1"])
    ['section10-2', 'section10-3']
    """
    folded = {c.casefold(): c for c in choices}
    return [folded[c] for c in difflib.get_close_matches(label.casefold(), list(folded), n=n, cutoff=0.6)]


def role_names(labels: Sequence[str], roles: Mapping[str, str]) -> list[str]:
    """Each label's Table 1 role (``roles[label]``), or ``"?" + label`` when it has none.

    The code that needs to know which marker is the lower lip or the chin is written in Table 1's
    labels (the roles); a lab's own marker set says which of its labels plays which role. A label
    without a role can never be taken for one, even when it is spelt like a Table 1 label.

    Examples
    --------
    >>> role_names(["section13-2", "Unlabeled1"], {"section13-2": "LIP_LO_MID"})
    ['LIP_LO_MID', '?Unlabeled1']
    """
    return [roles[x] if x in roles else f"?{x}" for x in labels]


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

# The actor's neutral face in the head frame, millimetres: X to the actor's left, Y up, Z forward
# (out of the face), origin between the ears. Headband markers asymmetric (as a rigid-body
# definition needs), about 13 cm above the ear line. The sample generator's actor wears it, and
# ``character init`` fits it to any mesh.
NEUTRAL_FACE_MM: dict[str, tuple[float, float, float]] = {
    "HEAD_FL": (38.0, 135.0, 55.0),
    "HEAD_FR": (-42.0, 131.0, 47.0),
    "HEAD_BL": (50.0, 127.0, -45.0),
    "HEAD_BR": (-46.0, 139.0, -62.0),
    "BROW_L_IN": (14.0, 31.0, 93.0),
    "BROW_L_MID": (32.0, 35.0, 89.0),
    "BROW_L_OUT": (50.0, 30.0, 78.0),
    "BROW_R_IN": (-14.0, 31.0, 93.0),
    "BROW_R_MID": (-32.0, 35.0, 89.0),
    "BROW_R_OUT": (-50.0, 30.0, 78.0),
    "ORB_UP_L": (36.0, 21.0, 86.0),
    "ORB_UP_R": (-36.0, 21.0, 86.0),
    "LID_UP_L": (32.0, 11.0, 89.0),
    "LID_LO_L": (32.0, 0.0, 87.0),
    "LID_UP_R": (-32.0, 11.0, 89.0),
    "LID_LO_R": (-32.0, 0.0, 87.0),
    "EAR_L": (72.0, -4.0, 6.0),
    "EAR_R": (-72.0, -4.0, 6.0),
    "ORB_LO_L": (35.0, -13.0, 85.0),
    "ORB_LO_R": (-35.0, -13.0, 85.0),
    "NOSTRIL_L": (13.0, -34.0, 104.0),
    "NOSTRIL_R": (-13.0, -34.0, 104.0),
    "PUFF_L": (46.0, -45.0, 80.0),
    "PUFF_R": (-46.0, -45.0, 80.0),
    "MOUTH_CORNER_L": (25.0, -61.0, 93.0),
    "MOUTH_CORNER_R": (-25.0, -61.0, 93.0),
    "LIP_UP_L": (12.0, -55.0, 104.0),
    "LIP_UP_R": (-12.0, -55.0, 104.0),
    "LIP_LO_L": (12.0, -67.0, 102.0),
    "LIP_LO_R": (-12.0, -67.0, 102.0),
    "JAW_L": (55.0, -72.0, 25.0),
    "JAW_R": (-55.0, -72.0, 25.0),
    "NOSE_BRIDGE": (0.0, 14.0, 96.0),
    "NOSE_TIP": (0.0, -24.0, 118.0),
    "LIP_UP_MID": (0.0, -54.0, 108.0),
    "LIP_LO_MID": (0.0, -68.0, 106.0),
    "CHIN": (0.0, -93.0, 98.0),
}
assert tuple(NEUTRAL_FACE_MM) == LABELS
