"""OpenIGTLink bridge: 3D Slicer (OpenIGTLinkIF) as one more client of the supervision session.

* :mod:`server.igtl.protocol`: framing checks and the messages pyigtl lacks;
* :mod:`server.igtl.server`: the TCP server (a reader and a writer thread per client);
* :mod:`server.igtl.bridge`: what is streamed out and what the messages in do.

Started by the app's lifespan when ``Settings.igtl_port`` is set (``ppsr serve --igtl-port``).
"""

from __future__ import annotations

from server.igtl.bridge import IGTLBridge

__all__ = ["IGTLBridge"]
