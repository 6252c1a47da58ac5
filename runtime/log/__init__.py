"""The research log: the MCAP writer, the reader that checks every message against its schema, the
salvage of a killed writer's file, `recover`, and `inspect`'s reading of a log.

Imports only `runtime.core`.
"""
