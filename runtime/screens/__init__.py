"""The two screens: the port, the fake backend, the browser backend with its page (`page/`), and the
screens check run before a child comes in.

Imports only `runtime.core`.
"""
