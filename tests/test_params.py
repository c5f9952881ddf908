"""pipeline.params: typed stage parameters, checked with the file and key path in the error."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from pipeline.errors import ManifestError
from pipeline.params import StageParams, describe, param


@dataclass(frozen=True)
class Params(StageParams):
    k: int = param(4, help="neighbours", min=1)
    falloff: str = param("shepard", choices=frozenset({"shepard", "linear"}))
    cutoff_hz: float | None = param(None, above=0.0)
    labels: tuple[str, ...] = param(("A", "B"))
    speeds: tuple[float, float] = param((3.0, 6.0))
    limits: dict[str, float] = param({})
    fps: int = param(25, corpus="fps")

    def check(self) -> None:
        if self.speeds[0] > self.speeds[1]:
            raise ValueError("speeds: expected low <= high")


def test_defaults_and_overrides_are_typed():
    p = Params.from_mapping({"k": 2.0, "cutoff_hz": 6, "labels": ["X"], "limits": {"a": 1}})
    assert p.k == 2 and isinstance(p.k, int)
    assert p.cutoff_hz == 6.0 and isinstance(p.cutoff_hz, float)
    assert p.labels == ("X",)
    assert p.limits == {"a": 1.0}
    assert Params.from_mapping(None) == Params()
    assert Params().to_dict()["labels"] == ["A", "B"]


@pytest.mark.parametrize(("values", "key", "words"), [
    ({"kk": 1}, "stage_parameters.rig.kk", "unknown parameter"),
    ({"k": "4"}, "stage_parameters.rig.k", "expected an integer"),
    ({"k": True}, "stage_parameters.rig.k", "expected an integer"),
    ({"k": 0}, "stage_parameters.rig.k", ">= 1"),
    ({"cutoff_hz": 0}, "stage_parameters.rig.cutoff_hz", "> 0.0"),
    ({"falloff": "cubic"}, "stage_parameters.rig.falloff", "one of linear, shepard"),
    ({"speeds": [1.0]}, "stage_parameters.rig.speeds", "expected a list"),
    ({"speeds": [7.0, 6.0]}, "stage_parameters.rig", "low <= high"),
    ({"cutoff_hz": float("nan")}, "stage_parameters.rig.cutoff_hz", "expected a number or null"),
])
def test_bad_values_name_file_and_key(values, key, words):
    with pytest.raises(ManifestError) as info:
        Params.from_mapping(values, file="corpus.yaml", key="stage_parameters.rig")
    assert info.value.file == "corpus.yaml"
    assert info.value.key_path == key
    assert words in info.value.reason


def test_describe_lists_every_parameter():
    rows = {r["name"]: r for r in describe(Params)}
    assert list(rows) == ["k", "falloff", "cutoff_hz", "labels", "speeds", "limits", "fps"]
    assert rows["k"]["limits"] == ">= 1" and rows["k"]["help"] == "neighbours"
    assert rows["fps"]["corpus"] == "fps"
    assert Params.corpus_fields() == {"fps": "fps"}


def test_mutable_defaults_are_not_shared():
    a, b = Params(), Params()
    a.limits["x"] = 1.0
    assert b.limits == {}


def test_layers_override_in_order_and_say_where_each_value_came_from():
    from pipeline.params import Layer

    output = Layer("corpus.yaml", "output", {"fps": 30}, label="corpus", keys={"fps": "output.fps"})
    corpus = Layer("corpus.yaml", "stage_parameters.rig", {"k": 2}, label="corpus")
    character = Layer("ape.yaml", "parameters.rig", {"k": 3, "fps": 60}, label="character ape")
    p, origin = Params.from_layers([output, corpus, character])
    assert (p.k, p.fps) == (3, 60)
    assert origin == {"fps": character, "k": character}
    p, origin = Params.from_layers([output, corpus])
    assert (p.k, p.fps, origin["fps"].key_of("fps")) == (2, 30, "output.fps")
    assert Params.from_layers([])[0] == Params()


def test_a_bad_layer_value_names_its_own_file_and_key():
    from pipeline.params import Layer

    output = Layer("corpus.yaml", "output", {"fps": "30"}, keys={"fps": "output.fps"})
    with pytest.raises(ManifestError) as info:
        Params.from_layers([output])
    assert (info.value.file, info.value.key_path) == ("corpus.yaml", "output.fps")
    good = Layer("corpus.yaml", "output", {"fps": 30}, keys={"fps": "output.fps"})
    with pytest.raises(ManifestError) as info:
        Params.from_layers([good, Layer("ape.yaml", "parameters.rig", {"kk": 1})])
    assert (info.value.file, info.value.key_path) == ("ape.yaml", "parameters.rig.kk")


def test_a_cross_field_failure_names_the_last_layer():
    from pipeline.params import Layer

    with pytest.raises(ManifestError) as info:
        Params.from_layers([Layer("corpus.yaml", "stage_parameters.rig", {"speeds": [1.0, 2.0]}),
                            Layer("ape.yaml", "parameters.rig", {"speeds": [7.0, 6.0]})])
    assert (info.value.file, info.value.key_path) == ("ape.yaml", "parameters.rig")
