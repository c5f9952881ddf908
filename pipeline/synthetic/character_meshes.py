"""Procedural meshes for the six shipped characters, each with a mouth slit.

Every head is a latitude-longitude grid over a deformed ellipsoid: longitude ``theta`` around
the vertical axis (0 faces ``+Z``, positive towards ``+X``, the character's left), latitude
``phi`` from the chin pole (-pi/2) to the crown pole (+pi/2). Shape features are smooth
displacements in parameter space: Gaussian bumps along the ellipsoid normal (nose, brows, eyes,
ears, cheeks, lips) and a snout field that pushes a region of the face forward and tapers it
(a serpent's long snout, a goose's flat bill, an ape's muzzle). Grid rows and columns are
spaced by arc length, with extra density at the face, so triangles stay even.

The mouth slit runs along one grid row between the two corner columns: the vertices of that row
are duplicated, the upper copies are used only by the triangles above and the lower copies only
by the triangles below, so the lips are separate sheets joined only at the two corner vertices.
At rest the lips are parted by a thin lens-shaped gap.

Feature points are placed by construction (a grid vertex at known ``theta, phi``), so each
character's manifest names them by vertex id. Generation is deterministic:
``python -m pipeline.synthetic.character_meshes OUT_DIR [--manifests DIR]`` regenerates the meshes
(binary PLY) and, with ``--manifests``, the character manifests.

Shapes: ``vertices (V, 3)`` float64 in centimetres, ``faces (T, 3)`` int64, ``Y`` up.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pipeline.formats.mesh import write_ply

__all__ = [
    "CHARACTER_NAMES",
    "GeneratedCharacter",
    "HeadSpec",
    "build_character",
    "character_manifest",
    "main",
    "write_characters",
]

# Bump: (theta, phi, sigma_theta, sigma_phi, amplitude_cm, mirrored)
Bump = tuple[float, float, float, float, float, bool]


@dataclass(frozen=True)
class HeadSpec:
    """Parameters of one procedural head (angles in radians, lengths in centimetres)."""

    name: str
    paper: str
    description: str
    axes: tuple[float, float, float]  # ellipsoid semi-axes x, y, z
    mouth_phi: float  # latitude of the slit
    mouth_theta: float  # corners at +-mouth_theta
    bumps: tuple[Bump, ...] = ()
    jaw_narrow: float = 0.0  # narrows the lower head in x
    snout_length: float = 0.0
    snout_theta: float = 0.5  # angular half-extent of the snout base
    snout_phi: float = 0.0  # latitude of the snout axis
    snout_phi_half: float = 0.4
    snout_plateau: float = 0.4  # 0 pointed tip, towards 1 blunt
    snout_taper_x: float = 0.3
    snout_taper_y: float = 0.3
    beak_hook: float = 0.0  # downward hook of the mouth line at theta = 0
    lip_bulge: float = 0.0  # fleshy lips
    lip_gap: float = 0.35  # rest gap at the middle, fraction of a row
    n_theta_half: int = 80
    n_phi: int = 100
    features: dict[str, tuple[float, float]] = field(default_factory=dict)
    coordinate_features: tuple[str, ...] = ()  # written as 3D coordinates, not vertex ids


def _m(*bumps: Bump) -> tuple[Bump, ...]:
    return bumps


def _mirror(features: dict[str, tuple[float, float]]) -> dict[str, tuple[float, float]]:
    """Complete ``*_L`` features with their ``*_R`` mirror (theta -> -theta)."""
    out = dict(features)
    for name, (theta, phi) in features.items():
        parts = name.split("_")
        if "L" in parts:
            out["_".join("R" if x == "L" else x for x in parts)] = (-theta, phi)
    return out


_BROWS = ("BROW_L_IN", "BROW_L_MID", "BROW_L_OUT")

SPECS: dict[str, HeadSpec] = {
    "human": HeadSpec(
        name="human",
        paper="000",
        description="Human head: flat face, small mouth, nose, brows, ears.",
        axes=(7.4, 10.5, 9.3),
        mouth_phi=-0.50,
        mouth_theta=0.30,
        jaw_narrow=0.3,
        lip_bulge=0.55,
        bumps=_m(
            (0.0, -0.20, 0.09, 0.17, 2.0, False),  # nose
            (0.0, -0.30, 0.06, 0.06, 0.6, False),  # nose tip
            (0.11, -0.34, 0.05, 0.05, 0.45, True),  # alae
            (0.30, 0.13, 0.22, 0.06, 0.55, True),  # brow ridges
            (0.32, -0.03, 0.11, 0.07, -0.7, True),  # eye sockets
            (0.32, -0.03, 0.07, 0.045, 0.55, True),  # eyeballs
            (0.55, -0.32, 0.20, 0.15, 0.45, True),  # cheeks
            (0.0, -0.82, 0.20, 0.12, 0.8, False),  # chin
            (1.57, -0.08, 0.10, 0.20, 1.6, True),  # ears
        ),
        features=_mirror(
            {
                "NOSE_BRIDGE": (0.0, 0.03),
                "NOSE_TIP": (0.0, -0.29),
                "NOSTRIL_L": (0.09, -0.38),
                "BROW_L_IN": (0.14, 0.15),
                "BROW_L_MID": (0.31, 0.18),
                "BROW_L_OUT": (0.48, 0.14),
                "ORB_UP_L": (0.32, 0.08),
                "LID_UP_L": (0.32, 0.0),
                "LID_LO_L": (0.32, -0.065),
                "ORB_LO_L": (0.34, -0.17),
                "EAR_L": (1.57, -0.08),
                "PUFF_L": (0.50, -0.44),
                "JAW_L": (0.80, -0.75),
                "CHIN": (0.0, -0.85),
            }
        ),
        coordinate_features=(
            "BROW_L_IN",
            "BROW_L_MID",
            "BROW_L_OUT",
            "BROW_R_IN",
            "BROW_R_MID",
            "BROW_R_OUT",
            "EAR_L",
            "EAR_R",
            "NOSE_BRIDGE",
        ),
    ),
    "tortoise": HeadSpec(
        name="tortoise",
        paper="000",
        description="Tortoise: blunt head, hooked beak-like mouth, tiny nose, side eyes, no ears.",
        axes=(5.6, 5.4, 6.6),
        mouth_phi=-0.34,
        mouth_theta=0.78,
        jaw_narrow=0.1,
        snout_length=2.0,
        snout_theta=0.8,
        snout_phi=-0.2,
        snout_phi_half=0.62,
        snout_plateau=0.75,
        snout_taper_x=0.12,
        snout_taper_y=0.1,
        beak_hook=0.9,
        bumps=_m(
            (0.0, -0.05, 0.05, 0.05, 0.35, False),  # small nose
            (0.60, 0.22, 0.10, 0.08, 0.9, True),  # eyes
            (0.60, 0.34, 0.16, 0.05, 0.35, True),  # brow scales
            (0.0, -0.34, 0.10, 0.10, 0.6, False),  # beak tip
        ),
        features=_mirror(
            {
                "NOSE_BRIDGE": (0.0, 0.14),
                "NOSE_TIP": (0.0, -0.05),
                "NOSTRIL_L": (0.05, -0.10),
                "BROW_L_IN": (0.45, 0.34),
                "BROW_L_MID": (0.60, 0.37),
                "BROW_L_OUT": (0.75, 0.33),
                "ORB_UP_L": (0.60, 0.30),
                "LID_UP_L": (0.60, 0.26),
                "LID_LO_L": (0.60, 0.17),
                "ORB_LO_L": (0.62, 0.09),
                "PUFF_L": (0.85, -0.20),
                "JAW_L": (1.0, -0.55),
                "CHIN": (0.0, -0.62),
            }
        ),
    ),
    "shrew": HeadSpec(
        name="shrew",
        paper="000",
        description="Shrew: long pointed snout over a small mouth, small eyes, round ears.",
        axes=(4.8, 4.4, 5.4),
        mouth_phi=-0.30,
        mouth_theta=0.24,
        jaw_narrow=0.1,
        snout_length=8.0,
        snout_theta=0.5,
        snout_phi=-0.02,
        snout_phi_half=0.48,
        snout_plateau=0.0,
        snout_taper_x=0.72,
        snout_taper_y=0.72,
        bumps=_m(
            (0.0, -0.02, 0.06, 0.06, 0.4, False),  # nose pad at the tip
            (0.80, 0.25, 0.06, 0.05, 0.45, True),  # small eyes
            (0.80, 0.34, 0.12, 0.04, 0.2, True),  # brow fur
            (1.15, 0.55, 0.12, 0.14, 1.6, True),  # ears
        ),
        features=_mirror(
            {
                "NOSE_BRIDGE": (0.0, 0.30),
                "NOSE_TIP": (0.0, -0.02),
                "NOSTRIL_L": (0.04, -0.06),
                "BROW_L_IN": (0.68, 0.35),
                "BROW_L_MID": (0.80, 0.37),
                "BROW_L_OUT": (0.92, 0.34),
                "ORB_UP_L": (0.80, 0.31),
                "LID_UP_L": (0.80, 0.28),
                "LID_LO_L": (0.80, 0.22),
                "ORB_LO_L": (0.82, 0.16),
                "EAR_L": (1.15, 0.55),
                "PUFF_L": (0.40, -0.34),
                "JAW_L": (0.55, -0.55),
                "CHIN": (0.0, -0.46),
            }
        ),
    ),
    "serpent": HeadSpec(
        name="serpent",
        paper="000",
        description="Serpent: flat head, long snout, very wide mouth to behind the eyes, no brows.",
        axes=(5.4, 3.8, 6.2),
        mouth_phi=-0.20,
        mouth_theta=1.05,
        snout_length=7.0,
        snout_theta=0.62,
        snout_phi=-0.08,
        snout_phi_half=0.62,
        snout_plateau=0.72,
        snout_taper_x=0.2,
        snout_taper_y=0.35,
        bumps=_m(
            (0.74, 0.30, 0.09, 0.10, 0.9, True),  # eyes on top-sides
            (0.06, 0.0, 0.04, 0.05, 0.25, True),  # nostril bumps at the tip
        ),
        features=_mirror(
            {
                "NOSE_BRIDGE": (0.0, 0.35),
                "NOSE_TIP": (0.0, 0.02),
                "NOSTRIL_L": (0.07, 0.02),
                "ORB_UP_L": (0.74, 0.42),
                "LID_UP_L": (0.74, 0.36),
                "LID_LO_L": (0.74, 0.24),
                "ORB_LO_L": (0.76, 0.17),
                "PUFF_L": (1.15, -0.10),
                "JAW_L": (1.20, -0.45),
                "CHIN": (0.0, -0.50),
            }
        ),
    ),
    "goose": HeadSpec(
        name="goose",
        paper="001",
        description="Goose: round head with a long flat bill, mouth along the bill, side eyes.",
        axes=(4.2, 5.0, 4.8),
        mouth_phi=-0.16,
        mouth_theta=0.62,
        snout_length=6.0,
        snout_theta=0.5,
        snout_phi=-0.14,
        snout_phi_half=0.36,
        snout_plateau=0.78,
        snout_taper_x=0.15,
        snout_taper_y=0.6,
        bumps=_m(
            (0.95, 0.22, 0.08, 0.07, 0.45, True),  # eyes
            (0.05, -0.06, 0.03, 0.03, -0.15, True),  # nostrils on the bill
            (0.0, 0.18, 0.10, 0.08, 0.5, False),  # forehead knob
        ),
        features=_mirror(
            {
                "NOSE_BRIDGE": (0.0, 0.20),
                "NOSE_TIP": (0.0, -0.08),
                "NOSTRIL_L": (0.05, -0.06),
                "ORB_UP_L": (0.95, 0.32),
                "LID_UP_L": (0.95, 0.27),
                "LID_LO_L": (0.95, 0.17),
                "ORB_LO_L": (0.97, 0.10),
                "PUFF_L": (0.78, -0.10),
                "JAW_L": (0.85, -0.40),
                "CHIN": (0.0, -0.32),
            }
        ),
    ),
    "ape": HeadSpec(
        name="ape",
        paper="001",
        description="Ape: protruding muzzle, wide fleshy mouth, flat nose, heavy brow ridge, ears.",
        axes=(7.6, 9.0, 8.0),
        mouth_phi=-0.52,
        mouth_theta=0.62,
        jaw_narrow=0.1,
        lip_bulge=0.6,
        snout_length=4.2,
        snout_theta=0.72,
        snout_phi=-0.48,
        snout_phi_half=0.5,
        snout_plateau=0.45,
        snout_taper_x=0.15,
        snout_taper_y=0.1,
        bumps=_m(
            (0.30, 0.14, 0.30, 0.08, 1.6, True),  # heavy brow ridge
            (0.30, 0.0, 0.12, 0.07, -0.8, True),  # deep eye sockets
            (0.30, -0.01, 0.07, 0.045, 0.55, True),  # eyeballs
            (0.0, -0.25, 0.12, 0.08, 0.5, False),  # flat nose
            (0.08, -0.31, 0.04, 0.04, -0.3, True),  # nostrils
            (1.57, 0.0, 0.13, 0.20, 1.8, True),  # ears
        ),
        features=_mirror(
            {
                "NOSE_BRIDGE": (0.0, 0.04),
                "NOSE_TIP": (0.0, -0.25),
                "NOSTRIL_L": (0.08, -0.31),
                "BROW_L_IN": (0.12, 0.17),
                "BROW_L_MID": (0.30, 0.20),
                "BROW_L_OUT": (0.50, 0.16),
                "ORB_UP_L": (0.30, 0.09),
                "LID_UP_L": (0.30, 0.03),
                "LID_LO_L": (0.30, -0.04),
                "ORB_LO_L": (0.33, -0.13),
                "EAR_L": (1.57, 0.0),
                "PUFF_L": (0.75, -0.40),
                "JAW_L": (0.95, -0.80),
                "CHIN": (0.0, -0.95),
            }
        ),
    ),
}

CHARACTER_NAMES: tuple[str, ...] = tuple(SPECS)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _lens(theta: np.ndarray, half: float) -> np.ndarray:
    """1 at the mouth's middle, 0 at and beyond the corners."""
    return np.sqrt(np.clip(1.0 - (theta / half) ** 2, 0.0, 1.0))


def _surface(spec: HeadSpec, theta: np.ndarray | float, phi: np.ndarray | float) -> np.ndarray:
    """Head surface at parameters ``theta, phi`` (broadcast), shape ``(..., 3)`` cm."""
    theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
    ax, ay, az = spec.axes
    cp, sp = np.cos(phi), np.sin(phi)
    p = np.stack([ax * cp * np.sin(theta), ay * sp, az * cp * np.cos(theta)], axis=-1)
    normal = p / np.array([ax, ay, az]) ** 2
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True) + 1e-12

    height = np.zeros(theta.shape)
    for t0, p0, st, sph, amp, mirrored in spec.bumps:
        for sign in (1.0, -1.0) if mirrored else (1.0,):
            dt = np.angle(np.exp(1j * (theta - sign * t0)))
            height += amp * np.exp(-0.5 * ((dt * np.cos(p0) / st) ** 2 + ((phi - p0) / sph) ** 2))
    if spec.lip_bulge:
        band = _lens(theta, spec.mouth_theta * 1.1)
        for offset in (0.07, -0.07):
            height += (
                spec.lip_bulge * band * np.exp(-0.5 * ((phi - spec.mouth_phi - offset) / 0.05) ** 2)
            )
    p = p + height[..., None] * normal

    if spec.jaw_narrow:
        p[..., 0] *= 1.0 - spec.jaw_narrow * np.clip(-sp, 0.0, 1.0) ** 2

    if spec.snout_length:
        r = np.hypot(theta / spec.snout_theta, (phi - spec.snout_phi) / spec.snout_phi_half)
        w = _smoothstep((1.0 - r) / (1.0 - spec.snout_plateau))
        y_axis = spec.axes[1] * math.sin(spec.snout_phi)
        p[..., 0] *= 1.0 - spec.snout_taper_x * w
        p[..., 1] = y_axis + (p[..., 1] - y_axis) * (1.0 - spec.snout_taper_y * w)
        p[..., 2] += spec.snout_length * w

    if spec.beak_hook:
        hook = np.exp(-0.5 * (theta / 0.22) ** 2) * np.exp(
            -0.5 * ((phi - spec.mouth_phi) / 0.2) ** 2
        )
        p[..., 1] -= spec.beak_hook * hook
    return p


def _spacing(weight: np.ndarray, grid: np.ndarray, n: int) -> np.ndarray:
    """``n + 1`` samples of ``grid`` (ends included) with equal integrated ``weight``."""
    cum = np.concatenate([[0.0], np.cumsum(weight)])
    cum /= cum[-1]
    return np.interp(np.linspace(0.0, 1.0, n + 1), cum, grid)


def _snap(values: np.ndarray, target: float) -> int:
    i = int(np.argmin(np.abs(values - target)))
    values[i] = target
    return i


@dataclass(frozen=True)
class GeneratedCharacter:
    """A generated head: mesh, feature vertex ids and the slit's two sides."""

    spec: HeadSpec
    vertices: np.ndarray  # (V, 3) float64 cm
    faces: np.ndarray  # (T, 3) int64
    feature_vertex: dict[str, int]  # marker label -> vertex id
    upper_slit: np.ndarray  # (S,) vertex ids of the upper lip edge (corners included)
    lower_slit: np.ndarray  # (S,) vertex ids of the lower lip edge (corners included)


def build_character(name: str) -> GeneratedCharacter:
    """Build the head named ``name`` (one of ``CHARACTER_NAMES``)."""
    if name not in SPECS:
        raise ValueError(f"`name` must be one of {sorted(SPECS)}, got {name!r}")
    spec = SPECS[name]

    # Arc-length spacing on a dense grid, weighted towards the face and the mouth.
    td = np.linspace(0.0, math.pi, 721)
    pd = np.linspace(-math.pi / 2, math.pi / 2, 721)
    dense = _surface(spec, td[None, :], pd[:, None])  # (P, T, 3)
    dt = np.linalg.norm(np.diff(dense, axis=1), axis=-1)  # (P, T-1)
    dp = np.linalg.norm(np.diff(dense, axis=0), axis=-1)  # (P-1, T)
    tmid, pmid = 0.5 * (td[1:] + td[:-1]), 0.5 * (pd[1:] + pd[:-1])
    wt = (0.5 * dt.mean(0) + 0.5 * dt.max(0)) * (1.0 + 1.5 * np.exp(-((tmid / 0.9) ** 2)))
    front = np.exp(-((td / 0.9) ** 2))
    wp = (dp * front).sum(1) / front.sum() + 0.3 * dp.mean(1)
    wp = wp * (1.0 + 2.0 * np.exp(-(((pmid - spec.mouth_phi) / 0.25) ** 2)))

    half = _spacing(wt, td, spec.n_theta_half + 1)  # 0 .. pi
    j_corner_half = _snap(half[1:-1], spec.mouth_theta) + 1
    thetas = np.concatenate([-half[::-1][:-1], half[:-1]])  # -pi .. < pi, 0 included
    n_t = thetas.size
    j0 = spec.n_theta_half + 1  # column of theta = 0
    j_left, j_right = j0 + j_corner_half, j0 - j_corner_half
    assert abs(thetas[j0]) < 1e-12 and abs(thetas[j_left] - spec.mouth_theta) < 1e-12

    rows = _spacing(wp, pd, spec.n_phi + 1)[1:-1]  # interior latitudes
    i_m = _snap(rows, spec.mouth_phi)
    n_p = rows.size

    grid = _surface(spec, thetas[None, :], rows[:, None])  # (n_p, n_t, 3)
    interior = np.arange(j_right + 1, j_left)  # slit columns (corners excluded)
    row_step = min(rows[i_m + 1] - rows[i_m], rows[i_m] - rows[i_m - 1])
    gap = spec.lip_gap * row_step * _lens(thetas[interior], spec.mouth_theta)
    grid[i_m, interior] = _surface(spec, thetas[interior], spec.mouth_phi - gap)
    upper = _surface(spec, thetas[interior], spec.mouth_phi + gap)

    index = np.arange(n_p * n_t).reshape(n_p, n_t)
    bottom, top = n_p * n_t, n_p * n_t + 1
    upper_index = np.arange(top + 1, top + 1 + interior.size)
    vertices = np.concatenate(
        [
            grid.reshape(-1, 3),
            _surface(spec, 0.0, -math.pi / 2)[None],
            _surface(spec, 0.0, math.pi / 2)[None],
            upper,
        ]
    )

    faces = []
    for i in range(n_p - 1):
        lo = index[i]
        hi = index[i + 1]
        if i == i_m:  # the row above the slit uses the upper copies
            lo = lo.copy()
            lo[interior] = upper_index
        lo_next, hi_next = np.roll(lo, -1), np.roll(hi, -1)
        faces.append(np.stack([lo, lo_next, hi_next], axis=1))
        faces.append(np.stack([lo, hi_next, hi], axis=1))
    ring_lo, ring_hi = index[0], index[-1]
    faces.append(np.stack([np.full(n_t, bottom), np.roll(ring_lo, -1), ring_lo], axis=1))
    faces.append(np.stack([ring_hi, np.roll(ring_hi, -1), np.full(n_t, top)], axis=1))
    faces_arr = np.concatenate(faces).astype(np.int64)

    def vertex_at(theta: float, phi: float, side: str | None = None) -> int:
        j = int(np.argmin(np.abs(np.angle(np.exp(1j * (thetas - theta))))))
        i = int(np.argmin(np.abs(rows - phi)))
        if side == "upper" and i == i_m and j in set(interior.tolist()):
            return int(upper_index[j - interior[0]])
        return int(index[i, j])

    th, ph = spec.mouth_theta, spec.mouth_phi
    feature_vertex = {
        "MOUTH_CORNER_L": int(index[i_m, j_left]),
        "MOUTH_CORNER_R": int(index[i_m, j_right]),
        "LIP_UP_MID": vertex_at(0.0, ph, "upper"),
        "LIP_LO_MID": vertex_at(0.0, ph, "lower"),
        "LIP_UP_L": vertex_at(0.5 * th, ph, "upper"),
        "LIP_UP_R": vertex_at(-0.5 * th, ph, "upper"),
        "LIP_LO_L": vertex_at(0.5 * th, ph, "lower"),
        "LIP_LO_R": vertex_at(-0.5 * th, ph, "lower"),
    }
    for label, (theta, phi) in spec.features.items():
        feature_vertex[label] = vertex_at(theta, phi)
    corners = [int(index[i_m, j_right]), int(index[i_m, j_left])]
    return GeneratedCharacter(
        spec=spec,
        vertices=vertices,
        faces=faces_arr,
        feature_vertex=feature_vertex,
        upper_slit=np.array([corners[0], *upper_index, corners[1]], dtype=np.int64),
        lower_slit=np.array([corners[0], *index[i_m, interior], corners[1]], dtype=np.int64),
    )


def _camera(vertices: np.ndarray) -> dict[str, Any]:
    """A slight three-quarter view from the front-left that frames the head.

    The bounding sphere of the box is loose for elongated heads, so the head is framed by its
    half extent across the view (with a margin) rather than by that sphere.
    """
    lo, hi = vertices.min(0), vertices.max(0)
    target = 0.5 * (lo + hi)
    radius = 0.55 * float(max(hi[0] - lo[0], hi[1] - lo[1]))   # across the view, 10% margin
    fov = 30.0
    distance = radius / math.tan(math.radians(fov / 2)) + 0.5 * float(hi[2] - lo[2])
    direction = np.array([0.35, 0.12, 1.0])
    direction /= np.linalg.norm(direction)
    position = target + distance * direction
    return {
        "position": [round(float(x), 3) for x in position],
        "target": [round(float(x), 3) for x in target],
        "up": [0.0, 1.0, 0.0],
        "fov_deg": fov,
        "near": round(0.05 * distance, 3),
        "far": round(4.0 * distance, 3),
    }


def character_manifest(character: GeneratedCharacter, *, mesh: str) -> dict[str, Any]:
    """The manifest of a generated character, feature points by construction.

    Feature points are named after the marker that drives them (lower case); those listed in
    the spec's ``coordinate_features`` are written as 3D coordinates (snapped on load), the rest
    as vertex ids.
    """
    from pipeline.mocap.markerset import LABELS

    spec = character.spec
    features: dict[str, Any] = {}
    markers: dict[str, str] = {}
    for label in LABELS:
        if label not in character.feature_vertex:
            continue
        vid = character.feature_vertex[label]
        if label in spec.coordinate_features:
            features[label.lower()] = [round(float(x), 4) for x in character.vertices[vid]]
        else:
            features[label.lower()] = vid
        markers[label] = label.lower()
    automatic = "automatic"
    regions: dict[str, Any] = dict.fromkeys(
        ("upper_lip", "lower_lip", "jaw", "brows", "eyelids", "rigid_skull"), automatic
    )
    if spec.name == "human":  # spell the other rule forms out once, as examples
        brows = [b.lower() for b in (*_BROWS, *(x.replace("_L_", "_R_") for x in _BROWS))]
        lids = ["lid_up_l", "lid_lo_l", "lid_up_r", "lid_lo_r"]
        regions["brows"] = {"within": 1.4, "of": brows, "closer_than": lids}
        lid_points = character.vertices[[character.feature_vertex[x.upper()] for x in lids]]
        near = np.linalg.norm(character.vertices[:, None, :] - lid_points[None], axis=2).min(1)
        regions["eyelids"] = [int(i) for i in np.flatnonzero(near <= 0.6)]
        regions["rigid_skull"] = {"beyond": 6.0, "of": "all", "metric": "euclidean"}
    return {
        "name": spec.name,
        "description": spec.description,
        "source": f"procedural (pipeline.synthetic.character_meshes), characters of paper {spec.paper}_*",
        "mesh": mesh,
        "units": "cm",
        "meters_per_unit": 0.01,
        "up_axis": "Y",
        "facing": "+Z",
        "feature_points": features,
        "markers": markers,
        "regions": regions,
        "camera": _camera(character.vertices),
    }


class _NoAliasDumper(yaml.SafeDumper):
    def ignore_aliases(self, data: Any) -> bool:
        return True


def write_characters(
    out_dir: Path, *, manifests_dir: Path | None = None, names: tuple[str, ...] = CHARACTER_NAMES
) -> list[Path]:
    """Write ``<name>.ply`` for each character into ``out_dir`` (and manifests, if asked)."""
    import os

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name in names:
        character = build_character(name)
        mesh_path = out_dir / f"{name}.ply"
        write_ply(mesh_path, character.vertices, character.faces)
        written.append(mesh_path)
        if manifests_dir is not None:
            manifests_dir = Path(manifests_dir)
            manifests_dir.mkdir(parents=True, exist_ok=True)
            rel = os.path.relpath(mesh_path.resolve(), manifests_dir.resolve())
            doc = character_manifest(character, mesh=rel)
            text = (
                f"# Generated by `python -m pipeline.synthetic.character_meshes {out_dir} --manifests "
                f"{manifests_dir}`; edit the generator, not this file.\n"
            )
            text += yaml.dump(
                doc, Dumper=_NoAliasDumper, sort_keys=False, default_flow_style=None, width=100
            )
            target = manifests_dir / f"{name}.yaml"
            tmp = target.with_name(target.name + ".tmp")
            tmp.write_text(text)
            tmp.replace(target)
            written.append(target)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m pipeline.synthetic.character_meshes",
        description="Regenerate the procedural character meshes.",
    )
    parser.add_argument("out_dir", type=Path, help="folder for <name>.ply")
    parser.add_argument(
        "--manifests",
        type=Path,
        default=None,
        help="also write <name>.yaml character manifests into this folder",
    )
    parser.add_argument("--only", nargs="*", default=None, choices=CHARACTER_NAMES)
    args = parser.parse_args(argv)
    names = tuple(args.only) if args.only else CHARACTER_NAMES
    for path in write_characters(args.out_dir, manifests_dir=args.manifests, names=names):
        print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
