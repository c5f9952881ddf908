"""QA dashboard: the take pages (take_page stage) and the index and data files (dashboard stage)
built from real stats/qa stage outputs, published by the engine's own publish_item, checked as XML
(links, tables, plots against the CSV, trend against the database, media only where present,
determinism). The real-browser test, which also checks what dashboard.js draws from the data
files, is test_dashboard_browser.py."""

from __future__ import annotations

import json
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

import numpy as np
import pytest

from pipeline.artifacts import BlendWeights, RenderRecord, Retargeted, Rig, SentenceClip, TakeStats
from pipeline.dashboard import html as dh
from pipeline.dashboard import index as dashboard
from pipeline.dashboard import layout, take_page
from pipeline.engine.executor import publish_item
from pipeline.engine.item import ItemContext
from pipeline.engine.manifests import load_stages
from pipeline.errors import InputError
from pipeline.formats import image as image_io
from pipeline.formats import statsdb
from pipeline.formats.artifacts import load_json, save_json
from pipeline.formats.table import read_table
from pipeline.formats.wav import write_wav
from pipeline.qa import take_row
from pipeline.rendering.sheets import contact_sheet
from stages import dashboard as dashboard_stage
from stages import qa as qa_stage
from stages import stats as stats_stage
from stages import take_page as take_page_stage

NS = {"h": "http://www.w3.org/1999/xhtml", "s": "http://www.w3.org/2000/svg"}
CHARACTERS = ("tortoise", "serpent")
SENTENCES = tuple(f"S{i:04d}" for i in range(1, 7))
NAMES = ["lip_up", "lip_lo", "corner_l", "corner_r", "chin"]
MOUTH = NAMES[:4]                    # the declared mouth: chin drives a feature point outside it
F = 30
OUTLIER = ("S0004", "tortoise")      # std x 6: a std_outlier warning
CHANGED = ("S0002", "tortoise")      # run 1 had another std with the same inputs: regression
WITH_MEDIA = ("S0001", "tortoise")   # contact sheet, audio, PNG and EXR frames published
UNCERTAIN = ("S0005", "serpent")     # the align stage flagged its offset sync_uncertain
# a capture take held for a manual offset, with its candidate offsets (ms, score)
HELD: dict[str, Any] = {"take": "T009", "candidates": [(120.0, 0.41), (-880.0, 0.38), (35.0, 0.3)]}


def _displacements(sentence: str, character: str) -> np.ndarray:
    """(F, K, 3) smooth mouth-like motion, zero at frame 0, a size per character."""
    k = np.arange(len(NAMES))
    t = np.arange(F)[:, None]
    seed = int(sentence[1:]) + 10 * CHARACTERS.index(character)
    amp = (0.5 + 0.1 * k) * (1.0 if character == "tortoise" else 3.0) * (1 + 0.03 * (seed % 5))
    if (sentence, character) == OUTLIER:
        amp = amp * 6.0
    mag = amp[None, :] * np.sin(np.pi * t / (F - 1) * (1 + k[None, :] % 3)) ** 2
    d = np.zeros((F, len(NAMES), 3))
    d[:, :, 1] = -mag * 0.8
    d[:, :, 2] = mag * 0.6
    return d


_NO_DEFORMER = object()   # the corpus chooses no blendshapes: the stats item has no weights input


def _stats_item(root: Path, sentence: str, character: str, *, weights: Any = _NO_DEFORMER) -> Path:
    """Run the real stats stage on a synthetic retarget/rig/clip/clean set; its artifact folder.

    ``weights``: the sentence's weights artifact folder, None for a failed weights item, or
    absent (the corpus chooses no blendshapes deformer)."""
    base = root / "artifacts" / character / sentence
    ret, rig, clip, clean, out = (base / n for n in ("ret", "rig", "clip", "clean", "stats"))
    for d in (ret, rig, clip, clean, out):
        d.mkdir(parents=True)
    disp = _displacements(sentence, character)
    rest = 10.0 * np.array([[0.0, 1, 0], [0, -1, 0], [1, 0, 0], [-1, 0, 0], [0, -2, 0]])
    poses = np.tile(np.eye(4), (F, 1, 1))
    Retargeted(displacements=disp, mapped=rest + disp, head_pose=poses, actor_displacements=disp * 40.0,
               fps=30, feature_names=tuple(NAMES),
               rbf={"condition_number": 1e4, "ill_conditioned": False}).save(ret)
    Rig(rest_vertices=rest, faces=np.array([[0, 1, 2]], np.int32), feature_points=rest,
        weights=np.eye(5, dtype=np.float32), static_weight=np.zeros(5, np.float32),
        feature_vertex=np.arange(5), vertex_region=np.array([0, 0, 0, 0, 1], dtype=np.int8),
        feature_names=tuple(NAMES), feature_markers=tuple(NAMES), regions=("lips", "jaw"),
        units="cm").save(rig)
    status = np.zeros((F, 5), dtype=np.uint8)
    status[:2, 1] = 1
    SentenceClip(face=np.zeros((F, 5, 3)), head_pose=poses, status=status, neutral_face=rest * 30.0,
                 sentence=sentence, labels=tuple(NAMES), fps=30, n_frames=F).save(clip, name=f"{sentence}.npz")
    uncertain = (sentence, character) == UNCERTAIN
    save_json(clip / "alignment.json", {"offset_ms": 12.5 + int(sentence[1:]), "confidence": 0.42 if uncertain else 0.9,
                                        "drift_ppm": 3.0, "method": "xcorr", "segments": [],
                                        "flags": ["sync_uncertain"] if uncertain else [], "sync_threshold": 0.5})
    save_json(clean / "report.json", {"gap_share_before": 0.04, "gap_share_after": 0.0})
    ctx = ItemContext(
        item=f"stats/{character}/{sentence}", stage="stats",
        partition={"character": character, "sentence": sentence}, params=stats_stage.Params(),
        inputs={"retarget": ret, "rig": rig, "clip": clip, "clean": clean,
                **({} if weights is _NO_DEFORMER else {"weights": weights})}, out_dir=out,
        sentence={"id": sentence, "text": f"kalimat {sentence}"}, take={"id": "T001"},
        character={"name": character}, key=f"key-{character}-{sentence}", markerset={"mouth": MOUTH},
    )
    stats_stage.run_item(ctx)
    return out


def _publish_media(out: Path) -> None:
    sentence, character = WITH_MEDIA
    renders = out / character / "renders"
    sheet = np.zeros((60, 120, 3), dtype=np.uint8)
    sheet[:, :, 0] = np.linspace(0, 255, 120, dtype=np.uint8)[None, :]
    sheet[10:50, 20:100, 1] = 200
    image_io.write_png(renders / f"{sentence}.contact.png", sheet)
    tiles = []
    for i in range(3):
        frame = np.full((40, 40, 3), 40 * i, dtype=np.uint8)
        frame[10:30, 10:30, 2] = 255
        tiles.append(frame)
        (renders / sentence).mkdir(parents=True, exist_ok=True)
        (renders / sentence / f"frame.{i:04d}.exr").write_bytes(b"not read by the dashboard")
    # The render stage's preview: the 3 frames in rows of 2, and its geometry in render.json.
    image_io.write_jpeg(renders / f"{sentence}.preview.jpg", contact_sheet(tiles, columns=2, gap=0))
    RenderRecord(sentence=sentence, character=character, fps=30.0, preview={
        "file": "preview.jpg", "count": 3, "columns": 2, "tile_width": 40, "tile_height": 40,
        "fps": 30.0}).save(out.parent / "artifacts" / "render")
    (out / character / "stats").mkdir(parents=True)
    (out / character / "stats" / f"{sentence}.displacement.csv").write_text("feature_point,0\n")
    (out / "takes").mkdir()
    (out / "takes" / "T001.alignment.json").write_text("{}")
    rate = 16000
    t = np.arange(rate) / rate
    wav = out / character / "usd" / "sentences" / f"{sentence}.wav"
    wav.parent.mkdir(parents=True)
    write_wav(wav, (0.2 * np.sin(2 * np.pi * 220 * t)).astype(np.float32), rate)


def held_align_item(root: Path) -> Path:
    """The folder of an align item held for a manual offset, as the align stage writes it."""
    folder = root / "artifacts" / "align" / HELD["take"]
    folder.mkdir(parents=True)
    cands = [{"offset_ms": o, "score": sc} for o, sc in HELD["candidates"]]
    save_json(folder / "alignment.json", {
        "take": HELD["take"], "offset_ms": 120.0, "confidence": 0.41, "method": "xcorr", "status": "held",
        "flags": ["sync_uncertain"], "sync_threshold": 0.5, "segments": [],
        "waiting": {"offset_ms": 120.0, "confidence": 0.41, "threshold": 0.5, "candidates": cands,
                    "needs": "offset_ms", "sentences": ["S0007", "S0008"], "wav": "/takes/T009.wav"}})
    (folder / "_held.json").write_text("{}")
    return folder


def corpus_context(out: Path, run_id: str = "run-2") -> dict:
    return {
        "run_id": run_id, "started_at": "2026-02-02T03:00:00+00:00", "output_dir": str(out),
        "corpus": "fixture", "characters": list(CHARACTERS),
        "sentences": [{"id": s, "text": f"kalimat <{s}> & co"} for s in SENTENCES],
        "takes": [{"id": "T001", "sentences": list(SENTENCES)}],
    }


def build_inputs(root: Path) -> dict:
    """Stats artifacts, a database with two runs and the qa stage's outputs of the second run.

    Returns a dict with ``out`` (output folder), ``stats`` (artifact folders), ``qa`` (qa
    artifact folder), ``db``.
    """
    out = root / "out"
    folders = [_stats_item(root, s, c) for c in CHARACTERS for s in SENTENCES]
    db = out / "qa" / "stats.sqlite"
    rows = []
    for folder in folders:
        row = take_row(TakeStats.load(folder))
        if (row["sentence"], row["character"]) == CHANGED:
            row["std"] *= 0.9
        rows.append(row)
    statsdb.append_run(db, {"run_id": "run-1", "started_at": "2026-02-01T03:00:00+00:00"}, rows)
    qa_out = root / "artifacts" / "qa"
    qa_out.mkdir(parents=True)
    qa_stage.run_item(ItemContext(item="qa/corpus", stage="qa", partition={}, params=qa_stage.Params(),
                            inputs={"stats": folders}, out_dir=qa_out,
                            corpus=corpus_context(out)))
    _publish_media(out)
    return {"out": out, "stats": folders, "qa": qa_out, "db": db, "align": [held_align_item(root)]}


def build_take_pages(root: Path, inputs: dict, *, name: str = "pages") -> list[Path]:
    """Run the take_page stage for every stats item and publish each page like the engine."""
    spec = load_stages()["take_page"]
    corpus = corpus_context(inputs["out"])
    texts = {s["id"]: s for s in corpus["sentences"]}
    folders = []
    for folder in inputs["stats"]:
        character, sentence = folder.parts[-3], folder.parts[-2]
        art = root / "artifacts" / name / character / sentence
        art.mkdir(parents=True)
        partition = {"character": character, "sentence": sentence}
        take_page_stage.run_item(ItemContext(
            item=f"take_page/{character}/{sentence}", stage="take_page", partition=partition,
            params=take_page_stage.Params(), inputs={"stats": folder, "usd": None, "renders": (
                root / "artifacts" / "render" if (sentence, character) == WITH_MEDIA else None)},
            out_dir=art,
            sentence=texts[sentence], output_dir=inputs["out"]))
        assert [p.name for p in art.iterdir()] == list(spec.outputs)
        publish_item({"artifact": str(art), "output_dir": str(inputs["out"]),
                      "partition": partition, "publish": spec.publish})
        folders.append(art)
    return folders


def build_site(root: Path, inputs: dict, *, run_id: str = "run-2", name: str = "dash") -> Path:
    """Run the dashboard stage into a fresh artifact folder and publish it like the engine."""
    art = root / "artifacts" / name
    art.mkdir(parents=True)
    ctx = ItemContext(item="dashboard/corpus", stage="dashboard", partition={},
                      params=dashboard_stage.Params(),
                      inputs={"stats": inputs["stats"], "qa": inputs["qa"],
                              "pages": inputs.get("pages", []), "align": inputs.get("align", [])},
                      out_dir=art,
                      corpus=corpus_context(inputs["out"], run_id))
    dashboard_stage.run_item(ctx)
    spec = load_stages()["dashboard"]
    for pattern in spec.outputs:
        assert list(art.glob(pattern)), pattern
    publish_item({"artifact": str(art), "output_dir": str(inputs["out"]), "partition": {},
                  "publish": spec.publish})
    return art


def build_published_site(root: Path) -> Path:
    """Everything: inputs, a built and published site. Returns the output folder."""
    inputs = build_inputs(root)
    inputs["pages"] = build_take_pages(root, inputs)
    build_site(root, inputs)
    return inputs["out"]


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> dict:
    root = tmp_path_factory.mktemp("dash")
    inputs = build_inputs(root)
    inputs["pages"] = build_take_pages(root, inputs)
    art = build_site(root, inputs)
    return {**inputs, "art": art, "root": root}


def read_data(path: Path) -> dict:
    """The JSON object of a ``data/<character>.js`` file."""
    text = path.read_text(encoding="utf-8")
    assert text.startswith(layout.DATA_PREFIX) and text.endswith(";\n")
    return json.loads(text[len(layout.DATA_PREFIX):-2])


def _xml(path: Path) -> ET.Element:
    return ET.fromstring(path.read_text(encoding="utf-8"))


def _text(el: ET.Element) -> str:
    return "".join(el.itertext()).strip()


def _takes_table(index: ET.Element, character: str) -> ET.Element:
    section = index.find(f".//h:section[@id='char-{character}']", NS)
    assert section is not None
    tab = section.find(".//h:table[@class='takes']", NS)
    assert tab is not None
    return tab


# ---------------------------------------------------------------- the published site

def test_every_page_is_published_and_well_formed(site):
    qa_dir = site["out"] / "qa"
    pages = sorted(p.name for p in (qa_dir / "takes").glob("*.html"))
    assert pages == sorted(f"{c}_{s}.html" for c in CHARACTERS for s in SENTENCES)
    assert (qa_dir / "index.html").is_file()
    assert sorted(p.name for p in (qa_dir / "assets").iterdir()) == ["dashboard.css",
                                                                    "dashboard.js"]
    assert sorted(p.name for p in (qa_dir / "data").iterdir()) == sorted(
        f"{c}.js" for c in CHARACTERS)
    for path in [qa_dir / "index.html", *(qa_dir / "takes").glob("*.html")]:
        root = _xml(path)  # raises on malformed markup
        assert root.tag == "{http://www.w3.org/1999/xhtml}html"


def test_no_reference_leaves_the_output_folder_and_every_link_resolves(site):
    out = site["out"].resolve()
    qa_dir = out / "qa"
    for path in [qa_dir / "index.html", *(qa_dir / "takes").glob("*.html")]:
        text = path.read_text()
        assert "http://" not in text.replace('xmlns="http://www.w3.org/', "") \
            and "https://" not in text and "//cdn" not in text
        ids = {el.get("id") for el in _xml(path).iter() if el.get("id")}
        for el in _xml(path).iter():
            for key in ("href", "src"):
                ref = el.get(key)
                if not ref or ref.startswith("data:"):
                    continue
                parts = urlsplit(ref)
                assert not parts.scheme and not parts.netloc, ref
                if not parts.path:
                    assert parts.fragment in ids, ref
                    continue
                target = (path.parent / unquote(parts.path)).resolve()
                assert target.is_relative_to(out), ref
                assert target.exists(), f"{path.name}: {ref}"
                if parts.fragment and target.suffix == ".html":
                    assert f'id="{parts.fragment}"' in target.read_text(), ref


def test_summary_counts(site):
    index = _xml(site["out"] / "qa" / "index.html")
    flags = load_json(site["qa"] / "flags.json")

    def by_id(i: str) -> str:
        el = index.find(f".//*[@id='{i}']")
        assert el is not None, i
        return _text(el)

    assert by_id("run-id") == "run-2"
    assert by_id("n-takes") == str(len(CHARACTERS) * len(SENTENCES))
    assert by_id("n-characters") == "2" and by_id("n-sentences") == "6"
    assert by_id("n-capture-takes") == "1" and by_id("n-runs") == "2"
    assert by_id("n-findings") == str(len(flags["findings"]))
    assert "2026-02-02T03:00:00+00:00" in ET.tostring(index, encoding="unicode")


def test_take_tables_hold_the_stats_figures_and_flags(site):
    index = _xml(site["out"] / "qa" / "index.html")
    flags = load_json(site["qa"] / "flags.json")["findings"]
    flagged = {(f["sentence"], f["character"]): f["check"] for f in flags}
    assert flagged == {OUTLIER: "std_outlier", CHANGED: "regression", UNCERTAIN: "sync_uncertain"}
    for character in CHARACTERS:
        tab = _takes_table(index, character)
        headers = [_text(th) for th in tab.findall(".//h:thead//h:th", NS)]
        std_col, all_col = headers.index("mouth std"), headers.index("all-points std")
        ths = tab.findall(".//h:thead//h:th", NS)
        assert ths[std_col].get("data-sort") == "number"
        assert "paper" in ths[std_col].get("title") and "every feature point" in ths[all_col].get("title")
        rows = tab.findall(".//h:tbody/h:tr", NS)
        assert [_text(r.findall("h:td", NS)[0]) for r in rows] == list(SENTENCES)
        for r in rows:
            cells = r.findall("h:td", NS)
            sentence = _text(cells[0])
            s = load_json(next(p for p in site["stats"]
                                     if p.parts[-2:] == (sentence, "stats")
                                     and p.parts[-3] == character) / "stats.json")
            assert float(cells[std_col].get("data-value")) == s["std"]  # exact repr
            assert float(cells[all_col].get("data-value")) == s["std_all_points"] != s["std"]
            badge = _text(cells[headers.index("findings")])
            assert badge == flagged.get((sentence, character), "\u2013")
            assert (r.get("class") or "") == {"regression": "error", "std_outlier": "flagged",
                                               "sync_uncertain": "flagged"}.get(
                flagged.get((sentence, character)), "")
            sync = _text(cells[headers.index("sync conf.")])
            assert sync == ("0.42 \u26a0 uncertain" if (sentence, character) == UNCERTAIN else "0.9")


def test_distribution_plot_per_character(site):
    index = _xml(site["out"] / "qa" / "index.html")
    for character in CHARACTERS:
        section = index.find(f".//h:section[@id='char-{character}']", NS)
        svg = section.find(".//s:svg[@class='plot box-strip']", NS)
        dots = svg.findall(".//s:circle", NS)
        assert len(dots) == len(SENTENCES)
        n_flagged = sum(1 for d in dots if "flagged" in d.get("class"))
        assert n_flagged == (2 if character == "tortoise" else 1)
        median = float(svg.find(".//s:line[@class='median']", NS).get("data-value"))
        tab = _takes_table(index, character)
        std_col = [_text(th) for th in tab.findall(".//h:thead//h:th", NS)].index("mouth std")
        stds = [float(r.findall("h:td", NS)[std_col].get("data-value"))
                for r in tab.findall(".//h:tbody/h:tr", NS)]
        assert median == pytest.approx(np.median(stds), rel=1e-12)


def _points(polyline: ET.Element) -> np.ndarray:
    return np.array([[float(v) for v in p.split(",")] for p in (polyline.get("points") or "").split()])


def test_displacement_plot_draws_the_csv_one_line_per_feature_point(site):
    sentence, character = "S0003", "serpent"
    folder = next(p for p in site["stats"] if p.parts[-3:-1] == (character, sentence))
    names, tab = read_table(folder / "displacement.csv")
    root = _xml(site["out"] / "qa" / "takes" / f"{character}_{sentence}.html")
    svg = root.find(".//s:svg[@class='plot line-plot displacement']", NS)
    groups = svg.findall("s:g[@class='series']", NS)
    assert [g.get("data-name") for g in groups] == names == NAMES
    xs, ys, values = [], [], []
    for g, row in zip(groups, tab, strict=True):
        (line,) = g.findall("s:polyline", NS)
        pts = _points(line)
        assert pts.shape == (F, 2)
        xs.append(pts[:, 0])
        ys.append(pts[:, 1])
        values.append(row)
    # Pixel coordinates are one affine map of (frame, |d|) for every line (y pointing down).
    xs, ys, values = np.concatenate(xs), np.concatenate(ys), np.concatenate(values)
    frames = np.tile(np.arange(F), len(NAMES))
    ax, bx = np.polyfit(frames, xs, 1)
    ay, by = np.polyfit(values, ys, 1)
    assert ax > 0 and ay < 0
    assert np.abs(ax * frames + bx - xs).max() < 0.006
    assert np.abs(ay * values + by - ys).max() < 0.006
    # The page's table shows the CSV values.
    cells = root.findall(".//h:table[@class='displacement-table']/h:tbody/h:tr", NS)
    assert [_text(r.find("h:th", NS)) for r in cells] == names
    shown = np.array([[float(_text(td)) for td in r.findall("h:td", NS)] for r in cells])
    assert np.allclose(shown, tab, rtol=1e-3, atol=0)


def test_sync_uncertain_shows_in_the_index_and_on_the_take_page(site):
    flags = load_json(site["qa"] / "flags.json")["findings"]
    (finding,) = [f for f in flags if f["check"] == "sync_uncertain"]
    assert (finding["sentence"], finding["character"], finding["severity"]) == (*UNCERTAIN, "warning")
    assert (finding["value"], finding["limit"]) == (0.42, 0.5)
    assert "confidence 0.42 < threshold 0.5" in finding["message"]
    index = _xml(site["out"] / "qa" / "index.html")
    cell = index.find(".//h:table[@class='takes']//h:span[@class='sync-uncertain']", NS)
    assert cell is not None and "threshold 0.5" in cell.get("title")
    sentence, character = UNCERTAIN
    page = _xml(site["out"] / "qa" / "takes" / f"{character}_{sentence}.html")
    banner = page.find(".//*[@id='sync-uncertain']", NS)
    assert banner is not None and "Sync uncertain" in _text(banner) and "offset_ms" in _text(banner)
    assert "confidence 0.42 is below the threshold 0.5" in _text(banner)
    other = _xml(site["out"] / "qa" / "takes" / f"{character}_S0004.html")
    assert other.find(".//*[@id='sync-uncertain']", NS) is None


def test_the_takes_waiting_for_a_manual_offset_are_listed_with_their_candidates(site):
    index = _xml(site["out"] / "qa" / "index.html")
    assert _text(index.find(".//*[@id='n-waiting']")) == "1"
    section = index.find(".//h:section[@id='waiting']", NS)
    assert section is not None and "offset_ms" in _text(section)
    (row,) = section.findall(".//h:table[@class='waiting']/h:tbody/h:tr", NS)
    cells = [_text(td) for td in row.findall("h:td", NS)]
    assert cells[:6] == ["T009", "/takes/T009.wav", "S0007, S0008", "+120.0", "0.41", "0.5"]
    shown = [_text(c) for c in row.findall(".//h:span[@class='candidate']", NS)]
    assert shown == [f"{o:+.1f}" for o, _ in HELD["candidates"]]


def test_take_page_cleaning_sync_and_trend_from_the_database(site):
    sentence, character = CHANGED
    root = _xml(site["out"] / "qa" / "takes" / f"{character}_{sentence}.html")
    s = load_json(next(p for p in site["stats"]
                             if p.parts[-3:-1] == (character, sentence)) / "stats.json")
    dl = root.find(".//h:dl[@id='cleaning-sync']", NS)
    figures = dict(zip([_text(x) for x in dl.findall("h:dt", NS)],
                       [_text(x) for x in dl.findall("h:dd", NS)], strict=True))
    assert figures["audio offset (ms)"] == dh.fmt(s["alignment"]["offset_ms"]) == "14.5"
    assert figures["sync confidence"] == "0.9"
    assert figures["gaps before cleaning (take)"] == "4%"
    assert figures["filled (sentence)"] == dh.fmt(2 / (F * 5), percent=True)
    # The findings and the trend are drawn by dashboard.js from this run's data file (the page
    # itself is cached): the page names the take and loads the file.
    assert root.find(".//*[@id='take-findings']").get("data-live-take") == sentence
    assert [el.get("src") for el in root.iter("{http://www.w3.org/1999/xhtml}script")] == [
        "../assets/dashboard.js", f"../data/{character}.js"]
    history = [r for r in statsdb.read_take_stats(site["db"])
               if (r["sentence"], r["character"]) == CHANGED]
    data = read_data(site["out"] / "qa" / "data" / f"{character}.js")
    assert data["run_id"] == "run-2" and data["character"] == character and data["units"] == "cm"
    assert [r["run_id"] for r in data["runs"]] == ["run-1", "run-2"]
    assert data["takes"][sentence]["std"] == [h["std"] for h in history]  # exact
    assert data["takes"][sentence]["std"][0] < data["takes"][sentence]["std"][1]
    assert [f["check"] for f in data["takes"][sentence]["findings"]] == ["regression"]
    assert sorted(data["takes"]) == list(SENTENCES)
    assert {s: [f["check"] for f in t["findings"]] for s, t in data["takes"].items()
            if t["findings"]} == {CHANGED[0]: ["regression"], OUTLIER[0]: ["std_outlier"]}
    # The index row's sparkline has one point per run, the last one marked.
    index = _xml(site["out"] / "qa" / "index.html")
    row = next(r for r in _takes_table(index, character).findall(".//h:tbody/h:tr", NS)
               if _text(r.find("h:td", NS)) == sentence)
    spark = row.find(".//s:svg[@class='sparkline']", NS)
    assert _points(spark.find("s:polyline", NS)).shape == (2, 2)
    assert [c.get("class") for c in spark.findall("s:circle", NS)] == ["last"]


def test_media_shown_only_where_published(site):
    sentence, character = WITH_MEDIA
    root = _xml(site["out"] / "qa" / "takes" / f"{character}_{sentence}.html")
    audio = root.find(".//h:audio", NS)
    assert audio.get("src") == f"../../{character}/usd/sentences/{sentence}.wav"
    sheet = root.find(".//h:img[@class='contact-sheet']", NS)
    assert sheet.get("src") == f"../../{character}/renders/{sentence}.contact.png"
    player = root.find(".//h:figure[@class='frame-player']", NS)
    assert {k: player.get(f"data-{k}") for k in ("count", "columns", "tile-width", "tile-height",
                                                  "fps")} == {"count": "3", "columns": "2",
                                                              "tile-width": "40",
                                                              "tile-height": "40", "fps": "30"}
    assert player.find(".//h:img[@class='frame']", NS).get("src") == \
        f"../../{character}/renders/{sentence}.preview.jpg"
    exr = root.find(".//h:a[@class='exr']", NS)
    assert exr.get("href") == f"../../{character}/renders/{sentence}/" and "3 EXR" in _text(exr)
    files = {_text(a): a.get("href") for a in root.findall(".//h:p[@id='files']/h:a", NS)}
    assert files == {
        "displacement table (CSV)": f"../../{character}/stats/{sentence}.displacement.csv",
        "T001 alignment": "../../takes/T001.alignment.json",
    }
    other = _xml(site["out"] / "qa" / "takes" / f"serpent_{sentence}.html")
    assert other.find(".//h:audio", NS) is None and other.find(".//h:img", NS) is None
    assert "No renders" in _text(other.find(".//h:section[@id='preview']", NS))
    assert [_text(a) for a in other.findall(".//h:p[@id='files']/h:a", NS)] == ["T001 alignment"]


def test_sentence_text_is_escaped(site):
    path = site["out"] / "qa" / "takes" / "tortoise_S0001.html"
    text = path.read_text()
    assert "kalimat &lt;S0001&gt; &amp; co" in text and "<S0001>" not in text
    assert _text(_xml(path).find(".//h:p[@class='sentence-text']", NS)) == "kalimat <S0001> & co"


def test_take_pages_do_not_depend_on_the_run(site):
    """A take page is cached across runs, so nothing of the run may be on it."""
    again = build_take_pages(site["root"], site, name="pages-again")
    for first, second in zip(site["pages"], again, strict=True):
        assert (first / "page.html").read_bytes() == (second / "page.html").read_bytes()
        assert b"run-2" not in (first / "page.html").read_bytes()


def test_two_builds_are_identical_apart_from_the_run_id(site, tmp_path):
    first = {p.relative_to(site["art"]): p.read_bytes() for p in site["art"].rglob("*")
             if p.is_file()}
    again = build_site(site["root"], site, name="again")
    second = {p.relative_to(again): p.read_bytes() for p in again.rglob("*") if p.is_file()}
    assert first == second
    # No absolute path of the build machine leaks into a page.
    assert not any(str(site["root"]).encode() in v for v in first.values())
    other = build_site(site["root"], site, run_id="run-zz9", name="other")
    third = {p.relative_to(other): p.read_bytes() for p in other.rglob("*") if p.is_file()}
    assert third.keys() == first.keys()
    assert third != first
    assert {k: v.replace(b"run-zz9", b"run-2") for k, v in third.items()} == first
    # Publishing the same site again leaves the output untouched and complete.
    publish_item({"artifact": str(again), "output_dir": str(site["out"]), "partition": {},
                  "publish": load_stages()["dashboard"].publish})
    assert (site["out"] / "qa" / "index.html").read_bytes() == first[Path("site/index.html")]


def test_missing_qa_outputs_are_an_input_error(site, tmp_path):
    empty = tmp_path / "qa"
    empty.mkdir()
    ctx = ItemContext(item="dashboard/corpus", stage="dashboard", partition={},
                      params=dashboard_stage.Params(),
                      inputs={"stats": site["stats"], "qa": empty}, out_dir=tmp_path / "o",
                      corpus=corpus_context(site["out"]))
    with pytest.raises(InputError, match="flags"):
        dashboard_stage.run_item(ctx)


def test_stage_without_database_or_stats_still_builds(tmp_path):
    qa_dir = tmp_path / "qa"
    save_json(qa_dir / "flags.json", {"run_id": "r", "checks": [], "findings": []})
    save_json(qa_dir / "summary.json", {"run_id": "r", "database": str(tmp_path / "no.sqlite")})
    out_dir = tmp_path / "art"
    out_dir.mkdir()
    summary = dashboard_stage.run_item(ItemContext(
        item="dashboard/corpus", stage="dashboard", partition={}, params=dashboard_stage.Params(),
        inputs={"stats": [], "qa": qa_dir}, out_dir=out_dir,
        corpus={"run_id": "r", "output_dir": str(tmp_path / "out"), "characters": ["ape"]}))
    assert summary == {"files": 2, "n_takes": 0, "n_runs": 0, "n_take_pages": 0, "n_findings": 0,
                       "n_waiting": 0}
    assert not (tmp_path / "no.sqlite").exists()
    assert "No statistics for this character" in (out_dir / "site" / "index.html").read_text()


# ---------------------------------------------------------------- pure helpers

def test_take_page_reads_the_table_with_the_one_reader_and_names_a_bad_file(site, tmp_path):
    """The page's table is the stats stage's CSV read back exactly by pipeline.formats.table (the
    take page used to parse it with its own code); a malformed file fails naming it."""
    folder = site["stats"][0]
    view = take_page_stage.load_take(folder, site["out"])
    names, tab = read_table(folder / "displacement.csv")
    assert list(view.feature_names) == names == NAMES and np.array_equal(view.table, tab)
    assert isinstance(view.stats, TakeStats) and view.stats.std == load_json(folder / "stats.json")["std"]
    broken = tmp_path / "stats"
    broken.mkdir()
    (broken / "stats.json").write_bytes((folder / "stats.json").read_bytes())
    (broken / "displacement.csv").write_text("feature_point,0,1\na,1,2\nb,1\n")
    with pytest.raises(InputError, match="line 3") as info:
        take_page_stage.load_take(broken, site["out"])
    assert info.value.file == str(broken / "displacement.csv")


def test_take_history_orders_by_run():
    runs = [{"run_id": "b", "started_at": "1"}, {"run_id": "a", "started_at": "2"}]
    rows = [{"run_id": "a", "sentence": "S1", "character": "c", "std": 2.0},
            {"run_id": "b", "sentence": "S1", "character": "c", "std": 1.0},
            {"run_id": "a", "sentence": "S2", "character": "c", "std": None}]
    rows.append({"run_id": "gone", "sentence": "S1", "character": "c", "std": 9.0})
    h = dashboard.take_history(runs, rows)
    assert h == {("S1", "c"): [1.0, 2.0], ("S2", "c"): [None, None]}


@pytest.mark.parametrize("lo,hi", [(0.0, 1.0), (0.0213, 0.0987), (-3.0, 250.0), (1e-6, 3e-6)])
def test_nice_ticks_cover_the_range_in_round_steps(lo, hi):
    ticks = dh.nice_ticks(lo, hi)
    assert ticks[0] <= lo and ticks[-1] >= hi and 3 <= len(ticks) <= 11
    steps = np.diff(ticks)
    assert np.allclose(steps, steps[0])
    mantissa = steps[0] / 10 ** np.floor(np.log10(steps[0]))
    assert any(np.isclose(mantissa, m) for m in (1.0, 2.0, 2.5, 5.0))


def test_box_strip_plot_median_and_dots():
    values = [3.0, 1.0, 2.0, float("nan"), 10.0]
    svg = ET.fromstring(dh.box_strip_plot(values, title="t", x_label="x", flagged=[4]))
    dots = svg.findall("s:circle", NS)
    assert len(dots) == 4 and [d.get("class") for d in dots].count("dot flagged") == 1
    med = svg.find("s:line[@class='median']", NS)
    assert float(med.get("data-value")) == 2.5
    # The median line sits between the dots of 2 and 3.
    x = {float(d.find("s:title", NS).text): float(d.get("cx")) for d in dots}
    assert x[2.0] < float(med.get("x1")) < x[3.0]
    assert float(med.get("x1")) == pytest.approx((x[2.0] + x[3.0]) / 2, abs=0.01)


def test_line_plot_breaks_at_nan_and_checks_shapes():
    svg = ET.fromstring(dh.line_plot([("a", [0, 1, 2, 3], [1.0, float("nan"), 2.0, 3.0])],
                                     title="t", x_label="x", y_label="y"))
    assert [len(_points(p)) for p in svg.findall(".//s:polyline", NS)] == [1, 2]
    with pytest.raises(ValueError, match="same"):
        dh.line_plot([("a", [0, 1], [1.0])], title="t", x_label="x", y_label="y")
    with pytest.raises(ValueError, match="at least one"):
        dh.line_plot([], title="t", x_label="x", y_label="y")


def test_table_checks_its_arguments():
    with pytest.raises(ValueError, match="2 cells"):
        dh.table(["a", "b"], [["1"]])
    with pytest.raises(ValueError, match="sort_keys"):
        dh.table(["a", "b"], [["1", "2"]], sort_keys=["text"])
    html = dh.table(["a", "b"], [["x", "1"]], sort_keys=["text", "number"],
                    sort_values=[["x", 1]])
    assert 'data-value="1.0"' in html and re.search(r'data-sort="number"', html)


def test_fmt():
    assert dh.fmt(0.0282611) == "0.02826" and dh.fmt(None) == "\u2013" and dh.fmt(float("nan")) == "\u2013"
    assert dh.fmt(0.051, percent=True) == "5.1%" and dh.fmt(np.int64(7)) == "7"


def test_index_trend_of_many_takes_draws_quartiles_and_the_flagged_takes():
    """Past 40 takes a line per take is unreadable and heavy (1529 takes x 60 runs): the index
    draws the median and quartiles of the takes per run, and the lines of the flagged takes."""
    rng = np.random.default_rng(7)
    runs = [{"run_id": f"r{i}", "started_at": f"2026-01-0{i + 1}T00:00:00"} for i in range(3)]
    stds = rng.random((50, 3)) + 1.0
    takes = [dashboard.TakeSummary(sentence=f"S{i:04d}", character="ape", std=float(stds[i, -1]),
                                   units="cm")
             for i in range(50)]
    history = {(t.sentence, "ape"): [float(v) for v in stds[i]] for i, t in enumerate(takes)}
    findings = [{"sentence": "S0007", "character": "ape", "severity": "warning",
                 "check": "std_outlier", "message": "far"}]
    site = dashboard.build_site(takes, run={"run_id": "r2", "characters": ["ape"]},
                                findings=findings, runs=runs, history=history)
    index = ET.fromstring(site["index.html"])
    trend = index.find(".//s:svg[@class='plot line-plot trend']", NS)
    groups = {g.get("data-name"): g for g in trend.findall("s:g", NS)}
    assert sorted(groups) == ["S0007", "lower quartile of the takes", "median of the takes",
                              "upper quartile of the takes"]
    # Pixel y is one affine map of the value for every series: check the quartiles against numpy.
    values = {name: np.quantile(stds, q, axis=0) for name, q in (
        ("lower quartile of the takes", 0.25), ("median of the takes", 0.5),
        ("upper quartile of the takes", 0.75))} | {"S0007": stds[7]}
    ys = {n: _points(g.find("s:polyline", NS))[:, 1] for n, g in groups.items()}
    v = np.concatenate([values[n] for n in groups])
    y = np.concatenate([ys[n] for n in groups])
    a, b = np.polyfit(v, y, 1)
    assert a < 0 and np.abs(a * v + b - y).max() < 0.006
    data = dashboard.character_data("ape", takes, run={"run_id": "r2"}, findings=findings,
                                    runs=runs, history=history)
    assert data["takes"]["S0007"]["std"] == history[("S0007", "ape")]
    assert [f["check"] for f in data["takes"]["S0007"]["findings"]] == ["std_outlier"]


def test_index_sparkline_shows_the_last_20_runs():
    runs = [{"run_id": f"r{i:02d}", "started_at": None} for i in range(25)]
    values = [1.0 + 0.01 * i for i in range(25)]
    take = dashboard.TakeSummary(sentence="S0001", character="ape", std=values[-1])
    index = ET.fromstring(dashboard.build_site([take], run={"run_id": "r24"}, runs=runs,
                                               history={("S0001", "ape"): values})["index.html"])
    spark = index.find(".//h:table[@class='takes']//s:svg[@class='sparkline']", NS)
    assert _points(spark.find("s:polyline", NS)).shape == (20, 2)
    assert spark.find("s:title", NS).text == ", ".join(dh.fmt(v) for v in values[-20:])
    assert spark.find("s:circle/s:title", NS).text == f"r24: {dh.fmt(values[-1])}"


def test_output_stages_import_no_other_stage_and_no_image_library():
    """The dashboard stage used to import the take_page stage, and the render stage encoded PNGs
    itself: shared names live in pipeline.dashboard, images in pipeline.formats.image."""
    import ast

    root = Path(__file__).resolve().parents[1]
    for name in ("render", "stats", "qa", "take_page", "dashboard"):
        tree = ast.parse((root / "stages" / f"{name}.py").read_text())
        imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        imported |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        assert not {m for m in imported if m == "stages" or m.startswith("stages.")}, name
        assert not {m for m in imported if m.split(".")[0] in ("PIL", "OpenEXR", "zlib", "struct")}, name


def test_take_page_names_both_stds_and_shows_the_papers_first(site):
    """The take page says which std is the paper's (over the 4 declared mouth points of 5) and
    which is over every feature point, with the values of stats.json."""
    folder = site["stats"][0]
    s = load_json(folder / "stats.json")
    html = take_page.take_page_html(take_page_stage.load_take(folder, site["out"]))
    figures = ET.fromstring(html).find(".//h:dl[@id='figures']", NS)
    items = dict(zip((_text(d) for d in figures.findall("h:dt", NS)),
                     (_text(d) for d in figures.findall("h:dd", NS)), strict=True))
    keys = list(items)
    assert keys[0] == "mouth std of |d|, the paper's (over 4 mouth feature points) (cm)"
    assert keys[1] == "all-points std of |d| (over all 5 feature points) (cm)"
    assert items[keys[0]] == dh.fmt(s["std"], digits=6) != items[keys[1]]
    assert items[keys[1]] == dh.fmt(s["std_all_points"], digits=6)
    labels = s["mouth"]["labels"]     # the driving labels exactly; their feature points' names when other
    assert s["mouth"]["feature_points"] == MOUTH and len(labels) == len(MOUTH)
    assert items["mouth markers (their feature points)"] == ", ".join(
        x if x.lower() == n else f"{x} ({n})" for x, n in zip(labels, MOUTH, strict=True))


def test_a_take_without_a_mouth_std_says_why_in_its_row():
    reason = "the marker set declares no mouth markers (markerset.mouth is empty): no mouth std"
    takes = [dashboard.TakeSummary(sentence="S0001", character="ape", std=None, std_all_points=0.3,
                                   mouth_reason=reason),
             dashboard.TakeSummary(sentence="S0002", character="ape", std=0.02, std_all_points=0.3,
                                   n_mouth_points=13)]
    index = ET.fromstring(dashboard.build_site(takes, run={"run_id": "r"})["index.html"])
    tab = _takes_table(index, "ape")
    headers = [_text(th) for th in tab.findall(".//h:thead//h:th", NS)]
    col = headers.index("mouth std")
    first, second = (r.findall("h:td", NS)[col] for r in tab.findall(".//h:tbody/h:tr", NS))
    assert first.get("data-value") is None and _text(first) == "\u2013 no mouth"
    assert first.find("h:span", NS).get("title") == reason
    assert second.get("data-value") == "0.02" and "13 mouth feature points" in second.find("h:span", NS).get("title")
    assert _text(tab.findall(".//h:tbody/h:tr", NS)[0].findall("h:td", NS)[headers.index("all-points std")]) == "0.3"
    summary = _text(index.find(".//h:section[@id='char-ape']/h:p", NS))
    assert "over 13 mouth feature points" in summary and "1 without a mouth std" in summary



# ------------------------------------------------- the blendshape reconstruction error

# serpent's sentences in a corpus that chooses the blendshapes deformer: mean marker error (mm), or
# None for a sentence whose weights item failed
BLEND_ERRORS: dict[str, float | None] = {"S0001": 0.2, "S0002": 0.8, "S0003": None}


def _weights_item(root: Path, sentence: str, error_mm: float | None) -> Path | None:
    """A weights artifact whose per-frame marker errors vary about ``error_mm`` (None: failed)."""
    if error_mm is None:
        return None
    folder = root / "artifacts" / "weights" / sentence
    folder.mkdir(parents=True)
    wave = np.cos(2 * np.pi * np.arange(F) / F)
    BlendWeights(weights=np.full((F, 4), 0.25), marker_error_mm=error_mm * (1 + 0.5 * wave),
                 vertex_error_mm=0.5 * error_mm * (1 + 0.2 * wave), names=("a", "b", "c", "d"), method="nnls",
                 sentence=sentence, take="T001", character="serpent", fps=30).save(folder)
    return folder


def build_blendshape_site(root: Path) -> dict:
    """Stats, qa, take pages and the dashboard of serpent's sentences of :data:`BLEND_ERRORS`."""
    out = root / "out"
    folders = [_stats_item(root, s, "serpent", weights=_weights_item(root, s, e)) for s, e in BLEND_ERRORS.items()]
    qa_out = root / "artifacts" / "qa"
    qa_out.mkdir(parents=True)
    qa_stage.run_item(ItemContext(item="qa/corpus", stage="qa", partition={}, params=qa_stage.Params(),
                                  inputs={"stats": folders}, out_dir=qa_out, corpus=corpus_context(out)))
    inputs = {"out": out, "stats": folders, "qa": qa_out, "align": []}
    inputs["pages"] = build_take_pages(root, inputs)
    build_site(root, inputs)
    return inputs


@pytest.fixture(scope="module")
def blend_site(tmp_path_factory) -> dict:
    return build_blendshape_site(tmp_path_factory.mktemp("blend"))


def _figures_of(page: Path) -> dict[str, str]:
    figures = _xml(page).find(".//h:dl[@id='figures']", NS)
    assert figures is not None
    return dict(zip((_text(d) for d in figures.findall("h:dt", NS)),
                    (_text(d) for d in figures.findall("h:dd", NS)), strict=True))


def test_without_the_blendshapes_deformer_no_page_shows_anything_of_them(site):
    """The corpus of the main fixture chooses skinning only: no column, no line, no median; the
    checks table lists the blendshape_error check (every check is listed) with no finding."""
    qa_dir = site["out"] / "qa"
    index = _xml(qa_dir / "index.html")
    for character in CHARACTERS:
        section = index.find(f".//h:section[@id='char-{character}']", NS)
        assert "blendshape" not in ET.tostring(section, encoding="unicode").lower()
    checks = index.find(".//h:section[@id='checks']", NS)
    row = next(r for r in checks.findall(".//h:tbody/h:tr", NS) if _text(r.find("h:td", NS)) == "blendshape_error")
    assert _text(row.findall("h:td", NS)[-1]) == "0"
    for page in (qa_dir / "takes").glob("*.html"):
        assert "blendshape" not in page.read_text().lower(), page.name


def test_the_blendshape_error_stands_beside_the_std_with_its_finding(blend_site):
    index = _xml(blend_site["out"] / "qa" / "index.html")
    tab = _takes_table(index, "serpent")
    ths = tab.findall(".//h:thead//h:th", NS)
    headers = [_text(th) for th in ths]
    col = headers.index(dh.BLEND_LABEL)
    assert headers[col - 2:col] == ["mouth std", "all-points std"] and ths[col].get("data-sort") == "number"
    assert "reconstruction error" in ths[col].get("title")
    flags = {f["sentence"]: f for f in load_json(blend_site["qa"] / "flags.json")["findings"]
             if f["check"] == "blendshape_error"}
    assert set(flags) == {"S0002", "S0003"}                     # above the limit, and the failed weights
    rows = {_text(r.findall("h:td", NS)[0]): r for r in tab.findall(".//h:tbody/h:tr", NS)}
    for folder in blend_site["stats"]:
        blend = load_json(folder / "stats.json")["blendshapes"]
        sentence = folder.parts[-2]
        cells = rows[sentence].findall("h:td", NS)
        cell, badge = cells[col], _text(cells[headers.index("findings")])
        if BLEND_ERRORS[sentence] is None:
            assert cell.get("data-value") is None and _text(cell) == "\u2013 no weights"
            assert cell.find("h:span", NS).get("title") == blend["reason"]
        else:
            assert float(cell.get("data-value")) == blend["marker_error_mm"]       # exact repr
            assert blend["marker_error_mm"] == pytest.approx(BLEND_ERRORS[sentence], rel=1e-12)
            assert _text(cell) == dh.fmt(blend["marker_error_mm"])
            assert f"p95 {dh.fmt(blend['marker_error_p95_mm'])} mm" in cell.find("h:span", NS).get("title")
        assert badge == ("blendshape_error" if sentence in flags else "\u2013")
    assert flags["S0002"]["message"].startswith("blendshape marker reconstruction error 0.8 mm (p95 ")
    assert "above the limit 0.35 mm (nnls, 4 shapes)" in flags["S0002"]["message"]
    assert "weights item did not succeed" in flags["S0003"]["message"]
    summary = _text(index.find(".//h:section[@id='char-serpent']/h:p", NS))
    assert f"median {dh.BLEND_LABEL} 0.5;" in summary               # of 0.2 and 0.8; the failed one has none


def test_the_take_page_has_the_blendshape_lines_only_with_the_deformer(blend_site):
    pages = blend_site["out"] / "qa" / "takes"
    good = load_json(blend_site["stats"][0] / "stats.json")["blendshapes"]
    items = _figures_of(pages / "serpent_S0001.html")
    key = f"{dh.BLEND_LABEL}, driving markers: mean / p95 over frames (nnls, 4 shapes)"
    assert items[key] == f"{dh.fmt(good['marker_error_mm'])} / {dh.fmt(good['marker_error_p95_mm'])}"
    assert items[f"{dh.BLEND_LABEL}, vertices against the skinning result: mean / max"] == (
        f"{dh.fmt(good['vertex_error_mm'])} / {dh.fmt(good['vertex_error_max_mm'])}")
    failed = _figures_of(pages / "serpent_S0003.html")
    reason = load_json(blend_site["stats"][2] / "stats.json")["blendshapes"]["reason"]
    assert failed[f"{dh.BLEND_LABEL}, driving markers"] == f"\u2013 ({reason})"
