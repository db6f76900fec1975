"""The synthetic forest simulator: scene, trajectory, VLP-16, GNSS, IMU and camera streams.

``edge.sim.run.simulate(out_dir, SimConfig(...))`` writes a recording (as if recorded live),
truth.csv and rig.toml; ``edge simulate`` is its command line. Modules, one job each: ``scene``
(the forest), ``trajectory`` (the vehicle), ``raycast`` and ``lidar`` (the VLP-16), ``gnss``,
``imu``, ``camerafeed`` (placing and driving ``camera``'s renderer), ``truth``, ``surfaces``
(distance to the true surfaces, for checks), ``seeding`` (the random streams), ``rigdefaults``.
"""
