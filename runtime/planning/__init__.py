"""Optimal action sequences (thesis chapter 3): OAssistMe and its history-sensitive extensions, the
child-response model's parameters.

Imports only `runtime.core`.
"""
