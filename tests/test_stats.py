"""Displacement statistics and MOS: the paper's published figures, the CSV tables, the stats stage."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from pipeline import statistics as stats
from pipeline.artifacts import BlendWeights, Retargeted, Rig, SentenceClip, TakeStats
from pipeline.cli.stats import format_mos, format_stats, mos_from_csv, stats_from_csv
from pipeline.engine.item import ItemContext
from pipeline.errors import InputError
from pipeline.formats.artifacts import save_json
from pipeline.formats.table import format_table, read_table, write_table
from pipeline.mocap import markerset
from pipeline.mocap.status import Status
from pipeline.qa import CheckContext, run_checks, take_row
from stages import stats as stats_stage

# Table 2 of the lab paper (000_*.txt): displacement of the 13 feature points of the tortoise
# face, frames 0..6 (the clean copy of the table, not the OCR'd duplicates after it).
PAPER_TABLE_2 = [
    [0, 0.03280, 0.01802, 0.02002, 0.02211, 0.05924, 0.04118],
    [0, 0.04272, 0.05779, 0.05979, 0.05758, 0.08291, 0.04578],
    [0, 0.04050, 0.06330, 0.06530, 0.06274, 0.09174, 0.06750],
    [0, 0.00043, 0.02840, 0.03040, 0.01781, 0.05430, 0.06513],
    [0, 0.03977, 0.00819, 0.01019, 0.01085, 0.07348, 0.03860],
    [0, 0.02760, 0.01664, 0.01864, 0.02070, 0.07058, 0.05456],
    [0, 0.05022, 0.05479, 0.05679, 0.05004, 0.08394, 0.02491],
    [0, 0.03332, 0.05128, 0.05328, 0.05462, 0.08032, 0.05359],
    [0, 0.06005, 0.07867, 0.08067, 0.06761, 0.06653, 0.03725],
    [0, 0.07162, 0.08527, 0.08727, 0.06401, 0.05020, 0.02566],
    [0, 0.04978, 0.07737, 0.07937, 0.07511, 0.06909, 0.04591],
    [0, 0.07993, 0.08839, 0.09039, 0.08011, 0.05988, 0.03526],
    [0, 0.05601, 0.07623, 0.07823, 0.06710, 0.04001, 0.02210],
]
# Table 5: counts of Very bad, Bad, Adequate, Good, Very good from 30 respondents.
PAPER_TABLE_5 = {
    "Human": [0, 0, 5, 10, 15],
    "Tortoise": [0, 0, 5, 12, 13],
    "Shrew": [0, 1, 8, 9, 12],
    "Serpent": [0, 3, 7, 11, 9],
}


def _write_table(path: Path, table, names=None) -> Path:
    table = np.asarray(table, dtype=float)
    names = names or [f"fp{k + 1}" for k in range(table.shape[0])]
    return write_table(path, table, names)


def test_paper_table_2_std_is_0_028261(tmp_path):
    table = np.array(PAPER_TABLE_2)
    assert table.shape == (13, 7)
    s = stats.table_stats(table, [f"fp{k}" for k in range(13)])
    assert round(s.std, 6) == 0.028261
    assert s.n_values == 91
    # Through the CSV path the CLI uses.
    d = stats_from_csv(_write_table(tmp_path / "t2.csv", table))
    assert f"{d['std']:.6f}" == "0.028261"
    assert d["max"] == 0.09174 and d["n_values"] == 91
    assert d["per_feature_point"]["fp1"]["max"] == 0.05924
    assert "0.028261" in format_stats(d)


def _ratings_csv(path: Path, *, with_sentence: bool = False) -> Path:
    lines = ["rater,character,score" + (",sentence" if with_sentence else "")]
    for character, counts in PAPER_TABLE_5.items():
        rater = 0
        for score, n in enumerate(counts, start=1):
            for _ in range(n):
                rater += 1
                extra = f",S{rater % 10 + 1:02d}" if with_sentence else ""
                lines.append(f"r{rater:02d},{character},{score}{extra}")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_paper_table_5_mos(tmp_path):
    d = mos_from_csv(_ratings_csv(tmp_path / "ratings.csv"))
    assert d["n_ratings"] == 120 and d["n_raters"] == 30
    assert round(d["mos"], 3) == 4.133
    per = {k: round(v, 3) for k, v in d["per_character"].items()}
    assert per == {"Human": 4.333, "Tortoise": 4.267, "Shrew": 4.067, "Serpent": 3.867}
    assert d["counts"]["Shrew"] == PAPER_TABLE_5["Shrew"]
    assert "4.133" in format_mos(d)
    json.dumps(d)  # the --json output


def test_mos_optional_sentence_column(tmp_path):
    d = mos_from_csv(_ratings_csv(tmp_path / "r.csv", with_sentence=True))
    assert round(d["mos"], 3) == 4.133
    assert len(d["per_sentence"]) == 10


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("", "empty file"),
        ("rater,score\nr1,3\n", "expected a header"),
        ("rater,character,score\n", "no ratings"),
        ("rater,character,score\nr1,Human\n", "line 2: 2 fields"),
        ("rater,character,score\nr1,Human,4\nr2,Human,6\n", "line 3: score '6'"),
        ("rater,character,score\nr1,Human,good\n", "not a number"),
        ("rater,character,score\nr1,Human,3.5\n", "not an integer"),
        ("rater,character,score\nr1,,3\n", "empty 'character'"),
    ],
)
def test_mos_csv_errors(tmp_path, text, needle):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(InputError, match=needle) as info:
        mos_from_csv(path)
    assert info.value.file == str(path)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("", "empty file"),
        ("name,0,1\na,0,1\n", "expected a header"),
        ("feature_point,0,2\na,0,1\n", "frame numbers 0..1"),
        ("feature_point,0,1\n", "no feature point rows"),
        ("feature_point,0,1\na,0,1\nb,0\n", "line 3: 2 fields, expected 3"),
        ("feature_point,0,1\na,0,x\n", "line 2: frame 1 of 'a': 'x' is not a number"),
        ("feature_point,0,1\na,0,-0.5\n", "negative"),
        ("feature_point,0,1\na,0,nan\n", "not finite"),
        ("feature_point,0,1\na,0,1\na,0,2\n", "appears twice"),
    ],
)
def test_table_csv_errors(tmp_path, text, needle):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(InputError, match=needle) as info:
        stats_from_csv(path)
    assert str(path) in str(info.value)


def test_table_csv_tolerates_blank_lines_and_spaces(tmp_path):
    path = tmp_path / "t.csv"
    path.write_text("feature_point, 0, 1\n\na, 0, 3\nb, 0, 1\n\n")
    d = stats_from_csv(path)
    assert d["max"] == 3.0 and d["n_values"] == 4
    assert d["std"] == pytest.approx(np.std([0, 3, 0, 1], ddof=1))


def test_displacement_table_is_magnitude_transposed():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(5, 4, 3))
    t = stats.displacement_table(d)
    assert t.shape == (4, 5)
    assert t[2, 3] == pytest.approx(np.sqrt(np.sum(d[3, 2] ** 2)))
    with pytest.raises(ValueError, match=r"\(F, K, 3\)"):
        stats.displacement_table(d[..., :2])


def test_region_stats_on_small_known_table():
    table = np.array([[0.0, 1.0, 2.0], [0.0, 3.0, 0.0], [1.0, 1.0, 1.0]])
    regions = stats.feature_regions(
        np.array([0, 2, 3]), np.array([0, -1, 1, 1]), ["lips", "jaw"]
    )
    assert regions == ["lips", "jaw", "jaw"]
    r = stats.region_stats(table, regions)
    assert list(r) == ["jaw", "lips"]
    assert r["lips"]["std"] == pytest.approx(1.0)  # std of 0, 1, 2
    assert r["lips"]["max"] == 2.0
    assert r["jaw"]["std"] == pytest.approx(np.std([0, 3, 0, 1, 1, 1], ddof=1))
    assert r["jaw"]["max"] == 3.0 and r["jaw"]["n_feature_points"] == 2
    assert stats.feature_regions(np.array([1]), np.array([0, -1]), ["lips"]) == ["unassigned"]


def test_ratio_is_scale_free():
    rng = np.random.default_rng(1)
    actor = rng.normal(size=(20, 6, 3))
    rest_actor = rng.normal(size=(6, 3)) * 30.0
    # A character that is the actor scaled by 0.01 moves the same in its own size: ratio 1.
    s_a = stats.table_stats(stats.displacement_table(actor), list("abcdef")).std
    s_c = stats.table_stats(stats.displacement_table(actor * 0.01), list("abcdef")).std
    r = stats.ratio(s_c, stats.rest_size(rest_actor * 0.01), s_a, stats.rest_size(rest_actor))
    assert r == pytest.approx(1.0)
    # Twice the motion on the same size amplifies by two.
    assert stats.ratio(2 * s_a, 5.0, s_a, 5.0) == pytest.approx(2.0)
    assert stats.ratio(1.0, 1.0, 0.0, 1.0) is None
    assert stats.ratio(None, 1.0, 1.0, 1.0) is None


def _make_item(tmp_path: Path, *, with_clip: bool = True,
               mouth: tuple[str, ...] = markerset.MOUTH13) -> ItemContext:
    rng = np.random.default_rng(2)
    F, K = 12, 4
    names = ("lip_up", "lip_lo", "corner_l", "chin")
    markers = ("LIP_UP_MID", "LIP_LO_MID", "MOUTH_CORNER_L", "CHIN")
    actor = rng.normal(size=(F, K, 3))
    actor[0] = 0.0
    disp = actor * 0.02  # the character moves the actor's motion scaled to its size
    rest_actor = rng.normal(size=(K, 3)) * 20.0
    rest_char = rest_actor * 0.01  # half as big as 0.02: the character amplifies by two
    ret_dir, rig_dir, clip_dir, clean_dir = (tmp_path / n for n in ("ret", "rig", "clip", "clean"))
    for d in (ret_dir, rig_dir, clip_dir, clean_dir):
        d.mkdir()
    Retargeted(displacements=disp, mapped=rest_char + disp, head_pose=np.tile(np.eye(4), (F, 1, 1)),
               actor_displacements=actor, fps=30, feature_names=names,
               rbf={"condition_number": 1e4, "ill_conditioned": False}).save(ret_dir)
    rest_vertices = np.vstack([rest_char, [[9.0, 9, 9]]])
    weights = np.zeros((5, K), np.float32)
    weights[np.arange(K), np.arange(K)] = 1
    Rig(rest_vertices=rest_vertices, faces=np.array([[0, 1, 2]], np.int32), feature_points=rest_char,
        weights=weights, static_weight=np.array([0, 0, 0, 0, 1], np.float32),
        feature_vertex=np.arange(K), vertex_region=np.array([0, 0, 0, 1, -1], dtype=np.int8),
        feature_names=names, feature_markers=markers, regions=("lips", "jaw"), units="cm").save(rig_dir)
    if with_clip:
        labels = ("CHIN", "LIP_UP_MID", "X", "LIP_LO_MID", "MOUTH_CORNER_L")
        neutral = np.zeros((5, 3))
        for k, m in enumerate(markers):
            neutral[labels.index(m)] = rest_actor[k]
        status = np.zeros((F, 5), dtype=np.uint8)
        status[:3, 0] = Status.FILLED_SPLINE  # 3 of 60 samples filled
        SentenceClip(face=np.zeros((F, 5, 3)), head_pose=np.tile(np.eye(4), (F, 1, 1)), status=status,
                     neutral_face=neutral, sentence="S0001", labels=labels, fps=30,
                     n_frames=F).save(clip_dir, name="S0001.npz")
        save_json(clip_dir / "alignment.json", {"offset_ms": 12.5, "confidence": 0.9, "sync_threshold": 0.5})
        save_json(clean_dir / "report.json", {"gap_share_before": {"CHIN": 0.1, "X": 0.3}})
    out = tmp_path / "out"
    out.mkdir()
    return ItemContext(
        item="stats/tortoise/S0001", stage="stats",
        partition={"character": "tortoise", "sentence": "S0001"}, params=stats_stage.Params(),
        inputs={"retarget": ret_dir, "rig": rig_dir, "clip": clip_dir, "clean": clean_dir},
        out_dir=out, sentence={"id": "S0001", "text": "saya"}, take={"id": "T001"},
        character={"name": "tortoise"}, key="k" * 64, markerset={"mouth": list(mouth)},
    )


def test_run_item_writes_table_and_stats(tmp_path):
    ctx = _make_item(tmp_path)
    summary = stats_stage.run_item(ctx)
    csv_path = ctx.out_dir / "displacement.csv"
    d = stats_from_csv(csv_path)
    s = json.loads((ctx.out_dir / "stats.json").read_text())
    # Every feature point of this rig is driven by a mouth label: both stds are the table's.
    assert d["std"] == s["std"] == s["std_all_points"] == summary["std"]
    assert s["mouth"]["n_feature_points"] == 4 and s["mouth"]["reason"] is None
    assert list(d["per_feature_point"]) == ["lip_up", "lip_lo", "corner_l", "chin"]
    # The CSV round-trips the magnitudes exactly.
    disp = np.load(ctx.inputs["retarget"] / "retarget.npz")["displacements"]
    lines = csv_path.read_text().splitlines()
    assert lines[0].startswith("feature_point,marker,0,")
    rows = [line.split(",") for line in lines[1:]]
    assert [r[1] for r in rows] == list(Rig.load(ctx.inputs["rig"]).feature_markers)   # the labels exactly
    assert np.array_equal(np.array([r[2:] for r in rows], dtype=float), stats.displacement_table(disp))
    assert s["ratio"]["std"] == pytest.approx(2.0)
    assert s["ratio"]["max"] == pytest.approx(2.0)
    assert s["ratio"]["per_region"]["lips"] == pytest.approx(2.0)
    assert set(s["per_region"]) == {"lips", "jaw"}
    assert s["actor"]["std"] == pytest.approx(s["std"] / 0.02)
    assert s["alignment"] == {"offset_ms": 12.5, "confidence": 0.9, "threshold": 0.5, "flags": []}
    assert s["cleaning"]["gap_share_before"] == pytest.approx(0.2)
    assert s["cleaning"]["gap_share_after"] is None
    assert s["cleaning"]["filled_share"] == pytest.approx(3 / 60)
    assert s["rbf"] == {"condition_number": 1e4, "ill_conditioned": False}


def test_run_item_is_byte_identical_on_rerun(tmp_path):
    ctx = _make_item(tmp_path)
    stats_stage.run_item(ctx)
    first = {p.name: p.read_bytes() for p in ctx.out_dir.iterdir()}
    for p in ctx.out_dir.iterdir():
        p.unlink()
    stats_stage.run_item(ctx)
    assert {p.name: p.read_bytes() for p in ctx.out_dir.iterdir()} == first


def test_run_item_tolerates_missing_reports(tmp_path):
    ctx = _make_item(tmp_path, with_clip=False)
    stats_stage.run_item(ctx)
    s = json.loads((ctx.out_dir / "stats.json").read_text())
    assert s["alignment"]["confidence"] is None
    assert s["cleaning"]["filled_share"] is None
    assert s["actor"]["rest_size_mm"] is None and s["ratio"]["std"] is None
    assert s["std"] is not None


def test_run_item_rejects_mismatched_feature_names(tmp_path):
    ctx = _make_item(tmp_path)
    rig = Rig.load(ctx.inputs["rig"])
    dataclasses.replace(rig, feature_names=("a", "b")).save(ctx.inputs["rig"])
    with pytest.raises(InputError, match="feature points") as info:
        stats_stage.run_item(ctx)
    assert info.value.file == str(ctx.inputs["retarget"] / "retarget.npz")


def test_run_item_rejects_nan_displacements(tmp_path):
    ctx = _make_item(tmp_path)
    ret = Retargeted.load(ctx.inputs["retarget"])
    disp = ret.displacements.copy()
    disp[5, 2, 1] = np.nan
    dataclasses.replace(ret, displacements=disp).save(ctx.inputs["retarget"])
    with pytest.raises(InputError, match="'corner_l', frame 5"):
        stats_stage.run_item(ctx)


def test_cleaning_figures_layouts():
    assert stats.cleaning_figures(None) == {
        "gap_share_before": None, "gap_share_after": None, "filled_share": None}
    per_marker = {"per_marker": {"A": {"gap_share_before": 0.2, "gap_share_after": 0.0},
                                 "B": {"gap_share_before": 0.4, "gap_share_after": 0.1}}}
    f = stats.cleaning_figures(per_marker)
    assert f["gap_share_before"] == pytest.approx(0.3)
    assert f["gap_share_after"] == pytest.approx(0.05)
    f = stats.cleaning_figures({"fills": {"spline": 30, "pca": 10}, "frames": 100, "n_markers": 4})
    assert f["filled_share"] == pytest.approx(0.1)


def test_run_item_records_its_cache_key_as_the_input_digest(tmp_path):
    """The regression check's identity is the engine's: the stats item's own key (it covers the
    parameters and inputs upstream), not a digest of hand-picked manifest fields."""
    ctx = _make_item(tmp_path)
    stats_stage.run_item(ctx)
    saved = TakeStats.load(ctx.out_dir)
    assert saved.input_digest == ctx.key == "k" * 64
    # An item without a key (made outside the engine) records none rather than a made-up one.
    for p in ctx.out_dir.iterdir():
        p.unlink()
    stats_stage.run_item(dataclasses.replace(ctx, key=""))
    assert TakeStats.load(ctx.out_dir).input_digest is None


def test_sentence_shares_follow_the_status_enum():
    """Filled means spline, PCA or rigid fill; repaired samples are measured ones; 255 missing."""
    status = np.array([[Status.MEASURED, Status.FILLED_SPLINE, Status.FILLED_PCA, Status.FILLED_RIGID],
                       [Status.REPAIRED_SPIKE, Status.REPAIRED_SWAP, Status.MISSING, Status.MEASURED]],
                      dtype=np.uint8)
    assert stats.status_figures(status) == {"filled_share": 3 / 8, "missing_share": 1 / 8}
    assert stats.status_figures(None) == {"filled_share": None, "missing_share": None}


# ---------------------------------------------------------------- the CSV tables

def test_table_csv_bytes_are_the_shortest_round_trip_reprs(tmp_path):
    table = np.array([[0.0, 0.1, 1 / 3], [0.0, 2.5e-7, 12.0]])
    path = write_table(tmp_path / "t.csv", table, ["lip_up", "chin"])
    assert path.read_bytes() == (b"feature_point,0,1,2\n"
                                 b"lip_up,0.0,0.1,0.3333333333333333\n"
                                 b"chin,0.0,2.5e-07,12.0\n")
    assert format_table(table, ["lip_up", "chin"]) == path.read_text()
    with pytest.raises(ValueError, match="commas"):
        format_table(table, ["a,b", "c"])


def test_table_csv_round_trips_exactly(tmp_path):
    rng = np.random.default_rng(3)
    tab = rng.random((4, 7)) * 1e-3
    names, back = read_table(write_table(tmp_path / "t.csv", tab, ["a", "b", "c", "d"]))
    assert names == ["a", "b", "c", "d"] and np.array_equal(back, tab)
    assert back.dtype == np.float64 and back.shape == (4, 7)


def test_stats_stage_writes_what_the_table_reader_reads(tmp_path):
    ctx = _make_item(tmp_path)
    stats_stage.run_item(ctx)
    names, table = read_table(ctx.out_dir / "displacement.csv")
    ret = Retargeted.load(ctx.inputs["retarget"])
    assert names == ["lip_up", "lip_lo", "corner_l", "chin"]
    assert np.array_equal(table, stats.displacement_table(ret.displacements))


def test_table_reader_errors_name_the_file(tmp_path):
    missing = tmp_path / "missing.csv"
    with pytest.raises(InputError, match="cannot read") as info:
        read_table(missing)
    assert info.value.file == str(missing)
    bad = tmp_path / "bad.csv"
    bad.write_bytes(b"feature_point,0\n\xff,1\n")
    with pytest.raises(InputError, match="not UTF-8") as info:
        read_table(bad)
    assert info.value.file == str(bad)


# ---------------------------------------------------------------- the paper's std: the mouth only

def _paper_take(tmp_path: Path, *, mouth: Sequence[str] = markerset.MOUTH13,
                feature_markers: Sequence[str] = markerset.FACE) -> ItemContext:
    """A tortoise driven by all 33 face markers of Table 1 whose 13 mouth feature points move as
    the paper's Table 2 and whose 20 others move much more (brows, lids, nose...)."""
    k_all, table2 = len(feature_markers), np.array(PAPER_TABLE_2)
    table = np.zeros((k_all, table2.shape[1]))
    mouth_rows = [k for k, m in enumerate(feature_markers) if m in markerset.MOUTH13]
    assert len(mouth_rows) in (0, 13)
    others = [k for k in range(k_all) if k not in mouth_rows]
    if mouth_rows:
        table[mouth_rows] = table2
    table[others, 1:] = 0.5 + 0.01 * np.arange(len(others))[:, None]
    disp = np.zeros((table.shape[1], k_all, 3))
    disp[:, :, 0] = table.T                                  # |d| is the table's value
    names = tuple(m.lower() for m in feature_markers)
    rest = np.random.default_rng(4).normal(size=(k_all, 3))
    ret_dir, rig_dir, out = (tmp_path / n for n in ("ret", "rig", "out"))
    for d in (ret_dir, rig_dir, out):
        d.mkdir()
    Retargeted(displacements=disp, mapped=rest + disp, head_pose=np.tile(np.eye(4), (7, 1, 1)),
               actor_displacements=disp * 30.0, fps=100, feature_names=names).save(ret_dir)
    Rig(rest_vertices=rest, faces=np.array([[0, 1, 2]], np.int32), feature_points=rest,
        weights=np.eye(k_all, dtype=np.float32), static_weight=np.zeros(k_all, np.float32),
        feature_vertex=np.arange(k_all), vertex_region=np.zeros(k_all, np.int8),
        feature_names=names, feature_markers=tuple(feature_markers), regions=("face",)).save(rig_dir)
    return ItemContext(
        item="stats/tortoise/S0001", stage="stats", partition={"character": "tortoise", "sentence": "S0001"},
        params=stats_stage.Params(), inputs={"retarget": ret_dir, "rig": rig_dir}, out_dir=out,
        sentence={"id": "S0001"}, take={"id": "T001"}, character={"name": "tortoise"},
        markerset={"mouth": list(mouth)},
    )


def test_headline_std_is_the_papers_over_the_13_mouth_points_of_33(tmp_path):
    """The paper's 0.028261 comes from its 13 mouth rows; a character drives 33 feature points.
    The headline std must be over the 13 (it would be ~0.19 over all 33), the all-points figure
    beside it under its own name, in the stage's summary, stats.json and the database row."""
    ctx = _paper_take(tmp_path)
    summary = stats_stage.run_item(ctx)
    s = TakeStats.load(ctx.out_dir)
    assert s.n_feature_points == 33 and s.mouth["n_feature_points"] == 13
    assert round(s.std, 6) == 0.028261 == round(summary["std"], 6)
    assert s.std_all_points == pytest.approx(np.std(read_table(ctx.out_dir / "displacement.csv")[1], ddof=1))
    assert s.std_all_points > 5 * s.std                       # not the same measure
    assert s.mouth["labels"] == [m for m in markerset.FACE if m in markerset.MOUTH13]
    assert s.mouth["feature_points"] == [m.lower() for m in s.mouth["labels"]]
    # The actor's std follows the same rule (the actor moved 30 times the character).
    assert s.actor["std"] == pytest.approx(30 * s.std) and s.actor["std_all_points"] == pytest.approx(
        30 * s.std_all_points)
    row = take_row(s)
    assert round(row["std"], 6) == 0.028261 and row["std_all_points"] == s.std_all_points
    assert row["n_mouth_points"] == 13 and row["mouth_reason"] is None


def test_headline_std_follows_the_declared_mouth_labels_not_table_1_names(tmp_path):
    """A lab's own labels (any spelling): the mouth is whatever markerset.mouth names."""
    lab = [f"section{k // 3 + 1}-{k % 3 + 1}" for k in range(33)]
    table1_of = dict(zip(lab, markerset.FACE, strict=True))
    mouth = [x for x in lab if table1_of[x] in markerset.MOUTH13]
    ctx = _paper_take(tmp_path, mouth=mouth, feature_markers=markerset.FACE)
    # Relabel the rig's driving markers with the lab's spelling.
    rig = Rig.load(ctx.inputs["rig"])
    dataclasses.replace(rig, feature_markers=tuple(lab)).save(ctx.inputs["rig"])
    stats_stage.run_item(ctx)
    s = TakeStats.load(ctx.out_dir)
    assert round(s.std, 6) == 0.028261 and s.mouth["labels"] == mouth


@pytest.mark.parametrize(("mouth", "markers", "needle"), [
    ((), markerset.FACE, "declares no mouth markers"),
    (markerset.MOUTH13, tuple(m for m in markerset.FACE if m not in markerset.MOUTH13),
     "none of the character's 20 feature points is driven by a mouth marker"),
])
def test_no_mouth_gives_no_std_and_says_why_never_the_all_points_figure(tmp_path, mouth, markers, needle):
    ctx = _paper_take(tmp_path, mouth=mouth, feature_markers=markers)
    summary = stats_stage.run_item(ctx)
    s = TakeStats.load(ctx.out_dir)
    assert s.std is None and summary["std"] is None and s.actor["std"] is None and s.ratio["std"] is None
    assert s.std_all_points is not None and s.std_all_points > 0
    assert needle in s.mouth["reason"] and s.mouth["n_feature_points"] == 0
    row = take_row(s)
    findings = [f for f in run_checks([row], CheckContext()) if f.check == "no_mouth_std"]
    assert len(findings) == 1 and needle in findings[0].message


def test_mouth_selection_and_std():
    sel = stats.mouth_selection(["CHIN", "BROW_L_IN", "LIP_UP_MID"], ["c", "b", "l"], ["LIP_UP_MID", "CHIN"])
    assert sel.rows == (0, 2) and sel.feature_points == ("c", "l") and sel.reason is None
    table = np.array([[0.0, 1.0], [0.0, 50.0], [0.0, 3.0]])
    assert stats.mouth_std(table, sel) == (pytest.approx(np.std([0, 1, 0, 3], ddof=1)), None)
    # No fallback: an empty declaration or a rig without driving markers has no mouth rows.
    assert stats.mouth_selection(["CHIN"], ["c"], []).rows == ()
    assert "rebuild the rig" in stats.mouth_selection([], ["c"], ["CHIN"]).reason
    assert stats.mouth_std(table, stats.mouth_selection([], ["c"], ["CHIN"]))[0] is None
    one = stats.mouth_selection(["CHIN"], ["c"], ["CHIN"])
    assert stats.mouth_std(np.array([[0.2]]), one) == (None, "1 mouth value (one feature point, one frame): no std")
    with pytest.raises(ValueError, match="one `feature_markers` label per feature point"):
        stats.mouth_selection(["CHIN"], ["a", "b"], ["CHIN"])


# ------------------------------------------------- the blend weights' reconstruction error

def _weights_item(tmp_path: Path, marker_error: np.ndarray, vertex_error: np.ndarray, *, shapes: int = 3,
                  method: str = "nnls") -> Path:
    folder = tmp_path / "weights"
    folder.mkdir()
    f = len(marker_error)
    BlendWeights(weights=np.linspace(0.0, 1.0, f * shapes).reshape(f, shapes), marker_error_mm=marker_error,
                 vertex_error_mm=vertex_error, names=tuple(f"pc{i:02d}" for i in range(shapes)), method=method,
                 sentence="S0001", take="T001", character="tortoise", fps=30).save(folder)
    return folder


def test_stats_carry_the_weights_items_reconstruction_error(tmp_path):
    """Known answers: per-frame marker errors 1, 2, ..., 12 mm have mean 6.5 and a (linear) 95th
    percentile of 1 + 0.95 * 11 = 11.45; the row and take_row carry those and the vertex figures."""
    ctx = _make_item(tmp_path)
    f = 12
    vertex = np.array([0.5] * (f - 1) + [4.0])
    ctx = dataclasses.replace(ctx, inputs={**ctx.inputs, "weights": _weights_item(
        tmp_path, np.arange(1.0, f + 1), vertex, shapes=3)})
    summary = stats_stage.run_item(ctx)
    s = json.loads((ctx.out_dir / "stats.json").read_text())
    assert s["blendshapes"] == {"marker_error_mm": 6.5, "marker_error_p95_mm": pytest.approx(11.45, abs=1e-12),
                                "vertex_error_mm": pytest.approx((0.5 * 11 + 4.0) / 12, abs=1e-15),
                                "vertex_error_max_mm": 4.0, "method": "nnls", "n_shapes": 3,
                                "converged": True, "reason": None}
    assert summary["blendshape_marker_error_mm"] == 6.5
    row = take_row(TakeStats.load(ctx.out_dir))
    assert (row["blendshape_marker_error_mm"], row["blendshape_marker_error_p95_mm"]) == (
        6.5, s["blendshapes"]["marker_error_p95_mm"])
    assert (row["blendshape_vertex_error_max_mm"], row["blendshape_method"], row["blendshape_shapes"],
            row["blendshape_reason"]) == (4.0, "nnls", 3, None)


def test_a_failed_weights_item_gives_null_figures_and_a_reason_never_zero(tmp_path):
    """The corpus chooses blendshapes (the engine plans the input) but the sentence's weights
    item failed (the engine gives None): no figure, the reason, and a QA finding saying so."""
    ctx = _make_item(tmp_path)
    ctx = dataclasses.replace(ctx, inputs={**ctx.inputs, "weights": None})
    stats_stage.run_item(ctx)
    blend = TakeStats.load(ctx.out_dir).blendshapes
    assert blend is not None and blend["reason"] == stats.blendshape.NO_WEIGHTS_REASON
    assert {k: v for k, v in blend.items() if k != "reason"} == dict.fromkeys(stats.blendshape.FIGURES)
    row = take_row(TakeStats.load(ctx.out_dir))
    assert row["blendshape_marker_error_mm"] is None and "did not succeed" in row["blendshape_reason"]
    found = [f for f in run_checks([row], CheckContext()) if f.check == "blendshape_error"]
    assert len(found) == 1 and found[0].value is None and "weights item did not succeed" in found[0].message


def test_without_the_blendshapes_deformer_stats_say_nothing_about_them(tmp_path):
    ctx = _make_item(tmp_path)           # no weights input: the corpus chooses skinning only
    summary = stats_stage.run_item(ctx)
    assert TakeStats.load(ctx.out_dir).blendshapes is None and "blendshape_marker_error_mm" not in summary
    row = take_row(TakeStats.load(ctx.out_dir))
    assert all(row[k] is None for k in row if k.startswith("blendshape_"))
    assert [f for f in run_checks([row], CheckContext()) if f.check == "blendshape_error"] == []


def test_weights_of_another_length_are_refused_naming_the_file(tmp_path):
    ctx = _make_item(tmp_path)           # 12 frames
    folder = _weights_item(tmp_path, np.ones(10), np.ones(10))
    with pytest.raises(InputError, match="10 frames of blend weights, but the sentence has 12") as info:
        stats_stage.run_item(dataclasses.replace(ctx, inputs={**ctx.inputs, "weights": folder}))
    assert info.value.file == str(folder / "weights.npz")


def test_blendshape_figures_refuse_to_average_errors_that_are_not_finite():
    solved = BlendWeights(weights=np.zeros((4, 2)), marker_error_mm=np.array([1.0, np.nan, 1.0, 1.0]),
                          vertex_error_mm=np.ones(4), names=("a", "b"), method="nnls")
    got = stats.blendshape_figures(solved)
    assert got["marker_error_mm"] is None and got["reason"] == (
        "1 of 4 frames have a reconstruction error that is not finite")
