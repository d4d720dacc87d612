"""Drawing one scene (a Diffusion Planner npz, optionally with ``sim_*`` / ``meta_*`` keys) in the ego frame."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon

from mdiff_jax.data.synthetic.drivers import STYLE_NAMES
from mdiff_jax.data.synthetic.roads import Maneuver, RoadType
from mdiff_jax.data.synthetic.traffic import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER, EGO_WIDTH


def new_figure(nrows: int = 1, ncols: int = 1, **kwargs):
    """``(Figure, axes)`` as ``pyplot.subplots`` returns them, without pyplot: the figure belongs to no GUI backend
    and no global figure list, so files are written with any backend selected and nothing needs closing."""
    subplot_keys = {"sharex", "sharey", "squeeze"}
    fig = Figure(**{k: v for k, v in kwargs.items() if k not in subplot_keys})
    return fig, fig.subplots(nrows, ncols, **{k: v for k, v in kwargs.items() if k in subplot_keys})

LIGHT_COLORS = ("#2ca02c", "#f2b701", "#d62728", "#9e9e9e")  # green, yellow, red, unknown
AGENT_COLORS = ("#1f77b4", "#9467bd", "#17becf")  # vehicle, pedestrian, bicycle
STATIC_COLORS = ("#8c564b", "#7f7f7f", "#ff7f0e", "#bcbd22")  # czone sign, barrier, cone, generic
EGO_COLOR = "#e4572e"
ROAD_COLOR = "#eceff1"
ROUTE_COLOR = "#cfe3ff"


def _box(x, y, cos, sin, width, length):
    """Corners [4, 2] of an oriented box centred at (x, y)."""
    forward = np.array([cos, sin]) * length / 2
    left = np.array([-sin, cos]) * width / 2
    centre = np.array([x, y])
    return np.array([centre + forward + left, centre - forward + left, centre - forward - left, centre + forward - left])


def _valid_rows(array: np.ndarray) -> np.ndarray:
    return np.any(array.reshape(array.shape[0], -1) != 0, axis=1)


def _lane_polygons(lanes: np.ndarray) -> list[np.ndarray]:
    """Lane surfaces (left boundary then right boundary reversed) from [L, P, 12] lane features."""
    centre = lanes[..., 0:2]
    left, right = centre + lanes[..., 4:6], centre + lanes[..., 6:8]
    return [np.concatenate([l, r[::-1]]) for l, r in zip(left, right)]


def draw_box(ax, x, y, cos, sin, width, length, color, alpha: float = 0.9, zorder: float = 5, lw: float = 0.5):
    """An oriented box centred at (x, y), filled with ``color`` and outlined in black."""
    ax.add_patch(Polygon(_box(x, y, cos, sin, width, length), closed=True, facecolor=color, edgecolor="k", lw=lw,
                             alpha=alpha, zorder=zorder))


def draw_ego(ax, rear_x: float = 0.0, rear_y: float = 0.0, heading: float = 0.0, width: float = EGO_WIDTH,
             length: float = EGO_LENGTH, rear_axle_to_center: float = EGO_REAR_AXLE_TO_CENTER, alpha: float = 1.0):
    """The ego box from its rear-axle pose, with a white heading arrow from the rear axle."""
    cos, sin = np.cos(heading), np.sin(heading)
    draw_box(ax, rear_x + rear_axle_to_center * cos, rear_y + rear_axle_to_center * sin, cos, sin, width, length,
             EGO_COLOR, alpha=alpha, zorder=9, lw=0.8)
    ax.arrow(rear_x, rear_y, 3.5 * cos, 3.5 * sin, width=0.08, head_width=0.7, color="white", zorder=9.5,
             length_includes_head=True, alpha=alpha)


def _draw_junction(scene: Mapping[str, np.ndarray], ax) -> None:
    """The intersection area and crosswalks of the ``sim_*`` keys, where present."""
    if "sim_intersection_polygon" in scene and scene["sim_intersection_valid"].any():
        polygon = scene["sim_intersection_polygon"][0][scene["sim_intersection_valid"][0]]
        ax.add_patch(Polygon(polygon, closed=True, facecolor="#e3e6e8", edgecolor="#b0b7bc", lw=0.6, zorder=0.5))
    if "sim_crosswalk_polygon" in scene:
        for polygon, ok in zip(scene["sim_crosswalk_polygon"], scene["sim_crosswalk_valid"]):
            if ok:
                ax.add_patch(Polygon(polygon, closed=True, facecolor="white", edgecolor="#90a4ae", hatch="////",
                                         lw=0.5, zorder=1.5))


def draw_sim_map(scene: Mapping[str, np.ndarray], ax) -> None:
    """The simulator's map (``sim_lane_*``: every lane along the logged path, not only the 100 m ``lanes`` crop):
    lane surfaces with the route tinted, boundaries, the junction and crosswalks."""
    valid = np.asarray(scene["sim_lane_valid"], bool)
    rows = np.flatnonzero(valid.any(-1))
    left, right = scene["sim_lane_left"], scene["sim_lane_right"]
    surfaces = {i: np.concatenate([left[i][valid[i]], right[i][valid[i]][::-1]]) for i in rows}
    route = [int(i) for i in scene.get("sim_route_lanes", ()) if i >= 0 and int(i) in surfaces]
    ax.add_collection(PolyCollection(list(surfaces.values()), facecolors=ROAD_COLOR, edgecolors="none", zorder=0))
    ax.add_collection(PolyCollection([surfaces[i] for i in route], facecolors=ROUTE_COLOR, edgecolors="none", zorder=1))
    _draw_junction(scene, ax)
    boundaries = [left[i][valid[i]] for i in rows] + [right[i][valid[i]] for i in rows]
    ax.add_collection(LineCollection(boundaries, colors="#90a4ae", linewidths=0.7, zorder=2))


def draw_sim_agents(ax, state: np.ndarray, valid: np.ndarray, size: np.ndarray, kind: np.ndarray) -> None:
    """The simulator's agents at one step: ``state`` [A, 5] box centre x, y, heading, vx, vy; ``valid`` [A];
    ``size`` [A, 2] width, length; ``kind`` [A] 0 vehicle, 1 pedestrian, 2 bicycle, 3 static, -1 padding."""
    for row, ok, (width, length), k in zip(state, valid, size, kind):
        if not ok or k < 0:
            continue
        color = AGENT_COLORS[k] if k < 3 else STATIC_COLORS[1]
        draw_box(ax, row[0], row[1], np.cos(row[2]), np.sin(row[2]), width, length, color, zorder=5)
        if k == 1:
            ax.plot(row[0], row[1], "o", ms=3.5, color=color, mec="k", mew=0.4, zorder=5.6)


def legend_handles(names=("vehicle", "pedestrian", "bicycle", "ego", "route lanes", "static object", "light green",
                          "light yellow", "light red", "limit km/h")) -> list:
    """Legend entries of the scene layers, by name."""
    styles = {
        "vehicle": dict(color=AGENT_COLORS[0], lw=6),
        "pedestrian": dict(color=AGENT_COLORS[1], lw=6),
        "bicycle": dict(color=AGENT_COLORS[2], lw=6),
        "ego": dict(color=EGO_COLOR, lw=6),
        "route lanes": dict(color=ROUTE_COLOR, lw=6),
        "static object": dict(color=STATIC_COLORS[2], marker="s", lw=0),
        "light green": dict(color=LIGHT_COLORS[0], lw=2),
        "light yellow": dict(color=LIGHT_COLORS[1], lw=2),
        "light red": dict(color=LIGHT_COLORS[2], lw=2),
        "limit km/h": dict(color="#37474f", marker="o", mfc="white", mec="#d62728", lw=0),
    }
    return [Line2D([], [], label=name, **styles[name]) for name in names]


def _meta_title(scene: Mapping[str, np.ndarray]) -> str:
    parts = []
    if "meta_road_type" in scene:
        parts.append(RoadType(int(scene["meta_road_type"])).name.lower())
    if "meta_ego_maneuver" in scene:
        parts.append(Maneuver(int(scene["meta_ego_maneuver"])).name.lower().replace("_", " "))
    if "meta_style" in scene:
        style = STYLE_NAMES[int(scene["meta_style"])]
        ratio = float(scene.get("meta_desired_speed_ratio", np.nan))
        parts.append(f"{style} driver ({ratio:.2f}x limit)")
    speed = float(np.hypot(*scene["ego_current_state"][4:6]))
    parts.append(f"ego {speed:.1f} m/s")
    return " | ".join(parts)


def _draw_lanes(scene: Mapping[str, np.ndarray], ax, lanes: np.ndarray) -> None:
    """Lane surfaces, the route tint, the junction, boundaries, and centre lines coloured by traffic light where a
    light is known, with a stop-line marker at the start of each signalised lane."""
    route = scene["route_lanes"][_valid_rows(scene["route_lanes"][..., :8])]
    ax.add_collection(PolyCollection(_lane_polygons(lanes), facecolors=ROAD_COLOR, edgecolors="none", zorder=0))
    ax.add_collection(PolyCollection(_lane_polygons(route), facecolors=ROUTE_COLOR, edgecolors="none", zorder=1))
    _draw_junction(scene, ax)
    boundaries = [lane[:, 0:2] + lane[:, 4:6] for lane in lanes] + [lane[:, 0:2] + lane[:, 6:8] for lane in lanes]
    ax.add_collection(LineCollection(boundaries, colors="#90a4ae", linewidths=0.7, zorder=2))
    light = np.argmax(lanes[:, 0, 8:12], axis=-1)
    centre_colors = [LIGHT_COLORS[k] if k < 3 else "#c5ccd1" for k in light]
    centre_widths = [2.2 if k < 3 else 0.6 for k in light]
    ax.add_collection(LineCollection([lane[:, 0:2] for lane in lanes], colors=centre_colors, linewidths=centre_widths,
                                     linestyles=[(0, (4, 3)) if k == 3 else "solid" for k in light], zorder=2.5))
    for lane, k in zip(lanes, light):
        if k < 3:  # the stop line of a signalised connector
            ax.plot(*lane[0, 0:2], "s", ms=5, color=LIGHT_COLORS[k], mec="k", mew=0.4, zorder=6)


def _draw_speed_limits(scene: Mapping[str, np.ndarray], ax, lanes: np.ndarray, radius: float) -> None:
    """A speed-limit badge (km/h, "?" where unknown) at the middle of each lane in view, skipping lanes whose badge
    would crowd another's or cover the expert's path."""
    limits = scene["lanes_speed_limit"][: len(lanes), 0]
    known = scene["lanes_has_speed_limit"][: len(lanes), 0]
    ego_path = np.concatenate([np.zeros((1, 2)), scene["ego_agent_future"][:, :2]])
    shown = []
    for lane, limit, has in zip(lanes, limits, known):
        mid = lane[len(lane) // 2, 0:2]
        outside = mid[0] < -0.5 * radius or mid[0] > 1.5 * radius or abs(mid[1]) > radius
        crowded = any(np.linalg.norm(mid - s) < 18.0 for s in shown)
        if outside or crowded or np.min(np.linalg.norm(ego_path - mid, axis=1)) < 4.0:  # keep the expert path clear
            continue
        shown.append(mid)
        text = f"{limit * 3.6:.0f}" if has else "?"
        ax.text(*mid, text, fontsize=6.5, ha="center", va="center", zorder=7, color="#37474f",
                bbox=dict(boxstyle="circle,pad=0.25", fc="white", ec="#d62728" if has else "#9e9e9e", lw=1.0))


def _draw_static_objects(scene: Mapping[str, np.ndarray], ax) -> None:
    """The static objects' boxes, coloured by type."""
    for row in scene["static_objects"][_valid_rows(scene["static_objects"])]:
        kind = int(np.argmax(row[6:10]))
        ax.add_patch(Polygon(_box(*row[:6]), closed=True, facecolor=STATIC_COLORS[kind], edgecolor="k", lw=0.4,
                                 zorder=4))


def _draw_neighbours(scene: Mapping[str, np.ndarray], ax) -> None:
    """Each neighbour's history fading in, its box now (fainter when standing still, with a heading arrow when
    moving) and its dashed future."""
    past, future = scene["neighbor_agents_past"], scene["neighbor_agents_future"]
    for n in np.flatnonzero(_valid_rows(past)):
        track, kind = past[n], int(np.argmax(past[n, -1, 8:11]))
        color = AGENT_COLORS[kind]
        fut = future[n][np.any(future[n] != 0, axis=-1)]
        if len(fut):
            ax.plot(fut[:, 0], fut[:, 1], "--", color=color, lw=0.9, alpha=0.7, zorder=3)
        ax.add_collection(LineCollection([track[:, :2]], colors=color, linewidths=2.0, alpha=0.35, zorder=3))
        now = track[-1]
        moving = np.hypot(now[4], now[5]) > 0.2
        ax.add_patch(Polygon(_box(now[0], now[1], now[2], now[3], now[6], now[7]), closed=True, facecolor=color,
                                 edgecolor="k", lw=0.5, alpha=0.9 if moving else 0.55, zorder=5))
        if kind == 1:  # pedestrians are tiny at this scale: mark them
            ax.plot(now[0], now[1], "o", ms=4.5, color=color, mec="k", mew=0.5, zorder=5.6)
        if moving:
            ax.arrow(now[0], now[1], now[2] * 0.35 * now[7], now[3] * 0.35 * now[7], width=0.05, head_width=0.5,
                     color="white", zorder=5.5, length_includes_head=True)


def _draw_ego_and_future(scene: Mapping[str, np.ndarray], ax) -> None:
    """The expert future as points coloured by time (with its colour bar) and the ego box at the origin."""
    ego_future = scene["ego_agent_future"]
    times = np.arange(1, len(ego_future) + 1) * 0.1
    points = ax.scatter(ego_future[:, 0], ego_future[:, 1], c=times, cmap="plasma", s=6, zorder=8)
    ax.figure.colorbar(points, ax=ax, fraction=0.035, pad=0.02, label="expert future time (s)")
    width, length = scene.get("sim_ego_size", (EGO_WIDTH, EGO_LENGTH))  # scenes without sim_ keys: nuPlan's ego
    offset = float(scene.get("sim_ego_rear_axle_to_center", EGO_REAR_AXLE_TO_CENTER))
    draw_ego(ax, width=width, length=length, rear_axle_to_center=offset)


def _set_view(ax, lanes: np.ndarray, radius: float) -> None:
    """Limits, aspect, labels and grid of the ego-frame view."""
    # From a little behind the ego to well ahead, and as wide as the lanes in it (at least +-25 m).
    x_lo, x_hi = -0.5 * radius, 1.5 * radius
    in_view = [lane[(lane[:, 0] > x_lo) & (lane[:, 0] < x_hi), 1] for lane in lanes]
    lateral = np.concatenate([np.abs(y) for y in in_view] + [np.zeros(1)])
    y_half = float(np.clip(lateral.max() + 6.0, 25.0, radius))
    ax.set_xlim(x_lo, x_hi)
    ax.set_ylim(-y_half, y_half)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, ego forward)")
    ax.set_ylabel("y (m, left)")
    ax.grid(True, lw=0.3, alpha=0.5)


def draw_scene(scene: Mapping[str, np.ndarray], ax=None, radius: float = 60.0, title: str | None = None):
    """Draws a scene in the ego frame and returns the matplotlib Axes.

    Layers: lane surfaces and boundaries (route lanes tinted), lane centre lines coloured by traffic light where a
    light is known, speed limits, crosswalks / intersection (if ``sim_*`` keys are present), static objects,
    neighbours (box at the current step, fading history, dashed future), the ego box and its expert future coloured
    by time.

    Args:
      scene: scene arrays (at least the Diffusion Planner keys).
      ax: Axes to draw on (a new figure if None).
      radius: half-width of the view around the ego (metres); the view extends further ahead than behind.
      title: figure title (default: road type, manoeuvre, style and speed from the ``meta_*`` keys).
    """
    if ax is None:
        _, ax = new_figure(figsize=(11, 7), dpi=110)
    ax.set_facecolor("#fafafa")
    lanes = scene["lanes"][_valid_rows(scene["lanes"][..., :8])]
    _draw_lanes(scene, ax, lanes)
    _draw_speed_limits(scene, ax, lanes, radius)
    _draw_static_objects(scene, ax)
    _draw_neighbours(scene, ax)
    _draw_ego_and_future(scene, ax)
    _set_view(ax, lanes, radius)
    ax.set_title(title if title is not None else _meta_title(scene), fontsize=10)
    handles = legend_handles()
    ax.legend(handles=handles, loc="lower left", fontsize=7, framealpha=0.9, ncol=2)
    return ax


def save_scene_plot(scene: Mapping[str, np.ndarray], path, radius: float = 60.0, title: str | None = None) -> None:
    """Draws a scene and writes it as an image file (format from the suffix)."""
    fig, ax = new_figure(figsize=(11, 7), dpi=110)
    draw_scene(scene, ax=ax, radius=radius, title=title)
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    fig.set_size_inches(11, float(np.clip(9.0 * (y1 - y0) / (x1 - x0) + 1.3, 4.5, 11.0)))  # fit the view's aspect
    fig.tight_layout()
    fig.savefig(path)
