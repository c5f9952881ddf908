"""Blendshape retargeting evaluated like the framework paper's Tables I-IV, on real input.

For each weight solver and basis size (25/50/75/100 % of the full basis): the marker
reconstruction error in mm on frames never used to build the basis, the time per frame (one
core), the weights' range, and the vertex error of the blendshape result ``W @ offsets`` against
the RBF + skinning result ``deform(rest, W_skin, retarget displacements) - rest`` on the same
held-out frames, on two characters (mm in the actor's scale: character units divided by the
retarget's ``scale_actor_to_character``).

The input is what the pipeline feeds the ``weights`` stage: the take read and matched as
``ingest`` does (:func:`pipeline.mocap.matching.ingest_take`), cleaned as ``clean`` does
(:func:`pipeline.mocap.cleaning.clean_take`: head frame, gaps filled, filtered), the driving
markers' displacements from the take's neutral frame
(:func:`pipeline.characters.blendshape_rig.driving_displacements`). The targets are made as the
``blendshapes`` stage makes generated ones: Chuang and Bregler's basis over the basis takes
(:func:`~pipeline.characters.blendshape_rig.actor_basis`), each frame through the RBF map fitted
on its take's neutral and the rig's skinning
(:func:`~pipeline.characters.blendshape_rig.retarget_basis`); a smaller basis is the first ``k``
shapes of the full one (the extremes of the leading principal components, so the targets of the
first ``k`` are the full set's). Two data sets:

1. the real OptiTrack ARENA facial take (100 Hz; its own labels: head ``root-*``, driving markers
   ``section*``), on characters made for it as ``character init --corpus`` makes them (the
   corpus's neutral face template fitted to the shipped meshes); basis from the first two thirds
   of the frames, held out: the last third;
2. the generated sample corpus (``python -m pipeline sample``: takes T001-T006, the Table 1
   marker set) on the shipped character manifests; basis from T001-T004, held out: T005-T006.

Timing: a per-frame (or causal) method is timed on the held-out frames repeated to ``--frames``
(its weights are solved take by take); Choe and Ko's iterated correction, which re-solves
every frame each round, on the held-out frames once, as is the naive per-frame
``scipy.optimize.nnls`` of the speed check (the issue's item 5: NNLS with 50 shapes).

    .venv/bin/python benchmarks/bench_blendshapes.py [--basis 60] [--frames 5000]
"""

from __future__ import annotations

import os

# One core: set before numpy is imported so BLAS starts single-threaded.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import yaml  # noqa: E402
from scipy.optimize import nnls  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.artifacts import CleanTake, Rig  # noqa: E402
from pipeline.characters.blendshape_rig import actor_basis, driving_displacements, retarget_basis  # noqa: E402
from pipeline.characters.blendshapes import solve_weights  # noqa: E402
from pipeline.characters.manifest import corpus_template, init_character, load_character  # noqa: E402
from pipeline.characters.retargeting import retarget_clip  # noqa: E402
from pipeline.characters.skinning import build_rig, deform  # noqa: E402
from pipeline.engine.manifests import load_corpus  # noqa: E402
from pipeline.formats.c3d import read_c3d_isolated  # noqa: E402
from pipeline.mocap.cleaning import CleanParams, clean_take  # noqa: E402
from pipeline.mocap.matching import ingest_take  # noqa: E402

ARENA = ROOT.parent / "shared" / "data" / "c3d" / "arena-facial-sing-first-half.c3d"
MESHES = ROOT / "manifests" / "characters" / "meshes"
CHARACTERS = ("human", "serpent")
SHARES = (0.25, 0.5, 0.75, 1.0)
SMOOTHNESS = 200.0            # mm^2 per unit weight^2 (the "nnls, smoothness" row)
CHUNK = 64                    # frames per block of the vertex-error products


# --------------------------------------------------------------------------------------------
# The input, as the pipeline's stages make it


@dataclass(frozen=True)
class Performance:
    """One clean take's driving markers: displacements from its neutral, the neutral, the face."""

    take: str
    displacements: np.ndarray    # (F, K, 3) mm, head frame
    neutral: np.ndarray          # (K, 3) mm, the driving markers at the take's neutral frame
    face: np.ndarray             # (F, M, 3) the clean take's head-frame markers
    neutral_face: np.ndarray     # (M, 3)
    labels: tuple[str, ...]


@dataclass(frozen=True)
class Dataset:
    """The clean takes of one benchmark, which frames build the basis and which are held out,
    and the characters' manifests."""

    title: str
    takes: dict[str, CleanTake]
    basis: list[tuple[str, slice]]
    held: list[tuple[str, slice]]
    manifests: dict[str, Path]


@dataclass(frozen=True)
class Setup:
    """One character on one data set: its rig, the performances on its driving markers, and per
    held-out take the RBF + skinning offsets; the retarget's actor-to-character scale."""

    title: str
    rig: Rig
    basis: list[Performance]
    held: list[Performance]
    skinned: list[np.ndarray]    # per held-out take (F, V, 3) float32, from the rest mesh
    scale: float                 # character units per actor mm


def clean_takes(corpus_file: Path) -> dict[str, CleanTake]:
    """Every take of a corpus read, matched and cleaned as the ``ingest`` and ``clean`` stages do
    (the corpus's marker set and head labels, the take's declared neutral frame or the automatic one)."""
    corpus = load_corpus(corpus_file, check_characters=False)
    ms = corpus.markerset
    out = {}
    for take_id, take in corpus.takes.items():
        path = Path(take["c3d"])
        raw = ingest_take(read_c3d_isolated(path), None, labels=list(ms["labels"]),
                          optional=tuple(ms["ignore"] or ()), c3d_file=path, take=take_id)
        params = dataclasses.replace(CleanParams(), head_labels=tuple(ms["head"]),
                                     neutral_frame=take.get("neutral_frame"))
        out[take_id] = clean_take(raw, params)
    return out


def performance(take_id: str, take: CleanTake, markers: Sequence[str], frames: slice = slice(None)) -> Performance:
    """The driving markers of ``take[frames]`` from the take's neutral frame (as the ``weights``
    stage solves them: a marker still missing after cleaning is held at the neutral)."""
    neutral_face = take.face[take.neutral_frame]
    face = take.face[frames]
    disp, neutral = driving_displacements(face, neutral_face, take.labels, markers)
    return Performance(take_id, np.nan_to_num(disp, nan=0.0), neutral, face, neutral_face, tuple(take.labels))


def skinning_offsets(rig: Rig, perf: Performance) -> tuple[np.ndarray, float]:
    """The RBF + skinning path on ``perf``: ``(F, V, 3)`` float32 offsets from the rest mesh
    (:func:`retarget_clip` on the take's neutral, then :func:`deform`), and the retarget's scale."""
    rest = rig.rest_vertices.astype(np.float32)
    ret = retarget_clip(perf.face, perf.neutral_face, perf.labels, rig.feature_points, rig.feature_markers)
    return deform(rest, rig.weights, ret.displacements) - rest[None], float(ret.scale_actor_to_character)


def setup(data: Dataset, name: str) -> Setup:
    """A character of ``data``: its rig (:func:`build_rig` on its manifest), the performances on
    its driving markers, and the RBF + skinning result of each held-out take."""
    rig = build_rig(load_character(data.manifests[name]))
    rest = rig.rest_vertices.astype(np.float32)
    basis = [performance(t, data.takes[t], rig.feature_markers, s) for t, s in data.basis]
    held = [performance(t, data.takes[t], rig.feature_markers, s) for t, s in data.held]
    skinned, scales = [], []
    for perf in held:
        offsets, scale = skinning_offsets(rig, perf)
        skinned.append(offsets)
        scales.append(scale)
    if max(scales) - min(scales) > 1e-3 * max(scales):
        raise ValueError(f"{name}: the held-out takes retarget at different scales {scales}")
    title = (f"{data.title}; character {name}: {len(rig.feature_markers)} driving markers, "
             f"{rest.shape[0]} vertices ({rig.units}, {scales[0]:.4g} per actor mm)")
    return Setup(title, rig, basis, held, skinned, scales[0])


def arena_dataset(tmp: Path, take: Path = ARENA) -> Dataset:
    """The ARENA take, its characters made as ``character init --corpus`` makes them (on a corpus
    manifest declaring the take's own labels, written to ``tmp``); frames split 2/3 : 1/3."""
    labels = list(read_c3d_isolated(take).original_labels)
    tmp.mkdir(parents=True, exist_ok=True)
    corpus = tmp / "corpus.yaml"
    corpus.write_text(yaml.safe_dump({
        "corpus": "arena",
        "sentences": [{"id": "S1", "text": "satu"}],
        "takes": [{"id": "sing", "c3d": str(take), "sentences": ["S1"], "ranges": [[0.0, 1.0]]}],
        "markerset": {"name": "arena", "labels": labels, "head": [x for x in labels if x.startswith("root")],
                      "ignore": [x for x in labels if not x.startswith(("root", "section"))]},
        "characters": [f"characters/{name}.yaml" for name in CHARACTERS],
        "output": {"dir": "out", "fps": 25},
    }, sort_keys=False))
    template = corpus_template(corpus)
    manifests = {name: init_character(MESHES / f"{name}.ply", tmp / "characters" / f"{name}.yaml", name=name,
                                      facing="+Z", template=template) for name in CHARACTERS}
    clean = clean_takes(corpus)["sing"]
    n = clean.face.shape[0]
    split = 2 * n // 3
    title = (f"ARENA take {take.name} (clean): {n} frames at {clean.rate:g} Hz, {len(clean.head_labels)} head "
             f"markers, neutral frame {clean.neutral_frame}; basis from frames 0-{split - 1}, held out "
             f"{split}-{n - 1}")
    return Dataset(title, {"sing": clean}, [("sing", slice(0, split))], [("sing", slice(split, None))], manifests)


def sample_dataset(folder: Path, basis_takes: Sequence[str] = ("T001", "T002", "T003", "T004"),
                   held_takes: Sequence[str] = ("T005", "T006")) -> Dataset:
    """The generated sample corpus in ``folder`` (made there by ``python -m pipeline sample`` when
    it has no corpus.yaml) on the shipped character manifests."""
    corpus = folder / "corpus.yaml"
    if not corpus.is_file():
        subprocess.run([sys.executable, "-m", "pipeline", "sample", str(folder)], cwd=ROOT, check=True,
                       capture_output=True)
    takes = clean_takes(corpus)
    manifests = {name: ROOT / "manifests" / "characters" / f"{name}.yaml" for name in CHARACTERS}
    frames = {t: takes[t].face.shape[0] for t in (*basis_takes, *held_takes)}
    title = (f"sample corpus (clean, 100 Hz): basis from {', '.join(f'{t} ({frames[t]})' for t in basis_takes)},"
             f" held out {', '.join(f'{t} ({frames[t]})' for t in held_takes)} frames")
    return Dataset(title, takes, [(t, slice(None)) for t in basis_takes], [(t, slice(None)) for t in held_takes],
                   manifests)


# --------------------------------------------------------------------------------------------
# The measures


def marker_error_mm(weights: np.ndarray, basis: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """``(F * K,)`` per-marker distances between ``W B`` and the targets (mm)."""
    return np.linalg.norm(np.einsum("fs,skc->fkc", weights, basis) - targets, axis=2).ravel()


def vertex_distances(weights: np.ndarray, offsets: np.ndarray, skinned: np.ndarray) -> np.ndarray:
    """``(F, V)`` distance of every vertex between ``W @ offsets`` and ``skinned`` (the skinning
    result's offsets), character units; its mean over vertices is
    :func:`pipeline.characters.blendshape_rig.vertex_error`."""
    flat = np.asarray(offsets, dtype=np.float64).reshape(offsets.shape[0], -1)
    out = np.empty(skinned.shape[:2])
    for f0 in range(0, len(weights), CHUNK):
        blended = (weights[f0:f0 + CHUNK] @ flat).reshape(-1, *skinned.shape[1:])
        out[f0:f0 + CHUNK] = np.linalg.norm(blended - skinned[f0:f0 + CHUNK], axis=2)
    return out


def basis_size_note(basis: Sequence[Performance], full: int) -> str:
    """Why the full basis is ``full`` shapes: the PCs the basis frames' variance needs, and the
    standard deviation of the last PC the full basis uses."""
    x = np.concatenate([p.displacements for p in basis]).reshape(-1, 3 * basis[0].displacements.shape[1])
    var = np.linalg.svd(x - x.mean(axis=0), compute_uv=False) ** 2 / len(x)
    share = np.cumsum(var) / var.sum()
    need = {q: int(np.searchsorted(share, q) + 1) for q in (0.99, 0.999)}
    pcs = (full + 1) // 2
    return (f"full basis {full} = min and max of PCs 1-{pcs} of {x.shape[1]} dims; 99% / 99.9% of the basis "
            f"frames' variance need {need[0.99]} / {need[0.999]} PCs; PC {pcs} std "
            f"{np.sqrt(var[pcs - 1]):.2f} mm, PC 1 std {np.sqrt(var[0]):.1f} mm")


@dataclass(frozen=True)
class Row:
    """One table row: a solver on one basis size."""

    method: str
    shapes: int
    us_per_frame: float
    marker: np.ndarray                 # per-marker distances on the held-out frames, mm
    weights: np.ndarray
    vertex: tuple[float, float]        # mean, p95 (mm, actor scale)
    own_basis_mm: float | None = None  # convex + correction: the error on its corrected basis


def us_per_frame(solve: Callable[[np.ndarray], np.ndarray], held: np.ndarray, frames: int) -> float:
    """µs per frame of ``solve``, timed on ``held`` repeated to ``frames`` frames."""
    reps = max(1, -(-frames // len(held)))
    long = np.concatenate([held] * reps)[: max(frames, len(held))]
    start = time.perf_counter()
    solve(long)
    return 1e6 * (time.perf_counter() - start) / len(long)


METHODS = (("lstsq", "lstsq", 0.0), ("nnls", "nnls", 0.0), ("convex", "convex (QP only)", 0.0),
           ("euclidean", "euclidean", 0.0), ("pca", "pca", 0.0), ("nnls", f"nnls, smoothness {SMOOTHNESS:g}",
                                                                   SMOOTHNESS))


def evaluate(case: Setup, full: int, frames: int, shares: Sequence[float] = SHARES) -> list[Row]:
    """Every solver on every basis size (``shares`` of ``full``) of one character."""
    chosen = actor_basis([(p.take, p.displacements, p.neutral) for p in case.basis], full)
    offsets, _ = retarget_basis(chosen, case.rig.rest_vertices, case.rig.feature_points, case.rig.weights,
                                case.rig.feature_markers)
    takes = [p.displacements for p in case.held]     # solved take by take (a causal solve restarts)
    held = np.concatenate(takes)
    rows = []
    for share in shares:
        k = max(1, round(share * full))
        basis = chosen.displacements[:k]

        def add(name: str, per_take: list[np.ndarray], us: float, own: float | None = None, k: int = k,
                basis: np.ndarray = basis) -> None:
            d = np.concatenate([vertex_distances(w, offsets[:k], sk)
                                for w, sk in zip(per_take, case.skinned, strict=True)]) / case.scale
            w = np.concatenate(per_take)
            rows.append(Row(name, k, us, marker_error_mm(w, basis, held), w,
                            (float(d.mean()), float(np.percentile(d, 95))), own))

        for method, label, smooth in METHODS:
            def solve(x: np.ndarray, method: str = method, smooth: float = smooth,
                      basis: np.ndarray = basis) -> np.ndarray:
                return solve_weights(x, basis, method=method, smoothness=smooth, correction_iterations=0).weights
            add(label, [solve(t) for t in takes], us_per_frame(solve, held, frames))
        # Choe and Ko: the correction fitted on each held-out take itself, as the weights stage
        # fits it on each sentence; the weights drive the given (uncorrected) targets
        start = time.perf_counter()
        solved = [solve_weights(t, basis, method="convex") for t in takes]
        us = 1e6 * (time.perf_counter() - start) / len(held)
        own = np.concatenate([marker_error_mm(s.weights, s.basis, t) for s, t in zip(solved, takes, strict=True)])
        flag = "" if all(s.converged for s in solved) else "!"
        add(f"convex + Choe-Ko ({max(s.corrections for s in solved)}{flag})", [s.weights for s in solved], us,
            float(own.mean()))
    return rows


def speed_check(case: Setup, shapes: int) -> str:
    """NNLS with ``shapes`` shapes: our solver against :func:`scipy.optimize.nnls` frame by frame."""
    chosen = actor_basis([(p.take, p.displacements, p.neutral) for p in case.basis], shapes)
    held = np.concatenate([p.displacements for p in case.held])
    b = chosen.displacements.reshape(shapes, -1).T
    start = time.perf_counter()
    ours = solve_weights(held, chosen.displacements, method="nnls").weights
    fast = len(held) / (time.perf_counter() - start)
    start = time.perf_counter()
    naive = np.array([nnls(b, t)[0] for t in held.reshape(len(held), -1)])
    slow = len(held) / (time.perf_counter() - start)
    return (f"speed check, NNLS with {shapes} shapes and {held.shape[1]} markers on {len(held)} held-out frames: "
            f"{fast:,.0f} frames/s (scipy.optimize.nnls per frame: {slow:,.0f} frames/s); largest weight "
            f"difference {np.abs(ours - naive).max():.1e}")


# --------------------------------------------------------------------------------------------
# The tables


def table(rows: Sequence[Row]) -> list[str]:
    """The rows as aligned plain text."""
    head = (f"{'method':<24} {'K':>3} {'us/frame':>9} {'mk mm':>7} {'mk p95':>7} {'w min':>8} {'w max':>8} "
            f"{'sum max':>7} {'vtx mm':>7} {'vtx p95':>7} {'own basis':>9}")
    lines = [head, "-" * len(head)]
    for r in rows:
        own = f"{r.own_basis_mm:>9.3f}" if r.own_basis_mm is not None else ""
        lines.append(f"{r.method:<24} {r.shapes:>3} {r.us_per_frame:>9.1f} {r.marker.mean():>7.3f} "
                     f"{np.percentile(r.marker, 95):>7.3f} {r.weights.min():>8.2f} {r.weights.max():>8.2f} "
                     f"{r.weights.sum(axis=1).max():>7.2f} {r.vertex[0]:>7.3f} {r.vertex[1]:>7.3f} {own}".rstrip())
    return lines


def summary(results: Sequence[tuple[str, list[Row]]]) -> list[str]:
    """The full-basis rows of every table side by side: held-out vertex error per table, then the
    method's worst weight range and its mean time; ranked by the mean vertex error."""
    names = [r.method.split(" (")[0] if r.method.startswith("convex +") else r.method for r in results[0][1]]
    full = [[r for r in rows if r.shapes == max(x.shapes for x in rows)] for _, rows in results]
    cols = [title for title, _ in results]
    head = (f"{'method at 100 %':<24}" + "".join(f" {c:>14}" for c in cols)
            + f" {'w min':>8} {'w max':>8} {'us/frame':>9}")
    lines = [head, "-" * len(head)]
    order = sorted(range(len(full[0])), key=lambda i: float(np.mean([rows[i].vertex[0] for rows in full])))
    for i in order:
        lines.append(f"{names[i]:<24}" + "".join(f" {rows[i].vertex[0]:>14.3f}" for rows in full)
                     + f" {min(rows[i].weights.min() for rows in full):>8.2f}"
                     f" {max(rows[i].weights.max() for rows in full):>8.2f}"
                     f" {np.mean([rows[i].us_per_frame for rows in full]):>9.1f}")
    best = names[order[0]]
    plausible = [names[i] for i in order if min(rows[i].weights.min() for rows in full) >= 0.0]
    lines.append(f"lowest held-out vertex error (mean over the tables): {best}; the lowest with non-negative weights: "
                 f"{plausible[0]}")
    return lines


LEGEND = (
    "us/frame: solve time per frame, one core. mk mm / mk p95: mean and 95th percentile of the per-marker distance "
    "|W B - t| on the held-out frames, on the given basis (what drives the targets). w min / w max / sum max: the "
    "weights' range and largest per-frame sum. vtx mm / vtx p95: mean and 95th percentile over the held-out frames "
    "and all mesh vertices of |W offsets - RBF + skinning offsets|, in actor mm (the mean is the weights stage's "
    "vertex_error_mm). own basis: Choe-Ko only, the marker error on its corrected basis (fitted to the held-out "
    "frames themselves); (n!) its rounds, ! = not converged in 20."
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--take", type=Path, default=ARENA)
    parser.add_argument("--sample", type=Path, default=None,
                        help="a generated sample corpus folder (default: generated into a temporary folder)")
    parser.add_argument("--basis", type=int, default=60, help="full basis size (100%%)")
    parser.add_argument("--frames", type=int, default=5000, help="frames timed per per-frame method")
    args = parser.parse_args()
    start = time.perf_counter()
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, data in (("ARENA", lambda: arena_dataset(Path(tmp) / "arena", args.take)),
                            ("sample", lambda: sample_dataset(args.sample or Path(tmp) / "sample"))):
            dataset = data()
            for name in CHARACTERS:
                case = setup(dataset, name)
                rows = evaluate(case, args.basis, args.frames)
                print("\n".join([case.title, basis_size_note(case.basis, args.basis), *table(rows), ""]), flush=True)
                results.append((f"{label} {name}", rows))
                if label == "sample" and name == "human":   # the item 5: 50 shapes, 33 markers
                    speed = speed_check(case, 50)
        print(speed)
    print("\n".join(["", *summary(results), "", LEGEND]))
    print(f"bench time {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
