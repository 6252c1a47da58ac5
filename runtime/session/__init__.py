"""One session, whatever its kind: the contracts a scenario kind fulfils, the wiring of clock, bus,
recorder, robot, screens, wizard and runner, the safe stop on every exit path, and the consoles.
"""
