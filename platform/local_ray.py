"""The embedded local Ray of ``platform.submit`` (driver side): what it binds, how it authenticates,
where it keeps its files, and that it is always an instance of its own.

- **Loopback only.** Ray binds its listeners by the node's address: on ``127.0.0.1`` every process
  (GCS, raylet, workers, driver, dashboard and its agent, runtime-env agent, monitor) listens on
  loopback, on any other address on all interfaces. ``ray.init(_node_ip_address="127.0.0.1")``
  alone does not do it: Ray replaces a loopback node address by the machine's network address
  (``resolve_ip_for_localhost``) unless its cluster mode is off, which is what
  ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0`` says (read when ``ray`` is imported, so set it early and
  in the environment the Ray processes inherit; see :func:`prepare_environment`). There is no
  ``RAY_NODE_IP_ADDRESS`` in Ray 2.60.
- **Token authentication, always.** ``RAY_AUTH_MODE=disabled`` in the user's environment started it
  open to any client that reaches a port (a task ran, the Jobs API answered); the embedded Ray
  forces ``token`` (Ray's token file, ``~/.ray/auth_token`` unless ``RAY_AUTH_TOKEN_PATH`` says
  otherwise, created on first use with mode 0600) and refuses to start if Ray still has it off.
- **A private temp dir.** Ray's default ``/tmp/ray`` is world-writable without the sticky bit, and
  Ray makes every dir it creates there mode 0777 (``try_make_directory_shared``), its ``_temp_dir``
  too; so the embedded Ray's temp dir is ``<base>/racing-ray-<uid>/ray`` inside a dir of mode 0700
  owned by the user (``base`` is ``$RAY_TMPDIR``, ``$TMPDIR`` or ``/tmp``, as for Ray), short
  enough for Ray's Unix sockets (107 bytes). Not ``$XDG_RUNTIME_DIR``: a small tmpfs that systemd
  empties at logout, under a training left running.
- **Its own instance.** ``ray.init(address="local")``: without it Ray reads ``ray_current_cluster``
  in its temp dir and attaches to the cluster a ``ray start`` on this machine recorded there, or
  fails with a traceback when that cluster has died and left the file behind.
- **Its own ports.** Every port Ray picks itself is free, but ``ray.init`` gives the dashboard
  agent's HTTP server (its Jobs API) Ray's fixed default 52365 and offers no argument to change it
  (``ray start`` has ``--dashboard-agent-listen-port``): a second embedded Ray on the machine —
  another user's, a second terminal, a second test worker — found it taken and ran without that
  server. :func:`own_agent_port` gives each embedded instance a free loopback port instead.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import stat
import sys
from collections.abc import Iterator
from pathlib import Path

from sim.errors import BadInputError, InfrastructureError

log = logging.getLogger(__name__)

LOOPBACK = "127.0.0.1"
CLUSTER_MODE_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
AUTH_MODE_ENV = "RAY_AUTH_MODE"
# sun_path holds 107 bytes; Ray's longest socket is <temp>/session_<date>_<time>_<us>_<pid>/sockets/plasma_store
_SOCKET_SUFFIX_LEN = len("/ray/session_2026-12-16_16-07-46_862415_4194304/sockets/plasma_store")
UNIX_SOCKET_PATH_MAX = 107


def prepare_environment() -> None:
    """Set what the embedded Ray reads from the environment; call it before ``import ray`` when you can.

    Safe after the import too: the flags Ray caches at import time are refreshed.
    """
    os.environ[CLUSTER_MODE_ENV] = "0"
    given = os.environ.get(AUTH_MODE_ENV)
    if given is not None and given.lower() != "token":
        log.warning("%s=%s ignored: the embedded Ray always uses token authentication", AUTH_MODE_ENV, given)
    os.environ[AUTH_MODE_ENV] = "token"
    if "ray" in sys.modules:
        _refresh_ray_flags()


def _refresh_ray_flags() -> None:
    from ray._private import ray_constants
    from ray._raylet import Config

    ray_constants.ENABLE_RAY_CLUSTER = False  # read by services.get_node_ip_address at each call
    Config.initialize("")  # Ray's C++ config re-reads RAY_AUTH_MODE (what Ray itself does to turn auth on)


def check_token_auth() -> None:
    """Refuse to go on without token authentication (exit 2, naming the variable)."""
    from ray._private.authentication.authentication_utils import is_token_auth_enabled

    if not is_token_auth_enabled():
        raise BadInputError("token authentication could not be turned on for the embedded Ray; unset it or set it "
                            "to 'token'", where=AUTH_MODE_ENV)


def ray_temp_dir() -> Path:
    """The embedded Ray's ``_temp_dir``: ``ray/`` inside :func:`private_dir` (Ray creates it, mode 0777)."""
    return private_dir() / "ray"


def private_dir_path() -> Path:
    """``<base>/racing-ray-<uid>``, or under ``/tmp`` where ``base`` is too long for Ray's Unix sockets."""
    base = os.environ.get("RAY_TMPDIR") or os.environ.get("TMPDIR") or "/tmp"
    path = Path(base) / f"racing-ray-{os.getuid()}"
    if len(str(path)) + _SOCKET_SUFFIX_LEN > UNIX_SOCKET_PATH_MAX:
        log.warning("%s is too long for Ray's Unix sockets; using /tmp instead", path)
        path = Path("/tmp") / f"racing-ray-{os.getuid()}"
    return path


def private_dir() -> Path:
    """:func:`private_dir_path`, created mode 0700; refused if it exists and is not a private dir of ours."""
    path = private_dir_path()
    try:
        path.mkdir(mode=0o700, parents=False)
    except FileExistsError:
        pass
    except OSError as exc:
        raise InfrastructureError(f"cannot create Ray's temp dir {path}: {exc}") from exc
    info = path.lstat()
    if not stat.S_ISDIR(info.st_mode) or info.st_uid != os.getuid():
        raise InfrastructureError(f"{path} exists but is not a directory owned by you (uid {os.getuid()}); "
                                  "remove it, or set RAY_TMPDIR to another base directory")
    if stat.S_IMODE(info.st_mode) != 0o700:
        path.chmod(0o700)  # umask, or an older run's mode
    return path


def free_loopback_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((LOOPBACK, 0))
        return int(probe.getsockname()[1])


@contextlib.contextmanager
def own_agent_port() -> Iterator[int]:
    """While ``ray.init`` runs in this block, the node it starts gives its dashboard agent's HTTP
    server a free loopback port rather than Ray's fixed 52365 (see the module's notes): the default
    of ``RayParams.dashboard_agent_listen_port``, the one parameter ``ray.init`` does not pass on
    (Ray 2.60), is replaced for the block and restored after it."""
    from ray._private import parameter

    init = parameter.RayParams.__init__
    port = free_loopback_port()

    def with_port(self, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        kwargs.setdefault("dashboard_agent_listen_port", port)
        init(self, *args, **kwargs)

    parameter.RayParams.__init__ = with_port
    try:
        yield port
    finally:
        parameter.RayParams.__init__ = init
