"""Meta-World v3 single-task environments with any subset of the paper's five factors: `MetaWorldEnvFactor`."""

from __future__ import annotations

import difflib
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces

from fame.contracts import TEACHER_CAMERA, TEACHER_IMAGE_SIZE, proprio
from fame.errors import ConfigError, FameError
from fame.factors import Factor, FactorSet, ObjectSize, make_factor

__all__ = [
    "FACTOR_NAMES",
    "OBJECT_ROOTS",
    "TABLE_BODIES",
    "MetaWorldConfig",
    "MetaWorldEnvFactor",
    "check_task",
    "episode_seed",
    "object_roots",
    "task_names",
]

# The paper's K = 5 factors, in its order: dataset D_k varies FACTOR_NAMES[k - 1].
FACTOR_NAMES = ("object_size", "object_colour", "lighting", "friction", "camera_pose")

# Top-level bodies that the generic rule (see object_roots) gets wrong: the mug, not the coffee machine whose
# button has a joint; the hammer, not the nail box.
OBJECT_ROOTS: dict[str, tuple[str, ...]] = {
    "coffee-pull-v3": ("obj",),
    "coffee-push-v3": ("obj",),
    "coffee-button-v3": ("coffee_machine",),
    "hammer-v3": ("hammerbody",),
}
TABLE_BODIES = ("tablelink",)  # friction varies on the table top as well as on the object
ROBOT_BODY = "hand"  # any body of the Sawyer: its top-level ancestor is the robot
_NAME_PREFIX = "fame_part"  # names given to unnamed object bodies, so the factors can find them


# The state a Meta-World state policy observes: the environment's own 39-entry observation (hand, gripper, objects,
# their previous frame, goal), as Meta-World's state-based baselines use it.
STATE_SOURCE = "metaworld-obs-v3"


def task_names() -> list[str]:
    """Every Meta-World v3 task name."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return list(ALL_V3_ENVIRONMENTS)


def episode_seed(base: int, episode: int) -> int:
    """The seed of episode `episode` of an environment seeded `base` (a uint32, independent of other pairs)."""
    return int(np.random.SeedSequence([int(base), int(episode)]).generate_state(1)[0])


@dataclass
class MetaWorldConfig:
    """One Meta-World task, its camera, and which factors vary from episode to episode."""

    task: str = "handle-pull-v3"
    camera: str = TEACHER_CAMERA
    image_size: tuple[int, int] = TEACHER_IMAGE_SIZE  # (H, W)
    max_steps: int = 500  # at most Meta-World's own limit (max_path_length, 500)
    factors: tuple[str, ...] = ()  # () = the standard environment
    split: str = "train"  # factor ranges: "train" (collection) or "eval" (test environments)
    seed: int = 0
    object_roots: tuple[str, ...] | None = None  # top-level bodies that are "the object"; None: OBJECT_ROOTS / rule
    reflections: bool = True  # False: ~20% faster software rendering; images differ by ~0.03/255 on average

    def __post_init__(self) -> None:
        self.image_size = tuple(int(v) for v in self.image_size)  # type: ignore[assignment]
        self.factors = tuple(self.factors)
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ConfigError(f"image_size must be (H, W) with positive sizes, got {self.image_size}")
        unknown = [f for f in self.factors if f not in FACTOR_NAMES]
        if unknown:
            raise ConfigError(f"unknown factors {unknown}; the Meta-World factors are {', '.join(FACTOR_NAMES)}")
        if len(set(self.factors)) != len(self.factors):
            raise ConfigError(f"factors lists a factor twice: {list(self.factors)}")
        self.factors = tuple(f for f in FACTOR_NAMES if f in self.factors)  # canonical order
        if self.split not in ("train", "eval"):
            raise ConfigError(f"split must be 'train' (collection ranges) or 'eval' (test ranges), not {self.split!r}")
        if not 1 <= int(self.max_steps) <= 500:
            raise ConfigError(f"max_steps must be in 1..500 (Meta-World stops at 500), got {self.max_steps}")
        if self.object_roots is not None:
            self.object_roots = tuple(self.object_roots)


def check_task(task: str) -> type:
    """The Meta-World env class of `task`, or a ConfigError that suggests close names."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    if task not in ALL_V3_ENVIRONMENTS:
        names = list(ALL_V3_ENVIRONMENTS)
        close = difflib.get_close_matches(task, names, n=3, cutoff=0.5)
        hint = f"did you mean {', '.join(close)}? " if close else ""
        raise ConfigError(
            f"unknown Meta-World task {task!r}; {hint}valid v3 tasks include {', '.join(names[:6])} "
            f"({len(names)} in all, listed by fame.sim.metaworld.task_names())"
        )
    return ALL_V3_ENVIRONMENTS[task]


def _subtree(model: mujoco.MjModel, root: int) -> list[int]:
    return [b for b in range(model.nbody) if model.body_rootid[b] == root]


def object_roots(model: mujoco.MjModel, task: str, override: Sequence[str] | None = None) -> list[str]:
    """The top-level bodies that make up the task's object(s).

    The rule: a child of the world that has at least one joint and one geom in its subtree and is neither the
    robot (the subtree holding `hand`) nor a mocap body. What moves is what the robot manipulates; fixtures such
    as a peg's hole block, a wall or a bin have no joint. `override`, then OBJECT_ROOTS[task], replace the rule.
    """
    names = override if override is not None else OBJECT_ROOTS.get(task)
    if names is not None:
        for n in names:
            b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n)
            if b < 0 or model.body_parentid[b] != 0:
                tops = [model.body(i).name for i in range(1, model.nbody) if model.body_parentid[i] == 0]
                raise ConfigError(f"{task}: {n!r} is not a top-level body; the top-level bodies are {tops}")
        return list(names)
    robot = model.body_rootid[model.body(ROBOT_BODY).id]
    roots = []
    for b in range(1, model.nbody):
        if model.body_parentid[b] != 0 or b == robot or model.body_mocapid[b] >= 0:
            continue
        sub = _subtree(model, b)
        if np.isin(model.jnt_bodyid, sub).any() and np.isin(model.geom_bodyid, sub).any():
            roots.append(model.body(b).name)
    if not roots:
        raise ConfigError(f"{task}: no top-level body with a joint besides the robot; name it in object_roots")
    return roots


def _unnamed_object_bodies(model: mujoco.MjModel, roots: Sequence[str]) -> bool:
    """Whether some geom of the objects hangs on an unnamed body (the factors look bodies up by name)."""
    for r in roots:
        for b in _subtree(model, model.body(r).id):
            if not model.body(b).name and np.any(model.geom_bodyid == b):
                return True
    return False


def _named_env_class(env_cls: type) -> type:
    """`env_cls` compiling its XML through MjSpec with every unnamed body named, otherwise the same model.

    Meta-World leaves some object parts unnamed (sweep, lever-pull, dial-turn, ...). Compiling through MjSpec gives
    the same model as MjModel.from_xml_path apart from the names (checked on sweep-v3: every other array equal).
    """

    def _initialize_simulation(self: Any) -> tuple[mujoco.MjModel, mujoco.MjData]:
        spec = mujoco.MjSpec.from_file(self.fullpath)
        for i, body in enumerate(b for b in spec.bodies if not b.name):
            body.name = f"{_NAME_PREFIX}{i}"
        model = spec.compile()
        # as gymnasium's MujocoEnv._initialize_simulation: grow the offscreen buffer to the render size
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    return type(env_cls.__name__, (env_cls,), {"_initialize_simulation": _initialize_simulation})


class MetaWorldEnvFactor(gymnasium.Env):
    """One Meta-World v3 task with any subset of FACTOR_NAMES re-sampled at every reset.

    Observations: {"image": (H, W, 3) uint8 RGB, upright; "proprio": (4,) float32, the end-effector position and
    gripper opening (Meta-World's first four observation entries); "state": (39,) float64, Meta-World's full
    observation with the goal}. Actions: (4,) in [-1, 1], Meta-World's [dx, dy, dz, gripper].

    Each episode gets fresh object positions and factor values, both drawn from one episode seed: reset(seed=s)
    uses s, reset() uses episode_seed(cfg.seed, n) for the n-th reset. `reset(options={"factors": names})` varies
    only `names` (a subset of cfg.factors) this episode; the others stay nominal. With factors=() nothing of the
    model is touched except the shadow map (rendering speed): the standard environment.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"]}
    render_mode = "rgb_array"

    def __init__(self, cfg: MetaWorldConfig | None = None) -> None:
        self.cfg = cfg = cfg or MetaWorldConfig()
        env_cls = check_task(cfg.task)
        from metaworld.policies import ENV_POLICY_MAP

        h, w = cfg.image_size
        self._env = self._make_env(env_cls, w, h)
        model = self._env.model
        cams = [model.camera(i).name for i in range(model.ncam)]
        if cfg.camera not in cams:
            self._env.close()
            raise ConfigError(f"{cfg.task} has no camera {cfg.camera!r}; its cameras are {', '.join(cams)}")
        self.object_roots = object_roots(model, cfg.task, cfg.object_roots)
        if cfg.factors and _unnamed_object_bodies(model, self.object_roots):
            self._env.close()
            self._env = self._make_env(_named_env_class(env_cls), w, h)
            model = self._env.model
        self.object_bodies = [
            model.body(b).name
            for r in self.object_roots
            for b in _subtree(model, model.body(r).id)
            if np.any(model.geom_bodyid == b)
        ]
        self.table_bodies = [b for b in TABLE_BODIES if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b) >= 0]
        # Without shadows Meta-World renders ~4x faster; must be set before the first render (the GL context
        # sizes its shadow map then).
        model.vis.quality.shadowsize = 0
        self._camera = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cfg.camera)
        # Meta-World's corner cameras look at the table upside down (their up axis points below the horizon):
        # turn those images by 180 degrees, flipping both axes, so an encoder sees the world upright.
        self._flip = bool(self._env.data.cam_xmat[self._camera].reshape(3, 3)[2, 1] < 0)
        self._factors = self._make_factors()
        self._applied: list[Factor] = []
        self._renderer: mujoco.Renderer | None = None
        self._policy = ENV_POLICY_MAP[cfg.task]()
        self._episodes = 0
        self._t = 0
        self._state: np.ndarray | None = None
        self.dt = float(self._env.dt)  # seconds per step: frame_skip * timestep
        self.rate_hz = 1.0 / self.dt
        self.action_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(0, 255, (h, w, 3), np.uint8),
                "proprio": spaces.Box(-np.inf, np.inf, (4,), np.float32),
                "state": spaces.Box(-np.inf, np.inf, (39,), np.float64),
            }
        )

    # -- construction ----------------------------------------------------------------------------------------------

    @staticmethod
    def _make_env(env_cls: type, width: int, height: int) -> Any:
        """The bare Meta-World env, set up as MT1 sets it, but drawing fresh object positions from its own seed."""
        env = env_cls(render_mode=None, width=width, height=height)  # rendering is ours, not gymnasium's
        env._partially_observable = False  # the goal is in the observation, as in MT1: the scripted policies read it
        env.__dict__.pop("sawyer_observation_space", None)  # a cached property computed for the old observability
        env._set_task_called = True
        # MT1 would freeze the object positions to one of 50 pre-drawn configurations; instead draw them from
        # env.np_random, which reset() seeds per episode (Meta-World ignores reset(seed=)).
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        return env

    def _make_factors(self) -> dict[str, Factor]:
        cfg, split = self.cfg, self.cfg.split
        out: dict[str, Factor] = {}
        for name in cfg.factors:
            if name in ("object_size", "object_colour"):
                f = make_factor(name, self.object_bodies, split=split)
            elif name == "friction":
                f = make_factor(name, [*self.object_bodies, *self.table_bodies], split=split)
            elif name == "lighting":
                f = make_factor(name, split=split)  # every scene light and the headlight
            else:
                # Pivot about the point on the optical axis as far away as the object, so a zero perturbation
                # is the nominal view and the object stays near the image centre.
                f = make_factor(name, cfg.camera, distance=self.object_roots[0], split=split)
            out[name] = f.bind(self._env.model, self._env.data)
        return out

    # -- the gymnasium API -----------------------------------------------------------------------------------------

    @property
    def model(self) -> mujoco.MjModel:
        """The MjModel (with this episode's factors applied)."""
        return self._env.model

    @property
    def data(self) -> mujoco.MjData:
        """The MjData."""
        return self._env.data

    @property
    def unwrapped_env(self) -> Any:
        """The Meta-World env underneath (a SawyerXYZEnv)."""
        return self._env

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        """A new episode: nominal model, then this episode's factor values, then Meta-World's reset."""
        s = int(seed) if seed is not None else episode_seed(self.cfg.seed, self._episodes)
        active = tuple((options or {}).get("factors", self.cfg.factors))
        extra = [f for f in active if f not in self.cfg.factors]
        if extra:
            raise ConfigError(f"options['factors'] = {list(active)} goes beyond this env's factors {self.cfg.factors}")
        model, data = self._env.model, self._env.data
        for f in reversed(self._applied):
            f.restore(model, data)
        # Factors first, so Meta-World's reset (hand settling, object placement) already runs in the varied scene.
        self._applied = [self._factors[n] for n in FACTOR_NAMES if n in active]
        values = FactorSet(self._applied, seed=s).apply(model, data)  # reseeds each factor from s: reproducible
        size = self._factors.get("object_size")
        if isinstance(size, ObjectSize) and self._renderer is not None:
            size.upload_meshes(self._renderer)  # scaled or, after a restore, nominal vertices
        self._env.seed(s)
        state, mw_info = self._env.reset()
        self._episodes += 1
        self._t = 0
        self._state = np.asarray(state, np.float64)
        info = {**mw_info, "factors": values, "seed": s}
        return self._observation(), info

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        """Meta-World's step; truncated at cfg.max_steps; never terminated (as Meta-World, success does not end it)."""
        if self._state is None:
            raise FameError("call reset() before step()")
        if self._t >= self.cfg.max_steps:
            raise FameError(f"the episode was truncated at {self.cfg.max_steps} steps; call reset() first")
        a = np.asarray(action, np.float32).reshape(-1)
        if a.shape != (4,) or not np.all(np.isfinite(a)):
            raise FameError(f"actions are 4 finite numbers [dx, dy, dz, gripper], got {np.asarray(action).tolist()}")
        state, reward, _, truncated, info = self._env.step(a)
        self._t += 1
        self._state = np.asarray(state, np.float64)
        info = {**info, "success": bool(info.get("success", 0.0)), "step": self._t}
        truncated = bool(truncated) or self._t >= self.cfg.max_steps
        return self._observation(), float(reward), False, truncated, info

    def expert_action(self) -> np.ndarray:
        """Meta-World's scripted policy for this task on the current state, clipped to [-1, 1]: (4,) float32."""
        if self._state is None:
            raise FameError("call reset() before expert_action()")
        with warnings.catch_warnings():
            # The policies warn whenever a gain saturates ("Constant(s) may be too high"), i.e. most steps.
            warnings.simplefilter("ignore", UserWarning)
            a = self._policy.get_action(self._state)
        return np.clip(np.asarray(a, np.float32), -1.0, 1.0)

    def render(self) -> np.ndarray:
        """The camera image of the current state (rendered now, after any change to model or data): (H, W, 3) uint8,
        upright."""
        return self._render()

    def close(self) -> None:
        """Free the renderer and the Meta-World env (idempotent)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._env is not None:
            self._env.close()
            self._env = None

    @property
    def factor_values(self) -> dict[str, dict[str, Any]]:
        """The factor values applied this episode, {name: value}."""
        return {f.name: f.value() for f in self._applied}

    # -- internals -------------------------------------------------------------------------------------------------

    def finger_distance(self) -> float:
        """The distance (m) between the two claws, which Meta-World's observation reports divided by 0.1 m."""
        d = self._env.data
        return float(np.linalg.norm(d.body("rightclaw").xpos - d.body("leftclaw").xpos))

    def _observation(self) -> dict[str, np.ndarray]:
        assert self._state is not None
        # The kit's proprioception contract, from the hand position and the measured finger distance: equal to
        # Meta-World's own first four entries (a test holds them to it), and to what the mock and the xArm report.
        state = {"proprio": proprio(self._state[:3], self.finger_distance()), "state": self._state.copy()}
        return {"image": self._render(), **state}

    def _render(self) -> np.ndarray:
        if self._renderer is None:
            h, w = self.cfg.image_size
            try:
                self._renderer = mujoco.Renderer(self._env.model, height=h, width=w)
            except Exception as e:  # GL context creation: the one step that depends on the machine
                raise FameError(
                    f"cannot create a MuJoCo renderer with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} "
                    f"({e}); set MUJOCO_GL=osmesa (software, needs libosmesa6) or egl (GPU) before starting Python"
                ) from e
            if not self.cfg.reflections:  # the scene keeps its flags from frame to frame
                self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        self._renderer.update_scene(self._env.data, camera=self._camera)
        image = self._renderer.render()
        return np.ascontiguousarray(image[::-1, ::-1]) if self._flip else image
