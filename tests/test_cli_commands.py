"""Every command of ``python -m pipeline`` through a real subprocess: its ``--json`` output read
for content, its error form (``{"error", "type", "file"}`` with ``--json``: the file and the
cause) and its exit codes (0 done, 1 refused or failed to run, 2 usage error of argparse, and for
``run``/``nightly`` 2 when some items failed).

The inputs are cheap and real: the shared real C3D and WAV files, tables and ratings written here
with known answers, the shipped human mesh in GLB, STL and OFF, a two-sentence sample corpus made
by the ``sample`` command itself, and the engine's fixture stages for ``run``/``nightly``/``plan``.
Each command costs a Python start and the imports of its modules (seconds), so the invocations
run side by side in two batches (the second needs the first's sample corpus and run).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from tests.test_engine import FIXTURE_STAGES, make_corpus

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
VICON = SHARED / "c3d" / "Vicon.c3d"
BROKEN_C3D = SHARED / "c3d" / "bad_parameter_section.c3d"
SPEECH = SHARED / "speech" / "1114_2_01.wav"
HUMAN = ROOT / "manifests" / "characters" / "human.yaml"
HUMAN_MESH = ROOT / "manifests" / "characters" / "meshes" / "human.ply"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
KEEP_RUNS = 30          # RunOptions.keep_runs: the run records build/runs/ keeps

# the commands that import the stages, scipy.signal, USD: ~4 s of CPU each, ~60 s in all (more on a busy
# machine), shared by the tests below through module fixtures
slow = pytest.mark.slow
real = pytest.mark.skipif(not (VICON.exists() and SPEECH.exists() and BROKEN_C3D.exists()),
                          reason=f"the shared real files are not at {SHARED}")

# A displacement table with known statistics: all six values 1, 2, 3, 0, 0, 6 (mean 2, max 6,
# sample std sqrt(26 / 5)); per feature point A: std 1, B: std sqrt(12).
TABLE = "feature_point,0,1,2\nA,1,2,3\nB,0,0,6\n"
# Ratings with a known MOS: human 5, 4, 4 (13 / 3), ape 1, 2 (3 / 2); all 16 / 5.
RATINGS = "rater,character,score,sentence\nr1,human,5,S0001\nr2,human,4,S0001\nr3,human,4,S0002\n" \
          "r1,ape,1,S0001\nr2,ape,2,S0002\n"


def _cli(*args: Any, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pipeline", *map(str, args)], cwd=ROOT, env=ENV,
                          capture_output=True, text=True, timeout=timeout, check=False)


def _main(*args: Any) -> subprocess.CompletedProcess[str]:
    """The same command through :func:`pipeline.cli.main.main` in this process, its output caught."""
    from pipeline.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in args])
        except SystemExit as exc:          # argparse's usage error
            code = int(exc.code or 0)
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


def _json(proc: subprocess.CompletedProcess[str]) -> Any:
    """The one JSON document on stdout (NaN or Infinity refused: every parser must read it)."""
    def refuse(token: str) -> Any:
        raise AssertionError(f"{token} in the --json output")

    return json.loads(proc.stdout, parse_constant=refuse)


def _ok(proc: subprocess.CompletedProcess[str]) -> Any:
    """The ``--json`` output of a command that exited 0."""
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return _json(proc)


def _error(proc: subprocess.CompletedProcess[str], file: Path | None, *causes: str) -> dict[str, Any]:
    """``proc`` failed with exit 1 and the ``--json`` error form naming ``file`` and each cause."""
    assert proc.returncode == 1, proc.stdout + proc.stderr
    doc = _json(proc)
    assert set(doc) >= {"error", "type", "file"}, doc
    if file is not None:
        assert doc["file"] == str(file) and str(file) in doc["error"], doc
    for cause in causes:
        assert cause in doc["error"], doc
    return doc


def _seed_old_runs(build: Path, n: int) -> list[Path]:
    """``n`` run records older than any real one (run ids sort by time)."""
    old = [build / "runs" / f"20000101T0000{i:02d}.000000-1" for i in range(n)]
    for folder in old:
        folder.mkdir(parents=True)
        (folder / "run.json").write_text("{}")
    return old


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import trimesh

    from pipeline.formats.mesh import load_mesh

    work = tmp_path_factory.mktemp("cli")
    (work / "table.csv").write_text(TABLE)
    (work / "negative.csv").write_text("feature_point,0,1,2\nA,1,-2,3\n")
    (work / "ratings.csv").write_text(RATINGS)
    (work / "bad_ratings.csv").write_text("rater,character,score\nr1,human,4\nr2,human,6\n")
    (work / "junk.off").write_text("this is not a mesh\n")
    vertices, faces = load_mesh(HUMAN_MESH)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    doc = yaml.safe_load(HUMAN.read_text())
    for suffix in ("glb", "stl", "off"):
        mesh.export(work / f"human.{suffix}")
        # GLB and OFF keep the PLY's vertex order, so the shipped manifest's vertex ids hold
        (work / f"human_{suffix}.yaml").write_text(yaml.safe_dump({**doc, "mesh": f"human.{suffix}"}))
    for name in ("nightly", "broken", "fresh"):
        make_corpus(work / name, n_takes=3, broken="T002" if name == "broken" else None)
    _seed_old_runs(work / "nightly" / "build", KEEP_RUNS + 1)
    return work


def _corpus_args(work: Path, name: str, *extra: str) -> list[Any]:
    return ["--corpus", work / name / "corpus.yaml", "--stages-dir", FIXTURE_STAGES,
            "--build", work / name / "build", *extra]


def _calls(in_processes: dict[str, Sequence[Any]],
           here: dict[str, Sequence[Any]]) -> dict[str, subprocess.CompletedProcess[str]]:
    """``in_processes`` each through ``python -m pipeline`` in its own process, three at a time,
    while ``here`` run one after another through :func:`pipeline.cli.main.main` in this process."""
    with ThreadPoolExecutor(max_workers=3) as pool:
        futures = {name: pool.submit(_cli, *args) for name, args in in_processes.items()}
        done = {name: _main(*args) for name, args in here.items()}
        return {**done, **{name: future.result() for name, future in futures.items()}}


@pytest.fixture(scope="module")
def light(work: Path) -> dict[str, subprocess.CompletedProcess[str]]:
    """The commands that import little (usage errors, stats, mos): seconds, not slow."""
    return _calls({
        "no_command": [],
        "stats": ["stats", work / "table.csv", "--json"],
        "mos_bad": ["mos", work / "bad_ratings.csv", "--json"],
    }, {
        "bad_choice": ["character", "frobnicate", HUMAN],
        "no_path": ["inspect", "--json"],
        "stats_human": ["stats", work / "table.csv"],
        "stats_negative": ["stats", work / "negative.csv", "--json"],
        "mos": ["mos", work / "ratings.csv", "--json"],
    })


@pytest.fixture(scope="module")
def first(work: Path) -> dict[str, subprocess.CompletedProcess[str]]:
    # Every command at least once through a real process (its exit code is the process's), the
    # other cases in this process: a Python start and the imports cost seconds each.
    return _calls({
        "params": ["params", "--json"],
        "inspect_c3d": ["inspect", VICON, "--json"],
        "clean": ["clean", VICON, work / "vicon.clean.c3d", "--json"],
        "check_off": ["character", "check", work / "human_off.yaml", "--json"],
        "sample": ["sample", work / "sample", "--sentences", "2"],
        "nightly": ["nightly", *_corpus_args(work, "nightly", "--scheduler", "sync", "--character", "alpha")],
        "run_broken": ["run", *_corpus_args(work, "broken", "--scheduler", "sync")],
        "plan_fresh": ["plan", *_corpus_args(work, "fresh", "--json")],
    }, {
        "params_clean": ["params", "clean"],
        "params_nosuch": ["params", "nosuch", "--json"],
        "inspect_wav": ["inspect", SPEECH, "--json"],
        "inspect_broken": ["inspect", BROKEN_C3D, "--json"],
        "clean_missing": ["clean", work / "nope.c3d", work / "nope.clean.c3d", "--json"],
        "clean_params": ["clean", VICON, work / "never.c3d", "--params", "[1]", "--json"],
        "init_stl": ["character", "init", work / "human.stl", "--out", work / "human_stl_init.yaml", "--json"],
        "init_junk": ["character", "init", work / "junk.off", "--out", work / "junk.yaml", "--json"],
        "check_glb": ["character", "check", work / "human_glb.yaml", "--json"],
        "check_missing": ["character", "check", work / "nope.yaml", "--json"],
        "sample_zero": ["sample", work / "sample0", "--sentences", "0"],
        "run_missing": ["run", "--corpus", work / "nope.yaml", "--build", work / "nope-build"],
        "plan_missing": ["plan", "--corpus", work / "nope.yaml", "--json"],
    })


@pytest.fixture(scope="module")
def second(work: Path, first: dict[str, subprocess.CompletedProcess[str]]) -> dict[str, Any]:
    """What needs the first batch: the sample corpus it generated, the nightly it ran."""
    assert first["sample"].returncode == 0, first["sample"].stdout + first["sample"].stderr
    sample = work / "sample"
    doc = yaml.safe_load((sample / "corpus.yaml").read_text())
    doc["takes"][1]["c3d"] = "takes/T009.c3d"            # a take file that is not there
    (sample / "missing_take.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    (work / "junk.wav").write_bytes(b"RIFF but not a wave file")
    return _calls({
        "validate": ["validate", "--corpus", sample / "corpus.yaml", "--json"],
        "align": ["align", sample / "takes" / "T002.c3d", sample / "takes" / "T002.wav", "--sentences", "S0002",
                  "--json"],
    }, {
        "validate_missing": ["validate", "--corpus", sample / "missing_take.yaml", "--json"],
        "align_junk": ["align", sample / "takes" / "T002.c3d", work / "junk.wav", "--json"],
        "plan_after": ["plan", *_corpus_args(work, "nightly", "--json")],
        "nightly_again": ["nightly", *_corpus_args(work, "nightly", "--scheduler", "sync")],
    })


# --- usage errors: argparse's exit 2 -----------------------------------------------------------


@pytest.mark.parametrize("call", ["no_command", "bad_choice", "no_path"])
def test_a_usage_error_exits_2_with_the_usage(light, call):
    proc = light[call]
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert proc.stderr.startswith("usage: python -m pipeline") and "error:" in proc.stderr
    assert proc.stdout == ""


# --- params ------------------------------------------------------------------------------------


@slow
def test_params_lists_every_stage_with_its_defaults_and_corpus_keys(first):
    from pipeline.engine.manifests import load_stages
    from stages.clean import Params as CleanParams

    proc = first["params"]
    assert proc.returncode == 0, proc.stderr
    listing = {entry["stage"]: entry for entry in _json(proc)}
    assert sorted(listing) == sorted(load_stages(None))
    assert listing["clean"]["implementation"] == "stages.clean"
    clean = {row["name"]: row for row in listing["clean"]["parameters"]}
    assert clean.keys() == set(CleanParams.__dataclass_fields__)
    assert clean["cutoff_hz"]["default"] == CleanParams().cutoff_hz and clean["cutoff_hz"]["help"]
    fps = {row["name"]: row for row in listing["align"]["parameters"]}["fps"]
    assert fps["default"] == 25 and fps["corpus"] == "output.fps" and "25" in fps["limits"]
    human = first["params_clean"]
    assert human.returncode == 0 and human.stdout.startswith("clean (stages.clean)") and "cutoff_hz" in human.stdout
    assert "align" not in human.stdout.split("\n")[0]


@slow
def test_params_of_an_unknown_stage_is_a_json_error_naming_the_stages(first):
    doc = _error(first["params_nosuch"], None, "no stage 'nosuch'", "clean", "retarget")
    assert doc["type"] == "ValueError"


# --- stats and mos: known answers ----------------------------------------------------------------


def test_stats_of_a_table_with_known_statistics(light, work):
    d = _ok(light["stats"])
    values = np.array([1, 2, 3, 0, 0, 6], float)
    assert d["std"] == pytest.approx(values.std(ddof=1), abs=1e-12) and d["std"] != pytest.approx(values.std())
    assert (d["mean"], d["max"], d["n_values"], d["n_feature_points"], d["n_frames"]) == (2.0, 6.0, 6, 2, 3)
    assert d["per_feature_point"]["A"] == {"std": 1.0, "mean": 2.0, "max": 3.0}
    assert d["per_feature_point"]["B"]["std"] == pytest.approx(np.sqrt(12.0), abs=1e-12)
    assert d["file"] == str(work / "table.csv")
    human = light["stats_human"]
    assert human.returncode == 0 and f"{values.std(ddof=1):.6f}" in human.stdout and "B " in human.stdout


def test_stats_refuses_a_negative_displacement_naming_the_file_and_line(light, work):
    doc = _error(light["stats_negative"], work / "negative.csv", "line 2", "-2 is negative")
    assert doc["type"] == "InputError"


def test_mos_of_ratings_with_a_known_score(light):
    d = _ok(light["mos"])
    assert d["mos"] == pytest.approx(16 / 5) and d["n_ratings"] == 5 and d["n_raters"] == 3
    assert d["per_character"] == pytest.approx({"human": 13 / 3, "ape": 1.5})
    assert d["counts"] == {"human": [0, 0, 0, 2, 1], "ape": [1, 1, 0, 0, 0]}
    assert d["per_sentence"] == pytest.approx({"S0001": 10 / 3, "S0002": 3.0})


def test_mos_refuses_a_score_out_of_range_naming_the_file_and_line(light, work):
    _error(light["mos_bad"], work / "bad_ratings.csv", "line 3", "'6' is not an integer in 1..5")


# --- inspect and clean on real files -------------------------------------------------------------


@slow
@real
def test_inspect_reads_a_real_c3d_as_ezc3d_does(first):
    import ezc3d

    d = _ok(first["inspect_c3d"])
    c = ezc3d.c3d(str(VICON))
    labels = [x.strip() for x in c["parameters"]["POINT"]["LABELS"]["value"]]
    points = c["data"]["points"]
    assert (d["kind"], d["file"], d["labels"], d["points"]) == ("c3d", str(VICON), labels, len(labels))
    assert d["frames"] == points.shape[2] and d["rate"] == c["header"]["points"]["frame_rate"]
    assert d["duration_s"] == pytest.approx(points.shape[2] / d["rate"])
    assert d["analog_channels"] == c["header"]["analogs"]["size"] and d["analog_rate"] == 2000.0
    assert 0.0 < d["gap_share"] < 0.05 and set(d["gap_share_per_marker"]) == set(labels)


@slow
@real
def test_inspect_reads_a_real_wav_as_soundfile_does(first):
    import soundfile

    d = _ok(first["inspect_wav"])
    info = soundfile.info(str(SPEECH))
    assert (d["kind"], d["file"], d["rate"], d["frames"], d["channels"], d["subtype"]) == (
        "audio", str(SPEECH), info.samplerate, info.frames, info.channels, info.subtype)
    assert d["duration_s"] == pytest.approx(info.frames / info.samplerate, abs=1e-3)
    assert d["peak"] == pytest.approx(float(np.abs(soundfile.read(str(SPEECH))[0]).max()))


@slow
@real
def test_inspect_of_a_broken_c3d_names_the_file_and_the_cause(first):
    proc = first["inspect_broken"]
    assert proc.returncode == 1, proc.stdout + proc.stderr
    d = _json(proc)
    assert d["file"] == str(BROKEN_C3D) and "corrupt parameter section" in d["error"] and "LABELS" in d["error"]


@slow
@real
def test_clean_writes_a_gap_free_take_and_reports_it(first, work):
    from pipeline.formats.c3d import read_c3d

    d = _ok(first["clean"])
    out = work / "vicon.clean.c3d"
    assert (d["input"], d["output"], d["markers"], d["frames"], d["rate"]) == (str(VICON), str(out), 51, 580, 100.0)
    assert d["gap_share_before"] == pytest.approx(_json(first["inspect_c3d"])["gap_share"])
    assert d["gap_share_before"] > 0.01 and d["gap_share_after"] == 0.0 and d["left_missing"] == []
    take = read_c3d(out)
    assert take.markers.shape == (580, 51, 3) and np.isfinite(take.markers).all()
    assert take.labels == _json(first["inspect_c3d"])["labels"] and take.rate == 100.0


@slow
def test_clean_errors_name_the_file_or_the_option(first, work):
    doc = _error(first["clean_missing"], work / "nope.c3d", "file not found")
    assert doc["type"] == "InputError"
    assert not (work / "nope.clean.c3d").exists()
    doc = _error(first["clean_params"], None, "--params", "expected a JSON object", "'[1]'")
    assert not (work / "never.c3d").exists()


# --- character: init and check, meshes as GLB, STL and OFF ---------------------------------------


@slow
def test_character_init_on_an_stl_mesh_places_and_checks_it(first, work):
    from pipeline.characters.manifest import load_character

    d = _ok(first["init_stl"])
    assert (d["manifest"], d["facing"], d["up"], d["units"]) == (str(work / "human_stl_init.yaml"), "+Z", "+Y", "cm")
    assert d["check"]["ok"] and d["check"]["errors"] == []
    summary = d["check"]["summary"]
    # STL stores a vertex per corner: welded back, the mesh is the PLY's 16233 vertices, 32400 faces
    assert (summary["mesh"], summary["vertices"], summary["faces"]) == (str(work / "human.stl"), 16233, 32400)
    assert summary["feature_points"] == 33
    assert len(load_character(work / "human_stl_init.yaml").vertices) == 16233


@slow
@pytest.mark.parametrize("suffix", ["glb", "off"])
def test_character_check_on_a_glb_or_off_mesh_keeps_the_vertex_ids(first, work, suffix):
    proc = first[f"check_{suffix}"]
    assert proc.returncode == 0, proc.stdout + proc.stderr
    d = _json(proc)
    assert d["ok"] and d["errors"] == []
    summary = d["summary"]
    assert (summary["mesh"], summary["vertices"], summary["faces"]) == (str(work / f"human.{suffix}"), 16233, 32400)
    assert summary["max_snap_distance"] < 1e-3 and summary["facing"] == "+Z"     # cm: the float32 of GLB


@slow
def test_character_errors_exit_1_naming_the_file(first, work):
    missing = first["check_missing"]
    assert missing.returncode == 1, missing.stdout + missing.stderr
    d = _json(missing)
    assert d["ok"] is False and any(str(work / "nope.yaml") in e and "cannot read" in e for e in d["errors"])
    doc = _error(first["init_junk"], work / "junk.off", "mesh")
    assert doc["type"] == "InputError"
    assert not (work / "junk.yaml").exists()


# --- sample, validate, align --------------------------------------------------------------------


@slow
def test_sample_writes_a_corpus_that_validates(first, second, work):
    proc = first["sample"]
    manifest = work / "sample" / "corpus.yaml"
    assert proc.returncode == 0 and proc.stdout.strip() == f"corpus manifest: {manifest}"
    doc = yaml.safe_load(manifest.read_text())
    assert [s["id"] for s in doc["sentences"]] == ["S0001", "S0002"]
    for take in doc["takes"]:
        for key in ("c3d", "wav"):
            assert (manifest.parent / take[key]).is_file()
        assert (manifest.parent / take["c3d"]).with_suffix(".truth.npz").is_file()
    validate = second["validate"]
    assert validate.returncode == 0, validate.stdout + validate.stderr
    v = _json(validate)
    from pipeline.engine.manifests import load_stages

    assert (v["corpus"], v["sentences"], v["takes"], v["errors"]) == (str(manifest), 2, 2, [])
    assert v["characters"] == doc["characters"] and sorted(v["stages"]) == sorted(load_stages(None))


@slow
def test_sample_refuses_zero_sentences(first, work):
    proc = first["sample_zero"]
    assert proc.returncode == 1 and "must be in 1..1529 sentences, got 0" in proc.stderr
    assert not (work / "sample0" / "corpus.yaml").exists()


@slow
def test_validate_names_a_missing_take_file(second, work):
    missing = work / "sample" / "takes" / "T009.c3d"
    proc = second["validate_missing"]
    assert proc.returncode == 1, proc.stdout + proc.stderr
    d = _json(proc)
    assert str(missing) in d["error"] or str(missing) in json.dumps(d.get("errors")), d


@slow
def test_align_finds_the_sample_takes_true_offset(second, work):
    take = work / "sample" / "takes" / "T002"
    truth = np.load(take.with_suffix(".truth.npz"))
    meta = json.loads(bytes(truth["__meta__"]).decode())
    d = _ok(second["align"])
    assert meta["offset_ms"] != 0.0             # a take that tells a sign error from a right answer
    assert d["offset_ms"] == pytest.approx(meta["offset_ms"], abs=5.0)
    assert d["drift_ppm"] == pytest.approx(meta["drift_ppm"], abs=50.0)
    assert (d["c3d"], d["wav"], d["method"], d["frames"]) == (str(take) + ".c3d", str(take) + ".wav", "xcorr",
                                                              meta["frames"])
    assert d["confidence"] >= d["sync_threshold"] and not d["sync_uncertain"]
    assert [s["sentence"] for s in d["segments"]] == ["S0002"]


@slow
def test_align_of_a_file_that_is_not_a_wav_names_it(second, work):
    _error(second["align_junk"], work / "junk.wav", "not a readable audio file")


# --- run, nightly and plan on the fixture stages -------------------------------------------------


def _record(work: Path, name: str) -> dict[str, Any]:
    return json.loads((work / name / "build" / "runs" / "latest" / "run.json").read_text())


def _runs(work: Path, name: str) -> list[Path]:
    """The run records of corpus ``name``, oldest first (latest, a link, left out)."""
    runs = work / name / "build" / "runs"
    return sorted(p for p in runs.iterdir() if p.is_dir() and not p.is_symlink())


@slow
def test_nightly_runs_every_character_and_then_nothing(first, second, work):
    proc = first["nightly"]
    assert proc.returncode == 0, proc.stdout + proc.stderr
    nightly, again_record = (json.loads((p / "run.json").read_text()) for p in _runs(work, "nightly")[-2:])
    record = nightly
    assert record["selection"]["characters"] is None          # --character is ignored: every character
    assert record["counts"]["retarget"] == {"ok": 12} and record["exit_code"] == 0
    for character in ("alpha", "beta"):
        assert (work / "nightly" / "out" / character / "S0006.json").is_file()
    again = second["nightly_again"]
    assert again.returncode == 0, again.stdout + again.stderr
    assert again_record["counts"]["retarget"] == {"cached": 12} and again_record["exit_code"] == 0
    assert again_record["run_id"] == _record(work, "nightly")["run_id"]


@slow
def test_the_last_30_run_records_are_kept(first, second, work):
    """31 old records were seeded before the first nightly: after two runs the 30 newest are left,
    the two runs among them, and latest is the second."""
    runs = work / "nightly" / "build" / "runs"
    kept = [p.name for p in _runs(work, "nightly")]
    seeded = [f"20000101T0000{i:02d}.000000-1" for i in range(KEEP_RUNS + 1)]
    assert len(kept) == KEEP_RUNS
    assert kept[:KEEP_RUNS - 2] == seeded[3:]                 # the three oldest went, the others stay
    assert os.readlink(runs / "latest") == kept[-1] and kept[-1] == _record(work, "nightly")["run_id"]


@slow
def test_a_run_where_a_take_fails_exits_2_and_names_it(first, work):
    proc = first["run_broken"]
    assert proc.returncode == 2, proc.stdout + proc.stderr
    record = _record(work, "broken")
    assert record["exit_code"] == 2
    assert [f["item"] for f in record["failures"]] == ["ingest/T002"]
    assert "ingest/T002" in proc.stdout and record["counts"]["ingest"] == {"ok": 2, "failed": 1}


@slow
def test_a_run_that_cannot_start_exits_1_naming_the_manifest(first, work):
    proc = first["run_missing"]
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert f"error: {work / 'nope.yaml'}: cannot read manifest" in proc.stderr
    assert not (work / "nope-build" / "runs").exists()


@slow
def test_plan_says_what_runs_and_why_then_that_it_is_cached(first, second):
    fresh = first["plan_fresh"]
    assert fresh.returncode == 0, fresh.stderr
    d = _json(fresh)
    items = {row["item"]: row for row in d["items"]}
    assert {i.split("/")[0] for i in items} == {"ingest", "rig", "retarget", "qa"}
    assert len(items) == 3 + 2 + 12 + 1 and d["errors"] == []
    assert all(row["state"] == "to-run" and row["reason"] != "cached" for row in items.values())
    assert set(d["estimate"]) and isinstance(d["warnings"], list)
    after = {row["item"]: row for row in _json(second["plan_after"])["items"]}
    assert after.keys() == items.keys()
    assert {i for i, row in after.items() if row["state"] == "to-run"} == {"qa/corpus"}   # qa is cache: false
    assert all(row["reason"] == "cached" and row["key"] for i, row in after.items() if i != "qa/corpus")


@slow
def test_plan_of_a_missing_corpus_is_a_json_error(first, work):
    _error(first["plan_missing"], work / "nope.yaml", "cannot read manifest")
