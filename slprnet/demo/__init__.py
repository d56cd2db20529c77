"""The simulated UR5 bin-picking demo: a client of the pose service, through the SDK only.

Conventions for the whole package: metres, radians (degrees in reports), seconds; the world frame is the
bin's (origin at the centre of the bin floor's top face, z up); poses are 4x4 ``T_world_frame``; the
camera is the scene generator's (OpenCV optical frame) and the service's poses are ``T_camera_object``.

Modules (import them directly; this package imports nothing heavy):

- :mod:`~slprnet.demo.robot_model` — UR5e + tool extension + Robotiq 2F-85 URDF, names, limits, loading
- :mod:`~slprnet.demo.robot` — the robot in the physics client: motors, gripper, state
- :mod:`~slprnet.demo.kinematics` — the kinematics client: IK, collision queries, obstacles
- :mod:`~slprnet.demo.world` — the cell: bin filled by the generator's physics, camera, pedestal, tote
- :mod:`~slprnet.demo.grasping` — grasp candidates from catalog hints and symmetry, finger clearance
- :mod:`~slprnet.demo.planning` — OMPL RRTConnect in joint space, straight tool motions
- :mod:`~slprnet.demo.gripper` — the 2F-85's opening over its stroke, measured on the kinematic model
- :mod:`~slprnet.demo.pick_types` — a pick's parameters, observed parts, plan and outcome
- :mod:`~slprnet.demo.pick_planning` — target and grasp choice and every motion, before the robot moves
- :mod:`~slprnet.demo.picking` — the picker: plans (above), executes, stirs a stuck pile
- :mod:`~slprnet.demo.perception` — the pose sources: the service through the SDK, or the simulation
- :mod:`~slprnet.demo.episode` — the loop, pose errors, report and pictures
- :mod:`~slprnet.demo.draw` — camera view with poses, strips, GIF
- :mod:`~slprnet.demo.service` — ``slprnet serve`` as a child process for the demo

Needs the ``sim`` extra (pybullet, airo-models, OMPL) and the SDK (``clients/``).
"""
