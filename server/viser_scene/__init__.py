"""The viser 3D scene of the boom: geometry, nodes, GUI panel and the replay/live controller.

:class:`SceneController` is started in the app's lifespan (setting ``PROGVALVE_SCENE``) and
reached from the browser through :mod:`progvalve_server.routers.viser_proxy`. The geometry and the
timeline are plain Python (:mod:`progvalve_server.viser_scene.geometry`, :mod:`~.timeline`).
"""

from progvalve_server.viser_scene.controller import SceneController

__all__ = ["SceneController"]
