"""A stage without a Params class: the planner refuses it."""

from tests.fixture_engine.fx_stages import peek as run_item

__all__ = ["run_item"]
