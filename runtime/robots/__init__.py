"""The robot port and its backends: the `Robot` facade every command goes through, the fake robot
(in-process or a separate process over ZeroMQ), the NAOqi backend (libqi) and the NAOqi emulator
that tests it without a robot.

Imports only `runtime.core`.
"""
