"""Synthetic bin-picking scenes: camera, bin, physics drop, depth rendering, noise, labels, shards, Siléane.

Conventions for the whole package: metres and radians; camera frame OpenCV optical (x right, y down,
z forward); poses ``T_camera_object`` (``p_camera = R @ p_object + t``), the object frame being the
catalog mesh frame (its inertial frame); world frame = the bin's (floor centre, z up); class ``0`` =
background (bin floor and walls), ``1..C`` = the dataset's objects in order; instance ``-1`` = background.

Modules (import them directly; this package imports nothing heavy):

- :mod:`~slprnet.scenes.camera` — the Kinect-v2-like default camera and its look-down pose (the camera
  model itself is :mod:`slprnet.geometry.camera`)
- :mod:`~slprnet.scenes.container` — the bin as five boxes
- :mod:`~slprnet.scenes.scene_object` — mesh + collision hull + size + symmetry of one part
- :mod:`~slprnet.scenes.physics` — pybullet drop until rest, escape / explosion handling
- :mod:`~slprnet.scenes.render` — Open3D ray casting of depth and instance labels, occlusion
- :mod:`~slprnet.scenes.noise` — range-dependent depth noise and dropouts
- :mod:`~slprnet.scenes.labels` — resampling and per-point class / instance / visibility
- :mod:`~slprnet.scenes.generator` — scenes, presets, datasets over worker processes
- :mod:`~slprnet.scenes.shard` — shard format v1: ``load_dataset``, ``Scene``, ``split_seed``
- :mod:`~slprnet.scenes.shard_writer` — the shard writer (``SceneWriter``, atomic files)
- :mod:`~slprnet.scenes.stats` — dataset statistics (``slprnet data inspect``)
- :mod:`~slprnet.scenes.sileane` — Siléane layout and export
- :mod:`~slprnet.scenes.sileane_import` — Siléane folders read back as scenes
"""
