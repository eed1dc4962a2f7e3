"""The embedded local Ray of ``platform.submit`` (driver side): what it binds.

- **Loopback only.** Ray binds its listeners by the node's address: on ``127.0.0.1`` every process
  (GCS, raylet, workers, driver, dashboard and its agent, runtime-env agent, monitor) listens on
  loopback, on any other address on all interfaces. ``ray.init(_node_ip_address="127.0.0.1")``
  alone does not do it: Ray replaces a loopback node address by the machine's network address
  (``resolve_ip_for_localhost``) unless its cluster mode is off, which is what
  ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` says (read when ``ray`` is imported, so set it early and
  in the environment the Ray processes inherit; see :func:`prepare_environment`). There is no
  ``RAY_NODE_IP_ADDRESS`` in Ray 2.60.
"""

from __future__ import annotations

import os
import sys

LOOPBACK = "127.0.0.1"
CLUSTER_MODE_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def prepare_environment() -> None:
    """Set what the embedded Ray reads from the environment; call it before ``import ray`` when you can.

    Safe after the import too: the flags Ray caches at import time are refreshed.
    """
    os.environ[CLUSTER_MODE_ENV] = "0"
    if "ray" in sys.modules:
        _refresh_ray_flags()


def _refresh_ray_flags() -> None:
    from ray._private import ray_constants

    ray_constants.ENABLE_RAY_CLUSTER = False  # read by services.get_node_ip_address at each call
