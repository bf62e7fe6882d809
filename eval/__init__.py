"""radarslam.eval: judge a run and compare methods.

- ``trajectory``: ATE / RPE / KITTI-style drift / final error on evo (numbers equal evo_ape/evo_rpe);
- ``map_quality``: map against the floor plan (per-wall RANSAC line fits, point-to-wall
  distances, ghost rate) and mover-removal scoring against simulator labels;
- ``run.evaluate_run``: one run folder -> metrics.json;
- ``report``: comparison tables (rich, markdown) and report.md; ``figures``: its PNGs;
- ``batch``: many logs, locally (worker processes) or on a Dask cluster.
"""

from radarslam.eval.report import print_comparison_table, write_report
from radarslam.eval.run import evaluate_run

__all__ = ["evaluate_run", "print_comparison_table", "write_report"]
