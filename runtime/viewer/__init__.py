"""The rerun view: events converted into rerun rows and a blueprint, the live view (its own process),
and the replay of a logged session, which uses the same conversion.

Imports only `runtime.core` (and `runtime.log` to read a log back).
"""
