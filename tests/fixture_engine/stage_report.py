from tests.fixture_engine.fx_stages import report as run_item

__all__ = ["run_item"]
