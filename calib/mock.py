"""The calibration board and a wrist camera in the mock's scene, and the scene's true poses to check calibrations by.

The board's face is a texture the kit renders from its BoardSpec (`BoardSpec.image`), on a thin box: on the gripper
(eye-to-hand, the paper's fixed camera), flat on the table (eye-in-hand, the wrist camera) or on a free body the
intrinsics capture moves around in front of the camera as a person would.
"""

from __future__ import annotations

import mujoco
import numpy as np

from calib.board import BoardSpec
from deploy.model import TCP_OFFSET
from deploy.robot import MockConfig, MockRobot
from deploy.scene import load_scene
from fame.errors import ConfigError
from fame.geometry import axis_angle_matrix, quat_wxyz

MOUNTS = ("gripper", "table", "free")
BOARD_BODY = "calib_board"
BOARD_GEOM = "calib_board"
WRIST_CAMERA = "wrist"
PX_PER_MM = 8.0  # texture resolution: finer than any view of it, so the renderer's filtering sets the sharpness
THICKNESS = 0.003  # m, a board on 3 mm plate
BACKING_MM = 12.0  # white border around the squares (part of the texture), as on the printed page
# The board on the gripper, in the TCP frame (board axes: x along the columns, y down the rows, z into the board):
# 55 mm to the side of the tool axis, its face looking along the tool's +x, its centre 100 mm above the TCP, its top
# edge towards the flange (upright when the tool points down).
GRIPPER_MOUNT = (np.array([0.055, 0.0, -0.10]), np.column_stack([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]]))
# Flat on the table, face up, clear of the workpieces' and the drawer's home places.
TABLE_MOUNT = (np.array([0.54, 0.03, THICKNESS / 2]), np.diag([1.0, -1.0, -1.0]))
# A wrist camera on the gripper (eye-in-hand): 75 mm beside the tool axis, 110 mm above the TCP, looking at the
# point 150 mm beyond the TCP, with a wider lens than the fixed camera (as wrist cameras have).
WRIST_POSITION = np.array([0.075, 0.0, -0.11])
WRIST_LOOK_AT = np.array([0.0, 0.0, 0.15])
WRIST_FOVY = 58.0
# Where the gripper-mounted board faces the fixed camera best (the mock's start pose for eye-to-hand): above the
# table's front half, the board turned towards the camera.
EYE_TO_HAND_START = np.array([0.45, -0.12, 0.30])
EYE_IN_HAND_START = np.array([0.50, 0.03, 0.33])


def _look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """A MuJoCo camera's rotation (3, 3) (columns x right, y up, z back) at `position` looking at `target`."""
    back = position - target
    back = back / np.linalg.norm(back)
    right = np.cross(up, back)
    right /= np.linalg.norm(right)
    return np.column_stack([right, np.cross(back, right), back])


def _geom_frame(rotation: np.ndarray) -> np.ndarray:
    """The box geom's rotation for a board frame `rotation`: the texture's face is the box's +z face, its image x
    along the box's x and its image top towards the box's +y, so the board frame is the box's (x, -y, -z)."""
    return rotation @ np.diag([1.0, -1.0, -1.0])


def add_board(spec: mujoco.MjSpec, board: BoardSpec, mount: str) -> None:
    """Attach the board to the scene: on the gripper, on the table, or on a free body (intrinsics)."""
    if mount not in MOUNTS:
        raise ConfigError(f"board mount {mount!r}: use one of {', '.join(MOUNTS)}")
    margin = round(BACKING_MM * PX_PER_MM)  # the white border is part of the texture: one face, no z-fighting
    image = np.pad(board.image(PX_PER_MM), margin, constant_values=255)
    texture = spec.add_texture(name=BOARD_GEOM, type=mujoco.mjtTexture.mjTEXTURE_2D, width=image.shape[1],
                               height=image.shape[0], nchannel=3)  # fmt: skip
    texture.data = np.ascontiguousarray(np.repeat(image[:, :, None], 3, axis=2)).tobytes()
    material = spec.add_material(name=BOARD_GEOM, specular=0.0, shininess=0.0)
    roles = list(material.textures)
    roles[mujoco.mjtTextureRole.mjTEXROLE_RGB] = BOARD_GEOM
    material.textures = roles
    w, h = board.size_m
    # The board frame's origin is the top-left corner; place the box by its centre.
    if mount == "gripper":
        parent = spec.body("gripper")
        offset, rot = GRIPPER_MOUNT
        centre_tcp = offset  # the board's centre in the TCP frame
        pos = centre_tcp + np.array([0.0, 0.0, TCP_OFFSET])  # the TCP sits TCP_OFFSET along the gripper body's z
    elif mount == "table":
        parent = spec.worldbody
        pos, rot = TABLE_MOUNT
    else:
        parent = spec.worldbody.add_body(name=BOARD_BODY, mocap=True, pos=[0.5, 0.0, 0.3])
        pos, rot = np.zeros(3), np.diag([1.0, -1.0, -1.0])  # the body frame is the box's (place_free_board)
    geom_rot = _geom_frame(rot)
    quat = quat_wxyz(geom_rot).tolist()
    # Geoms straight on the parent body (a massless child body would not compile); seen, never touched, no mass:
    # the physics is exactly as without the board.
    visual = {"contype": 0, "conaffinity": 0, "group": 2, "density": 0.0}
    m = BACKING_MM / 1000
    parent.add_geom(name=BOARD_GEOM, type=mujoco.mjtGeom.mjGEOM_BOX, size=[w / 2 + m, h / 2 + m, THICKNESS / 2],
                    pos=pos.tolist(), quat=quat, material=BOARD_GEOM, **visual)  # fmt: skip


def add_wrist_camera(spec: mujoco.MjSpec) -> None:
    """A camera on the gripper (eye-in-hand), looking past the TCP."""
    rot = _look_at(WRIST_POSITION, WRIST_LOOK_AT, np.array([1.0, 0.0, 0.0]))
    spec.body("gripper").add_camera(name=WRIST_CAMERA, pos=(WRIST_POSITION + np.array([0.0, 0.0, TCP_OFFSET])).tolist(),
                                    quat=quat_wxyz(rot).tolist(), fovy=WRIST_FOVY)  # fmt: skip


def calibration_robot(board: BoardSpec, mount: str, realtime: bool = False) -> MockRobot:
    """The mock xArm6 with the board mounted (gripper | table | free) and the wrist camera; simulated time unless
    `realtime`."""

    def edit(spec: mujoco.MjSpec) -> None:
        add_board(spec, board, mount)
        add_wrist_camera(spec)

    return MockRobot(MockConfig(realtime=realtime), model=load_scene(edit=edit))


def has_board(robot: MockRobot) -> bool:
    """Whether a mock's scene carries the calibration board."""
    return mujoco.mj_name2id(robot.model, mujoco.mjtObj.mjOBJ_GEOM, BOARD_GEOM) >= 0


# ---------------------------------------------------------------------------------------------------- truth
def _body_pose(data: mujoco.MjData, body: int) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = data.xmat[body].reshape(3, 3)
    t[:3, 3] = data.xpos[body]
    return t


def true_camera_to_base(robot: MockRobot, camera: str) -> np.ndarray:
    """The camera's pose in the robot base frame (4, 4), OpenCV axes (x right, y down, z forward)."""
    m, d = robot.model, robot.data
    with robot.lock:
        mujoco.mj_kinematics(m, d)
        cam = m.camera(camera).id
        world_cam = np.eye(4)
        world_cam[:3, :3] = d.cam_xmat[cam].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        world_cam[:3, 3] = d.cam_xpos[cam]
        base = _body_pose(d, m.body("link_base").id)
    return np.linalg.inv(base) @ world_cam


def true_board_pose(robot: MockRobot) -> np.ndarray:
    """The board frame's pose (4, 4) in the robot base frame."""
    m, d = robot.model, robot.data
    with robot.lock:
        mujoco.mj_kinematics(m, d)
        g = m.geom(BOARD_GEOM).id
        geom = np.eye(4)
        geom[:3, :3] = d.geom_xmat[g].reshape(3, 3)
        geom[:3, 3] = d.geom_xpos[g]
        base = _body_pose(d, m.body("link_base").id)
        size = m.geom_size[g]
    board_in_geom = np.eye(4)
    board_in_geom[:3, :3] = np.diag([1.0, -1.0, -1.0])
    m = BACKING_MM / 1000
    board_in_geom[:3, 3] = [-size[0] + m, size[1] - m, size[2]]  # the squares' top-left corner, on the face
    return np.linalg.inv(base) @ geom @ board_in_geom


def place_free_board(robot: MockRobot, pose_in_world: np.ndarray) -> None:
    """Put the free board (mount 'free') with its centre at a world pose (4, 4) in board axes (x along the columns,
    y down the rows, z into the board)."""
    m, d = robot.model, robot.data
    body = m.body(BOARD_BODY)
    mocap = int(m.body_mocapid[body.id])
    with robot.lock:
        d.mocap_pos[mocap] = pose_in_world[:3, 3]
        d.mocap_quat[mocap] = quat_wxyz(pose_in_world[:3, :3] @ np.diag([1.0, -1.0, -1.0]))
        mujoco.mj_kinematics(m, d)


class BoardWaver:
    """Stands in for a person showing the free board (mount 'free') to a camera for intrinsics: before every frame it
    puts the board somewhere else in view, at 0.45..0.9 m, tilted up to `max_tilt_deg`, turned any way."""

    def __init__(self, robot: MockRobot, camera: str, seed: int = 0, max_tilt_deg: float = 40.0) -> None:
        self.robot = robot
        self.camera = camera
        self.rng = np.random.default_rng(seed)
        self.max_tilt = np.radians(max_tilt_deg)

    def __call__(self) -> None:
        """Move the board to its next place."""
        m = self.robot.model
        cam = true_camera_to_base(self.robot, self.camera)  # OpenCV axes; the base is the world here
        fovy = np.radians(m.cam_fovy[m.camera(self.camera).id])
        u, v = self.rng.uniform(-0.8, 0.8, 2)  # where in the image (of the half-width) the board's centre goes
        ray = np.array([u * np.tan(fovy / 2) * 4 / 3, v * np.tan(fovy / 2), 1.0])
        centre = ray / np.linalg.norm(ray) * self.rng.uniform(0.45, 0.9)
        axis = np.array([*self.rng.normal(size=2), 0.0])
        tilt = axis_angle_matrix(axis / np.linalg.norm(axis), self.rng.uniform(0, self.max_tilt))
        roll = axis_angle_matrix(np.array([0.0, 0.0, 1.0]), self.rng.uniform(-np.pi, np.pi))
        pose = np.eye(4)
        pose[:3, :3] = tilt @ roll  # in the camera frame: z into the board, i.e. away from the camera
        pose[:3, 3] = centre
        place_free_board(self.robot, cam @ pose)
