from dataclasses import dataclass

from pipeline.params import StageParams, param
from tests.fixture_engine.fx_stages import retarget as run_item

__all__ = ["Params", "run_item"]


@dataclass(frozen=True)
class Params(StageParams):
    gain: float = param(2.0, help="written into result.json", min=0.0, max=10.0)
    fps: float = param(25.0, help="output frame rate, written into result.json", above=0.0, corpus="fps")
