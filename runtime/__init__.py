"""nao-session: the session runtime (engine) for NAO in autism therapy research."""

__version__ = "0.1.0"
