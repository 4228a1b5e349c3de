"""A policy driving the arm: observations at the policy rate, inference off the control path, timestamped chunks.

Three streams of work never wait on each other on a real arm: the camera's grab thread, the inference thread here and
the servo loop's thread. The executor (the caller's thread, at the policy rate) reads the newest frame and the robot's
state, commands the action whose slot is now, and starts the next inference early enough that its chunk arrives
before the current one runs out. On the mock's simulated clock everything runs in the caller's thread, and inference
either pauses simulated time or is charged a simulated latency, so a run is reproducible.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from deploy.camera import Camera, Frame
from deploy.loop import ControlLoop
from deploy.proprio import proprio_at
from deploy.reference import Plan, PlanBuilder
from deploy.robot import Robot, RobotState
from deploy.schedule import Chunk, ChunkSchedule, lead_slots
from fame.contracts import GRIPPER_INDEX
from fame.data.frames import live_view
from fame.errors import CameraError, ConfigError, FameError
from fame.models.policy import ChunkPolicy

log = logging.getLogger(__name__)


class RunStopped(FameError):
    """The runner stopped the arm: a stalled camera, an inference error or an expired chunk (the reason says which)."""


EXECUTIONS = ("slots", "splice")
ANCHORS = ("auto", "commanded", "plan")
PREFIX_MASKS = ("soft", "hard")


@dataclass(frozen=True)
class RunnerConfig:
    """How a policy drives the arm; one place for the runner's defaults."""

    steps: int | None = None  # DDIM steps per chunk (None: the policy's own)
    # Actions executed per chunk before the next replaces it (None: the policy's action_horizon; under splice the
    # least a plan takes, see fixed_horizon). Fewer replan more often: the mock state policy went from 41 to 47 of 50
    # at 4 instead of 8 (benchmarks/results).
    action_horizon: int | None = None
    sync: bool = False  # debugging: compute a chunk, execute it whole, then the next (the arm waits meanwhile)
    # "slots": each action is a target commanded at its policy tick (the earlier scheme); "splice": a chunk becomes
    # timed waypoints the servo loop follows from the cycle it arrives in (deploy.reference).
    execution: str = "slots"
    # splice only: the sampler keeps the actions the arm runs while the chunk is computed (the plan before's), so the
    # rest of the chunk continues from them (Real-Time Chunking's inpainting, hard mask then a soft one).
    prefix: bool = False
    # the prefix's mask: "soft" (1 over the delay, then decaying over the rest of the overlap, Real-Time Chunking's
    # default) or "hard" (1 over the delay, 0 after: only what the arm runs anyway is kept, the rest sampled freely)
    prefix_mask: str = "soft"
    # splice only: execute exactly action_horizon actions a chunk. By default a plan takes as many of the chunk's
    # actions as cover twice the predicted delay (within what the policy predicts), because with one inference at a
    # time a shorter chunk leaves the arm waiting (see PolicyRunner.plan_length); this keeps the short one.
    fixed_horizon: bool = False
    # splice only: what a continuing chunk's waypoints start from at its stamp. "commanded": the reference the arm was
    # commanded then, as a learned policy's deltas are (its demonstrations' actions are steps of the commanded target
    # from each frame); "plan": the newest plan itself, which a chunk continues when its first actions are that plan's
    # (the committed prefix) or when an oracle resumes its own last plan (ExpertPolicy.continues_plans); "auto": plan
    # in those two cases, else commanded (the state policy at 200 ms, 60 episodes: commanded 55, plan 49, -22 to +2).
    anchor: str = "auto"
    ensemble: float | None = None  # ACT temporal ensembling rate k (0.01 in ACT); None: off, the newest chunk rules
    sim_latency: str | float = "pause"  # simulated clock: "pause" | "measured" | seconds charged per chunk
    shadow: bool = False  # compute and log the intended actions, command none (the arm holds)
    max_chunk_age: float = 1.5  # s: an action from an observation older than this is refused, and the arm stops
    camera_timeout: float = 0.5  # s: no frame newer than this = a stalled camera, and the arm stops
    lead_margin: int | None = None  # extra slots of lead for the next inference; None: 1 on a wall clock, 0 simulated
    seed: int = 0  # the sampler's noise, per episode

    def __post_init__(self) -> None:
        if isinstance(self.sim_latency, str) and self.sim_latency not in ("pause", "measured"):
            raise ConfigError(f"sim_latency is 'pause', 'measured' or seconds, not {self.sim_latency!r}")
        if not isinstance(self.sim_latency, str) and not (math.isfinite(self.sim_latency) and self.sim_latency >= 0):
            raise ConfigError(f"a simulated latency must be >= 0 s, got {self.sim_latency}")
        if not all(math.isfinite(v) and v > 0 for v in (self.max_chunk_age, self.camera_timeout)):
            raise ConfigError("max_chunk_age and camera_timeout must be positive, finite seconds")
        if self.execution not in EXECUTIONS:
            raise ConfigError(f"execution is one of {', '.join(EXECUTIONS)}, not {self.execution!r}")
        if self.execution == "splice" and (self.sync or self.ensemble is not None):
            raise ConfigError(
                "--sync and --ensemble run on the slot scheme: choose them or --execution splice, not both"
            )
        if self.anchor not in ANCHORS:
            raise ConfigError(f"anchor is one of {', '.join(ANCHORS)}, not {self.anchor!r}")
        if self.anchor != "auto" and self.execution != "splice":
            raise ConfigError("--anchor sets where a spliced plan starts: use --execution splice")
        if self.fixed_horizon and self.execution != "splice":
            raise ConfigError("--fixed-horizon sets how much of a chunk a spliced plan runs: use --execution splice")
        if self.prefix and self.execution != "splice":
            raise ConfigError("--prefix keeps the actions a spliced plan runs meanwhile: it needs --execution splice")
        if self.prefix_mask not in PREFIX_MASKS:
            raise ConfigError(f"prefix_mask is one of {', '.join(PREFIX_MASKS)}, not {self.prefix_mask!r}")
        if self.prefix_mask != "soft" and not self.prefix:
            raise ConfigError("--prefix-mask shapes the committed prefix: use it with --prefix")
        if self.action_horizon is not None and self.action_horizon < 1:
            raise ConfigError(
                f"action_horizon is the actions executed per chunk, at least 1, not {self.action_horizon}"
            )


@dataclass
class Observed:
    """One policy tick's observation: the frame in the policy's view (h, w, 3) uint8, its capture stamp (s), the
    proprioception (P,) at that stamp, the raw frame and robot state for the log, and on the mock the task's
    privileged state (S,) read with them (what a state policy observes)."""

    view: np.ndarray
    stamp: float
    proprio: np.ndarray
    frame: Frame
    state: RobotState
    sim_state: np.ndarray | None = None
    target: np.ndarray | None = None  # the control loop's TCP target (3,) then: what an oracle's deltas add to


@dataclass
class TickResult:
    """What one tick did: the observation, the action commanded (or intended, in shadow; the hold action when none
    was due), the chunk and slot it came from."""

    observed: Observed
    action: np.ndarray
    chunk: Chunk | None
    slot: int | None


def check_observable(config: Any, camera: Camera, state_source: Callable[[], np.ndarray] | None) -> None:
    """Refuse a policy that cannot see here what it was trained on: another camera (an image policy), or no
    simulator state (a state policy on a real arm)."""
    if config.uses_state:
        if state_source is None:
            raise ConfigError(
                f"the policy observes the simulator's privileged state ({config.state_source or 'state'}), and a real "
                "arm has none: state policies are a simulation and diagnosis tool (--robot mock); a tag or tracker "
                "source would plug in here"
            )
        size = int(np.asarray(state_source()).size)
        if size != config.state_dim:  # e.g. a Meta-World state policy (39 entries) on the mock (13)
            raise ConfigError(
                f"the policy was trained on a state of {config.state_dim} entries ({config.state_source}); this "
                f"robot's has {size}: a state policy runs where its state was recorded"
            )
    if config.uses_image and config.camera and camera.name != config.camera:
        raise ConfigError(
            f"the policy was trained on camera {config.camera!r} but this run's camera is {camera.name!r}: a policy "
            "sees at deployment what it trained on; open that camera, or train (fine-tune) on this one"
        )


class Inference:
    """The policy behind a job queue: frames are encoded once each (by capture stamp) and reused by later chunks, so a
    chunk costs one frame's encoder pass and the sampler. Threaded on a wall clock; inline on a simulated one."""

    def __init__(
        self,
        policy: ChunkPolicy,
        steps: int | None,
        seed: int,
        threaded: bool,
        on_ready: Callable[[np.ndarray, float, float, int], Any] | None = None,
        horizon: int | None = None,
    ) -> None:
        """`on_ready(actions, stamp, ready, epoch)` runs the moment a chunk is computed (in the inference thread on
        a wall clock), before the executor collects it; what it returns rides on the collected Chunk as `plan`.
        `horizon`: actions per chunk (None: the policy's action_horizon)."""
        self.policy = policy
        self.horizon = horizon
        self.on_ready = on_ready
        self.steps = steps
        self.obs_horizon = policy.config.obs_horizon
        self.generator = torch.Generator(device=policy.device).manual_seed(seed)
        self.features: dict[float, tuple[torch.Tensor, np.ndarray | None]] = {}
        self.threaded = threaded
        self.latencies: list[float] = []
        self._jobs: queue.Queue = queue.Queue()
        # Finished chunks: (actions, stamp, ready time, gate weights, wall seconds, epoch, on_ready's result).
        self._done: list[tuple[np.ndarray, float, float, np.ndarray | None, float, int, Any]] = []
        self._error: BaseException | None = None
        self._busy = False
        self.epoch = 0  # bumped by a pause: chunks of an older epoch are discarded when they arrive
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._work, name="inference", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------ the work
    def _encode(self, window: list[Observed]) -> tuple[torch.Tensor | None, np.ndarray | None]:
        """Features (1, T_obs, D) of the window, encoding only frames not seen before; the newest frame's gate.
        (None, None) for a policy that sees no images."""
        if not self.policy.config.uses_image:
            return None, None
        missing = [o for o in window if o.stamp not in self.features]
        if missing:
            images = torch.from_numpy(np.stack([o.view for o in missing])).permute(0, 3, 1, 2)
            with torch.no_grad():
                f = self.policy.frame_features(images)
            gate = self.policy.last_gate_weights
            for i, o in enumerate(missing):
                self.features[o.stamp] = (f[i], None if gate is None else gate[i].cpu().numpy())
        keep = {o.stamp for o in window}
        for s in [s for s in self.features if s not in keep]:  # only the window's frames stay
            del self.features[s]
        return torch.stack([self.features[o.stamp][0] for o in window])[None], self.features[window[-1].stamp][1]

    def compute(
        self, window: list[Observed], prefix: tuple[np.ndarray, np.ndarray] | None = None
    ) -> tuple[np.ndarray, np.ndarray | None, float]:
        """A chunk (H, A) for the window, the newest frame's gate weights, and the wall seconds it took; `prefix`
        (committed actions (K, A), weights (K,)) is kept by the sampler (an oracle plans without it)."""
        t0 = time.perf_counter()
        if hasattr(self.policy, "plan"):  # an oracle (deploy.expert_policy) plans from the observation itself
            chunk = np.asarray(self.policy.plan(window, self.horizon), np.float64)
            seconds = time.perf_counter() - t0
            self.latencies.append(seconds)
            return chunk, None, seconds
        features, gate = self._encode(window)
        props = torch.from_numpy(np.stack([o.proprio for o in window]))[None]
        state = None
        if self.policy.config.uses_state:
            state = torch.from_numpy(np.stack([o.sim_state for o in window]).astype(np.float32))[None]
        kept = {}
        if prefix is not None:
            kept = {"prefix": torch.from_numpy(prefix[0][None].astype(np.float32)), "prefix_weights": prefix[1]}
        with torch.no_grad():
            chunk = self.policy.chunk_from_features(
                features, props, self.steps, self.generator, state=state, horizon=self.horizon, **kept
            )
        seconds = time.perf_counter() - t0
        self.latencies.append(seconds)
        return chunk[0].cpu().numpy().astype(np.float64), gate, seconds

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            window, stamp, clock, epoch, prefix = job
            try:
                actions, gate, seconds = self.compute(window) if prefix is None else self.compute(window, prefix)
                ready = clock.now()
                plan = self.on_ready(actions, stamp, ready, epoch) if self.on_ready is not None else None
                with self._lock:  # the result and the end of the job together: the executor never sees neither
                    self._done.append((actions, stamp, ready, gate, seconds, epoch, plan))
                    self._busy = False
            except BaseException as e:  # reported to the executor, which stops the arm
                self._error = e
            finally:
                self._busy = False

    # ------------------------------------------------------------------ the executor's side
    @property
    def busy(self) -> bool:
        """Whether a chunk is being computed or waits to be collected (simulated: for its release time)."""
        with self._lock:
            return self._busy or bool(self._done)

    def submit(self, window: list[Observed], clock: Any, charge: str | float, prefix: Any = None) -> None:
        """Start a chunk for `window` (its newest stamp is the chunk's), keeping a committed `prefix` if given.
        Simulated: computed now, released once the charged latency (0 for pause, the measured wall time, or fixed
        seconds) has passed on the clock."""
        self._busy = True
        stamp = window[-1].stamp
        if self.threaded:
            self._jobs.put((window, stamp, clock, self.epoch, prefix))
            return
        try:
            actions, gate, seconds = self.compute(window) if prefix is None else self.compute(window, prefix)
        except Exception as e:
            raise RunStopped(f"inference failed: {type(e).__name__}: {e}") from e
        finally:
            self._busy = False  # from here the pending result in _done keeps `busy` true until it is collected
        delay = 0.0 if charge == "pause" else seconds if charge == "measured" else float(charge)
        ready = clock.now() + delay
        plan = self.on_ready(actions, stamp, ready, self.epoch) if self.on_ready is not None else None
        with self._lock:
            self._done.append((actions, stamp, ready, gate, seconds, self.epoch, plan))

    def collect(self, now: float) -> list[Chunk]:
        """Chunks ready by `now`, oldest first; raises the inference thread's error, if it had one."""
        if self._error is not None:
            e, self._error = self._error, None
            raise RunStopped(f"inference failed: {type(e).__name__}: {e}") from e
        with self._lock:
            self._done = [d for d in self._done if d[5] == self.epoch]  # a pause discards what was in flight
            ready = [d for d in self._done if d[2] <= now + 1e-9]
            self._done = [d for d in self._done if d[2] > now + 1e-9]
        return [
            Chunk(actions=a, stamp=s, ready=r, latency=lat, gate_weights=g, plan=p) for a, s, r, g, lat, _, p in ready
        ]

    def close(self) -> None:
        """End the inference thread (a running chunk finishes first)."""
        if self._thread is not None:
            self._jobs.put(None)
            self._thread.join(timeout=10.0)
            if self._thread.is_alive():  # still computing: it must not share the policy with the next episode
                raise RunStopped("the inference thread did not finish its chunk within 10 s; restart the run")
            self._thread = None


@dataclass
class RunnerStats:
    """Per-episode figures for the screen and the log."""

    ticks: int = 0
    latencies: list[float] = field(default_factory=list)  # s per chunk (charged, on a simulated clock)
    ages: list[float] = field(default_factory=list)  # s from the observation to its action's command
    periods: deque = field(default_factory=lambda: deque(maxlen=50))

    def percentiles(self, values: list[float]) -> tuple[float, float]:
        """(p50, p99) of `values` in milliseconds (NaN when empty)."""
        if not values:
            return math.nan, math.nan
        p50, p99 = np.percentile(1000 * np.asarray(values), [50, 99])
        return float(p50), float(p99)


def _percentiles(values: list[float], scale: float = 1000.0) -> dict[str, float]:
    """{p50, p99, max} of values x scale (milliseconds, or millimetres), None when empty (JSON has no NaN)."""
    if not values:
        return {"p50": None, "p99": None, "max": None}
    a = scale * np.asarray(values, float)
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "max": float(a.max())}


class PolicyRunner:
    """Drives a ControlLoop from a policy, one `tick()` per policy period (the caller paces the ticks)."""

    def __init__(
        self,
        policy: ChunkPolicy,
        robot: Robot,
        camera: Camera,
        loop: ControlLoop,
        cfg: RunnerConfig | None = None,
        rate_hz: float = 10.0,
        state_source: Callable[[], np.ndarray] | None = None,
    ) -> None:
        """`state_source` gives the simulator's privileged state (S,) (the mock task's `state_vector`): a state
        policy needs one, and one is refused where there is none (a real arm)."""
        self.policy = policy
        self.robot = robot
        self.camera = camera
        self.loop = loop
        self.cfg = cfg or RunnerConfig()
        self.period = 1.0 / rate_hz
        self.realtime = robot.clock.realtime
        if self.realtime and self.cfg.sim_latency != "pause":
            log.info("--sim-latency applies to the simulated clock only; on the wall clock latency is real")
        if self.cfg.action_horizon is not None and self.cfg.action_horizon != policy.config.action_horizon:
            # The policy's own check (1..pred_horizon - obs_horizon + 1) applies; every runtime slices by it.
            policy.config = replace(policy.config, action_horizon=self.cfg.action_horizon)
        c = policy.config
        check_observable(c, camera, state_source)
        self.state_source = state_source if c.uses_state else None
        if hasattr(policy, "reset"):  # a policy with per-episode state (the scripted expert's phase)
            policy.reset()
        self.image_size = tuple(c.image_size)
        self.frame_size = tuple(c.frame_size) if c.frame_size else None
        self.obs_horizon = c.obs_horizon
        margin = self.cfg.lead_margin if self.cfg.lead_margin is not None else (1 if self.realtime else 0)
        self.margin = margin
        # The splice execution: chunks become plans the loop follows (deploy.reference), built the moment each is
        # computed; every plan of the episode is kept for its counts.
        self.splice = self.cfg.execution == "splice"
        if self.splice and loop.cfg.yaw:
            raise ConfigError("--execution splice plans TCP positions only: a yaw policy runs on the slot scheme")
        self.builder = PlanBuilder(loop.safety, loop.target_rotation, loop.cfg.ik, loop.kin) if self.splice else None
        self.plans: list[Plan] = []
        self._newest: Plan | None = None  # the newest chunk's plan since the last pause
        self._newest_lock = threading.Lock()  # the inference thread sets it, a pause clears it
        self._chunks: dict[int, Chunk] = {}  # id(plan) -> its collected chunk (gate weights for the log)
        self._starved0 = loop.starved_s
        self._predicted = 0
        self._warned_short = False  # chunks shorter than twice the delay (said once per runner)
        # The splice asks for every action the policy predicts from the current step on; each plan keeps what its
        # delay needs (plan_length).
        self.most = c.pred_horizon - c.obs_horizon + 1
        self.extend = self.splice and not self.cfg.fixed_horizon and self.most > c.action_horizon
        auto = bool(getattr(policy, "continues_plans", False))
        self.anchor_on_plan = self.cfg.anchor == "plan" or (self.cfg.anchor == "auto" and (auto or self.cfg.prefix))
        self.inference = Inference(
            policy,
            self.cfg.steps,
            self.cfg.seed,
            threaded=self.realtime and not self.cfg.sync,
            on_ready=self._plan_chunk if self.splice else None,
            horizon=self.most if self.extend else None,
        )
        self.schedule = ChunkSchedule(self.period, self.cfg.ensemble)
        self.window: deque[Observed] = deque(maxlen=self.obs_horizon)
        self.states: deque[RobotState] = deque(maxlen=4)
        self.stats = RunnerStats()
        self.paused = False
        self._gripper = math.nan
        self._hold = np.zeros(c.action_dim)
        self._hold[GRIPPER_INDEX] = -1.0
        self._last_tick: float | None = None
        self._submitted: float | None = None
        self.ready_chunks: list[Chunk] = []  # chunks that arrived this tick (for the log)

    # ------------------------------------------------------------------ observation
    def observe(self) -> Observed:
        """The newest frame (refused when stale) and the proprioception measured at its capture stamp."""
        try:
            frame = self.camera.read(timeout=self.cfg.camera_timeout)
        except CameraError as e:
            raise RunStopped(f"camera stalled: {e}") from e
        state = self.robot.read_state()
        age = state.stamp - frame.stamp
        if age > self.cfg.camera_timeout:
            raise RunStopped(
                f"camera stalled: the newest frame is {age:.2f} s old (limit {self.cfg.camera_timeout:.2f} s)"
            )
        if self.frame_size and frame.image.shape[:2] != self.frame_size:
            raise ConfigError(
                f"the camera gives {frame.image.shape[1]}x{frame.image.shape[0]} frames but the policy was trained on "
                f"{self.frame_size[1]}x{self.frame_size[0]}: open the camera at that size"
            )
        if math.isfinite(state.gripper):
            self._gripper = state.gripper
        self.states.append(state)
        p = proprio_at(self.states, frame.stamp, self._gripper)
        # On the simulated clock the physics stands still between the frame and this read: the state is the frame's.
        sim = self.state_source() if self.state_source is not None else None
        view = live_view(frame.image, self.image_size)
        return Observed(view, frame.stamp, p, frame, state, sim, self.loop.target_position)

    # ------------------------------------------------------------------ one tick
    def lead(self) -> int:
        """Slots of lead the next inference gets: from the charged latency (simulated) or the measured p90; none in
        sync mode (a chunk runs out, then the next is computed)."""
        if self.cfg.sync:
            return 0
        if not self.realtime:
            charge = self.cfg.sim_latency
            if charge == "pause":
                est = 0.0
            elif charge == "measured":
                est = float(np.percentile(self.stats.latencies, 90)) if self.stats.latencies else 0.0
            else:
                est = float(charge)
        else:
            est = float(np.percentile(self.stats.latencies, 90)) if self.stats.latencies else self.period
        return lead_slots(est, self.period, self.margin)

    def warm_up(self) -> float:
        """One inference on the current view before the episode starts (first calls are slow); its wall seconds."""
        obs = self.observe()
        window = [obs] * self.obs_horizon
        _, _, seconds = self.inference.compute(window)
        self.inference.features.clear()
        self.inference.latencies.clear()
        return seconds

    def tick(self) -> TickResult:
        """Observe, take in arrived chunks, start the next inference when due, and command the action due now."""
        now = self.robot.clock.now()
        if self._last_tick is not None:
            self.stats.periods.append(now - self._last_tick)
        self._last_tick = now
        obs = self.observe()
        self.window.append(obs)
        while len(self.window) < self.obs_horizon:  # the first observation fills the window, as in training
            self.window.appendleft(obs)
        self._take(self.inference.collect(now), now)
        if self.paused:
            return TickResult(obs, self._held_action(), None, None)
        if self.splice:
            return self._splice_tick(now, obs)
        if not self.inference.busy and self.schedule.remaining(now) <= self.lead():
            self._submitted = now
            if self.realtime and self.cfg.sync:  # inline; the chunk starts whole when it is done (debugging)
                self.inference.submit(list(self.window), self.robot.clock, "pause")
                now = self.robot.clock.now()
                chunks = self.inference.collect(now)
                for c in chunks:
                    c.stamp = c.ready
                self._take(chunks, now)
            else:
                # Simulated sync: the charged latency passes with the arm holding (it is what sync costs).
                self.inference.submit(list(self.window), self.robot.clock, self.cfg.sim_latency)
                self._take(self.inference.collect(now), now)
        due = self.schedule.due(now)
        if due is None:
            self._check_age(now, None)
            return TickResult(obs, self._held_action(), None, None)
        action, chunk, slot = due
        self._check_age(now, chunk)
        self.stats.ages.append(now - chunk.stamp)
        if not self.cfg.shadow:  # a chunk's first action carries its frame's stamp to the servo cycle that sends it
            self.loop.command(action, tag=chunk.stamp if len(chunk.executed) == 1 else None)
        self._hold[GRIPPER_INDEX] = action[GRIPPER_INDEX]
        self.stats.ticks += 1
        return TickResult(obs, np.asarray(action, float), chunk, slot)

    def _take(self, chunks: list[Chunk], now: float) -> None:
        for c in chunks:
            if self.splice:  # the loop has the plan already; the chunk is kept for the log and the figures
                c.index = len(self._chunks)
                if c.plan is not None:
                    self._chunks[id(c.plan)] = c
                    c.actions = c.plan.actions  # what the plan runs (a longer chunk was asked for: plan_length)
            else:
                c.index = self.schedule.stats.chunks
                if self.cfg.sync:  # whole: its first slot is the tick that takes it, none passed while it was computed
                    c.start = now
                self.schedule.add(c, now)
            self.stats.latencies.append(c.latency)
            self.ready_chunks.append(c)

    # ------------------------------------------------------------------ the splice execution
    def _plan_chunk(self, actions: np.ndarray, stamp: float, ready: float, epoch: int) -> Plan | None:
        """A computed chunk -> its plan, queued in the loop to take over at `ready` (Inference's on_ready: the
        inference thread on a wall clock). On a wall clock the next servo cycle anchors it and builds its TCP side
        (ControlLoop.hand_over), so it steers the first cycle after its arrival, bridged until this thread's IK is
        installed; on a simulated clock it is built here, then queued."""
        # The loop's generation first, the epoch second: pause() and stop_arm() bump the epoch before the hold bumps
        # the generation, so a pause anywhere during this either fails the epoch check or gets the plan refused.
        generation = self.loop.generation
        if epoch != self.inference.epoch:  # computed across a pause or a stop: discarded
            return None
        if self.inference.threaded and not self.cfg.shadow:
            h = self.loop.hand_over(lambda: self._begin_plan(actions, stamp, ready, epoch), generation, ready)
            plan = self.loop.wait_planned(h)
            with self._newest_lock:  # (a pause meanwhile forgot the plans: _forget under the same lock)
                if h.accepted and epoch == self.inference.epoch:
                    self._newest = plan
        else:
            plan = self._begin_plan(actions, stamp, ready, epoch)
            if plan is not None and (self.cfg.shadow or self.loop.splice(plan, ready, generation)):
                self._newest = plan
        if plan is not None and plan.joints is None:
            try:
                solution = self.builder.solve(plan)
            except BaseException:  # not left steering on its bridge: the arm holds, the error stops the run
                self.loop.hold()
                raise
            self.loop.install(plan, solution)
        return plan

    def _begin_plan(self, actions: np.ndarray, stamp: float, ready: float, epoch: int) -> Plan | None:
        """The plan's anchor and TCP side (no IK). A continuing chunk's waypoints are anchored at its stamp (on the
        commanded reference or the newest plan: RunnerConfig.anchor; the slots run while it was computed are the
        plan before's); the first after a start or a pause starts when it arrives, from where the arm holds (none of
        its motion has happened yet)."""
        if epoch != self.inference.epoch:
            return None
        first = self._newest is None
        start = max(stamp, ready) if first else stamp
        arm_q = self.loop.commanded_q
        arm_tcp = self.builder.tcp_kin.fk(arm_q)[0]
        # A chunk that continues the newest plan (an oracle resuming its own plan, a chunk sampled with that plan's
        # actions as its prefix) starts from that plan itself, not from the fade into it: captured as the plan
        # before takes over (at its arrival, when a plan covers twice the delay) the commanded reference is still the
        # plan before that one (the expert's memory and its anchor were 23 mm apart at take-overs, 4 of 60 episodes
        # oscillating at 300 ms). A learned policy's own deltas start from that commanded reference (cfg.anchor).
        ref = None if first else self.loop.reference(start, settled=self.anchor_on_plan)
        if ref is not None:  # no wind-up: a reference the arm has fallen behind is left for where the arm is
            now = self.loop.reference(self.robot.clock.now())
            lead = float(np.linalg.norm(now[2] - arm_tcp)) if now is not None else 0.0
            if lead > self.loop.cfg.safety.max_lead:
                self.loop.safety.note("lead_cap", f"the reference ran {1000 * lead:.0f} mm ahead of the arm")
                ref, start = None, ready
        if ref is None:
            q, v, tcp = arm_q, (np.zeros(6) if first else self.loop.commanded_v), None
        else:
            q, v, tcp = ref
        # A chunk later than predicted covers its own delay too (the next one is likely as late).
        late = 0 if first else math.ceil((ready - stamp) / self.period - 1e-6)
        kept = actions[: self.plan_length(max(self._predicted, late))]
        plan = self.builder.begin(kept, start, self.period, q, v, tcp, ready, stamp)
        plan.predicted_delay = self._predicted
        plan.arm_tcp = arm_tcp
        self.plans.append(plan)
        return plan

    def plan_length(self, delay: int) -> int:
        """Actions a plan takes from a chunk that arrives `delay` slots after its capture (the lead: the predicted
        latency in slots, plus the wall clock's margin): the action horizon, or with one inference at a time as many
        as cover twice the delay, within what the policy predicts. A chunk arrives about every `delay` slots and its
        first `delay` have begun by then, so a shorter one leaves the arm without new motion part of the time
        (measured: 4 actions at 300 ms starved the state policy two thirds of the time and cost 35 points of success
        against 0 ms; 8 did not starve it)."""
        base = self.policy.config.action_horizon
        return min(self.most, max(base, 2 * delay)) if self.extend else base

    def _warn_short_chunks(self, delay: int) -> None:
        """Once per runner (an episode): plans shorter than twice the delay (--fixed-horizon, or a policy that
        predicts too few)."""
        n = self.plan_length(delay)
        if self._warned_short or 2 * delay <= n:
            return
        self._warned_short = True
        hint = (
            f"without --fixed-horizon a plan takes up to {min(2 * delay, self.most)}"
            if self.cfg.fixed_horizon and self.most > n
            else f"this policy predicts at most {self.most}: a longer pred_horizon or a faster chunk keeps it moving"
        )
        log.warning(
            "chunks of %d actions at a delay of %d slots (%.0f ms): a chunk arrives every %d slots and brings about "
            "%d of new motion, so the arm waits the rest; %s",
            n, delay, 1000 * delay * self.period, delay, max(n - delay, 0), hint,
        )  # fmt: skip

    def _splice_tick(self, now: float, obs: Observed) -> TickResult:
        """Observe and start inference when due; the loop executes the plans between ticks. The tick reports the
        action whose slot holds now (for the log)."""
        newest = self._newest
        remaining = 0 if newest is None else max(0, newest.reachable - max(newest.slot(now), 0))
        if not self.inference.busy and remaining <= self.lead():
            self._submitted = now
            self._predicted = self.lead()
            self._warn_short_chunks(self._predicted)
            prefix = self._committed(self.window[-1].stamp, self._predicted) if self.cfg.prefix else None
            self.inference.submit(list(self.window), self.robot.clock, self.cfg.sim_latency, prefix)
            self._take(self.inference.collect(now), now)
        plan = newest if self.cfg.shadow else self.loop.plan
        if plan is None:
            self._check_age(now, None)
            return TickResult(obs, self._held_action(), None, None)
        self._expire(now - plan.stamp)
        slot = plan.slot(now)
        if not 0 <= slot < plan.reachable:
            return TickResult(obs, self._held_action(), self._chunks.get(id(plan)), None)
        action = np.asarray(plan.actions[slot], float)
        self._hold[GRIPPER_INDEX] = action[GRIPPER_INDEX]
        self.stats.ages.append(now - plan.stamp)
        self.stats.ticks += 1
        return TickResult(obs, action, self._chunks.get(id(plan)), slot)

    def _committed(self, stamp: float, delay: int) -> tuple[np.ndarray, np.ndarray] | None:
        """What the newest plan commands for the next chunk's slots (from `stamp` on): actions (K, A) and weights
        (K,): 1 for the `delay` slots the arm runs while the chunk is computed, then decaying to 0 over the rest of the
        plan's overlap (Real-Time Chunking's soft mask, c (e^c - 1) / (e - 1)), or 0 there with the hard mask. None
        without a plan to continue."""
        old = self._newest
        if old is None:
            return None
        c = self.policy.config
        most = c.pred_horizon - c.obs_horizon + 1
        rows = []
        for j in range(most):
            i = old.slot(stamp + j * self.period)
            if not 0 <= i < len(old.actions):
                break
            rows.append(old.actions[i])
        if not rows:
            return None
        k = len(rows)
        j = np.arange(k, dtype=float)
        soft = (k - j) / max(1.0, k - delay + 1.0)
        tail = soft * np.expm1(soft) / math.expm1(1.0) if self.cfg.prefix_mask == "soft" else np.zeros(k)
        w = np.where(j < delay, 1.0, tail)
        return np.stack(rows), np.clip(w, 0.0, 1.0).astype(np.float32)

    def execution_stats(self) -> dict[str, Any]:
        """What the execution did this episode: the slot scheme's counts, or per plan (frozen, late, executed,
        superseded; arrival to the cycle that took it; the plans' disagreement there) and starved servo time."""
        if not self.splice:
            s = self.schedule.stats
            return {"execution": "slots", "chunks": s.chunks, "executed": s.executed, "dropped": s.dropped,
                    "superseded": s.superseded, "starved": s.starved}  # fmt: skip
        plans = self.plans
        took = [p for p in plans if p.spliced is not None]
        kinds = ("frozen", "late", "executed", "superseded", "refused")
        total = {k: sum(getattr(p.count, k) for p in plans) for k in kinds}
        wait = [max(0.0, p.spliced - p.ready) for p in took]  # >= 0 but for the clock's rounding
        delay = [(p.spliced - p.stamp) / self.period for p in took]
        return {
            "execution": "splice",
            "anchor": "plan" if self.anchor_on_plan else "commanded",  # what auto resolved to
            "chunks": len(plans),
            **total,
            # 0 once the episode is over (shadow mode builds plans that never steer nor count)
            "unaccounted": sum(p.slots for p in plans) - sum(total.values()),
            "starved_s": self.loop.starved_s - self._starved0,
            "arrival_to_cycle_ms": _percentiles(wait),
            # the two parts of it: solving the waypoints (the inference thread), then waiting for the next cycle
            "build_ms": _percentiles([p.queued - p.ready for p in took]),
            "queued_to_cycle_ms": _percentiles([p.spliced - p.queued for p in took]),
            "delay_slots": {"predicted": [p.predicted_delay for p in took], "actual": delay},
            "mismatch_mm": _percentiles([p.mismatch for p in took if p.mismatch is not None], scale=1000.0),
            "truncated": sum(p.truncated is not None for p in plans),
        }

    def _held_action(self) -> np.ndarray:
        a = self._hold.copy()
        a[:GRIPPER_INDEX] = 0.0
        return a

    def _check_age(self, now: float, chunk: Chunk | None) -> None:
        newest = self.schedule.newest
        if chunk is not None:
            age = now - chunk.stamp
        elif newest is not None:
            age = now - newest.stamp
        elif self._submitted is not None:  # the first chunk of the episode is still being computed
            age = now - self._submitted
        else:
            return
        self._expire(age)

    def _expire(self, age: float) -> None:
        """Stop the run when the action in force comes from an observation older than max_chunk_age."""
        if age > self.cfg.max_chunk_age + 1e-9:
            raise RunStopped(
                f"expired chunk: the newest action is from an observation {age:.2f} s old (limit "
                f"{self.cfg.max_chunk_age:.2f} s); inference is too slow for this policy rate"
            )

    # ------------------------------------------------------------------ control
    def pause(self) -> None:
        """Hold the arm and forget the chunks, those in flight too; resume() starts from a fresh observation."""
        self.paused = True
        self._forget()  # before the hold: see _plan_chunk
        self.loop.hold()

    def resume(self) -> None:
        """Continue after pause(): the next tick starts a fresh inference (once any discarded one has ended)."""
        self._forget()
        self.paused = False

    def _forget(self) -> None:
        with self._newest_lock:
            self.inference.epoch += 1
            self._newest = None
        self.schedule = ChunkSchedule(self.period, self.cfg.ensemble)
        self._submitted = None

    def stop_arm(self, timeout: float = 3.0) -> None:
        """Decelerate within the loop's limits and hold; waits (on the robot's clock) until the arm is at rest."""
        try:
            self.inference.epoch += 1  # a chunk still being computed must not steer the arm once it is stopped
            self.loop.hold()
            end = self.robot.clock.now() + timeout
            while not self.loop.at_rest and self.robot.clock.now() < end:
                self.loop.wait(0.02)
        except FameError as e:  # the loop itself failed: the robot is stopped by its own error path
            log.error("holding after a stop: %s", e)

    def close(self) -> None:
        """End the inference thread."""
        self.inference.close()
