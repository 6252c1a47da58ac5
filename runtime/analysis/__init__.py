"""What logged sessions say in aggregate: the study's metrics per mode and task, and the fit of the
child-response model (eq. 3.14) to logged trials.
"""
