"""Tiny real stages for the engine tests: text files in, JSON out, with failure switches.

Each stage module (``stage_*.py``) has its typed ``Params`` class, as every stage must.

- a take whose C3D text contains ``BROKEN`` fails with an InputError naming the file;
- ingest writes the C3D text without its ``#`` comment lines: a take edited only in its comments
  makes the same output (early cutoff);
- ``FX_KILL_ITEM=<item>`` in the environment kills the process (SIGKILL) in the middle of that
  item, after it has written half of its output;
- ``FX_FAIL_ITEM=<item>`` makes that retarget item fail (a transient failure: same key after).
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

from pipeline.engine.item import ItemContext
from pipeline.errors import InputError


def read_take(ctx: ItemContext) -> dict:
    path = ctx.inputs["c3d"]
    text = Path(path).read_text()
    if "BROKEN" in text:
        raise InputError(path, "the take is broken (fixture)", take=(ctx.take or {})["id"])
    text = "\n".join(line for line in text.splitlines() if not line.startswith("#"))
    (ctx.out_dir / "data.json").write_text(json.dumps({"text": text, "scale": ctx.params.scale}))
    return {"chars": len(text)}


def rig(ctx: ItemContext) -> dict:
    mesh = Path(ctx.inputs["mesh"]).read_text()
    (ctx.out_dir / "rig.json").write_text(json.dumps({"mesh": mesh, "character": (ctx.character or {})["name"]}))
    return {}


def retarget(ctx: ItemContext) -> dict:
    data = json.loads((ctx.inputs["clip"] / "data.json").read_text())
    rig_data = json.loads((ctx.inputs["rig"] / "rig.json").read_text())
    out = ctx.out_dir / "result.json"
    if os.environ.get("FX_FAIL_ITEM") == ctx.item:
        raise RuntimeError(f"{ctx.item} failed (fixture)")
    if os.environ.get("FX_KILL_ITEM") == ctx.item:
        out.write_text('{"half": ')
        os.kill(os.getpid(), signal.SIGKILL)
    out.write_text(json.dumps({"sentence": (ctx.sentence or {})["id"], "text": data["text"], "rig": rig_data,
                               "gain": ctx.params.gain, "fps": ctx.params.fps}, sort_keys=True))
    return {"ok": True}


def qa(ctx: ItemContext) -> dict:
    names = sorted(Path(p).parent.name for p in ctx.inputs["results"])
    (ctx.out_dir / "summary.json").write_text(json.dumps({"n": len(names), "run": (ctx.corpus or {})["run_id"]}))
    return {"n": len(names)}


def report(ctx: ItemContext) -> dict:
    """After an optional retarget item: its text, or a note that it failed."""
    result = ctx.inputs["result"]
    text = json.loads((result / "result.json").read_text())["text"] if result is not None else None
    (ctx.out_dir / "report.json").write_text(json.dumps({"text": text}))
    return {"with_result": result is not None}


def peek(ctx: ItemContext) -> dict:
    """Reads the take's manual offset: the stage manifest must declare ``take.offset_ms``."""
    offset = (ctx.take or {}).get("offset_ms")
    (ctx.out_dir / "peek.json").write_text(json.dumps({"offset_ms": offset}))
    return {}
