"""Every part of the cache key through the real stages on the real sample corpus, and both locks.

Each test plans the sample corpus (no stage runs) with one part of the key changed and compares
every item's key with the unchanged plan's. An item below one that must run gets its key only at
run time, from its upstream items' output digests; here each key is settled with those digests
held fixed (the upstream outputs as they were), so an item's key changes exactly when a part of
its own key does: the items that read the changed field, and none other.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
import io
from pathlib import Path
from typing import Any

import pytest

from pipeline.engine.planner import Selection
from pipeline.engine.runner import RunOptions, lock, plan_corpus, run_corpus
from tests.test_corpus_run import sample_corpus_in, variant

CHARACTER = "serpent"


@pytest.fixture(scope="module")
def sample(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The sample corpus generated once (the plan generates it on first use) and its keys."""
    tmp = tmp_path_factory.mktemp("keys")
    corpus = sample_corpus_in(tmp)
    found: dict[str, Any] = {"tmp": tmp, "corpus": corpus}     # as test_corpus_run's variant takes it
    found["keys"] = keys_of(variant(found, "same", lambda doc: None), tmp / "build")
    return found


def keys_of(corpus: Path, build: Path) -> dict[str, str]:
    """Every item's key, its upstream items' output digests held fixed (named after the item)."""
    plan, _ = plan_corpus(RunOptions(corpus=corpus, build_dir=build, selection=Selection(characters=[CHARACTER])))
    keys = {}
    for item in plan.items.values():
        copy = dataclasses.replace(item, parts={**item.parts, "inputs": dict(item.parts["inputs"])})
        copy.settle(lambda upstream: f"output of {upstream}")
        keys[item.item] = copy.key
    return keys


def changed(sample: dict, keys: dict[str, str]) -> set[str]:
    assert set(keys) == set(sample["keys"])
    return {item for item, key in keys.items() if key != sample["keys"][item]}


# qa reads the manifest's digest: every edit reaches it (the dashboard reads the lists of takes
# and sentences: an edit of a take or a sentence reaches it).
CORPUS_WIDE = {"qa/corpus"}


def test_a_takes_offset_changes_the_key_of_its_alignment_only(sample: dict) -> None:
    def set_offset(doc: dict) -> None:
        doc["takes"][1]["offset_ms"] = 120

    keys = keys_of(variant(sample, "offset", set_offset), sample["tmp"] / "build")
    assert changed(sample, keys) == {"align/T002", "dashboard/corpus", *CORPUS_WIDE}


def test_a_sentences_text_changes_the_keys_of_the_stages_that_show_it(sample: dict) -> None:
    def set_text(doc: dict) -> None:
        assert doc["sentences"][2]["id"] == "S0003"
        doc["sentences"][2]["text"] = "sepatuku bersih"

    keys = keys_of(variant(sample, "text", set_text), sample["tmp"] / "build")
    assert changed(sample, keys) == {f"{stage}/{CHARACTER}/S0003" for stage in ("render", "usd", "take_page")} \
        | {"dashboard/corpus", *CORPUS_WIDE}


def test_the_marker_set_changes_the_keys_of_the_stages_that_read_each_part(sample: dict) -> None:
    build = sample["tmp"] / "build"
    head = keys_of(variant(sample, "head", lambda doc: doc["markerset"].update(
        head=["HEAD_FL", "HEAD_FR", "HEAD_BL"])), build)
    takes = [f"T00{i}" for i in range(1, 7)]
    assert changed(sample, head) == {f"clean/{t}" for t in takes} | CORPUS_WIDE
    labels = keys_of(variant(sample, "labels", lambda doc: doc["markerset"].update(
        labels=doc["markerset"]["labels"][::-1])), build)
    # ingest reads the labels; stats the mouth markers, which default to the labels' mouth
    # markers in the labels' order
    mouth = {f"stats/{CHARACTER}/S{i:04d}" for i in range(1, 11)}
    assert changed(sample, labels) == {f"ingest/{t}" for t in takes} | mouth | CORPUS_WIDE


def test_a_library_version_changes_every_key(sample: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    installed = importlib.metadata.version

    def upgraded(name: str) -> str:
        return "99.0.0" if name == "scipy" else installed(name)

    monkeypatch.setattr(importlib.metadata, "version", upgraded)
    keys = keys_of(variant(sample, "same", lambda doc: None), sample["tmp"] / "build")
    assert changed(sample, keys) == set(keys)


def test_a_stage_parameter_override_changes_that_stages_keys_only(sample: dict) -> None:
    keys = keys_of(variant(sample, "epsilon", lambda doc: doc.setdefault("stage_parameters", {}).update(
        retarget={"epsilon": 0.05})), sample["tmp"] / "build")
    assert changed(sample, keys) == {f"retarget/{CHARACTER}/S{i:04d}" for i in range(1, 11)} | CORPUS_WIDE


# ---- locks: a run holds build/.lock and the output folder's .lock ----------------------------

SMALL = Selection(characters=[CHARACTER], stages=["ingest"], sentences=["S0001"])


def _run(corpus: Path, build: Path, output_dir: Path | None = None) -> tuple[int, str]:
    out = io.StringIO()
    code = run_corpus(RunOptions(corpus=corpus, build_dir=build, output_dir=output_dir, scheduler="sync",
                                 selection=SMALL), out=out)
    return code, out.getvalue()


def test_a_run_on_the_same_output_folder_with_another_build_is_refused(sample: dict) -> None:
    tmp = sample["tmp"]
    held = tmp / "out" / ".lock"
    with lock(held):                                    # the first run, on build/ and out/
        code, text = _run(sample["corpus"], tmp / "build_b")
        assert code == 1 and f"{held} is held by pid" in text, text
        code, text = _run(sample["corpus"], tmp / "build_c", output_dir=tmp / "out_c")
    assert code == 0, text                              # another build and another output: it runs
    assert not (tmp / "build_b" / "runs").exists()      # the refused run left no record


def test_a_run_on_the_same_build_with_another_output_folder_is_refused(sample: dict) -> None:
    tmp = sample["tmp"]
    held = tmp / "build_d" / ".lock"
    with lock(held):
        code, text = _run(sample["corpus"], tmp / "build_d", output_dir=tmp / "out_d")
    assert code == 1 and f"{held} is held by pid" in text, text
    assert not (tmp / "out_d").exists()
