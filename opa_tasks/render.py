"""Render every camera of the OPA tasks to PNG files (`opa render`, `make demo`)."""
from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from opa_tasks.arrays import to_numpy


def render_task(task_id: str, out_dir: Path, seed: int = 0, options: Optional[dict] = None,
                camera_size: Optional[Sequence[int]] = None) -> List[Path]:
    """Reset `task_id` once and write `<out_dir>/<task_id>/<camera>.png` for every sensor camera and the render camera."""
    import imageio.v2 as imageio

    from opa_tasks.api import make

    size = None if camera_size is None else {"width": int(camera_size[0]), "height": int(camera_size[1])}
    env = make(task_id, obs_mode="rgbd", render_mode="rgb_array", sensor_configs=size)
    try:
        obs, _ = env.reset(seed=seed, options=options)
        folder = Path(out_dir) / task_id
        folder.mkdir(parents=True, exist_ok=True)
        images: Dict[str, np.ndarray] = {cam: to_numpy(d["rgb"])[0] for cam, d in obs["sensor_data"].items()}
        images["render_camera"] = to_numpy(env.render())[0]
        written = []
        for name, img in images.items():
            path = folder / f"{name}.png"
            imageio.imwrite(path, img.astype(np.uint8))
            written.append(path)
        return written
    finally:
        env.close()
