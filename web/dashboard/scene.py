"""The 3-d gait-manifold scene: draws the bins it is given, one cloud per leg.

:func:`scene_points` is the pure part (bin tables in, positions and colours out, tested
without viser); :class:`ManifoldScene` puts them into a viser scene. Each stored gait
pattern (bin) is a point at (PC1, PC2, cycle duration) in grid cells, anchored at that
leg's first bin so the cloud sits near that leg's axes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.core.messages import SIDES, BinInfo
from web.dashboard.live import rmse_colour

FloatArray = NDArray[np.float64]
#: Where each side's cloud is drawn (scene units = bin cells).
SIDE_OFFSET_X = {"left": -7.0, "right": 7.0}


@dataclass(frozen=True)
class SidePoints:
    bins: FloatArray  # (n, 3)
    colours: NDArray[np.uint8]  # (n, 3)
    replayed: FloatArray  # (m, 3)
    current: tuple[float, float, float] | None


def _key_text(b: BinInfo) -> str:
    return ",".join(str(int(k)) for k in b.key)


def scene_points(
    bin_tables: Mapping[str, Sequence[BinInfo]],
    current: Mapping[str, tuple[float, float, float]],
    replayed: Mapping[str, Sequence[str]],
    origin: dict[str, FloatArray],
    grid_pc: float,
    grid_dur: float,
    low: float,
    high: float,
) -> dict[str, SidePoints]:
    """Scene positions per leg; fills ``origin`` (a leg's anchor) the first time it is known."""
    cell = np.array([grid_pc, grid_pc, grid_dur])
    out: dict[str, SidePoints] = {}
    for side in SIDES:
        table = list(bin_tables.get(side, ()))
        x0 = np.array([SIDE_OFFSET_X[side], 0.0, 0.0])
        first = table[0].latent if table else current.get(side)
        if first is not None and side not in origin:
            origin[side] = np.floor(np.asarray(first, dtype=np.float64) / cell)
        o = origin.get(side, np.zeros(3))
        if table:
            pts = np.asarray([b.latent for b in table], dtype=np.float64) / cell - o + x0
            cols = np.asarray([rmse_colour(b.rmse_pct, low, high) for b in table], np.uint8)
        else:
            pts, cols = np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
        chosen = set(replayed.get(side, ()))
        rep = np.asarray(
            [p for b, p in zip(table, pts, strict=True) if _key_text(b) in chosen], np.float64
        ).reshape(-1, 3)
        cur = current.get(side)
        pos = None
        if cur is not None:
            c = np.asarray(cur, dtype=np.float64) / cell - o + x0
            pos = (float(c[0]), float(c[1]), float(c[2]))
        out[side] = SidePoints(bins=pts, colours=cols, replayed=rep, current=pos)
    return out


class ManifoldScene:
    """The gait manifold in a viser scene (``scene`` is ``server.scene``)."""

    def __init__(self, scene: Any, grid_pc: float, grid_dur: float) -> None:
        self.scene = scene
        self.grid_pc, self.grid_dur = grid_pc, grid_dur

    def build(self) -> None:
        scene = self.scene
        scene.set_up_direction("+z")
        scene.add_grid("/grid", width=30.0, height=14.0, cell_size=1.0, section_size=5.0)
        for side in SIDES:
            x0 = SIDE_OFFSET_X[side]
            # Axes from each side's origin: 1 scene unit = one bin cell of the grid.
            axes = np.array(
                [
                    [[x0, 0, 0], [x0 + 5, 0, 0]],
                    [[x0, 0, 0], [x0, 5, 0]],
                    [[x0, 0, 0], [x0, 0, 5]],
                ],
                dtype=np.float64,
            )
            cols = np.array([[[200, 40, 40]] * 2, [[40, 150, 40]] * 2, [[40, 70, 200]] * 2])
            scene.add_line_segments(f"/{side}/axes", axes, cols, thickness=0.06)
            scene.add_label(
                f"/{side}/title",
                f"{side.upper()} leg",
                position=(x0, 0, 7.0),
                anchor="bottom-center",
                font_screen_scale=1.4,
            )
            scene.add_label(
                f"/{side}/pc1",
                f"PC1 ({self.grid_pc:g} units/cell)",
                position=(x0 + 5.2, 0, 0),
                anchor="center-left",
            )
            scene.add_label(
                f"/{side}/pc2",
                f"PC2 ({self.grid_pc:g} units/cell)",
                position=(x0, 5.2, 0),
                anchor="center-left",
            )
            scene.add_label(
                f"/{side}/dur",
                f"cycle duration ({self.grid_dur:g} s/cell)",
                position=(x0, 0, 5.2),
                anchor="bottom-center",
            )

    def draw(self, points: Mapping[str, SidePoints]) -> None:
        scene = self.scene
        for side, p in points.items():
            if len(p.bins):
                scene.add_point_cloud(
                    f"/{side}/bins",
                    p.bins,
                    p.colours,
                    point_size=0.45,
                    point_shape="circle",
                    point_shading="flat",
                )
                # Smaller than the bins and drawn inside them: a replayed bin shows as a
                # coloured ring around a black dot, never hidden.
                scene.add_point_cloud(
                    f"/{side}/replayed",
                    p.replayed,
                    (20, 20, 20),
                    point_size=0.18,
                    point_shape="circle",
                    point_shading="flat",
                    visible=len(p.replayed) > 0,
                )
            if p.current is not None:
                scene.add_icosphere(
                    f"/{side}/current", radius=0.35, color=(40, 110, 230), position=p.current
                )

    def clear(self) -> None:
        for side in SIDES:
            for name in ("bins", "replayed", "current"):
                self.scene.remove_by_name(f"/{side}/{name}")
