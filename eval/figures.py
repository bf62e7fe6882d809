"""PNG figures of the report (matplotlib's object API on the Agg canvas: no display, no pyplot state).

Every figure: axes labelled in metres (or seconds), a legend, equal aspect for maps.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from radarslam.atomic import AtomicOutput
from radarslam.eval import io as eio

logger = logging.getLogger(__name__)

METHOD_COLOURS = {"odometry": "tab:orange", "ekf": "tab:green", "kiss_icp": "tab:purple", "slam": "tab:blue"}
MODE_COLOURS = {"long": "tab:red", "short": "tab:blue", "both": "tab:green"}


def _new_figure(w: float = 8.0, h: float = 6.0):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=110, layout="constrained")


def save_figure(fig, path: str | Path) -> Path:
    """Save a figure as PNG atomically (temp file + os.replace)."""
    with AtomicOutput(path) as out:
        fig.savefig(out.tmp, format="png", bbox_inches="tight", pad_inches=0.15)
    return out.path


def draw_floorplan(ax, fp) -> None:
    """Walls as thick grey lines, objects as hatched boxes (world frame, m)."""
    from matplotlib.patches import Polygon

    for i, w in enumerate(fp.walls):
        ax.plot(
            [w.start[0], w.end[0]],
            [w.start[1], w.end[1]],
            color="0.35",
            lw=2.5,
            solid_capstyle="butt",
            label="floor plan" if i == 0 else None,
            zorder=1,
        )
    for j, (_kind, (cx, cy), (w, h), yaw) in enumerate(fp.objects):
        c, s = np.cos(yaw), np.sin(yaw)
        corners = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]]) @ np.array(
            [[c, s], [-s, c]]
        ) + [cx, cy]
        ax.add_patch(
            Polygon(
                corners,
                closed=True,
                fill=False,
                edgecolor="0.2",
                hatch="///",
                lw=1.2,
                label="objects" if j == 0 else None,
                zorder=6,
            )
        )


def _map_figure(xy: np.ndarray):
    """A figure shaped like the map (a 30 m x 3 m corridor should not float in white space),
    legend outside on the right."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    span = np.ptp(xy, axis=0) if len(xy) else np.ones(2)
    ratio = float(np.clip((span[1] + 1.0) / (span[0] + 1.0), 0.15, 1.2))
    fig = _new_figure(11.0, 1.6 + 8.0 * ratio)
    return fig, fig.add_subplot()


def _extent_points(run: eio.RunFolder) -> np.ndarray:
    pts = []
    if run.floorplan is not None:
        for w in run.floorplan.walls:
            pts += [w.start, w.end]
    for t in list(run.trajectories.values()) + ([run.ground_truth] if run.ground_truth is not None else []):
        pts += list(t.positions_xyz[:, :2])
    return np.asarray(pts, float).reshape(-1, 2)


def _finish_map_axes(ax, title: str) -> None:
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="box")
    ax.grid(True, alpha=0.3)
    ax.set_title(title)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, framealpha=0.85, markerscale=3)


def trajectories_figure(run: eio.RunFolder, path: str | Path) -> Path:
    """Every method's trajectory (as estimated, world frame) and the ground truth over the floor plan."""
    fig, ax = _map_figure(_extent_points(run))
    if run.floorplan is not None:
        draw_floorplan(ax, run.floorplan)
    if run.ground_truth is not None:
        # only the span the run covered (a run of the first N frames of a long log)
        t_end = max((float(t.timestamps[-1]) for t in run.trajectories.values() if t.num_poses), default=np.inf)
        keep = run.ground_truth.timestamps <= t_end + 1e-6
        xyz = run.ground_truth.positions_xyz[keep]
        ax.plot(xyz[:, 0], xyz[:, 1], color="k", lw=2.0, ls="--", label="ground truth", zorder=3)
    for method in ("odometry", "ekf", "kiss_icp", "slam"):
        t = run.trajectories.get(method)
        if t is None:
            continue
        xyz = t.positions_xyz
        ax.plot(
            xyz[:, 0],
            xyz[:, 1],
            color=METHOD_COLOURS.get(method),
            lw=1.4,
            label=eio.METHOD_LABELS.get(method, method),
            zorder=4,
        )
        ax.plot(xyz[-1, 0], xyz[-1, 1], "o", color=METHOD_COLOURS.get(method), ms=4, zorder=5)
    _finish_map_axes(ax, f"Trajectories over the floor plan ({run.path.name})")
    return save_figure(fig, path)


def map_by_mode_figure(run: eio.RunFolder, path: str | Path) -> Path:
    """The SLAM map's points coloured by the mode that saw them (long / short / both)."""
    mp = run.map_points
    fig, ax = _map_figure(np.vstack([_extent_points(run), np.column_stack([mp["x"], mp["y"]])]))
    if run.floorplan is not None:
        draw_floorplan(ax, run.floorplan)
    modes = mp["mode"]
    for mode in ("long", "short", "both"):
        sel = modes == mode
        if sel.any():
            ax.scatter(
                mp["x"][sel],
                mp["y"][sel],
                s=2,
                color=MODE_COLOURS[mode],
                label=f"{mode} ({int(sel.sum())} pts)",
                zorder=2,
                linewidths=0,
            )
    if run.trajectories.get("slam") is not None:
        xyz = run.trajectories["slam"].positions_xyz
        ax.plot(xyz[:, 0], xyz[:, 1], color="k", lw=0.8, alpha=0.6, label="SLAM trajectory", zorder=3)
    _finish_map_axes(ax, f"SLAM map by radar mode ({run.path.name})")
    return save_figure(fig, path)


def occupancy_figure(run: eio.RunFolder, path: str | Path) -> Path | None:
    """The run's occupancy grid (map.pgm as map_server reads it: free white, occupied black,
    unknown grey) under the floor plan's walls and objects and the SLAM trajectory."""
    if not (run.path / eio.OCCUPANCY_YAML).is_file():
        return None
    from radarslam.backend.occupancy import FREE, OCCUPIED, UNKNOWN, occupancy_rgb

    grid = eio.read_occupancy_map(run.path / eio.OCCUPANCY_YAML)
    ext = grid.extent
    fig, ax = _map_figure(np.vstack([_extent_points(run), [[ext[0], ext[2]], [ext[1], ext[3]]]]))
    ax.imshow(occupancy_rgb(grid.cells), origin="lower", extent=ext, interpolation="nearest", zorder=0)
    if run.floorplan is not None:
        draw_floorplan(ax, run.floorplan)
        for line in ax.lines:  # walls thin and see-through: the grid under them must show
            line.set(color="tab:red", lw=0.8, alpha=0.7)
    if run.trajectories.get("slam") is not None:
        xyz = run.trajectories["slam"].positions_xyz
        ax.plot(xyz[:, 0], xyz[:, 1], color="tab:blue", lw=0.8, label="SLAM trajectory", zorder=3)
    n = {code: int((grid.cells == code).sum()) for code in (FREE, OCCUPIED, UNKNOWN)}
    for code, name in ((FREE, "free"), (OCCUPIED, "occupied"), (UNKNOWN, "unknown")):
        colour = np.asarray(occupancy_rgb(np.array([[code]], dtype=np.int8))[0, 0]) / 255.0
        ax.fill([], [], facecolor=colour, edgecolor="0.3", label=f"{name} ({n[code]} cells)")  # legend entry only
    _finish_map_axes(ax, f"Occupancy grid over the floor plan ({grid.resolution_m:.3g} m cells, {run.path.name})")
    return save_figure(fig, path)


def error_over_time_figure(metrics_list: Sequence[dict[str, Any]], path: str | Path) -> Path | None:
    """Position error over time (origin-aligned: drift from the start pose), one line per method (and per run)."""
    fig = _new_figure(8.0, 4.5)
    ax = fig.add_subplot()
    drawn = 0
    multi = len(metrics_list) > 1
    styles = ["-", "--", ":", "-."]
    for k, met in enumerate(metrics_list):
        for method, m in (met.get("methods") or {}).items():
            eot = m.get("errors_over_time")
            if not eot:
                continue
            label = eio.METHOD_LABELS.get(method, method) + (f" ({Path(str(met.get('run'))).name})" if multi else "")
            ax.plot(eot["t_s"], eot["error_m"], color=METHOD_COLOURS.get(method), ls=styles[k % 4], lw=1.3, label=label)
            drawn += 1
    if not drawn:
        return None
    ax.set_xlabel("time since start [s]")
    peaks = sorted(max(ln.get_ydata(), default=0.0) for ln in ax.get_lines())
    if len(peaks) > 1 and peaks[-1] > 10 * max(float(np.median(peaks)), 1e-9):
        # some methods far worse than the rest: a symmetric-log axis keeps the others readable
        ax.set_yscale("symlog", linthresh=0.01)
        ax.set_ylabel("position error, origin-aligned [m] (symlog)")
    else:
        ax.set_ylabel("position error, origin-aligned [m]")
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.set_title("Position error over time")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    return save_figure(fig, path)


def ate_cdf_figure(ate_by_method: dict[str, Sequence[float]], path: str | Path, title: str = "") -> Path | None:
    """Empirical CDF of the per-log ATE, one step line per method (share of logs with ATE <= x);
    a log axis when the methods' errors span more than a decade. None when no method has a value."""
    fig = _new_figure(8.0, 4.5)
    ax = fig.add_subplot()
    spans: list[float] = []
    for method, vals in ate_by_method.items():
        v = np.sort(np.asarray([x for x in vals if x is not None and np.isfinite(x)], float))
        if not v.size:
            continue
        share = np.arange(1, v.size + 1) / v.size
        label = f"{eio.METHOD_LABELS.get(method, method)} (n={v.size}, median {np.median(v):.3f} m)"
        ax.step(np.r_[v[0], v], np.r_[0.0, share], where="post", color=METHOD_COLOURS.get(method), lw=1.5, label=label)
        spans += [float(v[0]), float(v[-1])]
    if not spans:
        return None
    if min(spans) > 0 and max(spans) > 10 * min(spans):
        ax.set_xscale("log")
    ax.set_xlabel("ATE (SE(2)-aligned RMSE) [m]" + (" (log)" if ax.get_xscale() == "log" else ""))
    ax.set_ylabel("share of logs with ATE <= x")
    ax.set_ylim(0.0, 1.02)
    ax.grid(True, alpha=0.3)
    ax.set_title(title or "ATE distribution over the logs")
    ax.legend(loc="lower right", fontsize=8)
    return save_figure(fig, path)


def range_doppler_figure(
    rd_db: np.ndarray,
    range_axis_m: np.ndarray,
    velocity_axis_mps: np.ndarray,
    detections: dict[str, np.ndarray] | None,
    path: str | Path,
    title: str,
    movers: dict[str, np.ndarray] | None = None,
) -> Path:
    """Range-Doppler power map (dB) with CFAR detections.

    Args:
        rd_db: (n_range, n_doppler) power in dB.
        range_axis_m: (n_range,) range of each bin (m).
        velocity_axis_mps: (n_doppler,) radial velocity of each bin (m/s).
        detections: {"range_m": (K,), "velocity_mps": (K,)} or None.
        movers: simulator truth of moving scatterers, same keys, or None.
    """
    fig = _new_figure(7.0, 5.5)
    ax = fig.add_subplot()
    r, v = np.asarray(range_axis_m), np.asarray(velocity_axis_mps)
    im = ax.pcolormesh(v, r, rd_db, shading="nearest", cmap="viridis", rasterized=True)
    fig.colorbar(im, ax=ax, label="power [dB]")
    # zoom the velocity axis to what the robot's speed can produce (the full +-20 m/s is mostly empty)
    v_det = (
        np.abs(detections["velocity_mps"])
        if detections is not None and len(detections.get("velocity_mps", []))
        else np.zeros(1)
    )
    v_lim = min(float(np.max(np.abs(v))), max(3.0, float(np.max(v_det)) * 1.5 + 1.0))
    ax.set_xlim(-v_lim, v_lim)
    if detections is not None and len(detections.get("range_m", [])):
        ax.scatter(
            detections["velocity_mps"],
            detections["range_m"],
            s=22,
            facecolors="none",
            edgecolors="r",
            linewidths=1.0,
            label=f"CFAR detections ({len(detections['range_m'])})",
        )
    if movers is not None and len(movers.get("range_m", [])):
        ax.scatter(
            movers["velocity_mps"],
            movers["range_m"],
            marker="x",
            s=30,
            color="w",
            linewidths=1.2,
            label=f"movers, simulator truth ({len(movers['range_m'])})",
        )
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel("radial velocity [m/s]")
    ax.set_ylabel("range [m]")
    ax.set_title(title)
    return save_figure(fig, path)


def make_all(
    run_dirs: Sequence[Path], metrics_list: Sequence[dict[str, Any]], out: Path
) -> list[tuple[str, Path | None, str]]:
    """Draw every report figure into ``out/figures``; returns (caption, path or None, note)."""
    figs: list[tuple[str, Path | None, str]] = []
    fdir = out / "figures"
    multi = len(run_dirs) > 1
    for rd in run_dirs:
        run = eio.load_run(rd)
        tag = f"_{rd.name}" if multi else ""
        figs.append(
            (
                f"Trajectories over the floor plan{tag.replace('_', ' ')}",
                trajectories_figure(run, fdir / f"trajectories{tag}.png"),
                "",
            )
        )
        if run.map_points is not None and len(run.map_points["x"]):
            figs.append(
                (
                    f"Map by radar mode{tag.replace('_', ' ')}",
                    map_by_mode_figure(run, fdir / f"map_by_mode{tag}.png"),
                    "",
                )
            )
        else:
            figs.append(("Map by radar mode", None, "no map_points.npz"))
        p = occupancy_figure(run, fdir / f"occupancy{tag}.png")
        figs.append((f"Occupancy grid over the floor plan{tag.replace('_', ' ')}", p, "" if p else "no map.yaml"))
    p = error_over_time_figure(metrics_list, fdir / "error_over_time.png")
    figs.append(("Position error over time", p, "" if p else "no ground truth"))
    cap = "Range-Doppler map of one frame with CFAR detections"
    try:
        p, note = range_doppler_from_run(run_dirs[0], metrics_list[0].get("source"), fdir / "range_doppler.png")
    except ImportError as exc:  # the front-end is a later layer; say so rather than fake it
        p, note = None, f"front-end API unavailable ({exc})"
    figs.append((cap, p, note))
    return figs


def range_doppler_from_run(
    run_dir: Path, source: str | None, path: Path, frame_index: int | None = None, mode: str = "long"
) -> tuple[Path | None, str]:
    """Re-run the front-end's 2D FFT and CFAR on one frame of the run's source log (by default one
    with a mover in view, else the middle one) and draw that mode's range-Doppler map with the
    detections."""
    if not source:
        return None, "config.yaml names no source log"
    from radarslam.datasets import open_log
    from radarslam.eval.run import frontend_from_config

    run = eio.load_run(run_dir)
    log = open_log(source)
    if log.radar_config is None:
        return None, "the log has no ADC cubes"
    fe = frontend_from_config(run.config, log.radar_config)
    n_run = (run.summary.get("counts") or {}).get("frames") or len(log)
    if frame_index is None:
        # a frame with a mover in view shows both the static ridge and a moving target
        from radarslam.eval.run import frames_with_movers

        movers = frames_with_movers(log, n_run)
        frame_index = movers[len(movers) // 2] if movers else min(len(log), n_run) // 2
    target = frame_index
    for frame in eio.frames_at(log, [target]):
        if frame.cubes is None or mode not in frame.cubes:
            return None, "the log has no ADC cubes"
        prod = fe.mode_products(mode, frame.cubes[mode])
        rd = fe.modes[mode].rd
        power_db = 10.0 * np.log10(np.maximum(np.fft.fftshift(prod.power, axes=0).T, 1e-30))
        vel = np.fft.fftshift(rd.velocity_axis_mps)
        det = {"range_m": np.asarray(prod.range_m), "velocity_mps": np.asarray(prod.radial_velocity_mps)}
        title = f"Range-Doppler, {mode} mode, frame {frame.index} (t = {frame.t:.2f} s)"
        truth = None
        if frame.scatterers is not None:
            from radarslam.types import LABEL_MOVER

            sc = frame.scatterers[(frame.scatterers["mode"] == mode) & (frame.scatterers["label"] == LABEL_MOVER)]
            truth = {"range_m": sc["range"], "velocity_mps": sc["radial_velocity"]}
        return range_doppler_figure(power_db, rd.range_axis_m, vel, det, path, title, truth), ""
    return None, f"frame {target} not found"
