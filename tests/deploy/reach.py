"""A reach task for the runner's tests: episodes whose action heads the TCP to a fixed target, and a tiny policy."""

import numpy as np

TARGET = np.array([0.42, -0.06, 0.18])  # m, base frame: reachable from the mock's home pose (0.362, 0, 0.229)
HOME = np.array([0.362, 0.0, 0.229])
GAIN, STEP = 0.3, 0.01  # a P-controller toward the target, at most 1 cm per step (as the kit's actions)


def reach_action(p):
    """The expert's action (4,) at TCP position p: toward TARGET, capped at STEP, gripper open."""
    d = GAIN * (TARGET - p)
    n = np.linalg.norm(d)
    if n > STEP:
        d = d * STEP / n
    return np.array([*d, -1.0])


def write_reach_episodes(folder, episodes=16, steps=30, size=(32, 32), seed=0):
    """Episodes recorded on the mock (simulated clock) through the kit's session and control loop: the arm goes to a
    random start around the target (home among them), then follows reach_action; the frames are the mock camera's."""
    from deploy.camera import MockCamera
    from deploy.factory import make_robot
    from deploy.session import Session, SessionConfig

    rng = np.random.default_rng(seed)
    arm = make_robot("mock", realtime=False)
    with arm, MockCamera(arm, width=size[0], height=size[1]) as cam:
        session = Session(arm, cam, SessionConfig(out=str(folder), task="reach", seed=seed))
        try:
            for _ in range(episodes):
                extra = session.reset_scene()
                session.loop.move_to(TARGET + rng.uniform(-0.1, 0.1, 3))
                for _ in range(200):
                    session.loop.wait(0.02)
                    if session.loop.at_rest:
                        break
                writer, final = session.folder.open(session.meta(extra, "reach"))
                next_t = arm.clock.now()
                for _ in range(steps):
                    frame, state = session.observe()
                    a = reach_action(state.tcp_position)
                    session.loop.command(a)
                    session.write(writer, frame, state, a)
                    next_t = session.pace(next_t + 0.1)
                session.folder.finish(writer, final, success=True)
        finally:
            session.close()
    return folder


def train_reach_policy(root, epochs=100):
    """A tiny policy (random ResNet-18, 28 px, U-Net 16/32, 4 DDIM steps) trained on the reach episodes."""
    from fame.pipeline import run_warmup
    from fame.training import TrainConfig
    from tests.conftest import tiny_policy_config

    data = write_reach_episodes(root / "reach_data")
    cfg = TrainConfig(epochs=epochs, batch_size=64, lr=3e-3, lr_warmup_steps=5, cache_dir=str(root / "cache"),
                      checkpoint_every=epochs, progress=False, resume=False)  # fmt: skip
    run_warmup(tiny_policy_config(camera="realsense"), [data], root / "reach", cfg)
    return root / "reach"
