from dataclasses import dataclass

from pipeline.params import StageParams
from tests.fixture_engine.fx_stages import peek as run_item

__all__ = ["Params", "run_item"]


@dataclass(frozen=True)
class Params(StageParams):
    """No parameters."""
