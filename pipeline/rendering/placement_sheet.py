"""The placement sheet of a character: its mesh from the front, three-quarter and side, framed on
the head, regions coloured, the lip seam drawn and every feature point a dot labelled with its
marker's label. For a person to look at before trusting a character (``character check --sheet``,
the rig stage's ``sheet.png``).

Shapes: ``vertices (V, 3)``, ``faces (T, 3)``, ``feature_points (K, 3)`` (character units);
images ``(H, W, 3) uint8`` sRGB, row 0 at the top, pixel ``(x, y)`` covering
``[x, x+1) x [y, y+1)`` (as in :mod:`pipeline.rendering.gl`). The mesh is rendered by
:class:`pipeline.rendering.gl.Renderer`; each covered pixel is lifted back to the surface point
it shows (its camera distance ``Z``) and takes the region of the nearest vertex, so the regions
need no change to the renderer. The lip seam is where the upper- and lower-lip pixels meet (each
grown by a few pixels: the regions keep a one-ring gap, :func:`pipeline.characters.regions.split_lips`).

Text is drawn by the caller's painter (:class:`pipeline.formats.image.TextPainter`: this module
stays numpy and scipy only); :func:`placement_sheet` lays the labels out with its ``size``.
Visible feature points are filled dots of :data:`DOT_COLOUR`; points hidden behind the surface in a
view are rings of :data:`HIDDEN_COLOUR` (a mouth point on the back of the skull shows as a ring
in the front view).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy.ndimage import binary_dilation, minimum_filter
from scipy.spatial import cKDTree

from pipeline.characters import meshgraph
from pipeline.characters.model import AXES, REGION_NAMES, Character
from pipeline.errors import PipelineError
from pipeline.rendering import gl as gl_render
from pipeline.rendering.camera import Camera, camera_from_dict, project

__all__ = [
    "BACKGROUND",
    "DOT_COLOUR",
    "HIDDEN_COLOUR",
    "LABEL_COLOUR",
    "LEADER_COLOUR",
    "REGION_COLOURS",
    "SEAM_COLOUR",
    "VIEWS",
    "PlacementSheet",
    "RenderUnavailable",
    "SheetView",
    "TextItem",
    "head_frame",
    "placement_sheet",
    "seam_vertices",
    "view_cameras",
]

RGB = tuple[int, int, int]
TextItem = tuple[int, int, str, RGB]   # x, y (top-left), text, colour

REGION_COLOURS: dict[str, RGB] = {     # painted in this order: later regions win where they overlap
    "rigid_skull": (96, 112, 140),
    "jaw": (70, 160, 80),
    "brows": (225, 140, 40),
    "eyelids": (150, 80, 205),
    "lower_lip": (50, 95, 235),
    "upper_lip": (225, 50, 50),
}
FACE_COLOUR: RGB = (200, 192, 180)     # in no region
BACKGROUND: RGB = (28, 28, 32)
DOT_COLOUR: RGB = (255, 236, 0)
HIDDEN_COLOUR: RGB = (255, 120, 0)
SEAM_COLOUR: RGB = (0, 235, 235)
LABEL_COLOUR: RGB = (255, 255, 255)
LEADER_COLOUR: RGB = (150, 150, 150)
VIEWS = ("front", "three-quarter", "side")

_HEADER = 44        # pixels above the views: the character, its mesh and orientation
_LEGEND = 40        # pixels below: region colours, dots, seam
_DOT_RADIUS = 4
_LEADER_STEPS = (0, 12, 26, 44)   # pixels past the dot a label may move (beyond 0 with a leader line)
_FOV_DEG = 30.0
_MARGIN = 1.3


class RenderUnavailable(PipelineError):
    """No GL context to render with (no EGL driver, no llvmpipe)."""


class TextPainter(Protocol):
    """What lays out and draws text (:class:`pipeline.formats.image.TextPainter`)."""

    def size(self, text: str) -> tuple[int, int]: ...

    def draw(self, rgb: np.ndarray, items: Iterable[TextItem]) -> np.ndarray: ...


@dataclass(frozen=True)
class SheetView:
    """One view of the sheet: its camera and where the feature points landed on the sheet."""

    name: str
    camera: Camera
    origin: tuple[int, int]       # (x, y) of the view's top-left pixel on the sheet
    dots: np.ndarray              # (K, 2) float64 sheet pixel positions of the feature points
    visible: np.ndarray           # (K,) bool: not hidden behind the surface in this view


@dataclass(frozen=True)
class PlacementSheet:
    """The sheet's pixels (text drawn), its views and every text item with its box."""

    image: np.ndarray                                  # (H, W, 3) uint8
    views: tuple[SheetView, ...]
    texts: tuple[TextItem, ...]
    label_boxes: tuple[tuple[int, int, int, int], ...]  # (x0, y0, x1, y1) of each feature label


def _axis(name: str) -> np.ndarray:
    """(3,) unit vector of ``+Z``, ``-X``, ... or an unsigned ``Y`` / ``Z`` (taken positive)."""
    key = name.strip().upper()
    key = key if key[:1] in "+-" else "+" + key
    if key not in AXES:
        raise ValueError(f"Expected an axis among {sorted(AXES)}, got {name!r}")
    return np.asarray(AXES[key], dtype=np.float64)


def head_frame(feature_points: np.ndarray, direction: np.ndarray, up: np.ndarray,
               *, margin: float = _MARGIN) -> tuple[np.ndarray, float, float]:
    """Where a camera looking along ``-direction`` frames the head, from the feature points.

    Parameters
    ----------
    feature_points : (K, 3) array_like, K >= 1
    direction : (3,) unit vector from the head towards the camera
    up : (3,) the image's up (not parallel to ``direction``)
    margin : float
        The frame's half-size over the points' half-extent across the view (the skull and the
        labels reach past the face points).

    Returns
    -------
    target : (3,) the middle of the points' extent across the view
    half : float
        Half the frame's height at the target, in character units.
    depth : float
        How far the points reach from the target towards the camera.
    """
    p = np.asarray(feature_points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise ValueError(f"`feature_points` must have shape (K, 3) with K > 0, got {p.shape}")
    right = np.cross(-direction, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, -direction)
    centre = 0.5 * (p.min(0) + p.max(0))
    a, b = (p - centre) @ right, (p - centre) @ true_up
    target = centre + right * 0.5 * (a.max() + a.min()) + true_up * 0.5 * (b.max() + b.min())
    half = margin * 0.5 * max(float(np.ptp(a)), float(np.ptp(b)))
    scale = float(np.linalg.norm(np.ptp(p, axis=0))) or 1.0
    return target, max(half, 1e-3 * scale), float(((p - target) @ direction).max())


def view_cameras(character: Character, *, size: int) -> dict[str, Camera]:
    """The front, three-quarter and side cameras, each framed on the feature points (:func:`head_frame`).

    Front looks at the face along ``-facing``; the side camera sits on the character's left
    (``up x facing``) and the three-quarter one half-way between; ``up`` is the manifest's.

    Raises
    ------
    ValueError
        ``facing`` and ``up_axis`` are parallel, or the character has no feature points.
    """
    facing, up = _axis(character.facing), _axis(character.up_axis)
    left = np.cross(up, facing)
    if not np.linalg.norm(left) > 0.5:
        raise ValueError(f"character {character.name!r}: facing {character.facing} is parallel to "
                         f"up_axis {character.up_axis}")
    diagonal = float(np.linalg.norm(np.ptp(character.vertices, axis=0)))
    directions = {"front": facing, "three-quarter": (facing + left) / math.sqrt(2), "side": left}
    cameras = {}
    for name, d in directions.items():
        target, half, depth = head_frame(character.feature_points, d, up)
        distance = depth + half / math.tan(math.radians(_FOV_DEG) / 2)
        cameras[name] = camera_from_dict({
            "position": (target + distance * d).tolist(), "target": target.tolist(), "up": up.tolist(),
            "fov_deg": _FOV_DEG, "near": 0.02 * distance, "far": distance + diagonal,
        }, width=size, height=size)
    return cameras


def placement_sheet(character: Character, painter: TextPainter, *, size: int = 640) -> PlacementSheet:
    """Render the placement sheet of ``character``.

    Parameters
    ----------
    character : Character
        With its regions (:func:`pipeline.characters.manifest.load_character` builds them).
    painter : TextPainter
        Measures and draws the text.
    size : int
        Each view is ``size`` x ``size`` pixels; the sheet is ``3 size`` wide and
        ``size + 84`` high.

    Raises
    ------
    RenderUnavailable
        No GL context could be made.
    ValueError
        The character's orientation or mesh describes no view.
    """
    if int(size) < 64:
        raise ValueError(f"`size` must be at least 64 pixels, got {size}")
    size = int(size)
    cameras = view_cameras(character, size=size)
    region_of = _vertex_regions(character)
    seam_of = seam_vertices(character)
    tree = cKDTree(character.vertices)
    sheet = np.empty((_HEADER + size + _LEGEND, 3 * size, 3), np.uint8)
    sheet[:] = BACKGROUND
    views, texts, boxes = [], [], []
    extent = float(np.linalg.norm(np.ptp(character.feature_points, axis=0)))
    try:
        renderer = gl_render.Renderer(character.faces, len(character.vertices), width=size, height=size,
                                      albedo=(1.0, 1.0, 1.0), ambient=0.3)
    except Exception as exc:  # moderngl raises plain Exception when EGL finds no device
        raise RenderUnavailable(
            f"cannot render the placement sheet of {character.name!r}: no headless GL context "
            f"(moderngl/EGL: {exc}); install Mesa's EGL (llvmpipe) or run where a GPU driver is") from exc
    with renderer:
        for i, name in enumerate(VIEWS):
            camera = cameras[name]
            channels = renderer.render(character.vertices, camera)
            panel, z = _panel(channels, camera, tree, region_of, seam_of)
            xy, dist = project(character.feature_points, camera)
            visible = _visible(xy, dist, z, tol=0.02 * extent)
            origin = (i * size, _HEADER)
            dots = xy + np.asarray(origin, dtype=np.float64)
            # the front view labels every point; the others only those they show
            labelled = np.ones(len(dots), bool) if name == "front" else visible
            items, placed, leaders = _labels(dots, labelled, character.feature_markers, painter,
                                             bounds=(origin[0], _HEADER, origin[0] + size, _HEADER + size),
                                             colour=LABEL_COLOUR)
            for segment in leaders:
                _leader(panel, segment, origin)
            _dots(panel, xy, visible)
            sheet[_HEADER:_HEADER + size, i * size:(i + 1) * size] = panel
            views.append(SheetView(name=name, camera=camera, origin=origin, dots=dots, visible=visible))
            caption = f"{name} (from {_axis_name(camera.view[2, :3])})"
            texts.append((origin[0] + 6, _HEADER + 4, caption, LABEL_COLOUR))
            texts.extend(items)
            boxes.extend(placed)
    sheet[_HEADER:_HEADER + size, size - 1:size + 1] = BACKGROUND          # view separators
    sheet[_HEADER:_HEADER + size, 2 * size - 1:2 * size + 1] = BACKGROUND
    texts.extend(_header(character))
    texts.extend(_legend(sheet, character, painter, top=_HEADER + size + 8))
    image = painter.draw(sheet, texts)
    return PlacementSheet(image=image, views=tuple(views), texts=tuple(texts), label_boxes=tuple(boxes))


def _axis_name(direction: np.ndarray) -> str:
    """``+Z``-style name of the axis nearest ``direction``; two for a diagonal (``+Z+X``)."""
    d = direction / np.linalg.norm(direction)
    names = [("+" if d[a] > 0 else "-") + "XYZ"[a] for a in np.argsort(-np.abs(d)) if abs(d[a]) > 0.3]
    return "".join(names)


def _vertex_regions(character: Character) -> np.ndarray:
    """(V,) index into ``REGION_COLOURS`` (+1; 0 is no region), later regions painted over earlier."""
    out = np.zeros(len(character.vertices), np.int64)
    for k, name in enumerate(REGION_COLOURS, start=1):
        ids = np.asarray(character.regions.get(name, ()), dtype=np.int64)
        out[ids] = k
    return out


def _panel(channels: dict[str, np.ndarray], camera: Camera, tree: cKDTree,
           region_of: np.ndarray, seam_of: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 shaded, region-coloured view with the lip seam, and its (H, W) distances.

    The seam: the pixels whose nearest vertex is on it (:func:`seam_vertices`), and where the
    upper- and lower-lip pixels come within a few pixels of each other (a mouth slit, whose two
    sides meet on the image but not on the surface)."""
    z = channels["Z"]
    covered = np.isfinite(z)
    shade = np.clip(channels["R"].astype(np.float32), 0.0, 1.0)
    h, w = z.shape
    ys, xs = np.nonzero(covered)
    region = np.zeros((h, w), np.int64)
    on_seam = np.zeros((h, w), bool)
    if len(xs):
        world = _unproject(xs + 0.5, ys + 0.5, z[ys, xs].astype(np.float64), camera)
        nearest = tree.query(world)[1]
        region[ys, xs] = region_of[nearest]
        on_seam[ys, xs] = seam_of[nearest]
    palette = np.array([FACE_COLOUR, *REGION_COLOURS.values()], dtype=np.float32)
    rgb = palette[region] * shade[..., None]
    panel = np.where(covered[..., None], np.round(rgb), np.asarray(BACKGROUND, np.float32)).astype(np.uint8)
    names = list(REGION_COLOURS)
    upper = region == names.index("upper_lip") + 1
    lower = region == names.index("lower_lip") + 1
    grow = max(2, round(0.005 * w))
    seam = (binary_dilation(upper, iterations=grow) & binary_dilation(lower, iterations=grow) & covered) | on_seam
    panel[seam] = SEAM_COLOUR
    return panel, z


def seam_vertices(character: Character) -> np.ndarray:
    """(V,) bool: the lip seam on the mesh, the vertices whose one-ring holds both an upper-lip
    and a lower-lip vertex (the regions keep such a ring between them where they meet)."""
    n = len(character.vertices)
    flags = []
    for name in ("upper_lip", "lower_lip"):
        member = np.zeros(n, np.int32)
        member[np.asarray(character.regions.get(name, ()), dtype=np.int64)] = 1
        flags.append(member)
    if not (flags[0].any() and flags[1].any()):
        return np.zeros(n, bool)
    adj = meshgraph.adjacency(n, character.faces)
    near_upper = ((adj @ flags[0]) + flags[0]) > 0
    near_lower = ((adj @ flags[1]) + flags[1]) > 0
    return np.asarray(near_upper & near_lower)


def _unproject(x: np.ndarray, y: np.ndarray, distance: np.ndarray, camera: Camera) -> np.ndarray:
    """(N, 3) world points at camera ``distance`` along the rays through pixel positions (x, y)."""
    ndc_x = 2.0 * x / camera.width - 1.0
    ndc_y = 1.0 - 2.0 * y / camera.height
    p = camera.projection
    ray = np.stack([(ndc_x + p[0, 2]) / p[0, 0], (ndc_y + p[1, 2]) / p[1, 1], -np.ones_like(ndc_x)], axis=1)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    cam = ray * distance[:, None]
    r, t = camera.view[:3, :3], camera.view[:3, 3]
    return (cam - t) @ r


def _visible(xy: np.ndarray, dist: np.ndarray, z: np.ndarray, *, tol: float) -> np.ndarray:
    """(K,) bool: the point is in the view and no surface lies in front of it (``tol`` slack)."""
    h, w = z.shape
    nearest = minimum_filter(z, size=5, mode="nearest")   # the point's own surface within 2 px
    xi, yi = np.floor(xy[:, 0]).astype(np.int64), np.floor(xy[:, 1]).astype(np.int64)
    inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
    out = np.zeros(len(xy), bool)
    out[inside] = dist[inside] <= nearest[yi[inside], xi[inside]] + tol
    return out


def _dots(panel: np.ndarray, xy: np.ndarray, visible: np.ndarray) -> None:
    """Filled dots (dark rim) at the visible points, rings at the hidden ones; hidden drawn first."""
    h, w = panel.shape[:2]
    r = _DOT_RADIUS
    for k in [*np.flatnonzero(~visible), *np.flatnonzero(visible)]:
        cx, cy = xy[k]
        x0, x1 = max(0, int(cx) - r - 2), min(w, int(cx) + r + 3)
        y0, y1 = max(0, int(cy) - r - 2), min(h, int(cy) + r + 3)
        if x0 >= x1 or y0 >= y1:
            continue
        gy, gx = np.mgrid[y0:y1, x0:x1]
        d = np.hypot(gx + 0.5 - cx, gy + 0.5 - cy)
        patch = panel[y0:y1, x0:x1]
        if visible[k]:
            patch[d <= r + 1.5] = (0, 0, 0)
            patch[d <= r] = DOT_COLOUR
        else:
            patch[(d <= r + 1) & (d >= r - 1)] = HIDDEN_COLOUR


Box = tuple[int, int, int, int]   # x0, y0, x1, y1


def _labels(dots: np.ndarray, labelled: np.ndarray, labels: Sequence[str], painter: TextPainter, *,
            bounds: Box, colour: RGB) -> tuple[list[TextItem], list[Box], list[Box]]:
    """Each labelled dot's text near it: of eight directions at growing distances, the nearest
    place that stays in ``bounds`` and overlaps the fewest earlier labels and dots. A label set
    away from its dot gets a leader line ``(x0, y0, x1, y1)`` from the dot to the label."""
    bx0, by0, bx1, by1 = bounds
    r = _DOT_RADIUS + 2
    taken: list[Box] = []
    inside = (dots[:, 0] >= bx0) & (dots[:, 0] < bx1) & (dots[:, 1] >= by0) & (dots[:, 1] < by1)
    dot_boxes = [(int(x) - r, int(y) - r, int(x) + r, int(y) + r) for x, y in dots[inside]]
    items: list[TextItem] = []
    leaders: list[Box] = []
    for k in (int(i) for i in np.flatnonzero(labelled & inside)):
        w, h = painter.size(labels[k])
        cx, cy = int(dots[k, 0]), int(dots[k, 1])
        places = []
        for ring, away in enumerate(_LEADER_STEPS):
            q = r + away
            places += [(ring, (cx + q, cy - h // 2)), (ring, (cx - q - w, cy - h // 2)),
                       (ring, (cx - w // 2, cy - q - h)), (ring, (cx - w // 2, cy + q)),
                       (ring, (cx + q, cy - q - h)), (ring, (cx - q - w, cy - q - h)),
                       (ring, (cx + q, cy + q)), (ring, (cx - q - w, cy + q))]

        def crowding(place: tuple[int, tuple[int, int]], w: int = w, h: int = h) -> tuple[int, int, int]:
            ring, (x, y) = place
            box = (x, y, x + w, y + h)
            out = box[0] < bx0 or box[1] < by0 + 18 or box[2] > bx1 or box[3] > by1
            return int(out), sum(_overlap(box, b) for b in (*taken, *dot_boxes)), ring

        ring, (x, y) = min(places, key=crowding)
        x, y = min(max(x, bx0), bx1 - w), min(max(y, by0 + 18), by1 - h)
        taken.append((x, y, x + w, y + h))
        items.append((x, y, labels[k], colour))
        if ring:
            leaders.append((cx, cy, min(max(cx, x), x + w), min(max(cy, y), y + h)))
    return items, taken, leaders


def _leader(panel: np.ndarray, segment: Box, origin: tuple[int, int]) -> None:
    """A one-pixel line of :data:`LEADER_COLOUR` on ``panel`` (``segment`` in sheet pixels)."""
    x0, y0, x1, y1 = (segment[0] - origin[0], segment[1] - origin[1], segment[2] - origin[0], segment[3] - origin[1])
    n = max(abs(x1 - x0), abs(y1 - y0)) + 1
    xs = np.round(np.linspace(x0, x1, n)).astype(np.int64)
    ys = np.round(np.linspace(y0, y1, n)).astype(np.int64)
    ok = (xs >= 0) & (xs < panel.shape[1]) & (ys >= 0) & (ys < panel.shape[0])
    panel[ys[ok], xs[ok]] = LEADER_COLOUR


def _overlap(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def _header(character: Character) -> list[TextItem]:
    mesh = character.mesh_path.rsplit("/", 1)[-1] or "?"
    extent = " x ".join(f"{x:.3g}" for x in np.ptp(character.vertices, axis=0))
    return [
        (8, 6, f"{character.name}: {mesh}, {len(character.vertices)} vertices, {len(character.faces)} "
               f"triangles, {len(character.feature_names)} feature points", LABEL_COLOUR),
        (8, 24, f"facing {character.facing}, up {character.up_axis}, units {character.units} "
                f"({character.meters_per_unit:g} m), extent {extent}", LABEL_COLOUR),
    ]


def _legend(sheet: np.ndarray, character: Character, painter: TextPainter, *, top: int) -> list[TextItem]:
    """Colour swatches drawn on ``sheet`` (in place); their texts returned."""
    entries = [(REGION_COLOURS[name], f"{name} ({len(character.regions.get(name, ()))})")
               for name in REGION_NAMES if name in REGION_COLOURS]
    entries += [(FACE_COLOUR, "no region"), (SEAM_COLOUR, "lip seam"), (DOT_COLOUR, "feature point"),
                (HIDDEN_COLOUR, "hidden in this view (ring)")]
    x, items = 8, []
    for colour, text in entries:
        if x + 14 >= sheet.shape[1]:
            break
        sheet[top:top + 12, x:x + 12] = colour
        items.append((x + 16, top, text, LABEL_COLOUR))
        x += 16 + painter.size(text)[0] + 14
    return items
