"""The operator console's 3D scene (viser): what it draws, how it is driven, and who may act in it.

- :mod:`~backend.scene.server`: :class:`ConsoleScene`, the viser server and its update thread;
- :mod:`~backend.scene.build`, :mod:`~backend.scene.inputs`, :mod:`~backend.scene.plan_animation`,
  :mod:`~backend.scene.cameras`, :mod:`~backend.scene.replay`: the parts of :class:`ConsoleScene`
  (the one-time build, the clients' gestures and their admission, the plan and the trace, the
  camera presets, a console's replay drawn for its own views only);
- :mod:`~backend.scene.geometry` (meshes, colours, line segments) and :mod:`~backend.scene.bodies`
  (the arm as batched meshes): what is drawn;
- :mod:`~backend.scene.sessions`: :class:`SceneSessions`, the per-console capabilities that
  decide which viser clients may act (bound to the control lease).
"""

from backend.scene.server import ConsoleScene
from backend.scene.sessions import SceneSession, SceneSessions

__all__ = ["ConsoleScene", "SceneSession", "SceneSessions"]
