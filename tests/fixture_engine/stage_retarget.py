from tests.fixture_engine.fx_stages import retarget as run_item

__all__ = ["run_item"]
