"""What logged sessions say in aggregate: the study's metrics per mode and task (`metrics`), and the
fit of the child-response model (eq. 3.14, `fitting`) to logged trials (`fit_logs`).

Imports only `runtime.core`, `runtime.log` (to read logs) and `runtime.planning`.
"""
