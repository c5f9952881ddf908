"""Statistics of the corpus, numpy only: the paper's displacement table and its figures
(:mod:`~pipeline.statistics.displacement`), the figures of one take
(:mod:`~pipeline.statistics.take`), its blendshape reconstruction error
(:mod:`~pipeline.statistics.blendshape`) and the mean opinion score
(:mod:`~pipeline.statistics.mos`)."""

from pipeline.statistics.blendshape import blendshape_figures
from pipeline.statistics.displacement import (
    UNASSIGNED_REGION,
    MouthSelection,
    TableStats,
    displacement_table,
    feature_regions,
    mouth_selection,
    mouth_std,
    ratio,
    region_stats,
    rest_size,
    table_stats,
)
from pipeline.statistics.mos import mean_opinion_score
from pipeline.statistics.reach import mouth_reach
from pipeline.statistics.take import (
    checked_table,
    cleaning_figures,
    feature_names,
    status_figures,
    take_statistics,
)

__all__ = [
    "UNASSIGNED_REGION",
    "MouthSelection",
    "TableStats",
    "blendshape_figures",
    "checked_table",
    "cleaning_figures",
    "displacement_table",
    "feature_names",
    "feature_regions",
    "mean_opinion_score",
    "mouth_reach",
    "mouth_selection",
    "mouth_std",
    "ratio",
    "region_stats",
    "rest_size",
    "status_figures",
    "table_stats",
    "take_statistics",
]
