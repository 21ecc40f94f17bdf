"""A run drawn over its map: the driven path, the lane, goals, lights, signs and every infraction."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import matplotlib.transforms as mtransforms  # noqa: E402
import numpy as np  # noqa: E402

from sim.scoring import Scorer  # noqa: E402
from sim.world import World  # noqa: E402

MARKERS = {
    "lane_breaches": ("x", "tab:orange", "lane breach"),
    "collisions": ("X", "red", "collision"),
    "red_light_violations": ("s", "crimson", "red light"),
    "stop_sign_violations": ("8", "darkred", "stop sign"),
    "pedestrian_collisions": ("P", "magenta", "pedestrian"),
}


def plot_run(world: World, scorer: Scorer, out: str | Path, title: str = "") -> Path:
    out = Path(out)
    m = world.map
    xmin, ymin, xmax, ymax = m.bounds_world()
    fig, ax = plt.subplots(figsize=(10, 10 * (ymax - ymin) / max(xmax - xmin, 1e-6) + 1), dpi=110)
    rows, cols = m.grid.shape
    im = ax.imshow(m.grid != 0, origin="lower", cmap="Greys", vmin=0, vmax=1.6, interpolation="nearest",
                   extent=(0, cols * m.resolution, 0, rows * m.resolution))
    # The grid in its own frame, then the map origin's pose (maps may be rotated, e.g. yaw 3.14).
    im.set_transform(mtransforms.Affine2D().rotate(m.origin[2]).translate(m.origin[0], m.origin[1]) + ax.transData)
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    for line in world.lane_lines or [world.lane]:
        ax.plot(line[:, 0], line[:, 1], color="0.7" if world.lane_lines else "gold", lw=0.6)
    if scorer.path:
        p = np.array(scorer.path)
        ax.plot(p[:, 1], p[:, 2], color="tab:blue", lw=1.2, label="path")
    sx, sy, _ = world.start
    ax.plot([sx], [sy], "o", color="tab:green", ms=8, label="start")
    if scorer.goals:
        g = np.array(scorer.goals)
        ax.plot(g[:, 0], g[:, 1], "*", color="tab:purple", ms=11, label="goals")
        for k, (gx, gy) in enumerate(scorer.goals):
            ax.annotate(str(k + 1), (gx, gy), textcoords="offset points", xytext=(5, 5), fontsize=8)
    for lt in world.traffic_lights:
        ax.plot([lt.x], [lt.y], "^", color="black", ms=6)
    for sg in world.stop_signs:
        ax.plot([sg.x], [sg.y], "h", color="red", ms=7)
    for kind, (marker, color, label) in MARKERS.items():
        pts = [(i.x, i.y) for i in scorer.infractions if i.kind == kind]
        if pts:
            a = np.array(pts)
            ax.scatter(a[:, 0], a[:, 1], marker=marker, c=color, s=60, label=f"{label} ({len(pts)})", zorder=5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or world.name)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
