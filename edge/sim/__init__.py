"""The synthetic forest simulator: scene, trajectory, VLP-16, GNSS, IMU and camera streams.

``edge.sim.run.simulate(out_dir, SimConfig(...))`` writes a recording (as if recorded live),
truth.csv and rig.toml; ``edge simulate`` is its command line. Modules, one job each: ``forest``
(the scene's dataclasses) and ``scene`` (generating a forest), ``trajectory`` (the vehicle),
``intersect``, ``raycast`` and ``lidar`` (the VLP-16), ``gnss``, ``imu``, ``camerafeed`` (placing
and driving ``camera``'s renderer, whose parts live in ``render/``), ``labels``, ``truth``,
``surfaces`` (distance to the true surfaces, for checks), ``seeding`` (the random streams),
``rigdefaults``, ``bench``.
"""
