"""The 3D view of the hand, one room per concern:

- :mod:`~server.view.kinematics`: the drawn hand's geometry (motor angle to joint rotations,
  pads, object squeeze and colour); pure, no viser server.
- :mod:`~server.view.viser_server`: viser's lifecycle (a browser-blocked internal port,
  stop and port check).
- :mod:`~server.view.nodes` and :mod:`~server.view.gui`: the scene's nodes and readouts,
  built once and posed per sample.
- :mod:`~server.view.scene`: :class:`~server.view.scene.HandScene`, which ties them together.
- :mod:`~server.view.feeder`: the thread that feeds the scene from the latest sample.
- :mod:`~server.view.gate`: the public 3D-view port's gate in front of viser.
- :mod:`~server.view.routes`: ``/api/scene`` (live or a replayed trial) and the view's tickets.
- :mod:`~server.view.service`: the app's ``scene`` service that starts and stops the above.

Only ``kinematics``, ``viser_server``, ``nodes``, ``gui``, ``scene``, ``feeder`` and ``gate``
import viser; the app imports ``routes`` and ``service`` without it.
"""
