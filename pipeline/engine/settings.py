"""Stage parameters, resolved and checked before anything runs.

A stage's parameters are its module's ``Params`` class (:mod:`pipeline.params`): the one home of
their defaults. Layers override them, each value checked where it is written, so an error names
the file and the key path (``manifests/corpus.yaml at stage_parameters.retarget.kernal: unknown
parameter``):

1. the class defaults;
2. the corpus manifest's ``output.fps`` / ``output.audio_rate``, for the fields declared
   ``param(..., corpus="fps")`` / ``corpus="audio_rate"``, when the corpus sets them;
3. the corpus manifest's ``stage_parameters.<stage>``;
4. a character manifest's ``parameters.<stage>``, for that character's items.

:class:`Settings` resolves every stage for every character of a plan at once (``plan``, ``run``),
:func:`check_parameters` reports every problem of a corpus (``validate``), and
:func:`corpus_stage_params` gives the single-item commands a corpus's typed parameters.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterable, Mapping
from typing import Any

from pipeline.engine.manifests import Corpus, StageSpec
from pipeline.errors import ManifestError
from pipeline.params import Layer, StageParams, describe

__all__ = ["PARAMETERS_LIVE", "Settings", "check_parameters", "corpus_stage_params", "describe_stages",
           "params_class"]

PARAMETERS_LIVE = ("a stage's parameters and their defaults live in its module's Params class (python -m "
                   "pipeline params <stage> lists them); override them in the corpus manifest's "
                   "stage_parameters.<stage> or a character manifest's parameters.<stage>")


def params_class(spec: StageSpec) -> type[StageParams] | None:
    """The stage module's ``Params`` class (the one home of its parameters), if it declares one."""
    cls = getattr(importlib.import_module(spec.implementation), "Params", None)
    return cls if isinstance(cls, type) and issubclass(cls, StageParams) else None


def _layers(spec: StageSpec, cls: type[StageParams] | None, corpus: Corpus,
            character: Mapping[str, Any] | None) -> list[Layer]:
    """The override layers of one stage, lowest first (the class defaults below them all)."""
    layers = []
    tags = cls.corpus_fields() if cls is not None else {}
    from_output = {name: corpus.output[tag] for name, tag in tags.items() if tag in corpus.output}
    if from_output:
        layers.append(Layer(corpus.file, "output", from_output, label="corpus",
                            keys={name: f"output.{tags[name]}" for name in from_output}))
    layers.append(Layer(corpus.file, f"stage_parameters.{spec.name}",
                        corpus.stage_parameters.get(spec.name) or {}, label="corpus"))
    if character is not None:
        layers.append(Layer(character.get("manifest", ""), f"parameters.{spec.name}",
                            (character.get("parameters") or {}).get(spec.name) or {},
                            label=f"character {character.get('name')}"))
    return layers


def _where(layer: Layer, name: str) -> str:
    return f"{layer.label} {layer.keys[name] if layer.keys and name in layer.keys else layer.key}"


def _resolve(spec: StageSpec, corpus: Corpus, character: Mapping[str, Any] | None = None
             ) -> tuple[StageParams, dict[str, str]]:
    """One stage's typed parameters and, for each value not from the class defaults, where it
    came from."""
    cls = params_class(spec)
    if cls is None:
        raise ManifestError(spec.file, "implementation",
                            f"{spec.implementation} has no Params class: a stage declares its parameters as a "
                            "frozen dataclass named Params subclassing pipeline.params.StageParams")
    typed, origin = cls.from_layers(_layers(spec, cls, corpus, character))
    return typed, {name: _where(layer, name) for name, layer in origin.items()}


def _unknown_stages(corpus: Corpus, stages: Mapping[str, StageSpec],
                    characters: Mapping[str, Mapping[str, Any]]) -> Iterable[ManifestError]:
    known = ", ".join(sorted(stages))
    for name in corpus.stage_parameters:
        if name not in stages:
            yield ManifestError(corpus.file, f"stage_parameters.{name}", f"unknown stage; stages: {known}")
    for character in characters.values():
        for name in character.get("parameters") or {}:
            if name not in stages:
                yield ManifestError(character.get("manifest", ""), f"parameters.{name}",
                                    f"unknown stage; stages: {known}")


class Settings:
    """Every stage's resolved parameters for a corpus and the characters of a plan.

    Raises the first :class:`~pipeline.errors.ManifestError` on construction: nothing runs with a
    parameter that is unknown, of the wrong type or out of range.
    """

    def __init__(self, corpus: Corpus, stages: Mapping[str, StageSpec],
                 characters: Mapping[str, Mapping[str, Any]]) -> None:
        for error in _unknown_stages(corpus, stages, characters):
            raise error
        self._values: dict[tuple[str, str | None], dict[str, Any]] = {}
        self._origin: dict[tuple[str, str | None], dict[str, str]] = {}
        for spec in stages.values():
            self._add(spec, corpus, None, None)
            for name, character in characters.items():
                if (character.get("parameters") or {}).get(spec.name):
                    self._add(spec, corpus, name, character)

    def _add(self, spec: StageSpec, corpus: Corpus, name: str | None, character: Mapping[str, Any] | None) -> None:
        params, origin = _resolve(spec, corpus, character)
        values = params.to_dict()
        self._values[spec.name, name] = values
        self._origin[spec.name, name] = origin

    def params(self, stage: str, character: str | None = None) -> dict[str, Any]:
        """The stage's parameters as plain data (what goes into the key), for ``character``'s items."""
        return self._values.get((stage, character)) or self._values[stage, None]

    def overrides(self, stages: Iterable[str]) -> list[str]:
        """``align.fps = 30 (corpus output.fps)``: every value of ``stages`` not from a default."""
        wanted = set(stages)
        lines: list[str] = []
        for (stage, _character), origin in self._origin.items():
            if stage in wanted:
                values = self._values[stage, _character]
                lines.extend(f"{stage}.{name} = {values[name]!r} ({where})" for name, where in origin.items())
        return list(dict.fromkeys(lines))


def check_parameters(corpus: Corpus, stages: Mapping[str, StageSpec],
                     characters: Mapping[str, Mapping[str, Any]]) -> list[ManifestError]:
    """Every parameter problem of a corpus, every stage and every character (``validate``).

    A character's overrides are checked over the corpus's; where the corpus's own values are
    wrong, over the class defaults, so that one error does not hide another.
    """
    problems = list(_unknown_stages(corpus, stages, characters))
    for spec in stages.values():
        try:
            _resolve(spec, corpus)
            corpus_ok = True
        except ManifestError as exc:
            problems.append(exc)
            corpus_ok = False
        for character in characters.values():
            if not (character.get("parameters") or {}).get(spec.name):
                continue
            try:
                if corpus_ok:
                    _resolve(spec, corpus, character)
                elif (cls := params_class(spec)) is not None:
                    cls.from_layers(_layers(spec, cls, corpus, character)[-1:])
            except ManifestError as exc:
                problems.append(exc)
    return problems


def corpus_stage_params(corpus: Corpus, stages: Mapping[str, StageSpec], stage: str) -> Any:
    """The typed parameters a corpus run gives ``stage`` (before any character's overrides): what
    the single-item commands (``align --corpus``, ``clean --corpus``) use."""
    if stage not in stages:
        raise ManifestError(corpus.file, "", f"no stage {stage!r}; stages: {', '.join(sorted(stages))}")
    return _resolve(stages[stage], corpus)[0]


def describe_stages(stages: Mapping[str, StageSpec], names: Iterable[str] | None = None) -> list[dict[str, Any]]:
    """Per stage: its module and one row per parameter (``python -m pipeline params``)."""
    out = []
    for name in names or sorted(stages):
        if name not in stages:
            raise ValueError(f"no stage {name!r}; stages: {', '.join(sorted(stages))}")
        spec = stages[name]
        cls = params_class(spec)
        if cls is None:
            raise ValueError(f"stage {name!r}: {spec.implementation} has no Params class")
        rows = describe(cls)
        for row in rows:
            row["corpus"] = f"output.{row['corpus']}" if row.get("corpus") else None
        out.append({"stage": name, "implementation": spec.implementation, "parameters": rows})
    return out
