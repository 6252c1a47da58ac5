"""Scenario files of every kind: `load_scenario(path)` reads the file's `kind` and returns the loaded
program the session runs (storytelling: `runtime.provider`; receiver: `runtime.receiver`)."""
from __future__ import annotations

from runtime.provider.scenario import load_scenario

__all__ = ["load_scenario"]
