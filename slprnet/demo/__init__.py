"""The simulated UR5 bin-picking demo: a client of the pose service, through the SDK only, with a vacuum
suction tool, a Robotiq 2F-85, or both on a tool changer.

Conventions for the whole package: metres, radians (degrees in reports), seconds; the world frame is the
bin's (origin at the centre of the bin floor's top face, z up); poses are 4x4 ``T_world_frame``; the
camera is the scene generator's (OpenCV optical frame) and the service's poses are ``T_camera_object``.

Modules (import them directly; this package imports nothing heavy):

- :mod:`~slprnet.demo.robot_model` — UR5e + its tool (suction lance or extension + 2F-85) URDF, names, limits
- :mod:`~slprnet.demo.robot` — the robot in the physics client: motors, gripper, state
- :mod:`~slprnet.demo.kinematics` — the kinematics client: IK, collision queries, obstacles
- :mod:`~slprnet.demo.world` — the cell: bin filled by the generator's physics, camera, pedestal, tote,
  the tool changer
- :mod:`~slprnet.demo.collision` — parts' concave collision shapes (V-HACD pieces), cached
- :mod:`~slprnet.demo.planning` — OMPL RRTConnect in joint space, straight tool motions
- :mod:`~slprnet.demo.suction` — the cup: where it seals, when a held part tears off
- :mod:`~slprnet.demo.suction_grasps` — sealing sites of a mesh, candidates through a pose, the tool's sweep
- :mod:`~slprnet.demo.suction_planning` — a suction pick's site and motions
- :mod:`~slprnet.demo.suction_grip` — the vacuum in the physics client: seal, hold, tear-off
- :mod:`~slprnet.demo.grasping` — finger grasp candidates from hints and symmetry, finger clearance
- :mod:`~slprnet.demo.finger_grasps` — antipodal finger grasps of a mesh
- :mod:`~slprnet.demo.finger_planning` — a 2F-85 pick's grasp and motions
- :mod:`~slprnet.demo.gripper` — the 2F-85's opening over its stroke, measured on the kinematic model
- :mod:`~slprnet.demo.pick_types` — a pick's parameters, observed parts, plan and outcome
- :mod:`~slprnet.demo.pick_planning` — what every tool's planner shares: targets, masks, the motions
- :mod:`~slprnet.demo.picking` — the picker: plans, executes, stirs a stuck pile
- :mod:`~slprnet.demo.perception` — the pose sources: the service through the SDK, or the simulation
- :mod:`~slprnet.demo.episode` — the loop, the tool for each pick, recovery (capture again, stir, give up)
- :mod:`~slprnet.demo.episode_report` — pose errors, each pick and each part left, the pictures
- :mod:`~slprnet.demo.draw` — camera view with poses, strips, GIF
- :mod:`~slprnet.demo.service` — ``slprnet serve`` as a child process for the demo

Needs the ``sim`` extra (pybullet, airo-models, OMPL) and the SDK (``clients/``).
"""
