"""Hostile manifests (issue 17): names that become paths, schema holes, YAML bombs, bad values.

Every reproducer is a small file written into ``tmp_path``; the assertions are on the error the
real commands give (``python -m pipeline validate / plan / run``) and on what is, or is not,
written.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pipeline.cli.main import main
from pipeline.engine import manifests
from pipeline.engine.executor import publish_item
from pipeline.engine.manifests import (
    MAX_YAML_BYTES,
    MAX_YAML_DEPTH,
    PROJECT_ROOT,
    SCHEMAS_DIR,
    load_corpus,
    load_stages,
    load_yaml,
    validate,
)
from pipeline.errors import ManifestError, UnsafePathError
from pipeline.names import MAX_NAME_LENGTH, join_under, name_problem
from pipeline.params import StageParams, param

SERPENT = PROJECT_ROOT / "manifests" / "characters" / "serpent.yaml"
STAGES = PROJECT_ROOT / "manifests" / "stages"
MAX_MESSAGE = 2500      # a message is a few lines, whatever the manifest holds


def _character(folder: Path, stem: str, *, name: str = "") -> Path:
    """The serpent's manifest saved as ``<folder>/<stem>.yaml`` (its mesh path made absolute)."""
    doc = yaml.safe_load(SERPENT.read_text())
    doc["mesh"] = str((SERPENT.parent / doc["mesh"]).resolve())
    doc["name"] = name or stem
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{stem}.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def _corpus(tmp: Path, *, characters: list[str] | None = None, text: str | None = None, **take: object) -> Path:
    """A one-take corpus in ``tmp`` (empty C3D and WAV stand-ins: every test here is refused
    before they are read), or the YAML ``text`` as given."""
    (tmp / "t.c3d").write_bytes(b"")
    (tmp / "t.wav").write_bytes(b"")
    if text is None:
        doc = {"corpus": "hostile", "sentences": [{"id": "S0001", "text": "saya suka baju"}],
               "takes": [{"id": "T001", "c3d": "t.c3d", "wav": "t.wav", "sentences": ["S0001"], **take}],
               "characters": characters or ["serpent"]}
        text = yaml.safe_dump(doc, sort_keys=False)
    path = tmp / "corpus.yaml"
    path.write_text(text)
    return path


def _refused(path: Path, **kwargs: object) -> ManifestError:
    with pytest.raises(ManifestError) as info:
        load_corpus(path, check_files=False, **kwargs)   # type: ignore[arg-type]
    assert len(str(info.value)) < MAX_MESSAGE
    return info.value


def _command(*argv: str, timeout: float = 300, memory_mb: int | None = None) -> subprocess.CompletedProcess:
    """``python -m pipeline ARGV`` in a child (optionally under an address-space limit)."""
    def limit() -> None:
        if memory_mb is not None:
            resource.setrlimit(resource.RLIMIT_AS, (memory_mb * 2**20, memory_mb * 2**20))

    return subprocess.run([sys.executable, "-m", "pipeline", *argv], cwd=PROJECT_ROOT, capture_output=True,
                          text=True, timeout=timeout, preexec_fn=limit, check=False)


# ------------------------------------------------------------------------------------------
# 1. Path escape


def test_a_character_file_named_dot_dot_is_refused_and_the_run_writes_nothing(tmp_path):
    """``...yaml`` is character ``..``: the run used to write into ``<out>/../usd``."""
    work = tmp_path / "work"
    _character(tmp_path / "chars", "..", name="serpent")
    corpus = _corpus(tmp_path, characters=["chars/...yaml"])
    run = _command("run", "--corpus", str(corpus), "--build", str(tmp_path / "build"), "--out", str(work / "out"),
                   "--stage", "rig", "--scheduler", "sync")
    assert run.returncode == 1, run.stdout + run.stderr
    said = run.stdout + run.stderr
    assert "characters[0]" in said and "'..' is not a name" in said and "Traceback" not in said
    assert not work.exists() or sorted(os.listdir(work)) in ([], ["out"])
    assert not any((tmp_path / d).exists() for d in ("usd", "renders", "stats", "placement.png"))


@pytest.mark.parametrize("entry", ["..", "chars/.yaml", "chars/a b.yaml", "chars/x\n.yaml", "chars/-rf.yaml"])
def test_character_file_names_that_cannot_be_names_are_refused(tmp_path, entry):
    error = _refused(_corpus(tmp_path, characters=[entry]))
    assert error.key_path == "characters[0]" and "rename the file" in error.reason


def test_two_character_files_with_one_name_are_refused(tmp_path):
    _character(tmp_path / "a", "fox")
    _character(tmp_path / "b", "fox")
    error = _refused(_corpus(tmp_path, characters=["a/fox.yaml", "b/fox.yaml"]))
    assert error.key_path == "characters[1]" and "duplicate character 'fox'" in error.reason


def test_a_character_whose_name_differs_from_its_file_is_refused(tmp_path):
    """The file's stem used to override the schema-checked ``name:`` silently."""
    _character(tmp_path / "chars", "fox", name="snake")
    corpus = _corpus(tmp_path, characters=["chars/fox.yaml"])
    out = tmp_path / "validate.json"
    code = _main_json(["validate", "--corpus", str(corpus)], out)
    assert code == 1
    errors = json.loads(out.read_text())["errors"]
    assert any("fox.yaml at name: name 'snake' differs from the manifest's file name 'fox.yaml'" in e
               and "rename the file to snake.yaml" in e for e in errors), errors


def _main_json(argv: list[str], out: Path) -> int:
    """``main(argv + ["--json"])`` with its stdout in ``out``."""
    import contextlib

    with out.open("w") as f, contextlib.redirect_stdout(f):
        return main([*argv, "--json"])


def test_ids_differing_only_in_case_are_refused(tmp_path):
    """Two sentences ``S1`` and ``s1`` would be one file where the file system ignores case."""
    doc = yaml.safe_load(_corpus(tmp_path).read_text())
    doc["sentences"].append({"id": "s0001", "text": "lagi"})
    error = _refused(_corpus(tmp_path, text=yaml.safe_dump(doc)))
    assert error.key_path == "sentences[1].id" and "case is ignored" in error.reason


@pytest.mark.parametrize("template", ["{character}/../../escape.png", "/tmp/escape.png", "{sentence}/x.png",
                                      "{character:>999999999}.png", "{character.x}.png", "{character!r}", "{"])
def test_a_stage_publishing_outside_the_output_folder_is_refused(tmp_path, template):
    stages = tmp_path / "stages"
    stages.mkdir()
    for file in STAGES.glob("*.yaml"):
        (stages / file.name).write_text(file.read_text())
    rig = yaml.safe_load((stages / "rig.yaml").read_text())
    rig["publish"] = {"sheet.png": template}
    (stages / "rig.yaml").write_text(yaml.safe_dump(rig))
    with pytest.raises(ManifestError) as info:
        load_stages(stages)
    assert info.value.file.endswith("rig.yaml") and info.value.key_path == "publish.sheet.png"


def test_join_under_refuses_what_leaves_the_root(tmp_path):
    root = tmp_path / "out"
    (root / "serpent").mkdir(parents=True)
    (tmp_path / "elsewhere").mkdir()
    (root / "link").symlink_to(tmp_path / "elsewhere")
    assert join_under(root, "serpent/usd", "rig.usdc") == str(root / "serpent" / "usd" / "rig.usdc")
    for parts in (("..",), ("serpent/../..", "x"), ("/etc/passwd",), ("a\nb",), ("a\0b",), ("link", "x")):
        with pytest.raises(UnsafePathError):
            join_under(root, *parts)
    assert join_under(root, "link", "x", follow_links=False) == str(root / "link" / "x")   # lexical only
    with pytest.raises(UnsafePathError):
        join_under(root, "serpent/../../x", follow_links=False)


def test_publish_refuses_a_partition_that_leaves_the_output_folder(tmp_path):
    """Behind the manifest checks: the engine's own join refuses, and writes nothing."""
    artifact = tmp_path / "artifact"
    artifact.mkdir()
    (artifact / "sheet.png").write_bytes(b"png")
    out = tmp_path / "deep" / "out"
    out.mkdir(parents=True)
    spec = {"artifact": str(artifact), "output_dir": str(out), "partition": {"character": "../.."},
            "publish": {"sheet.png": "{character}/placement.png"}}
    with pytest.raises(UnsafePathError):
        publish_item(spec)
    assert not (tmp_path / "placement.png").exists() and sorted(os.listdir(tmp_path)) == ["artifact", "deep"]


# ------------------------------------------------------------------------------------------
# 2. Schema holes


@pytest.mark.parametrize(("key", "where"), [("sentence", "sentences[0].id"), ("take", "takes[0].id")])
def test_an_id_with_a_trailing_newline_is_refused(tmp_path, key, where):
    """``^...$`` took ``"S0001\\n"`` (Python's ``$`` matches before a final newline)."""
    doc = yaml.safe_load(_corpus(tmp_path).read_text())
    if key == "sentence":
        doc["sentences"][0]["id"] = "S0001\n"
        doc["takes"][0]["sentences"] = ["S0001\n"]
    else:
        doc["takes"][0]["id"] = "T001\n"
    error = _refused(_corpus(tmp_path, text=yaml.safe_dump(doc)))
    assert error.key_path == where and "\\n'" in error.reason


def test_a_character_name_with_a_trailing_newline_is_refused(tmp_path):
    path = _character(tmp_path, "fox", name="fox\n")
    with pytest.raises(ManifestError) as info:
        validate(load_yaml(path), "character.schema.json", path)
    assert info.value.key_path == "name" and "'fox\\n'" in info.value.reason


@pytest.mark.parametrize("length", [MAX_NAME_LENGTH + 1, 300, 5000])
def test_long_ids_are_refused_at_validation(tmp_path, length):
    """They used to pass and fail later with "File name too long"."""
    doc = yaml.safe_load(_corpus(tmp_path).read_text())
    doc["takes"][0]["id"] = "T" * length
    error = _refused(_corpus(tmp_path, text=yaml.safe_dump(doc)))
    assert error.key_path == "takes[0].id"
    assert f"is {length} characters long: at most {MAX_NAME_LENGTH}" in error.reason


def test_every_schema_name_length_is_the_name_rule():
    """The schemas' id and name lengths are :data:`pipeline.names.MAX_NAME_LENGTH`."""
    corpus = json.loads((SCHEMAS_DIR / "corpus.schema.json").read_text())["properties"]
    lengths = [corpus["sentences"]["items"]["properties"]["id"]["maxLength"],
               corpus["takes"]["items"]["properties"]["id"]["maxLength"],
               json.loads((SCHEMAS_DIR / "character.schema.json").read_text())["properties"]["name"]["maxLength"],
               json.loads((SCHEMAS_DIR / "stage.schema.json").read_text())["properties"]["name"]["maxLength"]]
    assert lengths == [MAX_NAME_LENGTH] * 4


@pytest.mark.parametrize(("name", "ok"), [("S0001", True), ("arena-sing_2", True), ("9", True), ("", False),
                                          (".", False), ("..", False), ("a/b", False), ("a\\b", False),
                                          ("a\0", False), ("S1\n", False), ("-rf", False), ("_x", False),
                                          ("a.b", False), ("é", False), ("x" * MAX_NAME_LENGTH, True),
                                          ("x" * (MAX_NAME_LENGTH + 1), False), (7, False)])
def test_the_name_rule(name, ok):
    assert (name_problem(name) is None) is ok


def test_duplicate_keys_are_refused_naming_file_key_and_line(tmp_path):
    text = _corpus(tmp_path).read_text() + "corpus: again\n"
    error = _refused(_corpus(tmp_path, text=text))
    first = text.splitlines().index("corpus: hostile") + 1
    assert error.key_path == f"line {len(text.splitlines())}"
    assert f"duplicate key 'corpus' (first at line {first})" in error.reason
    assert error.file == str(tmp_path / "corpus.yaml")


def test_duplicate_keys_in_a_nested_mapping_are_refused(tmp_path):
    text = _corpus(tmp_path).read_text().replace("- id: T001\n", "- id: T001\n  id: T002\n")
    error = _refused(_corpus(tmp_path, text=text))
    assert "duplicate key 'id'" in error.reason


def test_a_nul_in_a_path_is_refused_naming_the_file_and_line(tmp_path):
    """A path holding a NUL fails in the OS with "embedded null byte" naming nothing: refused where
    the manifest is read."""
    text = _corpus(tmp_path).read_text().replace("c3d: t.c3d", 'c3d: "t\\0.c3d"')
    assert "\\0" in text
    error = _refused(_corpus(tmp_path, text=text))
    assert "holds a NUL character" in error.reason and error.key_path.startswith("line ")
    assert error.file == str(tmp_path / "corpus.yaml")


def test_merge_keys_still_override(tmp_path):
    """A YAML merge (``<<: *base``) is not a duplicate: the mapping's own keys override it."""
    path = tmp_path / "m.yaml"
    path.write_text("base: &b {x: 1, y: 2}\nuse: {<<: *b, y: 3}\n")
    assert load_yaml(path)["use"] == {"x": 1, "y": 3}


# ------------------------------------------------------------------------------------------
# 3. YAML bombs


def _laughs(levels: int = 9) -> str:
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, levels):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]")
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("where", ["top", "stage_parameters"])
def test_a_billion_laughs_is_refused_quickly_and_briefly(tmp_path, where):
    """It used to be accepted after 42 s at 5 GB, and under another key gave a 312 MB message;
    here it runs under a 1.5 GB address-space limit."""
    body = _corpus(tmp_path).read_text()
    if where == "top":
        text = body + _laughs().replace("a0:", "x0:", 1)   # an unknown top-level key holding the bomb
    else:
        text = body + "stage_parameters:\n" + "".join(f"  {line}\n" for line in _laughs().splitlines())
    corpus = _corpus(tmp_path, text=text)
    run = _command("validate", "--corpus", str(corpus), timeout=120, memory_mb=1500)
    said = run.stdout + run.stderr
    assert run.returncode == 1 and len(said) < MAX_MESSAGE, said[:MAX_MESSAGE]
    assert "nodes once its aliases are expanded" in said and "Traceback" not in said


def test_a_small_alias_is_still_fine(tmp_path):
    path = tmp_path / "a.yaml"
    path.write_text("a: &x [1, 2]\nb: *x\n")
    assert load_yaml(path) == {"a": [1, 2], "b": [1, 2]}


@pytest.mark.parametrize(("text", "expected"), [
    ("a: &x [1, *x]\n", "recursive"),
    ("a: " + "[" * 200 + "]" * 200 + "\n", f"nested deeper than {MAX_YAML_DEPTH} levels"),
    ("a: &x " + "[" * 40 + "]" * 40 + "\nb: &y " + "[" * 20 + "*x" + "]" * 20 + "\n",
     f"deeper than {MAX_YAML_DEPTH} levels"),
])
def test_recursive_and_deep_yaml_is_refused(tmp_path, text, expected):
    path = tmp_path / "deep.yaml"
    path.write_text(text)
    with pytest.raises(ManifestError) as info:
        load_yaml(path)
    assert expected in info.value.reason


def test_an_oversized_or_special_manifest_is_refused(tmp_path):
    big = tmp_path / "big.yaml"
    with big.open("wb") as f:
        f.truncate(MAX_YAML_BYTES + 1)
    with pytest.raises(ManifestError, match="a manifest is at most"):
        load_yaml(big)
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    with pytest.raises(ManifestError, match="not a regular file"):
        load_yaml(fifo)
    with pytest.raises(ManifestError, match="not a regular file"):
        load_yaml(Path("/dev/zero"))
    latin = tmp_path / "latin.yaml"
    latin.write_bytes("corpus: caf\xe9\n".encode("latin-1"))
    with pytest.raises(ManifestError, match="not UTF-8"):
        load_yaml(latin)


def test_a_huge_value_under_a_wrong_key_gives_a_short_message(tmp_path):
    doc = yaml.safe_load(_corpus(tmp_path).read_text())
    doc["takes"][0]["sentences"] = {"x" * 5000: list(range(100_000))}
    error = _refused(_corpus(tmp_path, text=yaml.safe_dump(doc)))
    assert error.key_path == "takes[0].sentences" and "expected array" in error.reason


# ------------------------------------------------------------------------------------------
# 4. Values that gave bare errors


@pytest.mark.parametrize(("take", "where", "said"), [
    ({"ranges": [[0.0, float("nan")]]}, "takes[0].ranges[0][1]", "expected a finite number, got nan"),
    ({"ranges": [[float("inf"), 1.0]]}, "takes[0].ranges[0][0]", "expected a finite number, got inf"),
    ({"ranges": [[2.0, 1.0]]}, "takes[0].ranges[0]", "start < end"),
    ({"offset_ms": float("nan")}, "takes[0].offset_ms", "expected a finite number, got nan"),
    ({"offset_ms": 1e300}, "takes[0].offset_ms", "expected a value <= 3600000"),
    ({"offset_ms": "12"}, "takes[0].offset_ms", "expected number, got str '12'"),
    ({"neutral_frame": 10**12}, "takes[0].neutral_frame", "expected a value <= 100000000"),
])
def test_bad_take_values_name_the_entry_and_the_field(tmp_path, take, where, said):
    error = _refused(_corpus(tmp_path, **take))
    assert error.file == str(tmp_path / "corpus.yaml") and error.key_path == where and said in error.reason


def test_yaml_nan_through_validate(tmp_path):
    """``.nan`` parses as a float that a schema ``number`` took; then align failed with a bare error."""
    text = _corpus(tmp_path).read_text().replace("- id: T001\n", "- id: T001\n  offset_ms: .nan\n")
    run = _command("validate", "--corpus", str(_corpus(tmp_path, text=text)))
    assert run.returncode == 1
    said = run.stderr + run.stdout
    assert f"{tmp_path / 'corpus.yaml'} at takes[0].offset_ms: expected a finite number, got nan" in said


@pytest.mark.parametrize(("values", "key", "said"), [
    ({"output": {"fps": float("inf")}}, "output.fps", "expected a finite number, got inf"),
    ({"stage_parameters": {"clean": {"cutoff_hz": "12"}}}, "stage_parameters.clean.cutoff_hz",
     "expected a number or null, got '12'"),
    ({"stage_parameters": {"clean": {"cutoff_hz": float("nan")}}}, "stage_parameters.clean.cutoff_hz",
     "expected a number or null, got nan"),
    ({"stage_parameters": {"rig": {"k": 1e300}}}, "stage_parameters.rig.k", "expected an integer"),
    ({"stage_parameters": {"rig": {"k": 10**30}}}, "stage_parameters.rig.k", "expected an integer"),
    ({"stage_parameters": {"rig": {"x" * 5000: 1}}}, "stage_parameters.rig.'xxx", "unknown parameter"),
])
def test_bad_parameters_name_the_file_and_the_field(tmp_path, values, key, said):
    doc = {**yaml.safe_load(_corpus(tmp_path).read_text()), **values}
    corpus = _corpus(tmp_path, text=yaml.safe_dump(doc))
    out = tmp_path / "validate.json"
    code = _main_json(["validate", "--corpus", str(corpus)], out) if "output" not in values else None
    if code is None:     # a schema error: validate stops at it
        error = _refused(corpus)
        assert error.key_path == key and said in error.reason
        return
    assert code == 1
    errors = json.loads(out.read_text())["errors"]
    assert any(f"corpus.yaml at {key}" in e and said in e and len(e) < MAX_MESSAGE for e in errors), errors


def test_an_integer_parameter_beyond_64_bits_is_refused():
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Params(StageParams):
        n: int = param(4, help="a count", min=1)

    assert Params.from_mapping({"n": 2**62}).n == 2**62
    with pytest.raises(ManifestError, match="expected an integer"):
        Params.from_mapping({"n": 2**64})


def test_a_schema_pattern_dollar_is_the_end_of_the_string():
    """The translation keeps ``$`` inside a class and an escaped ``\\$`` as they are."""
    from pipeline.engine.manifests import _ecma_pattern

    assert _ecma_pattern("^[a-z]+$").search("abc") and not _ecma_pattern("^[a-z]+$").search("abc\n")
    assert _ecma_pattern("^[$]+$").search("$$") and not _ecma_pattern("^[$]+$").search("$$\n")
    assert _ecma_pattern(r"^a\$$").search("a$") and not _ecma_pattern(r"^a\$$").search("a$\n")
    reads = "^(take|corpus)(\\.[a-z][a-z0-9_]*)?$|^source_digests$"
    assert _ecma_pattern(reads).search("take.ranges") and not _ecma_pattern(reads).search("take.ranges\n")


def test_two_items_publishing_one_path_are_refused(tmp_path, capsys):
    """``{character}_{sentence}.html``: character ``a_b`` with sentence ``c`` is the page of ``a``
    with ``b_c``."""
    _character(tmp_path / "chars", "a_b")
    _character(tmp_path / "chars", "a")
    doc = yaml.safe_load(_corpus(tmp_path, characters=["chars/a_b.yaml", "chars/a.yaml"]).read_text())
    doc["sentences"] = [{"id": "c", "text": "satu"}, {"id": "b_c", "text": "dua"}]
    doc["takes"][0]["sentences"] = ["c", "b_c"]
    corpus = _corpus(tmp_path, text=yaml.safe_dump(doc))
    code = main(["plan", "--corpus", str(corpus), "--build", str(tmp_path / "build"), "--out", str(tmp_path / "out")])
    said = capsys.readouterr()
    assert code == 1
    assert "take_page.yaml at publish.page.html: take_page/a_b/c and take_page/a/b_c would both publish " \
           "qa/takes/a_b_c.html" in said.out + said.err


def test_too_many_nodes_without_aliases_are_refused(tmp_path, monkeypatch):
    """The same count as for aliases, on the nodes as written (at a limit of 1000 here: the real
    one, 500,000, takes the composer a while)."""
    monkeypatch.setattr(manifests, "MAX_YAML_NODES", 1000)
    path = tmp_path / "wide.yaml"
    path.write_text("a: [" + "0, " * 997 + "]\n")
    assert len(load_yaml(path)["a"]) == 997          # 1000 nodes: the mapping, its key, the list, 997 items
    path.write_text("a: [" + "0, " * 998 + "]\n")
    with pytest.raises(ManifestError, match="invalid YAML: more than 1,000 nodes"):
        load_yaml(path)
