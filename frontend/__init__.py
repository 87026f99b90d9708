"""Browser views of the reactive-DMP service: a viser scene (default) or a meshcat view.

Both bind in-process to the same ``server.services.Services`` object as the REST API, so a change
made in the browser (an obstacle dragged, a model activated, a training job started) is what the API
reports, and vice versa.

Public surface::

    from frontend import start_scene, SceneHandle
    handle = start_scene(services, settings)   # settings.scene_port (default 8080)
    print(handle.url); ...; handle.stop()

Everything else lives in private modules (``frontend._bridge``, ``frontend.scene``,
``frontend.teleop``, ``frontend.meshcat_view``). World frame, metres and seconds throughout;
quaternions in viser's (w, x, y, z) order (conversions in ``reactive_dmp.frames``).
"""

from .scene import SceneHandle, start_scene

__all__ = ["SceneHandle", "start_scene"]
