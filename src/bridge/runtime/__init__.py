"""Run time: connect a policy to a robot or the sim.

``ObsHistory`` (frames -> windows), ``run_episode`` (the closed loop), the ``Backend`` protocol and
its implementations (``SimBackend``, ``KinematicBackend``, ``FrankyBackend``), the openpi-protocol
``PolicyServer`` / ``PolicyClient`` / ``RemotePolicy``, and teleop recording.  Names are imported
lazily so ``bridge --help`` stays fast.
"""

from importlib import import_module

_EXPORTS = {
    "ObsHistory": "bridge.runtime.history",
    "HistoryConfig": "bridge.runtime.history",
    "TimingConfig": "bridge.runtime.timing",
    "run_episode": "bridge.runtime.loop",
    "LoopConfig": "bridge.runtime.loop",
    "EpisodeSummary": "bridge.runtime.loop",
    "load_log": "bridge.runtime.loop",
    "Backend": "bridge.runtime.backends",
    "RobotState": "bridge.runtime.backends",
    "SimBackend": "bridge.runtime.backends",
    "KinematicBackend": "bridge.runtime.backends",
    "RealtimeKinematicBackend": "bridge.runtime.backends",
    "FrankyBackend": "bridge.runtime.backends",
    "PolicyServer": "bridge.runtime.server",
    "ServerConfig": "bridge.runtime.server",
    "PolicyClient": "bridge.runtime.client",
    "RemotePolicy": "bridge.runtime.client",
    "ScriptedPolicy": "bridge.runtime.scripted_policy",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'bridge.runtime' has no attribute {name!r}")
