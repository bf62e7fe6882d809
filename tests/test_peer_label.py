from __future__ import annotations

from radarslam.eval.report import comparison_table, method_label


def _metrics(sensor: str | None) -> dict:
    row = {"ate_se2": {"rmse": 0.1}}
    met = {"run": "r", "methods": {"kiss_icp": row, "slam": row}, "notes": []}
    if sensor is not None:
        met["sensor"] = sensor
    return met


def test_the_peer_is_labelled_by_the_runs_sensor():
    assert method_label("kiss_icp", _metrics("laser")) == "kiss-icp (laser)"
    assert method_label("kiss_icp", _metrics("radar")) == "kiss-icp (radar)"
    # metrics written before the sensor was recorded: the radar the project is about
    assert method_label("kiss_icp", _metrics(None)) == "kiss-icp (radar)"
    table = comparison_table(_metrics("laser"))
    assert "kiss-icp (laser)" in list(table.columns[0].cells)
