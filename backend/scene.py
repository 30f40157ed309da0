"""The viser 3D scene server started by the runtime: the console's scene.

It lives in :mod:`backend.console_scene` (robot measured and commanded, cables coloured by
tension, the table, joint frames, tip path waypoints and plans, the executed trace, obstacles,
the teleoperation gizmo); this name is kept for the code that imports ``backend.scene.Scene``.
"""

from backend.console_scene import ConsoleScene as Scene

__all__ = ["Scene"]
