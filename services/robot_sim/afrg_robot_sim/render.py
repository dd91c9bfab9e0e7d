"""Offscreen render of the simulated cell to a PNG (for the docs).

    MUJOCO_GL=egl python -m afrg_robot_sim.render --out docs/img/cell.png

The disc is first put on the edge (fixed-point grinding at 3 N) so the picture shows the
grinding pose; ``MUJOCO_GL`` defaults to ``egl`` (``osmesa`` also works).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path


def render_cell_png(out: str | os.PathLike, width: int = 1280, height: int = 960,
                    grind_s: float = 4.0) -> Path:
    """Render the cell after ``grind_s`` seconds of fixed-point grinding; return the path."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco
    from PIL import Image

    from .cell import Scenario, SimulatedCell
    from .drive import FixedPointDriver

    cell = SimulatedCell(Scenario(), control_rate_hz=100.0)
    FixedPointDriver(cell, target_force_n=3.0).run(grind_s)
    renderer = mujoco.Renderer(cell.model, height=height, width=width)
    try:
        camera = mujoco.MjvCamera()
        camera.lookat[:] = [0.3, 0.12, 0.3]  # between the arm and the edge
        camera.distance = 1.45
        camera.azimuth = -60.0
        camera.elevation = -22.0
        renderer.update_scene(cell.data, camera=camera)
        pixels = renderer.render()
    finally:
        renderer.close()
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(pixels).save(path)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m afrg_robot_sim.render", description=__doc__)
    parser.add_argument("--out", default="docs/img/cell.png")
    parser.add_argument("--width", type=int, default=1280)
    parser.add_argument("--height", type=int, default=960)
    args = parser.parse_args(argv)
    print(render_cell_png(args.out, args.width, args.height))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
