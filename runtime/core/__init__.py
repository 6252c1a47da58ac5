"""The engine's foundation: events and their log contract, the session clock (real or virtual), the event
bus, user errors, strict file validation, ZeroMQ CURVE security, and the facts read from events.

Imports nothing else of `runtime`: every other layer builds on it.
"""
