"""Real-time control across processes: a controller server and its robot clients.

The paper tested its controllers "in real-time ... between the Matlab process and the robot
simulator (implemented by TCP/IP sockets)". Here ``python -m pipelines.serve`` holds trained
controllers behind a TCP socket; a robot (a real one, another simulator, or tmaze's own
closed loop with ``evaluator.engine=remote``) opens a session per robot and sends its sensor
vector every control step.

Modules: :mod:`~tmaze.serve.wire` (the versioned wire protocol, ``docs/serve.md``),
:mod:`~tmaze.serve.engine` (sessions and how they are stepped), :mod:`~tmaze.serve.server`
(the event loop), :mod:`~tmaze.serve.client` (the robot side), :mod:`~tmaze.serve.stage`
(what ``pipelines.serve`` runs), :mod:`~tmaze.serve.stats` (counters and latencies),
:mod:`~tmaze.serve.priority` (real-time scheduling for a control loop).
"""

from tmaze.serve.client import Client, RemoteError, RemotePolicy, RemoteSession, ServerGone, connect
from tmaze.serve.priority import set_realtime_priority

__all__ = [
    "Client",
    "RemoteError",
    "RemotePolicy",
    "RemoteSession",
    "ServerGone",
    "connect",
    "set_realtime_priority",
]
