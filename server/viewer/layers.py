"""Scene layers the user can toggle: named groups of scene nodes shown or hidden together.

A node's drawn visibility is its *content* visibility (does it have something to show: a
plan's CT points, a learned path) AND the visibility of every layer it belongs to. The scene
sets content visibility through :meth:`LayerSet.show`; the Layers panel toggles layers through
:meth:`LayerSet.set`. Neither overrides the other: a path hidden by its layer stays hidden when
a new path is drawn, and shows up when the layer is switched back on.

Adding a layer is one call, e.g. the CT slice layer (``server/viewer/ct_layer.py``)::

    scene.layers.add("CT", ("/ppsr/ct_slice",), visible=True)

before the dashboard builds its Layers panel (the panel lists every layer registered by then).
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Mapping
from typing import Any

from ppsr_core.errors import InvalidInputError

__all__ = ["LayerSet"]


class LayerSet:
    """Named layers over the handles of a scene.

    Args:
        handles: Node name -> Viser scene handle (anything with a ``visible`` attribute); the
            mapping is read when a layer is added or toggled, so it may grow later.
    """

    def __init__(self, handles: Mapping[str, Any]) -> None:
        self._handles = handles
        self._lock = threading.RLock()
        self._layers: dict[str, tuple[str, ...]] = {}
        self._on: dict[str, bool] = {}
        self._content: dict[str, bool] = {}

    @property
    def names(self) -> tuple[str, ...]:
        """The layers, in the order they were added."""
        with self._lock:
            return tuple(self._layers)

    def nodes(self, layer: str) -> tuple[str, ...]:
        """The nodes of ``layer``.

        Raises:
            InvalidInputError: No such layer.
        """
        with self._lock:
            return self._layers[self._check(layer)]

    def is_on(self, layer: str) -> bool:
        """Whether ``layer`` is switched on."""
        with self._lock:
            return self._on[self._check(layer)]

    def add(self, layer: str, nodes: Iterable[str], *, visible: bool = True) -> None:
        """Register ``layer`` over ``nodes`` (existing node names), on or off.

        Raises:
            InvalidInputError: An empty or already used name, an unknown node, no nodes.
        """
        names = tuple(nodes)
        with self._lock:
            if not isinstance(layer, str) or not layer or layer in self._layers:
                raise InvalidInputError(f"layer name {layer!r} is empty or already used")
            if not names:
                raise InvalidInputError(f"layer {layer!r} has no nodes")
            unknown = [n for n in names if n not in self._handles]
            if unknown:
                raise InvalidInputError(f"layer {layer!r}: unknown scene nodes {unknown}")
            self._layers[layer] = names
            self._on[layer] = bool(visible)
            for name in names:
                self._content.setdefault(name, bool(self._handles[name].visible))
                self._apply(name)

    def set(self, layer: str, on: bool) -> bool:
        """Switch ``layer`` on or off; True if that changed anything.

        Raises:
            InvalidInputError: No such layer.
        """
        with self._lock:
            layer = self._check(layer)
            if self._on[layer] == bool(on):
                return False
            self._on[layer] = bool(on)
            for name in self._layers[layer]:
                self._apply(name)
            return True

    def show(self, node: str, content: bool) -> None:
        """Set whether ``node`` has something to show; drawn only if its layers are on too."""
        with self._lock:
            self._content[node] = bool(content)
            self._apply(node)

    def drawn(self, node: str) -> bool:
        """Whether ``node`` is drawn now (its content and all its layers visible)."""
        with self._lock:
            return self._visible(node)

    def _check(self, layer: str) -> str:
        if layer not in self._layers:
            raise InvalidInputError(f"no layer {layer!r}; layers: {', '.join(self._layers)}")
        return layer

    def _visible(self, node: str) -> bool:
        content = self._content.get(node)
        if content is None:  # never set through show(): what the node shows now
            handle = self._handles.get(node)
            content = True if handle is None else bool(handle.visible)
        if not content:
            return False
        return all(self._on[layer] for layer, nodes in self._layers.items() if node in nodes)

    def _apply(self, node: str) -> None:
        handle = self._handles.get(node)
        if handle is not None:
            handle.visible = self._visible(node)
