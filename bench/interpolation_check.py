"""Per-frame SLAM poses of a run folder, interpolated (slam.tum) against the placement from the
next keyframe alone (the pipeline before issue 18) and against the keyframes alone: ATE
(SE(2)-aligned RMSE) of each against the run's ground_truth.tum.

    python bench/interpolation_check.py OUT      # OUT from `radarslam run ... -o OUT`
"""

from __future__ import annotations

import json
import sys

import numpy as np

from radarslam.datasets.tum import read_tum
from radarslam.eval.trajectory import associate, ate, to_evo
from radarslam.geometry import between, compose
from radarslam.types import Trajectory2D


def main(run: str) -> None:
    ekf, slam, gt = (read_tum(f"{run}/{n}.tum") for n in ("ekf", "slam", "ground_truth"))
    kt = np.asarray(json.loads(open(f"{run}/summary.json").read())["keyframe_t"])
    E, S, t = ekf.xyyaw, slam.xyyaw, ekf.t
    kidx = np.searchsorted(t, kt)  # the frame that closed each keyframe: there slam.tum is the keyframe
    kpose, kekf = S[kidx], E[kidx]
    nxt = np.array(
        [
            compose(kpose[k], between(kekf[k], E[n]))
            for n, k in enumerate(np.minimum(np.searchsorted(kt, t - 1e-9), len(kt) - 1))
        ]
    )
    rows = (
        ("interpolated (slam.tum)", Trajectory2D(t, *S.T)),
        ("from the next keyframe", Trajectory2D(t, *nxt.T)),
        ("keyframes only", Trajectory2D(kt, *kpose.T)),
    )
    for name, tr in rows:
        r, e = associate(to_evo(gt), to_evo(tr))
        print(f"{name:26s} ATE {ate(r, e, how='se2')['rmse']:.5f} m ({len(tr)} poses)")


if __name__ == "__main__":
    from radarslam.environment import versions_line

    main(sys.argv[1])
    print(f"environment: {versions_line()}")
