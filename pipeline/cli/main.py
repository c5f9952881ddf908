"""Command line: ``python -m pipeline <command>``.

Corpus commands (``run``, ``plan``, ``validate``, ``nightly``) take the selectors CHARACTER,
SENTENCES, STAGE, ITEMS and FORCE as options; ``params`` lists every stage's parameters.
Single-item commands (``inspect``, ``clean``, ``align``, ``stats``, ``mos``, ``character check``,
``character init``) print a human report, or one JSON object with ``--json``; on failure they
print the cause (``{"error": ...}`` with ``--json``) and exit non-zero. ``plan``, ``validate`` and
``params`` with ``--json`` give the same ``{"error", "type", "file"}`` when they cannot start (a
manifest that does not load, no such stage); argparse's usage errors exit 2.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pipeline.engine.manifests import PROJECT_ROOT
from pipeline.errors import PipelineError

__all__ = ["main"]


def _split(value: str | None) -> list[str] | None:
    if value is None or not value.strip():
        return None
    return [v.strip() for v in value.split(",") if v.strip()]


def _add_corpus_options(p: argparse.ArgumentParser) -> None:
    default_corpus = Path(os.environ.get("CORPUS") or PROJECT_ROOT / "manifests" / "corpus.yaml")
    p.add_argument("--corpus", type=Path, default=default_corpus,
                   help="corpus manifest (default manifests/corpus.yaml, the embedded sample)")
    p.add_argument("--stages-dir", type=Path, default=None, help="stage manifests folder (default manifests/stages)")
    p.add_argument("--build", type=Path, default=PROJECT_ROOT / "build", help="cache and run records (default build/)")
    p.add_argument("--out", type=Path, default=None, help="deliverables folder (default: the manifest's, else out/)")
    p.add_argument("--character", default=None, help="only these characters (comma-separated)")
    p.add_argument("--sentences", default=None,
                   help="only these sentences: ids or ranges, e.g. S0001-S0005,S0009 or 1-5")
    p.add_argument("--stage", default=None, help="only these stages (and what they need upstream)")
    p.add_argument("--items", default=None, help="only these items (and their dependents), e.g. clean/T003")
    p.add_argument("--force", action="store_true", help="rerun the selected items even when cached")


def _options(args: argparse.Namespace, argv: list[str]):
    from pipeline.engine.planner import Selection, parse_sentence_selector
    from pipeline.engine.runner import RunOptions

    sentences = None
    if args.sentences:
        from pipeline.engine.manifests import load_yaml

        doc = load_yaml(args.corpus.resolve())
        known = [s["id"] for s in (doc.get("sentences") or [])] if isinstance(doc, dict) else []
        sentences = parse_sentence_selector(args.sentences, known)
    selection = Selection(
        characters=_split(args.character), sentences=sentences, stages=_split(args.stage),
        items=_split(args.items), force=bool(args.force),
    )
    return RunOptions(
        corpus=args.corpus.resolve(), stages_dir=args.stages_dir, build_dir=args.build.resolve(),
        output_dir=args.out.resolve() if args.out else None, selection=selection,
        scheduler=getattr(args, "scheduler", "local"), workers=getattr(args, "workers", None),
        wait_for_lock=getattr(args, "wait", False), argv=argv,
    )


def _cmd_run(args: argparse.Namespace, argv: list[str]) -> int:
    from pipeline.engine.runner import run_corpus

    return run_corpus(_options(args, argv))


def _cmd_nightly(args: argparse.Namespace, argv: list[str]) -> int:
    args.character = None
    return _cmd_run(args, argv)


def _cmd_plan(args: argparse.Namespace, argv: list[str]) -> int:
    from pipeline.engine.estimate import format_estimate, space_warnings
    from pipeline.engine.manifests import load_stages
    from pipeline.engine.preflight import preflight
    from pipeline.engine.runner import plan_and_estimate

    options = _options(args, argv)
    plan, corpus, estimate = plan_and_estimate(options)
    errors = list(preflight(corpus, load_stages(options.stages_dir)).errors)
    rows: list[dict[str, Any]] = [
        {"item": i.item, "state": "cached" if i.cached else "to-run", "reason": i.reason or "cached",
         "key": i.key or None, "waits_on": i.waits_on} for i in plan.items.values()]
    build, output = Path(options.build_dir), corpus.output_dir
    warnings = space_warnings(estimate, build_dir=build, output_dir=output)
    if args.json:
        print(json.dumps({"items": rows, "notes": plan.notes, "parameters": plan.parameters, "errors": errors,
                          "estimate": estimate.as_dict(), "warnings": warnings}, indent=1))
        return 1 if errors else 0
    for note in plan.notes:
        print(f"note: {note}")
    if plan.parameters:
        print(f"parameters: {', '.join(plan.parameters)}")
    width = max((len(r["item"]) for r in rows), default=10)
    for r in rows:
        print(f"{r['item']:<{width}}  {r['state']:<7}  {'' if r['state'] == 'cached' else r['reason']}")
    to_run = sum(r["state"] == "to-run" for r in rows)
    waiting = sum(bool(r["waits_on"]) for r in rows)
    print(f"{len(rows)} items: {len(rows) - to_run} cached, {to_run} to run"
          + (f" ({waiting} only if their upstream output changes)" if waiting else ""))
    print(format_estimate(estimate, build_dir=build, output_dir=output, workers=os.cpu_count() or 1))
    for warning in warnings:
        print(f"warning: {warning}")
    for error in errors:
        print(f"error: {error}")
    return 1 if errors else 0


def _cmd_validate(args: argparse.Namespace, argv: list[str]) -> int:
    """Every manifest against its schema, every stage's parameters for every character, the take
    files, and their C3D headers against the marker set and the characters (unless the corpus's
    sample takes are still to be generated at the first run)."""
    from pipeline.engine.manifests import check_take_files, load_corpus, load_stages, sample_pending
    from pipeline.engine.planner import load_character_manifest
    from pipeline.engine.preflight import complete_roles, preflight
    from pipeline.engine.settings import check_parameters

    corpus = load_corpus(args.corpus, check_files=False)
    stages = load_stages(args.stages_dir)
    notes = []
    if sample_pending(corpus):
        notes.append(f"the sample takes are generated into {corpus.sample['dir'] if corpus.sample else ''} "
                     "at the first run: their files are not checked")
    else:
        check_take_files(corpus)
    problems: list[str] = []
    characters = {}
    for name, path in corpus.characters.items():
        doc, error = load_character_manifest(name, path)
        if error is not None:
            problems.append(error["message"])
        else:
            characters[name] = doc
    problems.extend(str(exc) for exc in check_parameters(corpus, stages, characters))
    if not sample_pending(corpus):
        notes.extend(complete_roles(corpus, check_declared=True))
        problems.extend(preflight(corpus, stages).errors)
    result = {"corpus": str(corpus.file), "sentences": len(corpus.sentences), "takes": len(corpus.takes),
              "characters": list(corpus.characters), "stages": list(stages), "errors": problems, "notes": notes}
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"{corpus.file}: {len(corpus.sentences)} sentences, {len(corpus.takes)} takes, "
              f"characters {', '.join(corpus.characters)}; {len(stages)} stages: {', '.join(stages)}")
        for note in notes:
            print(f"note: {note}")
        for p in problems:
            print(f"error: {p}")
        print("all manifests valid" if not problems else f"{len(problems)} manifest error(s)")
    return 1 if problems else 0


def _cmd_params(args: argparse.Namespace, argv: list[str]) -> int:
    """Every stage's parameters: name, type, default, limits, the corpus key that overrides it, help."""
    from pipeline.engine.manifests import load_stages
    from pipeline.engine.settings import describe_stages

    listing = describe_stages(load_stages(args.stages_dir), [args.stage] if args.stage else None)
    if args.json:
        print(json.dumps(listing, indent=1, default=str))
        return 0
    for entry in listing:
        print(f"{entry['stage']} ({entry['implementation']})")
        rows = entry["parameters"]
        if not rows:
            print("  (no parameters)")
        wide = [max((len(str(r[k])) for r in rows), default=0) for k in ("name", "type", "default")]
        for r in rows:
            extra = "; ".join(x for x in (r["limits"], f"corpus {r['corpus']} overrides the default"
                                          if r["corpus"] else "") if x)
            print(f"  {r['name']:<{wide[0]}}  {r['type']:<{wide[1]}}  {json.dumps(r['default']):<{wide[2]}}  "
                  f"{r['help']}{f' [{extra}]' if extra else ''}")
    return 0


def _single(args: argparse.Namespace, compute: Callable[[], dict[str, Any]],
            fmt: Callable[[dict[str, Any]], str]) -> int:
    """Run a single-item command: JSON or human output; errors are reported, never raised."""
    try:
        result = compute()
        text = _strict_json(result) if args.json else fmt(result)
    except (PipelineError, OSError, ValueError) as exc:
        return _report_error(exc, as_json=args.json)
    print(text)
    return 1 if isinstance(result, dict) and result.get("error") else 0


def _report_error(exc: Exception, *, as_json: bool) -> int:
    """A command's failure: ``{"error", "type", "file"}`` on stdout with ``--json``, else one line on
    stderr; exit code 1."""
    if as_json:
        file = getattr(exc, "file", None) or getattr(exc, "filename", None)
        print(json.dumps({"error": str(exc), "type": type(exc).__name__, "file": file}, default=str))
    else:
        print(f"error: {exc}", file=sys.stderr)
    return 1


def _strict_json(result: Any) -> str:
    """``result`` as JSON that every parser reads: a NaN or infinity is an error, not a token."""
    try:
        return json.dumps(result, indent=1, sort_keys=True, default=_json_default, allow_nan=False)
    except ValueError as exc:
        raise ValueError(f"the result holds a number that is not finite (NaN or infinity), which JSON "
                         f"cannot carry: {exc}") from exc


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


def _pretty(d: dict[str, Any]) -> str:
    return json.dumps(d, indent=1, sort_keys=True, default=_json_default)


def _cmd_inspect(args: argparse.Namespace, argv: list[str]) -> int:
    from pipeline.cli import inspect as insp

    fmt = getattr(insp, "format_inspection", _pretty)
    return _single(args, lambda: insp.inspect_path(args.path), fmt)


def _json_object(text: str | None) -> dict[str, Any] | None:
    """``--params`` of the single-item commands: a JSON object (a bad one is the command's error)."""
    if not text:
        return None
    value = json.loads(text)
    if not isinstance(value, dict):
        raise ValueError(f"--params: expected a JSON object, got {text!r}")
    return value


def _cmd_clean(args: argparse.Namespace, argv: list[str]) -> int:
    from pipeline.cli import clean as clean_cli

    head = _split(args.head_labels)
    return _single(args, lambda: clean_cli.clean_file(args.input, args.output, _json_object(args.params),
                                                      head_labels=head, corpus=args.corpus),
                   getattr(clean_cli, "format_report", _pretty))


def _cmd_align(args: argparse.Namespace, argv: list[str]) -> int:
    from pipeline.cli import align as align_cli

    return _single(args, lambda: align_cli.align_files(args.c3d, args.wav, _json_object(args.params),
                                                       sentences=_split(args.sentences), corpus=args.corpus),
                   getattr(align_cli, "format_alignment", _pretty))


def _cmd_stats(args: argparse.Namespace, argv: list[str]) -> int:
    from pipeline.cli import stats as stats_cli

    return _single(args, lambda: stats_cli.stats_from_csv(args.table), getattr(stats_cli, "format_stats", _pretty))


def _cmd_mos(args: argparse.Namespace, argv: list[str]) -> int:
    from pipeline.cli import stats as stats_cli

    return _single(args, lambda: stats_cli.mos_from_csv(args.ratings), getattr(stats_cli, "format_mos", _pretty))


def _cmd_character(args: argparse.Namespace, argv: list[str]) -> int:
    from pipeline.characters import manifest as characters

    if args.action == "check":
        result: dict[str, Any] = {}

        def check() -> dict[str, Any]:
            result.update(characters.check_character(args.path))
            if args.sheet and "vertices" in result["summary"]:   # the manifest loaded
                result["sheet"] = str(_write_sheet(characters.load_character(args.path), args.sheet))
            return result

        fmt = getattr(characters, "format_check", _pretty)
        code = _single(args, check, lambda d: fmt(d) + (f"\n  placement sheet: {d['sheet']}" if "sheet" in d else ""))
        return code or (0 if result.get("ok") else 1)  # errors exit 1, warnings alone 0
    out = args.out or Path(args.path).with_suffix(".yaml")
    checked: dict[str, Any] = {}

    def init() -> dict[str, Any]:
        template = characters.corpus_template(args.corpus) if args.corpus else None
        made = characters.place_character(args.path, out, name=args.name, facing=args.facing, up=args.up,
                                          template=template, draft=args.draft)
        checked.update(characters.check_character(made.manifest))
        result = {**made.as_dict(), "check": checked}
        if template is None:
            return {**result, "template": "table1"}
        return {**result, "template": template.source, "roles": template.roles,
                "guessed": list(template.guessed), "problems": list(template.problems)}

    def report(d: dict[str, Any]) -> str:
        second = d["candidates"][1] if len(d["candidates"]) > 1 else None
        if d["facing_guessed"] and d["up_guessed"] and second:
            how = (f"facing {d['facing']} and up {d['up']} (estimated, confidence {d['confidence']:.2f}, then facing "
                   f"{second[0]} up {second[1]}: look at it)")
        elif d["facing_guessed"] and second:
            how = (f"facing {d['facing']} (estimated, confidence {d['confidence']:.2f}, then {second[0]}: look at it), "
                   f"up {d['up']} (given)")
        elif d["up_guessed"] and second:
            how = (f"facing {d['facing']} (given), up {d['up']} (estimated, confidence {d['confidence']:.2f}, then "
                   f"{second[1]}: look at it)")
        else:
            how = f"facing {d['facing']} (given), up {d['up']} (given)"
        lines = [f"wrote {d['manifest']} (neutral face: {d['template']})",
                 f"  {how}, units {d['units']} ({d['meters_per_unit']} m per "
                 f"unit), scale {d['scale_units_per_mm']:.4g} {d['units']} per mm of the actor's face, head width "
                 f"{d['head_width']:.4g} {d['units']}"]
        if d.get("guessed"):
            lines.append("guessed roles (check them): " + ", ".join(f"{x} {d['roles'][x]}" for x in d["guessed"]))
        lines += [f"role check: {p}" for p in d.get("problems", [])]
        lines.append(characters.format_check(d["check"]))
        return "\n".join(lines)

    code = _single(args, init, report)
    return code or (0 if checked.get("ok") else 1)  # written, but it does not check: exit 1


def _write_sheet(character: Any, out: Path) -> Path:
    """The placement sheet of ``character`` as a PNG at ``out``."""
    from pipeline.formats.image import TextPainter, write_png
    from pipeline.rendering.placement_sheet import placement_sheet

    return write_png(out, placement_sheet(character, TextPainter()).image)


def _cmd_sample(args: argparse.Namespace, argv: list[str]) -> int:
    from pipeline.synthetic import corpus as sample_corpus

    manifest = sample_corpus.generate_corpus(args.out_dir, n_sentences=args.sentences, seed=args.seed,
                                             drift_ppm=args.drift_ppm)
    print(f"corpus manifest: {manifest}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m pipeline", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    for name, helptext in (("run", "run the corpus: plan, schedule, publish to out/"),
                           ("nightly", "run every character, recomputing only what changed")):
        p = sub.add_parser(name, help=helptext)
        _add_corpus_options(p)
        p.add_argument("--scheduler", default=os.environ.get("SCHEDULER") or "local",
                       help="local (default: a LocalCluster, one process per core), sync, or tcp://host:8786")
        p.add_argument("--workers", type=int, default=None, help="worker processes of the local cluster")
        p.add_argument("--wait", action="store_true", help="wait for another run's lock instead of refusing")
        p.set_defaults(func=_cmd_run if name == "run" else _cmd_nightly)

    p = sub.add_parser("plan", help="dry run: every item as cached or to-run, with the reason")
    _add_corpus_options(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_plan)

    p = sub.add_parser("validate", help="validate every manifest against its schema, and the files they name")
    _add_corpus_options(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_validate)

    p = sub.add_parser("params", help="every stage's parameters: type, default, limits, corpus override, help")
    p.add_argument("stage", nargs="?", default=None, help="only this stage")
    p.add_argument("--stages-dir", type=Path, default=None, help="stage manifests folder (default manifests/stages)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_params)

    p = sub.add_parser("inspect", help="what ingest reads from a C3D or WAV file")
    p.add_argument("path", type=Path)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_inspect)

    p = sub.add_parser("clean", help="clean one C3D take outside a corpus")
    p.add_argument("input", type=Path)
    p.add_argument("output", type=Path)
    p.add_argument("--head-labels", default=None, help="comma-separated head marker labels (enables stabilisation)")
    p.add_argument("--corpus", type=Path, default=None,
                   help="use this corpus manifest's clean parameters and marker set's head labels")
    p.add_argument("--params", default=None,
                   help="JSON object of clean parameters (over the defaults or the corpus's)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_clean)

    p = sub.add_parser("align", help="offset, drift, confidence and segments of a take and its WAV")
    p.add_argument("c3d", type=Path)
    p.add_argument("wav", type=Path)
    p.add_argument("--sentences", default=None, help="comma-separated sentence ids spoken in the take")
    p.add_argument("--corpus", type=Path, default=None,
                   help="use this corpus manifest's align and clean parameters and marker set")
    p.add_argument("--params", default=None,
                   help="JSON object of align parameters (over the defaults or the corpus's)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_align)

    p = sub.add_parser("stats", help="statistics of a displacement table (CSV)")
    p.add_argument("table", type=Path)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_stats)

    p = sub.add_parser("mos", help="mean opinion score from reviewers' ratings (CSV)")
    p.add_argument("ratings", type=Path)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_mos)

    p = sub.add_parser("character", help="check a character manifest, or make one for any mesh")
    p.add_argument("action", choices=("check", "init"))
    p.add_argument("path", type=Path, help="character manifest (check) or mesh file (init)")
    p.add_argument("--out", type=Path, default=None, help="init: manifest to write")
    p.add_argument("--name", default=None, help="init: character name")
    p.add_argument("--draft", action="store_true",
                   help="init: write the manifest even when the template fit is refused, to correct by hand "
                        "(exit 1 until check passes)")
    p.add_argument("--corpus", type=Path, default=None,
                   help="init: fit this corpus's own neutral face (markerset.neutral), keyed by its labels "
                        "(default: Table 1's)")
    p.add_argument("--facing", default=None, choices=("+X", "-X", "+Y", "-Y", "+Z", "-Z"),
                   help="init: the axis the mesh's face looks along (default: estimated; init refuses when unsure)")
    p.add_argument("--up", default=None, choices=("+Y", "+Z"),
                   help="init: the mesh's up axis (default: estimated with the facing; init refuses when unsure, "
                        "or when the mesh's up is neither +Y nor +Z)")
    p.add_argument("--sheet", type=Path, default=None,
                   help="check: also render the placement sheet (front, three-quarter, side; regions, lip seam, "
                        "labelled feature points) to this PNG")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_character)

    p = sub.add_parser("sample", help="generate a synthetic corpus (the sample, or larger for benchmarks)")
    p.add_argument("out_dir", type=Path)
    p.add_argument("--sentences", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--drift-ppm", type=float, default=0.0)
    p.set_defaults(func=_cmd_sample)
    return parser


def _joined_axes(argv: list[str]) -> list[str]:
    """``--facing -X`` as ``--facing=-X``: argparse takes a value starting with ``-`` for an option."""
    out: list[str] = []
    args = iter(argv)
    for arg in args:
        value = next(args, None) if arg in _AXIS_OPTIONS else None
        out.append(arg if value is None else f"{arg}={value}")
    return out


_AXIS_OPTIONS = frozenset({"--facing", "--up"})


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(_joined_axes(argv))
    try:
        return int(args.func(args, ["python -m pipeline", *argv]) or 0)
    except BrokenPipeError:
        # The reader went away (``... | head``): not an error of ours, and nothing more to say.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except (PipelineError, ValueError) as exc:
        # plan, validate and params with --json answer in JSON too (a manifest error, no such stage)
        return _report_error(exc, as_json=bool(getattr(args, "json", False)))
