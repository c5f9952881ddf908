from dataclasses import dataclass

from pipeline.params import StageParams, param
from tests.fixture_engine.fx_stages import read_take as run_item

__all__ = ["Params", "run_item"]


@dataclass(frozen=True)
class Params(StageParams):
    scale: float = param(1.0, help="written into data.json", above=0.0)
    timeout_s: float = param(120.0, help="read by nothing: a change reruns ingest with the same output", above=0.0)
