"""Dashboard panels about the view: the scene's layers (folder "Layers") and the camera
presets (folder "View").

* :class:`LayersPanel`: one checkbox per layer of ``scene.layers`` (every layer registered
  when the panel is built: the scene's own, and e.g. the CT slice layer's). The scene is shared
  by every browser, so a toggle shows or hides the layer for all of them, like the rest of the
  dashboard.
* :class:`ViewPanel`: one button per camera preset (``scene.camera_preset``): overview,
  puncture site, along the needle. A preset moves the camera of the browser that clicked it
  (a camera is per browser); without a client (a server-side call) every browser's.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING, Any

from ppsr_core.errors import PPSRError

if TYPE_CHECKING:
    import viser

    from .scene import SupervisionScene

__all__ = ["LayersPanel", "ViewPanel"]

_log = logging.getLogger(__name__)


class LayersPanel:
    """Checkboxes that switch the scene's layers on and off (folder "Layers").

    Args:
        server: The Viser server.
        scene: The :class:`~server.viewer.scene.SupervisionScene` (its ``layers``).
        folder: Folder title.
    """

    def __init__(
        self, server: viser.ViserServer, scene: SupervisionScene, *, folder: str = "Layers"
    ) -> None:
        self._scene = scene
        #: Layer name -> its checkbox.
        self.checkboxes: dict[str, Any] = {}
        with server.gui.add_folder(folder, expand_by_default=False):
            for name in scene.layers.names:
                box = server.gui.add_checkbox(
                    name, scene.layers.is_on(name), hint=f"Show or hide: {name}"
                )
                box.on_update(self._make_callback(name))
                self.checkboxes[name] = box

    def _make_callback(self, name: str) -> Any:
        def on_update(event: Any) -> None:
            if event.client_id is None:  # assigned by the server
                return
            self._scene.set_layer(name, bool(self.checkboxes[name].value))

        return on_update


class ViewPanel:
    """Camera preset buttons (folder "View").

    Args:
        server: The Viser server.
        scene: The :class:`~server.viewer.scene.SupervisionScene` (its ``camera_preset``).
        folder: Folder title.
    """

    def __init__(
        self, server: viser.ViserServer, scene: SupervisionScene, *, folder: str = "View"
    ) -> None:
        from .scene import CAMERA_PRESETS

        self._server = server
        self._scene = scene
        #: Preset name -> its button.
        self.buttons: dict[str, Any] = {}
        with server.gui.add_folder(folder):
            for name in CAMERA_PRESETS:
                button = server.gui.add_button(name.capitalize(), hint=f"Camera: {name}")
                button.on_click(self._make_callback(name))
                self.buttons[name] = button

    def _make_callback(self, name: str) -> Any:
        def on_click(event: Any) -> None:
            client = getattr(event, "client", None)
            self.apply(name, None if client is None else [client])

        return on_click

    def apply(self, name: str, clients: list[Any] | None = None) -> int:
        """Move the cameras of ``clients`` (default: every connected browser) to preset
        ``name``; returns how many were moved."""
        try:
            position, look_at, up = self._scene.camera_preset(name)
        except PPSRError:
            _log.warning("viewer: camera preset %r refused", name, exc_info=True)
            return 0
        targets = list(self._server.get_clients().values()) if clients is None else clients
        moved = 0
        for client in targets:
            try:
                with client.atomic():
                    client.camera.up_direction = tuple(float(v) for v in up)
                    client.camera.look_at = tuple(float(v) for v in look_at)
                    client.camera.position = tuple(float(v) for v in position)
                moved += 1
            except Exception:  # a browser that just left must not stop the others
                _log.debug("viewer: camera preset for a departed client dropped", exc_info=True)
        return moved
