"""A synthetic driving world with exact ground truth, written in the KITTI odometry layout.

No real dataset can be downloaded here, so sequences are rendered: a textured two-lane road
that follows the camera path, grass and dirt beside it, a sky with clouds and skylines at
infinity, and buildings, trees, poles, signs, fences, hedges and parked cars at many depths.

    poses = generate_motion(200, seed=1)            # or load_pose_file("00.txt", 200)
    renderer = Renderer(World.build(poses, seed=1), 640, 192)
    rgb = renderer.render(poses[0])                 # (192, 640, 3) uint8
    generate_sequence("out", "00", num_frames=200)  # out/sequences/00/image_2/*.png, poses
    generate_log("logs", "05", num_frames=200)      # logs/05.mcap: JPEG frames + pose topic
    generate_sequence("out", "90", num_frames=200, seed=900, world="heldout")

``generate_sequence`` / ``generate_log`` draw each sequence's look (textures, objects, lighting,
weather, sensor, camera mount and lens, driving style) from a world family (:mod:`.randomise`);
``World.build(poses, seed)`` without a look is the original, unrandomised world.

Frames: KITTI camera convention throughout (x right, y down, z forward, metres; poses are
camera-to-world, the first one the identity), 10 Hz.
"""

from core.camera import kitti_intrinsics
from ingest.synth.generate import generate_log, generate_sequence
from ingest.synth.motion import generate_motion, load_pose_file, rebase
from ingest.synth.render import Renderer
from ingest.synth.world import World

__all__ = [
    "Renderer",
    "World",
    "generate_log",
    "generate_motion",
    "generate_sequence",
    "kitti_intrinsics",
    "load_pose_file",
    "rebase",
]
