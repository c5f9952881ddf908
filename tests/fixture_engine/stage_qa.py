from tests.fixture_engine.fx_stages import qa as run_item

__all__ = ["run_item"]
