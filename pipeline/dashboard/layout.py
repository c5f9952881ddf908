"""Where the dashboard's files are, relative to each other under ``<output>/qa/``::

    index.html                         summary, findings, per character: distribution, trend, table
    takes/<character>_<sentence>.html  one take (:func:`take_page_name`)
    data/<character>.js                this run's findings and each take's standard deviation
                                       across runs (:func:`data_file_name`, :data:`DATA_PREFIX`)
    assets/dashboard.css, dashboard.js the files of :data:`ASSETS_DIR`
    ../<character>/placement.png       the rig stage's placement sheet (:func:`placement_sheet_name`)

The take_page and dashboard stages both use these names, so a take page loads the data file the
dashboard writes and the index links the take pages.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["ASSETS_DIR", "DATA_PREFIX", "data_file_name", "placement_sheet_name", "take_page_name"]

ASSETS_DIR = Path(__file__).resolve().parent / "assets"
DATA_PREFIX = "window.QA_DATA = "   # data/<character>.js is this, one JSON object, then ";"


def take_page_name(character: str, sentence: str) -> str:
    """File name of a take's page under ``takes/``."""
    return f"{character}_{sentence}.html"


def data_file_name(character: str) -> str:
    """File name, under ``qa/data/``, of the dashboard's per-character data for the take pages."""
    return f"{character}.js"


def placement_sheet_name(character: str) -> str:
    """Where the rig stage publishes a character's placement sheet, relative to the output folder
    (``publish`` in ``manifests/stages/rig.yaml`` says the same)."""
    return f"{character}/placement.png"
