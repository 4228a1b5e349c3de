"""Simulation: Meta-World with the paper's factors, and the scripted-policy data collection built on it."""

import glob
import logging
import os
import sys


def choose_mujoco_gl() -> str:
    """MUJOCO_GL as the user set it, else egl where an NVIDIA GPU is visible, else osmesa (software).

    MuJoCo fixes its OpenGL backend when it is first imported, so this runs when fame.sim is imported, before any
    of its modules imports mujoco; worker processes inherit the choice through the environment.
    """
    backend = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not backend:
        backend = "egl" if glob.glob("/dev/nvidia[0-9]*") else "osmesa"
        os.environ["MUJOCO_GL"] = backend
        if "mujoco" in sys.modules:
            logging.getLogger(__name__).warning(
                "mujoco was imported before fame.sim, so it keeps the GL backend it picked then; set MUJOCO_GL=%s "
                "before starting Python to render headless",
                backend,
            )
    if backend in ("egl", "osmesa"):
        # PyOpenGL must agree with MuJoCo's backend, or the first render fails.
        os.environ.setdefault("PYOPENGL_PLATFORM", backend)
    return backend


choose_mujoco_gl()


def _load_triton_first() -> None:
    """Import triton (torch's GPU compiler, pulled in by diffusers) before MuJoCo's software renderer.

    Both carry LLVM: with Mesa's loaded first (MUJOCO_GL=osmesa), importing triton afterwards segfaults
    (seen here: `import fame.sim.collect` then `import fame.models.policy`). The other order is safe.
    """
    try:
        import triton  # noqa: F401
    except ImportError:
        pass


if os.environ.get("MUJOCO_GL") == "osmesa":
    _load_triton_first()
