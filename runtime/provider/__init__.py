"""The storytelling study (thesis chapter 2): the scenario and story files, the runner's state
machine (greeting, assessment, theme, main story, farewell), the modes, counterbalancing, the
assessed profile (eq. 2.1) and the simulated child.
"""
