"""Exit 0 if SAPIEN can create a CPU (lavapipe) render system and render one frame, else exit 1.

Used by scripts/setup.sh before and after installing Mesa, so the set-up only touches the
system when rendering is actually broken.
"""
from __future__ import annotations

import sys


def main() -> int:
    try:
        import numpy as np
        import sapien

        scene = sapien.Scene([sapien.physx.PhysxCpuSystem(), sapien.render.RenderSystem(sapien.Device("cpu"))])
        scene.add_ground(0)
        scene.set_ambient_light([0.5, 0.5, 0.5])
        cam = scene.add_camera("check", 32, 32, 1.0, 0.01, 10.0)
        cam.set_local_pose(sapien.Pose([-1, 0, 0.5]))
        scene.update_render()
        cam.take_picture()
        rgb = cam.get_picture("Color")
        if not np.isfinite(rgb).all():
            raise RuntimeError("rendered frame has non-finite values")
    except Exception as exc:  # any failure means "cannot render here"
        print(f"SAPIEN render check failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    print("SAPIEN render check passed (CPU render system created and a frame rendered)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
