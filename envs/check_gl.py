"""Check that headless MuJoCo rendering works here; say what to install if not.

python -m envs.check_gl
"""

from __future__ import annotations

import ctypes.util
import sys

HINT = (
    "Headless MuJoCo rendering needs the system EGL/OpenGL libraries (Mesa). On Debian/Ubuntu:\n"
    "    sudo apt-get update\n"
    "    sudo apt-get install -y libegl1 libgl1 libgles2 libegl-mesa0 libgl1-mesa-dri\n"
    "then run `make setup` again (or set MUJOCO_GL=egl yourself)."
)


def main() -> int:
    missing = [lib for lib in ("EGL", "OpenGL") if ctypes.util.find_library(lib) is None]
    if missing:
        print(f"missing system libraries: {', '.join('lib' + m for m in missing)}\n{HINT}", file=sys.stderr)
        return 1
    import envs  # noqa: F401  (selects MUJOCO_GL=egl before mujoco loads)
    from envs.scene import build_model, make_renderer

    try:
        renderer = make_renderer(build_model(""), 32)
        renderer.render()
        renderer.close()
    except Exception as e:  # any failure here means no headless rendering
        print(f"MuJoCo cannot render headless: {e}\n{HINT}", file=sys.stderr)
        return 1
    print("headless MuJoCo rendering (EGL): ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
