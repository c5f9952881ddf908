from tests.fixture_engine.fx_stages import read_take as run_item

__all__ = ["run_item"]
