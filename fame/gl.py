"""MuJoCo's OpenGL backend, chosen before anything imports mujoco: MUJOCO_GL as set, else EGL with a GPU, else OSMesa.

Imported first by every package that may import mujoco next (fame.sim, fame.factors, deploy): MuJoCo fixes its
backend at its first import, and two copies of LLVM must load in the right order (see _load_triton_first).
"""

import glob
import logging
import os
import sys


def choose_mujoco_gl() -> str:
    """MUJOCO_GL as the user set it, else egl where an NVIDIA GPU is visible, else osmesa (software).

    Worker processes inherit the choice through the environment.
    """
    backend = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not backend:
        backend = "egl" if glob.glob("/dev/nvidia[0-9]*") else "osmesa"
        os.environ["MUJOCO_GL"] = backend
        if "mujoco" in sys.modules:
            logging.getLogger(__name__).warning(
                "mujoco was imported before fame-kit, so it keeps the GL backend it picked then; set MUJOCO_GL=%s "
                "before starting Python to render headless",
                backend,
            )
    if backend in ("egl", "osmesa"):
        # PyOpenGL must agree with MuJoCo's backend, or the first render fails.
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


def _load_triton_first() -> None:
    """Import triton (torch's GPU compiler, pulled in by diffusers) before MuJoCo's software renderer.

    Both carry LLVM: with Mesa's loaded first (MUJOCO_GL=osmesa), importing triton afterwards segfaults
    (seen here: `import fame.sim.collect` then `import fame.models.policy`). The other order is safe.
    """
    try:
        import triton  # noqa: F401
    except ImportError:
        pass


choose_mujoco_gl()
if os.environ.get("MUJOCO_GL") == "osmesa":
    _load_triton_first()
