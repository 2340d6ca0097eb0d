"""The mock tabletop: a simulated robot, its scene and renderer, a scripted expert, scoring and the recorder.

Nothing here drives a real arm. ``oasis-robot run --robot mock`` and ``oasis-robot record`` use it; training
(server side) uses it to record demonstrations and to evaluate a policy in closed loop.

- :mod:`~oasis_client.sim.scene`: blocks, task families, instructions and success checks
- :mod:`~oasis_client.sim.render`: camera images of a scene
- :mod:`~oasis_client.sim.expert`: the scripted expert that solves a task
- :mod:`~oasis_client.sim.robot`: :class:`MockRobot`, the ``Robot`` adapter over all of it
- :mod:`~oasis_client.sim.scoring`: which episodes a run poses, the two baselines, the per-task table
- :mod:`~oasis_client.sim.demonstrations`: scripted-expert demonstrations (``oasis-robot record``), written by
  :mod:`~oasis_client.lerobot_writer`
"""
