"""The reversed tasks (thesis chapter 5): the robot plays a child with a chosen profile so that
therapists can train on it. Its scenario, the runner, the robot's decisions, perception scripts and
the simulated trainee.
"""
